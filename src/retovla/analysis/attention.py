"""The paper's analytical metrics (appendix "Formal Definition of Analytical Metrics").

  alpha_ij^(l,h)  cross-attention weight from action-expert query i to key j, layer l, head h
  M_reg = 1/(N_q H L) sum_l sum_h sum_i sum_{j in K_reg} alpha_ij^(l,h)     (register mass)
  M_img = same over j in K_img                                               (image mass)
  Delta M_img = M_img(baseline) - M_img(RetoVLA)
  Delta A = || v_t - v_hat_t ||_2     (action delta; here at each flow step of the policy's own sampling,
                                      v_t and v_hat_t each on its own trajectory from the same noise x_1)

Two choices of ours, not the paper's (issue 16):
  * Delta A is taken over the dataset's action dimensions only (config.action_feature.shape[0]), not
    all max_action_dim outputs: LeRobot's loss trains only those, the other rows of action_out_proj
    keep their random init.
  * beside the paper's M_img, M_img renormalised over the non-register keys,
        M_img^renorm = 1/(N_q H L) sum_l,h,i [ sum_{j in K_img} alpha_ij / (1 - sum_{j in K_reg} alpha_ij) ],
    i.e. M_img / (1 - M_reg) per query and head. Appending K register keys to a softmax scales every
    other weight by (1 - M_reg) even if the registers take over nothing; M_img^renorm removes that.

Attention is captured through `RetoVLMWithExpertModel.attention_recorder`; off, it costs nothing.
Note on eq. 2-3: sigmoid(g) = 0 makes K_reg = 0, so the register logits are 0, not -inf: the
registers keep attention mass and renormalise the other weights, while adding nothing to the
attended values (V_reg = 0). A closed gate therefore does not give back the baseline's actions.
With register_gate "logit" or "query" (docs/gates.md) the gate is a bias on the register logits, which
the recorder receives and alpha includes; closed (bias -inf) it gives the K = 0 actions exactly.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import Tensor


def attention_weights(
    mask: Tensor, query: Tensor, keys: Tensor, num_heads: int, logit_bias: Tensor | None = None
) -> Tensor:
    """alpha, B x H x Q x L, computed as LeRobot's (0.6-0.7) eager attention does (float32, GQA repeat).

    query: B x Q x H x d; keys: B x L x H_kv x d; mask: B x Q x L bool; logit_bias: B x Q x L float (a
    logit-form gate on the register keys) or None.
    """
    groups = num_heads // keys.shape[2]
    keys = keys.repeat_interleave(groups, dim=2)
    logits = torch.einsum("bqhd,blhd->bhql", query.float(), keys.float()) * query.shape[-1] ** -0.5
    if logit_bias is not None:
        logits = logits + logit_bias[:, None]
    logits = logits.masked_fill(~mask[:, None], torch.finfo(torch.float32).min)
    return logits.softmax(dim=-1)


@contextmanager
def capture_cross_attention(policy) -> Iterator[list[dict]]:
    """Records the expert's cross-attention of every layer (and flow step) run inside the block.

    Each record keeps alpha reduced over heads and queries (see `attention_record`), so long
    rollouts of the full model stay small.
    """
    vlm = policy.model.vlm_with_expert
    records: list[dict] = []

    def recorder(layer, mask, query, keys, values, num_registers, logit_bias=None):
        alpha = attention_weights(mask, query, keys, vlm.num_attention_heads, logit_bias).detach()
        record = attention_record(layer, alpha, num_registers, vlm.prefix_camera_index)
        if logit_bias is not None and num_registers:  # the gate each query applied (B x Q)
            record["gate"] = logit_bias[..., -1].detach().exp()
        records.append(record)

    vlm.attention_recorder = recorder
    try:
        yield records
    finally:
        vlm.attention_recorder = None


def attention_record(layer: int, alpha: Tensor, num_registers: int, camera_index: Tensor) -> dict:
    """One layer's record from alpha (B x H x Q x L, the last K = num_registers keys the registers).

    The sums of eq. M_reg / M_img commute with the mean over heads and queries, so it keeps:
      key_mass (B x L): 1/(H N_q) sum_h sum_i alpha_ij;
      key_mass_non_reg (B x L_prefix): 1/(H N_q) sum_h sum_i alpha_ij / (1 - sum_{j' in K_reg} alpha_ij'),
        the attention renormalised over the non-register keys (= key_mass[:L_prefix] when K = 0);
      num_registers; camera_index (L_prefix long, -1 = not an image patch); image_mask (L_prefix bool).
    `capture_cross_attention` adds "gate" (B x Q) with a logit-form gate: each query's gate value.
    """
    n_vlm = alpha.shape[-1] - num_registers
    non_reg = alpha[..., :n_vlm].sum(-1, keepdim=True).clamp_min(torch.finfo(alpha.dtype).tiny)  # 1 - M_reg per query
    return {
        "layer": layer,
        "key_mass": alpha.mean(dim=(1, 2)),
        "key_mass_non_reg": (alpha[..., :n_vlm] / non_reg).mean(dim=(1, 2)),
        "num_registers": num_registers,
        "camera_index": camera_index,
        "image_mask": camera_index >= 0,
    }


MASSES = ("M_reg", "M_img", "M_rest", "M_img_renorm")
SIGN_TOL = 1e-6  # |Delta M_img| (and a mass) below this counts as neither positive nor negative (float32 round-off)


def _group_masses(r: dict) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(M_reg, M_img, M_rest, M_img_renorm) of one record, each a B vector (names as in MASSES)."""
    mass, k = r["key_mass"], r["num_registers"]
    n_vlm = mass.shape[-1] - k
    image = r["image_mask"][:n_vlm].to(mass.device)
    m_reg = mass[:, n_vlm:].sum(-1)
    m_img = mass[:, :n_vlm][:, image].sum(-1)
    m_rest = mass[:, :n_vlm][:, ~image].sum(-1)  # language, state, special and padded keys
    m_img_renorm = r["key_mass_non_reg"][:, image].sum(-1)  # M_img / (1 - M_reg), per query and head
    return m_reg, m_img, m_rest, m_img_renorm


def attention_masses(records: list[dict]) -> dict:
    """M_reg, M_img, the rest (language, state, padding) and M_img_renorm, per layer and overall (mean
    over layers); with a logit-form gate also "gate", the mean gate of the queries (per injected layer
    and overall).

    Masses are averaged over samples, heads and queries (and over flow steps when several were
    recorded); records of batches of different sizes are weighted by their sample count.
    """
    sums: dict[int, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    counts: dict[int, int] = defaultdict(int)
    for r in records:
        for name, value in zip(MASSES, _group_masses(r), strict=True):
            sums[r["layer"]][name] += value.sum().item()
        if "gate" in r:  # logit-form gates: the mean gate over queries
            sums[r["layer"]]["gate"] += r["gate"].mean(1).sum().item()
        counts[r["layer"]] += r["key_mass"].shape[0]
    layers = {
        layer: {name: total / counts[layer] for name, total in masses.items()} for layer, masses in sorted(sums.items())
    }
    overall = {name: sum(m[name] for m in layers.values()) / len(layers) for name in MASSES}
    # with register_layers="last" most layers have no registers; M_reg over the injected ones alone:
    injected = [m["M_reg"] for m in layers.values() if m["M_reg"] > 0]
    overall["M_reg_injected"] = sum(injected) / len(injected) if injected else 0.0
    gates = [m["gate"] for m in layers.values() if "gate" in m]
    if gates:  # "logit", "query": the gate the queries applied, mean over injected layers
        overall["gate"] = sum(gates) / len(gates)
    return {"layers": layers, **overall}


def sample_masses(records: list[dict]) -> dict[str, Tensor]:
    """M_reg, M_img, M_rest, M_img_renorm of each sample (B vectors), averaged over layers and flow steps.

    All records must come from the same batch (one forward or one chunk's flow steps).
    """
    stacked = [torch.stack(group) for group in zip(*(_group_masses(r) for r in records), strict=True)]
    return {name: values.mean(0) for name, values in zip(MASSES, stacked, strict=True)}


def sample_layer_masses(records: list[dict]) -> dict[int, dict[str, Tensor]]:
    """`sample_masses` per layer l: {l: {M_reg, M_img, M_rest, M_img_renorm}}, B vectors averaged over that
    layer's records (flow steps). All records must come from the same batch."""
    by_layer: dict[int, list[dict]] = defaultdict(list)
    for r in records:
        by_layer[r["layer"]].append(r)
    return {layer: sample_masses(rs) for layer, rs in sorted(by_layer.items())}


def patch_attention(records: list[dict], renormalised: bool = False) -> list[Tensor]:
    """Per camera, the attention mass on each of its image patches (B x N_img, row-major patch order),
    averaged over layers and flow steps: the spatial attention map of Fig. 7a-b. Sums over patches to
    that camera's share of M_img (of M_img_renorm with `renormalised`)."""
    key = "key_mass_non_reg" if renormalised else "key_mass"
    camera = records[0]["camera_index"]
    cameras = int(camera.max().item()) + 1
    maps = []
    for c in range(cameras):
        where = (camera == c).nonzero().squeeze(1)
        maps.append(torch.stack([r[key][:, where.to(r[key].device)] for r in records]).mean(0))
    return maps


# ------------------------------------------------------------------------------ interventions
def action_dims(policy) -> int:
    """A, the dataset's action dimensions: the first A of max_action_dim outputs, the only ones
    LeRobot's SmolVLA loss trains (the rest of action_out_proj keeps its init)."""
    return policy.config.action_feature.shape[0]


def velocity(policy, batch: dict, noise: Tensor, time: Tensor, all_dims: bool = False) -> Tensor:
    """v_t (B x chunk x A) of the training forward at fixed noise (B x chunk x max_action_dim) and time (B),
    i.e. at x_t = t noise + (1 - t) batch["action"] (LeRobot's flow-matching input), not on the sampling
    trajectory (`flow_steps`); with `all_dims` every output (B x chunk x max_action_dim), padded rows included."""
    seen = []
    handle = policy.model.action_out_proj.register_forward_hook(lambda m, a, out: seen.append(out.detach()))
    try:
        with torch.no_grad():
            policy.forward(dict(batch), noise=noise, time=time)
    finally:
        handle.remove()
    return seen[-1] if all_dims else seen[-1][..., : action_dims(policy)]


@contextmanager
def flow_steps(policy) -> Iterator[list[dict]]:
    """Records every flow step of the policy's own sampling run inside the block, attention included.

    LeRobot's Euler loop (`sample_actions`): x_1 = noise, x_{t+dt} = x_t + dt v_t with dt = -1/num_steps, so
    t = 1, 1 - 1/n, ..., 1/n. v_t comes from the model's own `denoise_step` (either inference path). Per
    step: {"time": t, "x_t": B x chunk x max_action_dim (the input of that step), "v_t": the same, "records":
    that step's cross-attention records (`capture_cross_attention`)}.
    """
    model, steps = policy.model, []
    step = model.denoise_step  # the class's bound method

    def denoise_step(prefix_pad_masks, past_key_values, x_t, timestep):
        first = len(records)
        v_t = step(prefix_pad_masks=prefix_pad_masks, past_key_values=past_key_values, x_t=x_t, timestep=timestep)
        time = timestep.reshape(-1)[0].item()
        x_t, v = x_t.detach().clone(), v_t.detach().clone()
        steps.append({"time": time, "x_t": x_t, "v_t": v, "records": records[first:]})
        return v_t

    with capture_cross_attention(policy) as records:
        model.denoise_step = denoise_step
        try:
            yield steps
        finally:
            del model.denoise_step  # back to the class's method


def action_delta(v: Tensor, v_hat: Tensor) -> float:
    """Delta A = ||v_t - v_hat_t||_2 per sample (over chunk and action dims), averaged over the batch.

    v, v_hat: B x chunk x A (from `velocity`, so the action dimensions only)."""
    return (v - v_hat).flatten(1).norm(dim=1).mean().item()


@contextmanager
def gate_override(policy, value: float | None):
    """Replace sigmoid(g) by `value` (in [0, 1]) inside the block (the paper's gate sweep).

    The same for register_gate "logit" (value 0 closes the gate exactly); for "query" it replaces
    sigmoid(b_l), the offset of every token's gate sigmoid(w_l . x_i + b_l), keeping w_l . x_i.
    """
    gate = policy.model.register_injection.gate
    if value is not None and not 0.0 <= value <= 1.0:
        raise ValueError(f"a gate value replaces sigmoid(g) and must lie in [0, 1]; got {value}.")
    previous, gate.override = gate.override, value
    try:
        yield
    finally:
        gate.override = previous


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
