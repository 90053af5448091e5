"""Checks of what reaches the policy (after its preprocessor), so bad input fails at the door.

`check_batch` raises `BatchError` (a ValueError) naming the key, what was expected and what was
given, instead of a shape error from deep inside attention. Handled, not refused (documented in
the README and tested):

- a camera the config lists but the robot lacks: pass any image for it with
  `<key>_padding_mask` False (SmolVLA's own mechanism); a missing camera without its mask is refused;
- a camera key the config does not list: ignored, with one warning naming it;
- an image of another size: resized with padding to `resize_imgs_with_padding`, as SmolVLA does;
- an over-long instruction: the preprocessor truncates it to `tokenizer_max_length` tokens;
- float16 / float64 / bfloat16 images, state or actions: converted to float32.
"""

from __future__ import annotations

import logging

import torch
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from torch import Tensor

logger = logging.getLogger(__name__)
_warned: set[str] = set()


class BatchError(ValueError):
    """A batch the policy cannot use; the message names the key, the expectation and the value."""


def _describe(value) -> str:
    if isinstance(value, Tensor):
        return f"tensor {tuple(value.shape)} {str(value.dtype).removeprefix('torch.')}"
    return type(value).__name__


def _tensor(batch: dict, key: str, ndims: tuple[int, ...], what: str) -> Tensor:
    value = batch[key]
    if not isinstance(value, Tensor):
        raise BatchError(f"{key}: expected a tensor ({what}); got {_describe(value)}.")
    if value.ndim not in ndims:
        raise BatchError(f"{key}: expected {what}; got {_describe(value)}.")
    return value


def _finite(key: str, value: Tensor) -> None:
    if value.is_floating_point() and not torch.isfinite(value).all():
        rows = sorted({int(i) for i in (~torch.isfinite(value)).flatten(1).any(1).nonzero().flatten()})
        kind = "NaN" if torch.isnan(value).any() else "inf"
        raise BatchError(f"{key}: contains {kind} (batch rows {rows[:8]}); every value must be finite.")


IMAGE = "B x 3 x H x W float in [0, 1] (or B x T x 3 x H x W)"


def _check_image(key: str, value: Tensor, config) -> None:
    what = IMAGE
    if value.ndim not in (4, 5):
        raise BatchError(f"{key}: expected {what}; got {_describe(value)}.")
    channels = value.shape[-3]
    if channels != 3:
        hint = " (channels last? use image.permute(0, 3, 1, 2))" if value.shape[-1] == 3 else ""
        raise BatchError(f"{key}: expected 3 channels at dim -3 ({what}); got {_describe(value)}{hint}.")
    if not value.is_floating_point():
        raise BatchError(f"{key}: expected a float image in [0, 1]; got {_describe(value)} (use image.float() / 255).")
    _finite(key, value)
    low, high = value.min().item(), value.max().item()
    if low < -1e-3 or high > 1 + 1e-3:
        raise BatchError(
            f"{key}: expected values in [0, 1]; got [{low:.3g}, {high:.3g}] (0-255 images: divide by 255; "
            "the policy maps [0, 1] to SigLIP's [-1, 1] itself)."
        )
    expected = tuple(config.image_features[key].shape[-2:])
    if config.resize_imgs_with_padding is None and tuple(value.shape[-2:]) != expected:
        raise BatchError(
            f"{key}: expected images of {expected[0]} x {expected[1]} (resize_imgs_with_padding is None); "
            f"got {tuple(value.shape[-2:])}."
        )


def _check_cameras(batch: dict, config) -> list[str]:
    cameras = [k for k in config.image_features if "empty_camera" not in k]
    missing = [k for k in cameras if k not in batch]
    if missing:
        raise BatchError(
            f"missing camera(s) {missing}: the policy expects {cameras}; the batch has "
            f"{sorted(k for k in batch if k.startswith('observation.image'))}. For a camera the robot lacks, pass "
            "any image with '<key>_padding_mask' = False (it is then masked out)."
        )
    extra = [
        k
        for k in batch
        if k.startswith("observation.image") and not k.endswith("_padding_mask") and k not in config.image_features
    ]
    for k in extra:
        if k not in _warned:
            _warned.add(k)
            logger.warning("RetoVLA: camera key %s is not in the policy's input features %s; ignored.", k, cameras)
    for k in cameras:
        _check_image(k, _tensor(batch, k, (4, 5), IMAGE), config)
        mask = batch.get(f"{k}_padding_mask")
        if mask is not None and (not isinstance(mask, Tensor) or mask.ndim != 1):
            raise BatchError(f"{k}_padding_mask: expected a B bool tensor; got {_describe(mask)}.")
    return cameras


