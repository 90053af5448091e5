"""The paper's analytical metrics (appendix "Formal Definition of Analytical Metrics").

  alpha_ij^(l,h)  cross-attention weight from action-expert query i to key j, layer l, head h
  M_reg = 1/(N_q H L) sum_l sum_h sum_i sum_{j in K_reg} alpha_ij^(l,h)     (register mass)
  M_img = same over j in K_img                                               (image mass)
  Delta M_img = M_img(baseline) - M_img(RetoVLA)
  Delta A = || v_t - v_hat_t ||_2     (action delta at fixed noise and time)

Attention is captured through `RetoVLMWithExpertModel.attention_recorder`; off, it costs nothing.
Note on eq. 2-3: sigmoid(g) = 0 makes K_reg = 0, so the register logits are 0, not -inf: the
registers keep attention mass and renormalise the other weights, while adding nothing to the
attended values (V_reg = 0). A closed gate therefore does not give back the baseline's actions.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import Tensor


def attention_weights(mask: Tensor, query: Tensor, keys: Tensor, num_heads: int) -> Tensor:
    """alpha, B x H x Q x L, computed as LeRobot 0.6.1's eager attention does (float32, GQA repeat).

    query: B x Q x H x d; keys: B x L x H_kv x d; mask: B x Q x L bool.
    """
    groups = num_heads // keys.shape[2]
    keys = keys.repeat_interleave(groups, dim=2)
    logits = torch.einsum("bqhd,blhd->bhql", query.float(), keys.float()) * query.shape[-1] ** -0.5
    logits = logits.masked_fill(~mask[:, None], torch.finfo(torch.float32).min)
    return logits.softmax(dim=-1)


@contextmanager
def capture_cross_attention(policy) -> Iterator[list[dict]]:
    """Records the expert's cross-attention weights of every layer (and flow step) run inside the block.

    Each record: layer, alpha (B x H x Q x L), num_registers, image_mask (L_prefix bool).
    """
    vlm = policy.model.vlm_with_expert
    records: list[dict] = []

    def recorder(layer, mask, query, keys, values, num_registers):
        records.append(
            {
                "layer": layer,
                "alpha": attention_weights(mask, query, keys, vlm.num_attention_heads).detach(),
                "num_registers": num_registers,
                "image_mask": vlm.prefix_image_mask,
            }
        )

    vlm.attention_recorder = recorder
    try:
        yield records
    finally:
        vlm.attention_recorder = None


def attention_masses(records: list[dict]) -> dict:
    """M_reg, M_img and the rest (language, state, padding), per layer and overall (mean over layers).

    Masses are averaged over batch, heads and queries (and over flow steps when several were recorded).
    """
    per_layer: dict[int, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        alpha, k = r["alpha"], r["num_registers"]
        n_vlm = alpha.shape[-1] - k
        image = r["image_mask"][:n_vlm].to(alpha.device)
        m_reg = alpha[..., n_vlm:].sum(-1).mean().item() if k else 0.0
        m_img = alpha[..., :n_vlm][..., image].sum(-1).mean().item()
        per_layer[r["layer"]]["M_reg"].append(m_reg)
        per_layer[r["layer"]]["M_img"].append(m_img)
        per_layer[r["layer"]]["M_rest"].append(1.0 - m_reg - m_img)
    layers = {
        layer: {name: sum(values) / len(values) for name, values in masses.items()}
        for layer, masses in sorted(per_layer.items())
    }
    overall = {name: sum(m[name] for m in layers.values()) / len(layers) for name in ("M_reg", "M_img", "M_rest")}
    return {"layers": layers, **overall}


# ------------------------------------------------------------------------------ interventions
def velocity(policy, batch: dict, noise: Tensor, time: Tensor) -> Tensor:
    """v_t (B x chunk x max_action_dim) of the flow-matching model at fixed noise and time."""
    seen = []
    handle = policy.model.action_out_proj.register_forward_hook(lambda m, a, out: seen.append(out.detach()))
    try:
        with torch.no_grad():
            policy.forward(dict(batch), noise=noise, time=time)
    finally:
        handle.remove()
    return seen[-1]


def action_delta(v: Tensor, v_hat: Tensor) -> float:
    """Delta A = ||v_t - v_hat_t||_2 per sample (over chunk and action dims), averaged over the batch."""
    return (v - v_hat).flatten(1).norm(dim=1).mean().item()


@contextmanager
def gate_override(policy, value: float | None):
    """Replace sigmoid(g) by `value` (in [0, 1]) inside the block (the paper's gate sweep)."""
    gate = policy.model.register_injection.gate
    if value is not None and not 0.0 <= value <= 1.0:
        raise ValueError(f"a gate value replaces sigmoid(g) and must lie in [0, 1]; got {value}.")
    previous, gate.override = gate.override, value
    try:
        yield
    finally:
        gate.override = previous


@contextmanager
def register_noise(policy, scale: float = 1.0, seed: int = 0):
    """Replace R_scene by (1 - scale) R_scene + scale N, N Gaussian with R_scene's mean and std.

    scale 1 is the paper's noise replacement; scale 0 changes nothing.
    """
    generator = torch.Generator().manual_seed(seed)

    def replace(module, args, r_scene):
        noise = torch.randn(r_scene.shape, generator=generator).to(r_scene) * r_scene.std() + r_scene.mean()
        return (1.0 - scale) * r_scene + scale * noise

    handle = policy.model.spatial_aggregator.register_forward_hook(replace)
    try:
        yield
    finally:
        handle.remove()


@contextmanager
def without_registers(policy):
    """Drop the registers from the expert's attention entirely (same weights otherwise)."""
    injection = policy.model.register_injection
    original = injection.forward
    injection.forward = lambda r_scene: {}
    try:
        yield
    finally:
        injection.forward = original
