"""The paper's addition to SmolVLA, in plain torch (no LeRobot): registers, aggregator, gate, injection.

Symbols follow RetoVLA (section METHOD):
  P       VLM image-patch features, B x N x D_vlm (all cameras, concatenated)
  R_init  learnable register tokens, K x D_vlm
  R_scene = Attention(Q=R_init, K=P, V=P)                         (eq. 1)
  K_final = [K_vlm ; sigmoid(g) K_reg],  V_final = [V_vlm ; sigmoid(g) V_reg]   (eq. 2, 3)

`register_gate` chooses how the gate acts (issue 20; "scalar" is the paper's eq. 2-3), one `Gate` class each (`GATES`):
  scalar  K_reg, V_reg scaled by sigmoid(g). sigmoid(g) = 0 leaves the register logits at 0, not -inf.
  logit   log sigmoid(g) added to the register keys' logits, K_reg and V_reg unscaled: the registers'
          softmax weights are multiplied by sigmoid(g) before renormalising, so g -> -inf is K = 0 exactly.
  query   as logit, with a gate per expert query token i and layer l, sigmoid(w_l . x_i + b_l), x_i the
          token's normed hidden state (the input of q_proj); one gate for all heads.
"""

from __future__ import annotations

from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class SpatialContextAggregator(nn.Module):
    """Eq. 1: K learnable registers query all image patches through one multi-head attention block.

    The keys/values are layer-normalised first (pre-norm, as in a standard pre-LN attention block):
    SmolVLA feeds the VLM patch features scaled by sqrt(D_vlm), and the norm makes the aggregator
    indifferent to that scale. Padded (missing) cameras are masked out of the keys.
    """

    def __init__(self, dim: int, num_registers: int, num_heads: int, init_std: float = 0.02):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"aggregator_num_heads={num_heads} must divide the VLM width D_vlm={dim}.")
        self.registers = nn.Parameter(torch.randn(num_registers, dim) * init_std)  # R_init, K x D_vlm
        self.norm = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)

    @property
    def num_registers(self) -> int:
        return self.registers.shape[0]

    def forward(self, patches: Tensor, valid: Tensor | None = None) -> Tensor:
        """patches: P, B x N x D_vlm; valid: B x N bool (False = padding). Returns R_scene, B x K x D_vlm.

        A sample with no valid patch at all gets R_scene = 0 (nothing to summarise).
        """
        dtype = self.registers.dtype
        kv = self.norm(patches.to(dtype))
        query = self.registers.unsqueeze(0).expand(patches.shape[0], -1, -1)
        if valid is None:
            r_scene, _ = self.attn(query, kv, kv, need_weights=False)
            return r_scene
        empty = ~valid.any(dim=1)  # B
        key_padding_mask = ~valid & ~empty[:, None]  # True = ignore; an empty sample attends to all...
        r_scene, _ = self.attn(query, kv, kv, key_padding_mask=key_padding_mask, need_weights=False)
        return r_scene.masked_fill(empty[:, None, None], 0.0)  # ...and is then zeroed


class Gate(nn.Module):
    """A gate mode (`register_gate`): how sigmoid(g) of eq. 2-3, or a gate like it, weighs the registers.

    One class per mode, registered in `GATES`: its parameters and `build`, whether it scales K_reg, V_reg
    (`in_values`, eq. 2-3) or biases the register logits (`log`), whether it differs per query token
    (`per_token`), and which of its parameters are its offset (`offset_parameters`; `OFFSET_NAMES` finds them in
    a checkpoint's state dict). Calling it gives the value the training log shows. `override` (in [0, 1], or
    None) replaces the gate's offset for analysis (the paper's gate sweep).
    """

    mode: ClassVar[str]
    in_values: ClassVar[bool] = False  # True: eq. 2-3, sigmoid(g) K_reg, sigmoid(g) V_reg; False: a logit bias
    per_token: ClassVar[bool] = False  # one value per checkpoint: a rollout's trace of it is constant
    #: what the one value it logs (`forward`) is, where that is not the gate itself (the main report says it)
    value_note: ClassVar[str | None] = None
    OFFSET_NAMES: ClassVar[str]  # regex of the offset parameters' names under the gate module
    override: float | None

    @classmethod
    def build(cls, init: float, layers: list[int], expert_dim: int | None) -> Gate:
        """The gate of a model whose injected layers are `layers` and whose expert is `expert_dim` wide."""
        raise NotImplementedError

    def log(self, layer: int, hidden: Tensor) -> Tensor:
        """The logit-form gate of `layer` for queries with normed hidden states `hidden` (B x Q x D_exp)."""
        raise NotImplementedError

    def offset_parameters(self) -> list[nn.Parameter]:
        """The parameters `register_gate_lr_scale` gives their own learning rate."""
        raise NotImplementedError