def _check_state(batch: dict, config) -> None:
    if OBS_STATE not in batch:
        raise BatchError(f"missing {OBS_STATE}: the policy needs the robot state (B x {_state_dim(config)}).")
    state = _tensor(batch, OBS_STATE, (2, 3), f"B x {_state_dim(config)} float")
    if not state.is_floating_point():
        raise BatchError(f"{OBS_STATE}: expected float; got {_describe(state)}.")
    expected = _state_dim(config)
    if state.shape[-1] > config.max_state_dim:
        raise BatchError(
            f"{OBS_STATE}: {state.shape[-1]} dims exceed max_state_dim = {config.max_state_dim}; "
            "raise --policy.max_state_dim (a new model) or select fewer state dims."
        )
    if expected is not None and state.shape[-1] != expected:
        raise BatchError(f"{OBS_STATE}: expected {expected} dims (the policy's input feature); got {state.shape[-1]}.")
    _finite(OBS_STATE, state)


def _state_dim(config) -> int | None:
    feature = config.robot_state_feature
    return None if feature is None else feature.shape[-1]


def _check_language(batch: dict, config, vocab_size: int | None) -> None:
    for key in (OBS_LANGUAGE_TOKENS, OBS_LANGUAGE_ATTENTION_MASK):
        if key not in batch:
            raise BatchError(
                f"missing {key}: the instruction is tokenised by the policy's preprocessor (pass 'task' through "
                "make_retovla_pre_post_processors / the saved policy_preprocessor)."
            )
    tokens = _tensor(batch, OBS_LANGUAGE_TOKENS, (2,), "B x L integer token ids")
    mask = _tensor(batch, OBS_LANGUAGE_ATTENTION_MASK, (2,), "B x L bool")
    if tokens.dtype not in (torch.int64, torch.int32):
        raise BatchError(f"{OBS_LANGUAGE_TOKENS}: expected int64 token ids; got {_describe(tokens)}.")
    if mask.dtype != torch.bool:
        raise BatchError(f"{OBS_LANGUAGE_ATTENTION_MASK}: expected a bool mask; got {_describe(mask)}.")
    if mask.shape != tokens.shape:
        raise BatchError(
            f"{OBS_LANGUAGE_ATTENTION_MASK}: expected the tokens' shape {tuple(tokens.shape)}; got {tuple(mask.shape)}."
        )
    if tokens.shape[1] > config.tokenizer_max_length:
        raise BatchError(
            f"{OBS_LANGUAGE_TOKENS}: {tokens.shape[1]} tokens exceed tokenizer_max_length = "
            f"{config.tokenizer_max_length}; the preprocessor truncates instructions to that length."
        )
    if tokens.numel() and (tokens.min() < 0 or (vocab_size is not None and tokens.max() >= vocab_size)):
        raise BatchError(
            f"{OBS_LANGUAGE_TOKENS}: token ids must lie in [0, {vocab_size}); got [{int(tokens.min())}, "
            f"{int(tokens.max())}] (tokenised with another tokenizer?)."
        )
    empty = [int(i) for i in (~mask.bool().any(1)).nonzero().flatten()]
    if tokens.shape[1] == 0 or empty:
        raise BatchError(
            f"{OBS_LANGUAGE_ATTENTION_MASK}: batch rows {empty or 'all'} have no instruction token; "
            "give every sample a task instruction."
        )


def _check_action(batch: dict, config) -> None:
    if ACTION not in batch:
        raise BatchError(f"missing {ACTION}: training needs the action chunk (B x {config.chunk_size} x A).")
    action = _tensor(batch, ACTION, (3,), f"B x {config.chunk_size} x A float")
    expected = config.action_feature.shape[-1]
    if action.shape[-1] > config.max_action_dim:
        raise BatchError(
            f"{ACTION}: {action.shape[-1]} dims exceed max_action_dim = {config.max_action_dim}; raise "
            "--policy.max_action_dim (a new model)."
        )
    if action.shape[-1] != expected or action.shape[1] != config.chunk_size:
        raise BatchError(f"{ACTION}: expected B x {config.chunk_size} x {expected}; got {_describe(action)}.")
    _finite(ACTION, action)
    pad = batch.get("action_is_pad")
    if pad is not None and (not isinstance(pad, Tensor) or tuple(pad.shape) != tuple(action.shape[:2])):
        raise BatchError(f"action_is_pad: expected {tuple(action.shape[:2])} bool; got {_describe(pad)}.")


def check_batch(batch: dict, config, training: bool = False, vocab_size: int | None = None) -> dict:
    """`batch` with float16/float64 images, state and action as float32, or `BatchError` unless it is
    what the policy's forward (training) or action selection needs."""
    if not isinstance(batch, dict):
        raise BatchError(f"expected a dict batch of tensors; got {_describe(batch)}.")
    batch = dict(batch)
    for key in [*config.image_features, OBS_STATE, ACTION]:
        value = batch.get(key)
        if isinstance(value, Tensor) and value.dtype in (torch.float16, torch.float64, torch.bfloat16):
            batch[key] = value.float()
    cameras = _check_cameras(batch, config)
    _check_state(batch, config)
    _check_language(batch, config, vocab_size)
    keys = [*cameras, OBS_STATE, OBS_LANGUAGE_TOKENS]
    if training:
        _check_action(batch, config)
        keys.append(ACTION)
    sizes = {k: batch[k].shape[0] for k in keys}
    if len(set(sizes.values())) > 1:
        raise BatchError(f"batch sizes differ between keys: {sizes}; every key needs the same batch size.")
    return batch
