"""RetoVLA = LeRobot's SmolVLA + register tokens in the action expert's cross-attention.

Follows LeRobot 0.7 (`lerobot.policies.smolvla`). Data flow of one observation:

  images --SigLIP+connector--> P (B x N x D_vlm) --SpatialContextAggregator--> R_scene (B x K x D_vlm)   eq. 1
  R_scene --RegisterInjection--> {layer l: sigmoid(g) K_reg, sigmoid(g) V_reg}  (B x K x H_kv x d_head)
  expert cross-attention at layer l: keys [K_vlm ; sigmoid(g) K_reg], values [V_vlm ; sigmoid(g) V_reg]   eq. 2-3
  (register_gate "logit" / "query": K_reg, V_reg unscaled, log gate added to the register logits; registers.py)

R_scene and the register K/V are computed in `embed_prefix`, i.e. once per observation together with
the VLM prefix, and reused by every flow-matching step, as the prefix K/V cache is. With K = 0 no
module is added and every override defers to LeRobot's code, so the model is LeRobot's SmolVLA bit for bit
(tested against LeRobot's own forward and sampling).
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Unpack

import safetensors.torch
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy, RTCActionSelectKwargs, _missing_keys
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy, VLAFlowMatching
from lerobot.policies.smolvla.smolvlm_with_expert import SmolVLMWithExpertModel
from lerobot.utils.device_utils import resolve_safetensors_device
from lerobot.utils.import_utils import require_package
from torch import Tensor

from .configuration_retovla import RetoVLAConfig
from .cpu_bfloat16 import slow_bfloat16_message
from .fast_inference import ChunkPlan, release, sdpa_attention
from .registers import RegisterInjection, SpatialContextAggregator, append_registers, register_logit_bias
from .validation import check_batch, check_dataset_features

logger = logging.getLogger(__name__)

#: State-dict prefixes of the parameters RetoVLA adds to SmolVLA (all of them; nothing else is new).
REGISTER_PREFIXES = ("model.spatial_aggregator.", "model.register_injection.")
TRAINING_RNG_FILE = "training_rng.safetensors"
_HUB_KWARGS = ("force_download", "resume_download", "proxies", "token", "cache_dir", "local_files_only", "revision")


class RetoVLMWithExpertModel(SmolVLMWithExpertModel):
    """SmolVLA's VLM + action expert, whose expert cross-attention also sees the register K/V.

    Adds behaviour only, no weights: `RetoVLAFlowMatching` re-classes the instance that LeRobot's
    `VLAFlowMatching.__init__` builds (LeRobot hard-codes `SmolVLMWithExpertModel` there).
    """

    #: {layer index: (sigmoid(g) K_reg, sigmoid(g) V_reg)} for the current observation; set by
    #: `RetoVLAFlowMatching.embed_prefix`, read by the cross-attention layers until the next prefix.
    register_kv: dict[int, tuple[Tensor, Tensor]] | None = None
    #: With a logit-form gate ("logit", "query"): (layer, normed expert hidden states B x Q x D_exp) ->
    #: log gate (0-d or B x Q x 1), `RegisterInjection.log_gate`; None for the scalar gate. Set with register_kv.
    register_log_gate: Callable | None = None
    #: Analysis hook (None = off, no cost): called as recorder(layer, mask, query, keys, values,
    #: num_registers, logit_bias) at every expert cross-attention, after the registers are appended;
    #: logit_bias (B x Q x L float32, see `register_logit_bias`) is None for the scalar gate.
    attention_recorder: Callable | None = None
    #: Camera of each prefix position (L_prefix long: camera index in `config.image_features` order,
    #: -1 for language, state and special tokens), set with the prefix when recording.
    prefix_camera_index: Tensor | None = None
    _image_features: list[Tensor] | None = None  # collects P while a prefix is embedded
    _cross: tuple[int, int, tuple[Tensor, Tensor] | None, Tensor | None] | None = None

    def embed_image(self, image: Tensor) -> Tensor:
        """LeRobot's image embedding (B x 3 x H x W -> B x N_img x D_vlm), also kept as P when asked."""
        features = super().embed_image(image)
        if self._image_features is not None:
            self._image_features.append(features)
        return features

    def forward_cross_attn_layer(self, model_layers, inputs_embeds, layer_idx, *args, **kwargs):
        registers = (self.register_kv or {}).get(layer_idx)
        if registers is None and self.attention_recorder is None:
            return super().forward_cross_attn_layer(model_layers, inputs_embeds, layer_idx, *args, **kwargs)
        # LeRobot calls the attention interface twice in a cross-attention layer when it runs
        # without cache (training: VLM prefix self-attention, then the expert's cross-attention) and
        # once with a filled cache (denoising: the expert only). The expert's call is the last one.
        prefix_too = len(inputs_embeds) == 2 and not kwargs.get("past_key_values")
        log_gate = None
        if registers is not None and self.register_log_gate is not None:
            expert = model_layers[1][layer_idx]  # x_i as LeRobot computes it for the expert's q_proj
            hidden = expert.input_layernorm(inputs_embeds[1]).to(expert.self_attn.q_proj.weight.dtype)
            log_gate = self.register_log_gate(layer_idx, hidden)
        self._cross = (1 if prefix_too else 0, layer_idx, registers, log_gate)
        try:
            return super().forward_cross_attn_layer(model_layers, inputs_embeds, layer_idx, *args, **kwargs)
        finally:
            self._cross = None

    #: Set by `RetoVLAFlowMatching` while it runs its fast inference path (see fast_inference.py).
    fast_attention: bool = False

    def get_attention_interface(self) -> Callable:
        attend = sdpa_attention if self.fast_attention else super().get_attention_interface()
        if self._cross is None:
            return attend
        expert_call, layer_idx, registers, log_gate = self._cross
        calls = itertools.count()

        def attend_with_registers(mask, batch_size, head_dim, query, keys, values):
            if next(calls) != expert_call:
                return attend(mask, batch_size, head_dim, query, keys, values)
            num_registers, bias = 0, None
            if registers is not None:
                # No RoPE on the register keys: registers summarise the whole scene and have no
                # position (as DINOv2's registers get no position embedding). An unrotated key acts
                # as a key at relative position 0 of the expert's queries, whose positions start at 0.
                keys, values, mask = append_registers(keys, values, mask, *registers)
                num_registers = registers[0].shape[1]
                if log_gate is not None:
                    bias = register_logit_bias(log_gate, mask, num_registers)
            if self.attention_recorder is not None:
                self.attention_recorder(layer_idx, mask, query, keys, values, num_registers, bias)
            if bias is None:
                return attend(mask, batch_size, head_dim, query, keys, values)
            biased = sdpa_attention if self.fast_attention else self.eager_attention_with_bias
            return biased(mask, batch_size, head_dim, query, keys, values, bias)

        return attend_with_registers

    def eager_attention_with_bias(self, attention_mask, batch_size, head_dim, query, keys, values, logit_bias):
        """LeRobot's `eager_attention_forward` with `logit_bias` (B x Q x L, float32) added to the scaled
        logits before masking: the logit-form gates. Step for step the same ops otherwise (a zero bias
        gives LeRobot's output bit for bit, tested)."""
        heads, kv_heads = self.num_attention_heads, self.num_key_value_heads
        length = keys.shape[1]
        keys = keys[:, :, :, None, :].expand(batch_size, length, kv_heads, heads // kv_heads, head_dim)
        keys = keys.reshape(batch_size, length, heads, head_dim)
        values = values[:, :, :, None, :].expand(batch_size, length, kv_heads, heads // kv_heads, head_dim)
        values = values.reshape(batch_size, length, heads, head_dim)
        query, keys = query.to(dtype=torch.float32).transpose(1, 2), keys.to(dtype=torch.float32).transpose(1, 2)
        logits = torch.matmul(query, keys.transpose(2, 3))
        logits *= head_dim**-0.5
        logits = logits.to(dtype=torch.float32) + logit_bias[:, None]
        logits = torch.where(attention_mask[:, None, :, :], logits, torch.finfo(logits.dtype).min)
        probs = torch.nn.functional.softmax(logits, dim=-1).to(dtype=values.dtype)
        out = torch.matmul(probs, values.permute(0, 2, 1, 3)).permute(0, 2, 1, 3)
        return out.reshape(batch_size, -1, heads * head_dim)


class RetoVLAFlowMatching(VLAFlowMatching):
    """LeRobot's `VLAFlowMatching` with the Spatial Context Aggregator and the register injection."""

    def __init__(self, config: RetoVLAConfig, rtc_processor=None):
        super().__init__(config, rtc_processor=rtc_processor)
        vlm = self.vlm_with_expert
        vlm.__class__ = RetoVLMWithExpertModel  # adds methods only (see its docstring)
        self.spatial_aggregator: SpatialContextAggregator | None = None
        self.register_injection: RegisterInjection | None = None
        k = config.num_register_tokens
        if k == 0:
            return
        d_vlm = vlm.config.text_config.hidden_size
        expert = vlm.lm_expert.config
        self.spatial_aggregator = SpatialContextAggregator(
            d_vlm,
            num_registers=k,
            num_heads=config.aggregator_num_heads or vlm.config.text_config.num_attention_heads,
            init_std=config.register_init_std,
        )
        self.register_injection = RegisterInjection(
            d_vlm,
            num_kv_heads=expert.num_key_value_heads,
            head_dim=expert.head_dim,
            layers=config.injected_layers(vlm.num_vlm_layers),
            gate_init=config.gate_init,
            gate=config.register_gate,
            expert_dim=expert.hidden_size,
        )

    def embed_prefix(self, images, img_masks, lang_tokens, lang_masks, state: Tensor = None):
        """LeRobot's prefix embedding; with registers, also R_scene and the register K/V (eq. 1-3)."""
        vlm = self.vlm_with_expert
        vlm.register_log_gate = None
        if self.spatial_aggregator is None and vlm.attention_recorder is None:
            vlm.register_kv = None
            return super().embed_prefix(images, img_masks, lang_tokens, lang_masks, state=state)
        vlm._image_features = []
        try:
            prefix = super().embed_prefix(images, img_masks, lang_tokens, lang_masks, state=state)
            features = vlm._image_features
        finally:
            vlm._image_features = None
        if vlm.attention_recorder is not None:
            vlm.prefix_camera_index = self._image_positions(features, prefix[0].shape[1])
        if self.spatial_aggregator is None:
            vlm.register_kv = None
            return prefix
        patches = torch.cat(features, dim=1)  # P: B x (cameras * N_img) x D_vlm
        valid = torch.cat([m[:, None].expand(-1, f.shape[1]) for m, f in zip(img_masks, features, strict=True)], 1)
        vlm.register_kv = self.register_injection(self.spatial_aggregator(patches, valid))
        if not self.register_injection.gate.in_values:  # "logit", "query": a bias on the register logits
            vlm.register_log_gate = self.register_injection.log_gate
        return prefix

    # ------------------------------------------------------------------ fast inference
    def _fast(self) -> bool:
        # RTC guidance differentiates the flow step with respect to x_t: LeRobot's path, which autograd knows
        return self.config.fast_inference and not self.training and not self._rtc_enabled()

    def sample_actions(self, images, img_masks, lang_tokens, lang_masks, state, noise=None, **kwargs) -> Tensor:
        """LeRobot's sampling loop; with `fast_inference`, SDPA in the prefix pass and planned flow steps."""
        if not self._fast():
            return super().sample_actions(images, img_masks, lang_tokens, lang_masks, state, noise=noise, **kwargs)
        self.vlm_with_expert.fast_attention = True
        try:
            return super().sample_actions(images, img_masks, lang_tokens, lang_masks, state, noise=noise, **kwargs)
        finally:
            self.vlm_with_expert.fast_attention = False
            self._plan = None

    def denoise_step(self, prefix_pad_masks, past_key_values, x_t, timestep):
        """One flow step; on the fast path from a `ChunkPlan` made at the chunk's first step."""
        if not self.vlm_with_expert.fast_attention or past_key_values is None:
            return super().denoise_step(prefix_pad_masks, past_key_values, x_t, timestep)
        plan = getattr(self, "_plan", None)
        if plan is None or plan.cache is not past_key_values:
            plan = self._plan = ChunkPlan(self, prefix_pad_masks, past_key_values, self.vlm_with_expert.register_kv)
        return plan.velocity(x_t, timestep)

    def _image_positions(self, features: list[Tensor], prefix_len: int) -> Tensor:
        """L_prefix long: the camera of each image-patch token, -1 elsewhere (LeRobot's layout: per
        camera [2 start tokens] + N_img patches + [1 end token] with add_image_special_tokens, then language, state)."""
        index = torch.full((prefix_len,), -1, dtype=torch.long)
        start = 0
        for camera, f in enumerate(features):
            start += 2 if self.add_image_special_tokens else 0
            index[start : start + f.shape[1]] = camera
            start += f.shape[1] + (1 if self.add_image_special_tokens else 0)
        return index


class RetoVLAPolicy(SmolVLAPolicy):
    """RetoVLA for LeRobot: `--policy.type=retovla`. Everything but the model is SmolVLA's."""

    config_class = RetoVLAConfig
    name = "retovla"

    def __init__(self, config: RetoVLAConfig, **kwargs):
        # LeRobot's SmolVLAPolicy.__init__ with the model class swapped (it hard-codes
        # VLAFlowMatching); the rest of SmolVLAPolicy is inherited unchanged.
        require_package("transformers", extra="smolvla")
        PreTrainedPolicy.__init__(self, config)
        config.validate_features()
        if kwargs.get("dataset_meta") is not None:  # lerobot-train: refuse a dataset that does not fit, before training
            check_dataset_features(config, kwargs["dataset_meta"].features)
        self.config = config
        self.init_rtc_processor()
        self.model = RetoVLAFlowMatching(config, rtc_processor=self.rtc_processor)
        self.reset()
        # The training noise a_1 and flow time t come from the policy's own RNG stream, seeded from the
        # run's seed (lerobot-train seeds before it builds the policy) and saved with every checkpoint:
        # LeRobot's resume restores the global RNG, but its DataLoader then draws a seed from it, which
        # would shift every later a_1 and t. With this stream a resumed run is bit-identical to an
        # uninterrupted one (tested with a real kill -9). LeRobot seeds every data-parallel rank alike;
        # the stream adds the rank, so that ranks draw different a_1 and t for their different samples.
        self.training_rng_state = torch.Generator().manual_seed(torch.initial_seed() + _rank()).get_state()

    def forward(self, batch: dict[str, Tensor], noise=None, time=None, reduction: str = "mean"):
        """SmolVLA's training forward; with registers, the loss dict also reports sigmoid(g) as
        `register_gate`, so lerobot-train logs the gate over training. Bad batches raise `BatchError`."""
        batch = check_batch(batch, self.config, training=True, vocab_size=self._vocab_size())
        if self.training and (noise is None or time is None):
            noise, time = self._training_noise_and_time(batch, noise, time)
        loss, loss_dict = super().forward(batch, noise=noise, time=time, reduction=reduction)
        if self.model.register_injection is not None:
            loss_dict["register_gate"] = self.register_gate.item()
        return loss, loss_dict

    def train(self, mode: bool = True):
        """nn.Module.train; entering training also frees the fast path's packed weight copies."""
        if mode:
            release(self)
        return super().train(mode)

    def _training_noise_and_time(self, batch: dict[str, Tensor], noise, time) -> tuple[Tensor, Tensor]:
        """a_1 ~ N(0, I) (B x chunk x max_action_dim) and t (B), by LeRobot's own samplers, from the
        policy's RNG stream (drawn on CPU, then moved to the batch's device)."""
        action = batch["action"]
        shape = (action.shape[0], action.shape[1], self.config.max_action_dim)
        with torch.random.fork_rng(devices=[]):
            torch.set_rng_state(self.training_rng_state)
            noise = self.model.sample_noise(shape, "cpu") if noise is None else noise
            time = self.model.sample_time(shape[0], "cpu") if time is None else time
            self.training_rng_state = torch.get_rng_state()
        return noise.to(action.device), time.to(action.device)

    def _get_action_chunk(
        self, batch: dict[str, Tensor], *, noise: Tensor | None = None, **kwargs: Unpack[RTCActionSelectKwargs]
    ) -> Tensor:
        """SmolVLA's chunk prediction (behind select_action and predict_action_chunk), after `check_batch`."""
        batch = check_batch(batch, self.config, vocab_size=self._vocab_size())
        self._warn_slow_bfloat16()
        return super()._get_action_chunk(batch, noise=noise, **kwargs)

    def _warn_slow_bfloat16(self) -> None:
        """Once per policy: bfloat16 weights on a CPU without bfloat16 instructions (cpu_bfloat16.py)."""
        if getattr(self, "_bfloat16_checked", False):
            return
        self._bfloat16_checked = True
        message = slow_bfloat16_message(self, self.model.action_out_proj.weight.device)
        if message:
            logger.warning(message)

    def _vocab_size(self) -> int:
        return self.model.vlm_with_expert.get_vlm_model().text_model.get_input_embeddings().num_embeddings

    @property
    def register_gate(self) -> Tensor | None:
        """sigmoid(g), the registers' current weight (None for K = 0); with register_gate="query" the mean
        over layers of sigmoid(b_l), the gate of a token whose w_l . x_i is 0."""
        injection = self.model.register_injection
        return None if injection is None else injection.gate().detach()

    def gate_offset_parameters(self) -> list[torch.nn.Parameter]:
        """The gate's offset: [g] ("scalar", "logit") or every layer's b_l ("query"); [] for K = 0. The
        parameters that `register_gate_lr_scale` gives their own learning rate."""
        injection = self.model.register_injection
        return [] if injection is None else injection.gate.offset_parameters()

    def get_optim_params(self):
        """SmolVLA's (every parameter, one group); with register_gate_lr_scale != 1, a second AdamW group
        holding the gate's offset at optimizer_lr * scale. LeRobot's scheduler multiplies each group's
        initial lr by the same factor, so the gate follows SmolVLA's schedule at that multiple."""
        scale = self.config.register_gate_lr_scale
        gate = self.gate_offset_parameters()
        if scale == 1.0 or not gate:
            return super().get_optim_params()
        ids = {id(p) for p in gate}
        rest = [p for p in self.parameters() if id(p) not in ids]
        return [{"params": rest}, {"params": gate, "lr": self.config.optimizer_lr * scale}]

    def register_parameter_names(self) -> list[str]:
        """Names of the parameters RetoVLA adds to SmolVLA."""
        return [n for n, _ in self.named_parameters() if n.startswith(REGISTER_PREFIXES)]

    # ------------------------------------------------------------------ saving and loading
    def _save_pretrained(self, save_directory: Path) -> None:
        """LeRobot's save, made atomic per file: written into `.partial/`, then moved in with
        os.replace, weights first and config.json last. A kill mid-save leaves either the previous
        files or a folder without config.json, which refuses to load; never a truncated file.
        Under FSDP2 LeRobot's save gathers on every rank and writes on the main one only; so here."""
        from lerobot.distributed import is_main_process  # torch.distributed's checkpointing: loaded when saving

        save_directory = Path(save_directory)
        partial = save_directory / ".partial"
        main = is_main_process()
        if main:
            shutil.rmtree(partial, ignore_errors=True)
            partial.mkdir(parents=True)
        super()._save_pretrained(partial)  # a collective when sharded: every rank calls it
        if not main:
            return
        safetensors.torch.save_file({"state": self.training_rng_state}, str(partial / TRAINING_RNG_FILE))
        names = sorted((f.name for f in partial.iterdir()), key=lambda name: name == "config.json")
        for name in names:
            with open(partial / name, "rb") as f:
                os.fsync(f.fileno())
            os.replace(partial / name, save_directory / name)
        partial.rmdir()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: PreTrainedConfig | None = None, **kwargs):
        """Load a RetoVLA checkpoint, or a SmolVLA one (e.g. `lerobot/smolvla_base`) as RetoVLA.

        A SmolVLA checkpoint gets the default register settings (K=2, last layer), unless `config`
        (a `RetoVLAConfig`) says otherwise. Loading is strict: every saved weight must be used and
        only the register parameters may be new; they are listed in a warning.
        """
        if config is None:
            hub_kwargs = {k: kwargs[k] for k in _HUB_KWARGS if k in kwargs}
            try:
                config = PreTrainedConfig.from_pretrained(pretrained_name_or_path, **hub_kwargs)
            except Exception as err:  # truncated JSON, unknown or wrong-typed fields, no config.json
                raise ValueError(
                    f"{pretrained_name_or_path}: its config.json cannot be read as a policy config "
                    f"({type(err).__name__}: {err}). Was the save cut short, or the file edited? Use another "
                    "checkpoint (checkpoints/last is the last whole one); nothing was changed on disk."
                ) from err
        if not isinstance(config, RetoVLAConfig):
            config = to_retovla_config(config)
        policy = super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)
        rng_file = Path(str(pretrained_name_or_path)) / TRAINING_RNG_FILE
        if rng_file.is_file():  # where training left its noise stream (see __init__)
            policy.training_rng_state = _rank_stream(safetensors.torch.load_file(str(rng_file))["state"])
        return policy

    @classmethod
    def _load_checkpoint(cls, model, checkpoint, map_location: str, strict: bool):
        """LeRobot's checkpoint hook (one `model.safetensors` or its shards), strict but for the register
        parameters, which may be new (a SmolVLA checkpoint): they are listed in a warning."""
        model_file = ", ".join(str(f) for f in checkpoint.files)
        expected = set(model.state_dict())
        missing, unexpected = set(expected), set()
        try:
            for file in checkpoint.files:  # load_state_dict runs LeRobot's key renames (old SigLIP names)
                result = model.load_state_dict(
                    safetensors.torch.load_file(str(file), device=resolve_safetensors_device(map_location)),
                    strict=False,
                )
                missing.intersection_update(result.missing_keys)
                unexpected.update(result.unexpected_keys)
        except Exception as err:  # truncated or corrupted file, shape mismatch
            raise ValueError(f"Could not load policy weights from {model_file}: {err}") from err
        missing = _missing_keys(model, expected - missing)  # a tied weight filled through its twin is not missing
        new = sorted(k for k in missing if k.startswith(REGISTER_PREFIXES))
        missing = sorted(set(missing) - set(new))
        if missing or unexpected:
            raise ValueError(
                f"{model_file} does not match this RetoVLA config: missing keys {missing[:10]}"
                f"{' ...' if len(missing) > 10 else ''} ({len(missing)}), unexpected keys {sorted(unexpected)[:10]}"
                f" ({len(unexpected)}). Was it saved with another VLM shape, num_register_tokens or register_layers?"
            )
        if new:
            logger.warning(
                "RetoVLA: %d new register parameters, initialised fresh (not in %s): %s", len(new), model_file, new
            )
        model.new_parameter_names = new
        return model

    def _get_default_peft_targets(self) -> dict:
        targets = super()._get_default_peft_targets()
        if self.model.spatial_aggregator is not None:  # the registers are new: train them in full
            targets["modules_to_save"] = [*targets["modules_to_save"], "spatial_aggregator", "register_injection"]
        return targets


def _rank() -> int:
    return torch.distributed.get_rank() if torch.distributed.is_initialized() else 0


def _rank_stream(state: Tensor) -> Tensor:
    """The saved noise stream (written by rank 0) for this rank: itself on rank 0 (a resumed single-process
    run is bit-identical), on a rank r > 0 a stream seeded from it and r, so ranks keep distinct streams."""
    if _rank() == 0:
        return state
    seed = int(torch.randint(2**62, (1,), generator=torch.Generator().set_state(state)))
    return torch.Generator().manual_seed(seed + _rank()).get_state()


def to_retovla_config(config: SmolVLAConfig, **register_fields) -> RetoVLAConfig:
    """A `RetoVLAConfig` with every field of a SmolVLA config, plus register settings."""
    if not isinstance(config, SmolVLAConfig):
        raise ValueError(
            f"Cannot load a {type(config).__name__} (type {config.type!r}) checkpoint as RetoVLA; "
            "only SmolVLA and RetoVLA checkpoints carry the weights RetoVLA is built from."
        )
    fields = {f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.init}
    return RetoVLAConfig(**fields, **register_fields)