class RegisterGate(Gate):
    """The learnable gate g of eq. 2-3 ("scalar", the paper's): K_reg and V_reg enter scaled by sigmoid(g).
    sigmoid(g) = 0 leaves the register logits at 0, not -inf."""

    mode: ClassVar[str] = "scalar"
    in_values: ClassVar[bool] = True
    OFFSET_NAMES: ClassVar[str] = r"logit"  # g

    def __init__(self, init: float = 0.0):
        super().__init__()
        self.logit = nn.Parameter(torch.tensor(float(init)))  # g
        self.override: float | None = None

    @classmethod
    def build(cls, init: float, layers: list[int], expert_dim: int | None) -> RegisterGate:
        return cls(init)

    def forward(self) -> Tensor:
        if self.override is not None:
            return torch.as_tensor(self.override, dtype=self.logit.dtype, device=self.logit.device)
        return torch.sigmoid(self.logit)

    def log(self, layer: int | None = None, hidden: Tensor | None = None) -> Tensor:
        """log sigmoid(g), 0-d (the same for every layer and query; the arguments are for `QueryGate`'s
        signature). With `override`, log(override): -inf for 0, a gate closed exactly."""
        if self.override is not None:
            return torch.as_tensor(self.override, dtype=self.logit.dtype, device=self.logit.device).log()
        return F.logsigmoid(self.logit)

    def offset_parameters(self) -> list[nn.Parameter]:
        """[g]."""
        return [self.logit]


class LogitGate(RegisterGate):
    """The "logit" gate (ours, issue 20): log sigmoid(g) added to the register keys' logits, K_reg and V_reg unscaled:
    the registers' softmax weights are multiplied by sigmoid(g) before renormalising, so g -> -inf is K = 0."""

    mode: ClassVar[str] = "logit"
    in_values: ClassVar[bool] = False  # the scalar gate's g, applied as log sigmoid(g) on the logits


class QueryGate(Gate):
    """Selective gate ("query"): sigmoid(w_l . x_i + b_l) for expert query token i at injected layer l.

    x_i is the token's normed hidden state (B x Q x D_exp, the input of the layer's q_proj). One gate per
    token, shared by the heads: the heads already split their register attention through their own
    q . k; what a scalar gate lacks is a per-token way to shut the registers out (the paper's
    limitation: "a more selective gating mechanism"). w_l = 0 and b_l = `init` at the start, so every
    token's gate is sigmoid(init), the scalar gate's initial value.

    `override` (in [0, 1], or None) replaces sigmoid(b_l) in every layer, w_l . x_i kept: the gate sweep
    of this mode (0: closed for every token, 1: open for every token, sigmoid(b_l): the model as is).
    """

    mode: ClassVar[str] = "query"
    per_token: ClassVar[bool] = True
    value_note: ClassVar[str | None] = (
        "the mean over layers of sigmoid(b_l): the gate of a token whose w_l . x_i is 0 (each token's own gate is "
        "sigmoid(w_l . x_i + b_l); docs/gates.md)"
    )
    OFFSET_NAMES: ClassVar[str] = r"proj\.\d+\.bias"  # every layer's b_l

    def __init__(self, dim: int, layers: list[int], init: float = 0.0):
        super().__init__()
        self.proj = nn.ModuleDict({str(i): nn.Linear(dim, 1) for i in layers})  # w_l, b_l
        for proj in self.proj.values():
            nn.init.zeros_(proj.weight)
            nn.init.constant_(proj.bias, float(init))
        self.override: float | None = None

    @classmethod
    def build(cls, init: float, layers: list[int], expert_dim: int | None) -> QueryGate:
        if expert_dim is None:
            raise ValueError("register_gate='query' needs the expert's width (expert_dim) for w_l.")
        return cls(expert_dim, layers, init)

    def forward(self) -> Tensor:
        """sigmoid(b_l) averaged over layers: the gate of a token with w_l . x_i = 0 (for logs)."""
        if self.override is not None:
            return torch.as_tensor(float(self.override))
        return torch.stack([torch.sigmoid(p.bias[0]) for p in self.proj.values()]).mean()

    def log(self, layer: int, hidden: Tensor) -> Tensor:
        """log sigmoid(w_l . x_i + b_l): hidden x, B x Q x D_exp -> B x Q x 1 (float32)."""
        proj = self.proj[str(layer)]
        bias = proj.bias
        if self.override is not None:
            bias = torch.as_tensor(float(self.override), dtype=bias.dtype, device=bias.device).logit().view(1)
        return F.logsigmoid(F.linear(hidden.to(proj.weight.dtype), proj.weight, bias).float())

    def offset_parameters(self) -> list[nn.Parameter]:
        """Every layer's b_l (w_l keeps the model's learning rate)."""
        return [proj.bias for proj in self.proj.values()]


