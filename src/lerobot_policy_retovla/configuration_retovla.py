"""RetoVLA's configuration: SmolVLA's, plus the register tokens of the paper (section METHOD).

Every `SmolVLAConfig` field keeps its meaning; `num_register_tokens=0` is the SmolVLA baseline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

from .registers import GATES, PAPER_GATE
from .vlm_home import resolve_vlm_name

REGISTER_LAYER_CHOICES = ("last", "all")


def cross_attention_layers(
    num_layers: int, num_expert_layers: int, self_attn_every_n_layers: int, attention_mode: str
) -> list[int]:
    """Indices (in the VLM's layer numbering, as LeRobot's (0.6-0.7) `SmolVLMWithExpertModel.forward`
    counts them) of the layers where the action expert cross-attends to the VLM's keys/values."""
    if "cross" not in attention_mode:
        return []
    multiple_of = num_layers // num_expert_layers if num_expert_layers > 0 else 1
    layers = []
    for i in range(num_layers):
        has_expert = multiple_of <= 1 or i % multiple_of == 0
        is_self_attn = self_attn_every_n_layers > 0 and i % self_attn_every_n_layers == 0
        if has_expert and not is_self_attn:
            layers.append(i)
    return layers


@PreTrainedConfig.register_subclass("retovla")
@dataclass
class RetoVLAConfig(SmolVLAConfig):
    """SmolVLA + register tokens routed into the action expert's cross-attention.

    Args (beyond `SmolVLAConfig`):
        num_register_tokens: K, the number of learnable register tokens R_init (K x D_vlm).
            0 builds exactly LeRobot's SmolVLA (same weights, same outputs).
        register_layers: the expert cross-attention layers that receive the register keys/values:
            "last" (the final cross-attention layer, as the authors' release describes), "all", or a
            list of layer indices (VLM numbering; with the default SmolVLA shape the cross-attention
            layers are the odd ones, 1, 3, ..., 15). On the command line: `--policy.register_layers=[1,3]`.
        gate_init: initial value of the gate logit g; the registers enter scaled by sigmoid(g), so
            the default 0.0 starts at sigmoid(0) = 0.5 (g = -2 gives 0.12, g = 2 gives 0.88). With
            register_gate="query", the initial bias b_l of every layer's gate (docs/gates.md).
        register_gate: how the gate acts (docs/gates.md): "scalar" (the paper's eq. 2-3: K_reg, V_reg
            scaled by sigmoid(g)); "logit" (log sigmoid(g) added to the register keys' attention logits,
            values unscaled: g -> -inf gives the K = 0 actions exactly); "query" (logit form, one gate per
            expert query token and injected layer, sigmoid(w_l . x_i + b_l) from the token's normed hidden
            state, shared by the heads; w_l = 0 at init, so it starts at the scalar gate's sigmoid(gate_init)).
        register_gate_lr_scale: the learning rate of the gate's offset (g; b_l with "query") is
            optimizer_lr times this, through `get_optim_params` (LeRobot's scheduler scales it alike).
            1.0 (default) is SmolVLA's single learning rate. Under AdamW a scalar moves at most about
            lr per step, which bounds how far g can go in a short run (measured in docs/gates.md).
        aggregator_num_heads: heads of the Spatial Context Aggregator's attention; None = the VLM's
            number of attention heads (15 for SmolVLM2-500M). Must divide D_vlm.
        register_init_std: standard deviation of the normal initialisation of R_init.
        fast_inference: select_action / predict_action_chunk through `fast_inference.py` (SDPA attention,
            per-chunk caching of what the flow steps share). Changes numerics slightly (float32: max
            action difference <= 1e-4, measured and tested); False runs LeRobot's code path exactly.
            Training is never affected.
        fast_inference_expert_dtype: "float32" (default: the expert's own dtype) or "bfloat16": on the
            fast path, run the action expert's linear layers in bfloat16. Faster where bfloat16 matmuls
            are (AMX CPUs, GPUs); changes the actions more (difference measured in the benchmark).
    """

    num_register_tokens: int = 2
    register_layers: list[int] | str = "last"
    gate_init: float = 0.0
    register_gate: str = PAPER_GATE
    register_gate_lr_scale: float = 1.0
    aggregator_num_heads: int | None = None
    register_init_std: float = 0.02
    fast_inference: bool = True
    fast_inference_expert_dtype: str = "float32"

    def __post_init__(self):
        super().__post_init__()
        # A tiny-VLM folder recorded by a checkpoint made elsewhere is rebuilt at its stable place.
        self.vlm_model_name = resolve_vlm_name(self.vlm_model_name)
        self._validate_registers()

    # ---------------------------------------------------------------- validation
    def _validate_registers(self) -> None:
        if self.fast_inference_expert_dtype not in ("float32", "bfloat16"):
            raise ValueError(
                "fast_inference_expert_dtype must be 'float32' or 'bfloat16'; "
                f"got {self.fast_inference_expert_dtype!r}."
            )
        k = self.num_register_tokens
        if isinstance(k, bool) or not isinstance(k, int) or k < 0:
            raise ValueError(f"num_register_tokens must be an integer >= 0 (0 = the SmolVLA baseline); got {k!r}.")
        if not (isinstance(self.gate_init, int | float) and math.isfinite(self.gate_init)):
            raise ValueError(f"gate_init must be a finite number (sigmoid(g) at init); got {self.gate_init!r}.")
        if self.register_gate not in GATES:
            raise ValueError(
                f"register_gate must be one of {', '.join(map(repr, GATES))} ('scalar' is the paper's gate, "
                f"'logit' and 'query' are described in docs/gates.md); got {self.register_gate!r}."
            )
        scale = self.register_gate_lr_scale
        if isinstance(scale, bool) or not isinstance(scale, int | float) or not (math.isfinite(scale) and scale > 0):
            raise ValueError(
                f"register_gate_lr_scale must be a positive number (1.0 = the model's learning rate); got {scale!r}."
            )
        if not (self.register_init_std > 0 and math.isfinite(self.register_init_std)):
            raise ValueError(f"register_init_std must be a positive number; got {self.register_init_std!r}.")
        heads = self.aggregator_num_heads
        if heads is not None and (isinstance(heads, bool) or not isinstance(heads, int) or heads < 1):
            raise ValueError(
                f"aggregator_num_heads must be a positive integer or None (= the VLM's heads); got {heads!r}."
            )
        self.register_layers = self._normalise_register_layers(self.register_layers)
        if k == 0:
            return
        if "cross" not in self.attention_mode:
            raise ValueError(
                f"attention_mode={self.attention_mode!r} has no expert cross-attention for the registers "
                "to join; use attention_mode='cross_attn' or num_register_tokens=0."
            )
        if self.num_vlm_layers > 0:  # otherwise the VLM's depth is known only once it is loaded
            self.injected_layers(self.num_vlm_layers)

    @staticmethod
    def _normalise_register_layers(value: list[int] | str) -> list[int] | str:
        error = f"register_layers must be 'last', 'all' or a list of layer indices; got {value!r}."
        if isinstance(value, str):
            if value.strip() in REGISTER_LAYER_CHOICES:
                return value.strip()
            try:  # "1,3" or "[1, 3]" from a command line or an old config
                value = [int(part) for part in value.strip().strip("[]").split(",") if part.strip()]
            except ValueError:
                raise ValueError(error) from None
        if not isinstance(value, list | tuple) or not all(
            isinstance(i, int) and not isinstance(i, bool) for i in value
        ):
            raise ValueError(error)
        if not value:
            raise ValueError("register_layers is an empty list; give at least one layer index, 'last' or 'all'.")
        return sorted(set(value))

    def injected_layers(self, num_vlm_layers: int) -> list[int]:
        """The layer indices that receive register keys/values, for a VLM cut to `num_vlm_layers`.

        Raises ValueError naming the allowed indices when a listed layer is not a cross-attention layer.
        """
        allowed = cross_attention_layers(
            num_vlm_layers, self.num_expert_layers, self.self_attn_every_n_layers, self.attention_mode
        )
        if self.num_register_tokens == 0:
            return []
        if not allowed:
            raise ValueError(
                f"This shape has no expert cross-attention layer (attention_mode={self.attention_mode!r}, "
                f"self_attn_every_n_layers={self.self_attn_every_n_layers}, num_vlm_layers={num_vlm_layers}); "
                "registers need one. Use attention_mode='cross_attn' with self_attn_every_n_layers >= 2 (or <= 0)."
            )
        if self.register_layers == "last":
            return [allowed[-1]]
        if self.register_layers == "all":
            return allowed
        wrong = [i for i in self.register_layers if i not in allowed]
        if wrong:
            raise ValueError(
                f"register_layers={self.register_layers} lists {wrong}, which are not expert cross-attention "
                f"layers; allowed for this shape: {allowed} (or 'last' / 'all')."
            )
        return list(self.register_layers)
