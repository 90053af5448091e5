"""The paper's addition to SmolVLA, in plain torch (no LeRobot): registers, aggregator, gate, injection.

Symbols follow RetoVLA (section METHOD):
  P       VLM image-patch features, B x N x D_vlm (all cameras, concatenated)
  R_init  learnable register tokens, K x D_vlm
  R_scene = Attention(Q=R_init, K=P, V=P)                         (eq. 1)
  K_final = [K_vlm ; sigmoid(g) K_reg],  V_final = [V_vlm ; sigmoid(g) V_reg]   (eq. 2, 3)
"""

from __future__ import annotations

import torch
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


class RegisterGate(nn.Module):
    """The learnable gate g of eq. 2-3; the registers enter scaled by sigmoid(g).

    `override` (a float in [0, 1], or None) replaces sigmoid(g) for analysis (the paper's gate sweep).
    """

    def __init__(self, init: float = 0.0):
        super().__init__()
        self.logit = nn.Parameter(torch.tensor(float(init)))  # g
        self.override: float | None = None

    def forward(self) -> Tensor:
        if self.override is not None:
            return torch.as_tensor(self.override, dtype=self.logit.dtype, device=self.logit.device)
        return torch.sigmoid(self.logit)


class RegisterInjection(nn.Module):
    """Projects R_scene to the expert's cross-attention key/value space, once per injected layer.

    For layer l: K_reg = R_scene W_k^l, V_reg = R_scene W_v^l (B x K x H_kv x d_head), both scaled by
    sigmoid(g) with one gate g shared by all layers, as the paper has a single g.
    """

    def __init__(self, dim: int, num_kv_heads: int, head_dim: int, layers: list[int], gate_init: float = 0.0):
        super().__init__()
        self.layers = list(layers)
        self.num_kv_heads, self.head_dim = num_kv_heads, head_dim
        width = num_kv_heads * head_dim
        self.k_proj = nn.ModuleDict({str(i): nn.Linear(dim, width) for i in self.layers})
        self.v_proj = nn.ModuleDict({str(i): nn.Linear(dim, width) for i in self.layers})
        self.gate = RegisterGate(gate_init)

    def forward(self, r_scene: Tensor) -> dict[int, tuple[Tensor, Tensor]]:
        """r_scene: B x K x D_vlm -> {layer: (sigmoid(g) K_reg, sigmoid(g) V_reg)}, each B x K x H_kv x d_head."""
        gate = self.gate()
        shape = (*r_scene.shape[:2], self.num_kv_heads, self.head_dim)
        return {
            i: (gate * self.k_proj[str(i)](r_scene).view(shape), gate * self.v_proj[str(i)](r_scene).view(shape))
            for i in self.layers
        }


def append_registers(
    keys: Tensor, values: Tensor, mask: Tensor, reg_keys: Tensor, reg_values: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Eq. 2-3: K_final = [K_vlm ; K_reg], V_final = [V_vlm ; V_reg] (the gate is already in K_reg, V_reg).

    keys/values: B x L x H_kv x d_head; mask: B x Q x L bool; reg_*: B x K x H_kv x d_head.
    The mask gains K columns that every query sees. Returns (B x (L+K) x H_kv x d_head) x 2, B x Q x (L+K).
    """
    keys = torch.cat([keys, reg_keys.to(keys.dtype)], dim=1)
    values = torch.cat([values, reg_values.to(values.dtype)], dim=1)
    seen = mask.new_ones(*mask.shape[:-1], reg_keys.shape[1])
    return keys, values, torch.cat([mask, seen], dim=-1)
