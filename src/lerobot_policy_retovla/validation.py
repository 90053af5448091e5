"""Checks of what reaches the policy, so bad input fails at the door.

`check_batch` checks the batch the model gets (after its preprocessor); `check_observation` checks a
raw observation before the preprocessor (run by `processor_retovla.RawObservationCheckStep`, the first
step after renaming, so LeRobot's normalizer and tokenizer never see a malformed one), and
`check_action` what the postprocessor gets. Each raises `BatchError` (a ValueError) naming the key,
what was expected and what was given, instead of a shape error from deep inside LeRobot or attention.
Handled, not refused (documented in the README and tested):

- a camera the config lists but the robot lacks: pass any image for it with
  `<key>_padding_mask` False (SmolVLA's own mechanism); a missing camera without its mask is refused;
- a camera key the config does not list: ignored, with one warning naming it;
- an image of another size: resized with padding to `resize_imgs_with_padding`, as SmolVLA does;
- an over-long instruction: the preprocessor truncates it to `tokenizer_max_length` tokens;
- float16 / float64 / bfloat16 images, state or actions: converted to float32.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from torch import Tensor

logger = logging.getLogger(__name__)
_warned: set[str] = set()


class BatchError(ValueError):
    """A batch the policy cannot use; the message names the key, the expectation and the value."""


@dataclass(frozen=True)
class InputSpec:
    """What the policy reads, from its config: the cameras (empty cameras left out), each camera's
    required H x W (None where images are resized with padding), the state width and its maximum."""

    cameras: tuple[str, ...]
    image_sizes: dict[str, tuple[int, int]] | None
    state_dim: int | None
    max_state_dim: int

    @classmethod
    def from_config(cls, config) -> InputSpec:
        cameras = tuple(k for k in config.image_features if "empty_camera" not in k)
        sizes = None
        if config.resize_imgs_with_padding is None:
            sizes = {k: tuple(config.image_features[k].shape[-2:]) for k in cameras}
        feature = config.robot_state_feature
        return cls(cameras, sizes, None if feature is None else feature.shape[-1], config.max_state_dim)


def _describe(value) -> str:
    if isinstance(value, Tensor):
        return f"tensor {tuple(value.shape)} {str(value.dtype).removeprefix('torch.')}"
    if type(value).__module__ == "numpy":
        return f"numpy {type(value).__name__} {getattr(value, 'shape', '')} (convert with torch.from_numpy)"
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


IMAGE = "B x 3 x H x W, float in [0, 1] or uint8 (or B x T x 3 x H x W)"


def _check_image(key: str, value: Tensor, expected: tuple[int, int] | None) -> None:
    what = IMAGE
    if value.ndim not in (4, 5):
        raise BatchError(f"{key}: expected {what}; got {_describe(value)}.")
    channels = value.shape[-3]
    if channels != 3:
        hint = " (channels last? use image.permute(0, 3, 1, 2))" if value.shape[-1] == 3 else ""
        raise BatchError(f"{key}: expected 3 channels at dim -3 ({what}); got {_describe(value)}{hint}.")
    if value.dtype == torch.uint8:  # LeRobot 0.7's loader sends uint8; SmolVLA's prepare_images divides by 255
        _check_size(key, value, expected)
        return
    if not value.is_floating_point():
        raise BatchError(
            f"{key}: expected a float image in [0, 1] or a uint8 one; got {_describe(value)} "
            "(use image.float() / 255 or image.to(torch.uint8))."
        )
    _finite(key, value)
    low, high = value.min().item(), value.max().item()
    if low < -1e-3 or high > 1 + 1e-3:
        raise BatchError(
            f"{key}: expected values in [0, 1]; got [{low:.3g}, {high:.3g}] (0-255 images: divide by 255; "
            "the policy maps [0, 1] to SigLIP's [-1, 1] itself)."
        )
    _check_size(key, value, expected)


def _check_size(key: str, value: Tensor, expected: tuple[int, int] | None) -> None:
    if expected is not None and tuple(value.shape[-2:]) != tuple(expected):
        raise BatchError(
            f"{key}: expected images of {expected[0]} x {expected[1]} (resize_imgs_with_padding is None); "
            f"got {tuple(value.shape[-2:])}."
        )


def _check_cameras(batch: dict, spec: InputSpec, known: set[str]) -> list[str]:
    cameras = list(spec.cameras)
    missing = [k for k in cameras if k not in batch]
    if missing:
        raise BatchError(
            f"missing camera(s) {missing}: the policy expects {cameras}; the batch has "
            f"{sorted(k for k in batch if k.startswith('observation.image'))}. For a camera the robot lacks, pass "
            "any image with '<key>_padding_mask' = False (it is then masked out)."
        )
    extra = [
        k for k in batch if k.startswith("observation.image") and not k.endswith("_padding_mask") and k not in known
    ]
    for k in extra:
        if k not in _warned:
            _warned.add(k)
            logger.warning("RetoVLA: camera key %s is not in the policy's input features %s; ignored.", k, cameras)
    for k in cameras:
        _check_image(k, _tensor(batch, k, (4, 5), IMAGE), None if spec.image_sizes is None else spec.image_sizes[k])
        mask = batch.get(f"{k}_padding_mask")
        if mask is not None and (not isinstance(mask, Tensor) or mask.ndim != 1):
            raise BatchError(f"{k}_padding_mask: expected a B bool tensor; got {_describe(mask)}.")
    return cameras


def _check_state(batch: dict, spec: InputSpec) -> None:
    expected = spec.state_dim
    if OBS_STATE not in batch:
        raise BatchError(f"missing {OBS_STATE}: the policy needs the robot state (B x {expected}).")
    state = _tensor(batch, OBS_STATE, (2, 3), f"B x {expected} float")
    if not state.is_floating_point():
        raise BatchError(f"{OBS_STATE}: expected float; got {_describe(state)}.")
    if state.shape[-1] > spec.max_state_dim:
        raise BatchError(
            f"{OBS_STATE}: {state.shape[-1]} dims exceed max_state_dim = {spec.max_state_dim}; "
            "raise --policy.max_state_dim (a new model) or select fewer state dims."
        )
    if expected is not None and state.shape[-1] != expected:
        raise BatchError(f"{OBS_STATE}: expected {expected} dims (the policy's input feature); got {state.shape[-1]}.")
    _finite(OBS_STATE, state)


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
    spec = InputSpec.from_config(config)
    cameras = _check_cameras(batch, spec, set(config.image_features))
    _check_state(batch, spec)
    _check_language(batch, config, vocab_size)
    keys = [*cameras, OBS_STATE, OBS_LANGUAGE_TOKENS]
    if training:
        _check_action(batch, config)
        keys.append(ACTION)
    _same_batch_size({k: batch[k].shape[0] for k in keys})
    return batch


def _same_batch_size(sizes: dict[str, int]) -> None:
    if len(set(sizes.values())) > 1:
        raise BatchError(f"batch sizes differ between keys: {sizes}; every key needs the same batch size.")


# ------------------------------------------------------------------ raw observations and actions
def check_observation(observation: dict, task, spec: InputSpec) -> None:
    """A raw observation, as a robot or an env loop hands it to the preprocessor: images 3 x H x W or
    B x 3 x H x W, float in [0, 1] or uint8, the state D or B x D, `task` a string or one per batch row.
    Raises `BatchError` naming the key; changes nothing (the preprocessor batches and converts)."""
    if not isinstance(observation, dict):
        raise BatchError(f"expected the observation as a dict of tensors; got {_describe(observation)}.")
    known = set(spec.cameras)
    view = dict(observation)
    for key in [*spec.cameras, OBS_STATE]:  # unbatched (one sample) -> B = 1, as the preprocessor will batch it
        value = view.get(key)
        if not isinstance(value, Tensor) and key in view:
            raise BatchError(f"{key}: expected a torch tensor; got {_describe(value)}.")
        if isinstance(value, Tensor) and value.ndim == (3 if key != OBS_STATE else 1):
            view[key] = value[None]
    cameras = _check_cameras(view, spec, known | {k for k in view if "empty_camera" in k})
    _check_state(view, spec)
    sizes = {k: view[k].shape[0] for k in [*cameras, OBS_STATE]}
    _same_batch_size(sizes)
    _check_task(task, next(iter(sizes.values())))


def _check_task(task, batch_size: int) -> None:
    how = "pass the instruction as 'task': a string, or a list of one string per batch row"
    if task is None:
        raise BatchError(f"missing task: the policy is conditioned on a language instruction; {how}.")
    tasks = [task] if isinstance(task, str) else task
    if not isinstance(tasks, list | tuple) or not all(isinstance(t, str) for t in tasks):
        raise BatchError(f"task: expected a string or a list of strings; got {_describe(task)} ({how}).")
    if len(tasks) != batch_size:
        raise BatchError(f"task: {len(tasks)} instructions for a batch of {batch_size}; {how}.")
    empty = [i for i, t in enumerate(tasks) if not t.strip()]
    if empty:
        raise BatchError(f"task: rows {empty} are empty; give every sample an instruction.")


def check_action(action, action_dim: int) -> None:
    """What the postprocessor gets: a float action A, B x A or B x T x A with A = `action_dim`, finite."""
    if not isinstance(action, Tensor):
        raise BatchError(f"{ACTION}: expected a tensor (B x {action_dim}); got {_describe(action)}.")
    if action.ndim not in (1, 2, 3) or action.shape[-1] != action_dim:
        raise BatchError(
            f"{ACTION}: expected B x {action_dim} (or B x T x {action_dim}), the policy's action feature; got "
            f"{_describe(action)}. An action of another width cannot be unnormalised with this checkpoint's stats."
        )
    if not action.is_floating_point():
        raise BatchError(f"{ACTION}: expected float; got {_describe(action)}.")
    _finite(ACTION, action if action.ndim > 1 else action[None])


def check_dataset_features(config, features: dict) -> None:
    """At the start of training (LeRobot passes the dataset's metadata to the policy): the dataset's
    state and action widths must fit the policy. LeRobot compares the cameras itself (unless a rename
    map is given) but not these; a checkpoint's config fixes the state width, the dataset gives it.
    `features` is `LeRobotDatasetMetadata.features` ({key: {"shape": [...], ...}})."""
    spec = InputSpec.from_config(config)
    state = features.get(OBS_STATE, {}).get("shape")
    if state and spec.state_dim is not None and state[-1] != spec.state_dim:
        raise BatchError(
            f"the dataset's {OBS_STATE} is {state[-1]} wide, the policy's input feature {spec.state_dim} (its "
            "config, e.g. from --policy.pretrained_path). Train on a dataset with that state, or start a new policy "
            "from this dataset (without --policy.pretrained_path, or with --policy.input_features unset)."
        )
    for key, limit, flag in (
        (OBS_STATE, config.max_state_dim, "max_state_dim"),
        (ACTION, config.max_action_dim, "max_action_dim"),
    ):
        shape = features.get(key, {}).get("shape")
        if shape and shape[-1] > limit:
            raise BatchError(
                f"the dataset's {key} is {shape[-1]} wide, more than {flag} = {limit}; raise --policy.{flag} "
                "(a new model: the pretrained projections have that width)."
            )