#: The gate modes (`register_gate`), one class each; "scalar" is the paper's eq. 2-3.
GATES: dict[str, type[Gate]] = {g.mode: g for g in (RegisterGate, LogitGate, QueryGate)}
GATE_MODES = tuple(GATES)
#: The paper's gate (eq. 2-3): the config's default, and the arms' names without a mode (`k2`).
PAPER_GATE = RegisterGate.mode


class RegisterInjection(nn.Module):
    """Projects R_scene to the expert's cross-attention key/value space, once per injected layer.

    For layer l: K_reg = R_scene W_k^l, V_reg = R_scene W_v^l (B x K x H_kv x d_head). With gate "scalar"
    both are scaled by sigmoid(g), one g shared by all layers, as the paper has a single g; with "logit"
    and "query" they are not, and `log_gate` gives the bias the attention adds to their logits.
    `expert_dim` (D_exp, the expert's width) is needed by "query" only.
    """

    def __init__(
        self,
        dim: int,
        num_kv_heads: int,
        head_dim: int,
        layers: list[int],
        gate_init: float = 0.0,
        gate: str = PAPER_GATE,
        expert_dim: int | None = None,
    ):
        super().__init__()
        if gate not in GATES:
            raise ValueError(f"gate must be one of {tuple(GATES)}; got {gate!r}.")
        self.layers = list(layers)
        self.num_kv_heads, self.head_dim = num_kv_heads, head_dim
        width = num_kv_heads * head_dim
        self.k_proj = nn.ModuleDict({str(i): nn.Linear(dim, width) for i in self.layers})
        self.v_proj = nn.ModuleDict({str(i): nn.Linear(dim, width) for i in self.layers})
        self.gate = GATES[gate].build(gate_init, self.layers, expert_dim)

    @property
    def mode(self) -> str:
        """The gate mode's name (`GATES`)."""
        return self.gate.mode

    def forward(self, r_scene: Tensor) -> dict[int, tuple[Tensor, Tensor]]:
        """r_scene: B x K x D_vlm -> {layer: (sigmoid(g) K_reg, sigmoid(g) V_reg)}, each B x K x H_kv x d_head
        (K_reg, V_reg unscaled with gate "logit" or "query")."""
        shape = (*r_scene.shape[:2], self.num_kv_heads, self.head_dim)
        gate = self.gate() if self.gate.in_values else None  # logit, query: the gate acts on the logits
        out = {}
        for i in self.layers:
            k, v = self.k_proj[str(i)](r_scene).view(shape), self.v_proj[str(i)](r_scene).view(shape)
            out[i] = (k, v) if gate is None else (gate * k, gate * v)
        return out

    def log_gate(self, layer: int, hidden: Tensor) -> Tensor | None:
        """The logit-form gate of `layer` for expert queries with normed hidden states `hidden` (B x Q x D_exp):
        None ("scalar": the gate is in K_reg, V_reg), log sigmoid(g) 0-d ("logit"), B x Q x 1 ("query")."""
        if self.gate.in_values:
            return None
        return self.gate.log(layer, hidden)


def append_registers(
    keys: Tensor, values: Tensor, mask: Tensor, reg_keys: Tensor, reg_values: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Eq. 2-3: K_final = [K_vlm ; K_reg], V_final = [V_vlm ; V_reg] (a scalar gate is already in K_reg, V_reg).

    keys/values: B x L x H_kv x d_head; mask: B x Q x L bool; reg_*: B x K x H_kv x d_head.
    The mask gains K columns that every query sees. Returns (B x (L+K) x H_kv x d_head) x 2, B x Q x (L+K).
    """
    keys = torch.cat([keys, reg_keys.to(keys.dtype)], dim=1)
    values = torch.cat([values, reg_values.to(values.dtype)], dim=1)
    seen = mask.new_ones(*mask.shape[:-1], reg_keys.shape[1])
    return keys, values, torch.cat([mask, seen], dim=-1)


def register_logit_bias(log_gate: Tensor, mask: Tensor, num_registers: int) -> Tensor:
    """The logit-form gate (ours, issue 20) as an additive attention bias, B x Q x (L+K) float32: 0 on the L VLM keys,
    log_gate (0-d, or B x Q x 1 per query) on the K register keys. mask: B x Q x (L+K), after
    `append_registers`. softmax(s + bias) weights register j by gate * exp(s_j), renormalised."""
    b, q, total = mask.shape
    gate = log_gate.float().expand(b, q, num_registers)
    return torch.cat([gate.new_zeros(b, q, total - num_registers), gate], dim=-1)
