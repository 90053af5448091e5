"""Fast inference path: the same model, with the work that LeRobot repeats removed.

A new action chunk is one prefix pass (vision encoder + VLM over images, language, state) and
`num_steps` flow-matching steps of the action expert against the cached prefix K/V. In LeRobot each
step recomputes, per layer, things that do not change within a chunk: the expert's K/V projections
of the prefix K/V (cross-attention layers), the RoPE sin/cos, the attention masks, and the dtype
copies of the prefix cache; its eager attention also materialises the GQA-expanded K/V and the
float32 logits. `ChunkPlan` computes those once per chunk; every step then runs the expert layers
with PyTorch's `scaled_dot_product_attention` and `rms_norm`, and on CPU in float32 its linear layers
through MKL's packed GEMM (the weights re-packed only when they change; same products, about 1.3-2x
faster at the expert's 50-row matmuls). `sdpa_attention` also replaces the prefix pass's eager attention.

Dtypes follow the weights, layer by layer, as in LeRobot: every projection's input is cast to that
projection's weight dtype, attention runs in the dtype of its values (LeRobot's eager attention returns
that dtype), and the residual stream takes the dtype of the output projections (LeRobot adds in place).
This matters for `load_vlm_weights=true`, where LeRobot loads the VLM and most of the expert in
bfloat16 but rebuilds the expert's cross-attention `k_proj`/`v_proj` in float32.

Numerics: not bit-identical to LeRobot (other kernels, other summation order). The measured
difference on the full SmolVLA shape in float32 is reported by benchmarks/speed_vs_smolvla.py and
tested (max |a - a_lerobot| <= 1e-4). `fast_inference=False` gives LeRobot's code path exactly.
`fast_inference_expert_dtype="bfloat16"` also runs the expert's linear layers in bfloat16 (AMX on
recent Xeons, tensor cores on GPUs): faster again, at a measured, larger action difference.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from lerobot.policies.smolvla.modeling_smolvla import make_att_2d_masks
from torch import Tensor

from .registers import append_registers, register_logit_bias


def additive_mask(mask: Tensor, dtype: torch.dtype) -> Tensor:
    """B x Q x L bool -> B x 1 x Q x L bias: 0 where attended, the dtype's lowest value elsewhere.

    Like LeRobot's eager attention (which writes finfo.min into masked logits), a row with no key
    left becomes uniform rather than NaN, as padded prefix queries need.
    """
    bias = torch.zeros(mask.shape, dtype=dtype, device=mask.device)
    return bias.masked_fill_(~mask, torch.finfo(dtype).min)[:, None]


def attend(query: Tensor, keys: Tensor, values: Tensor, bias: Tensor) -> Tensor:
    """softmax(q k^T / sqrt(d) + bias) v in the values' dtype, as LeRobot's eager attention returns it.

    query: B x Q x H x d; keys, values: B x L x H_kv x d (GQA without expanded copies); bias:
    B x 1 x Q x L in the values' dtype -> B x Q x H x d.
    """
    dtype = values.dtype
    out = F.scaled_dot_product_attention(
        query.transpose(1, 2).to(dtype),
        keys.transpose(1, 2).to(dtype),
        values.transpose(1, 2),
        attn_mask=bias,
        enable_gqa=query.shape[2] != keys.shape[2],
    )
    return out.transpose(1, 2)


def sdpa_attention(
    mask: Tensor, batch_size: int, head_dim: int, query: Tensor, keys: Tensor, values: Tensor, logit_bias=None
) -> Tensor:
    """LeRobot's attention interface on `attend`: mask B x Q x L bool -> B x Q x (H d); `logit_bias`
    (B x Q x L float32, a logit-form register gate) is added to the logits."""
    bias = additive_mask(mask, values.dtype)
    if logit_bias is not None:
        bias = bias + logit_bias[:, None].to(bias.dtype)
    out = attend(query, keys, values, bias)
    return out.reshape(batch_size, query.shape[1], -1)


def rope_tables(positions: Tensor, head_dim: int, max_wavelength: float = 10_000) -> tuple[Tensor, Tensor]:
    """cos, sin (B x L x 1 x d/2, float32) of LeRobot's RoPE for integer positions B x L."""
    half = head_dim // 2
    exponents = (2.0 / head_dim) * torch.arange(half, dtype=torch.float32, device=positions.device)
    radians = positions[..., None].float() / (max_wavelength**exponents)
    return radians.cos()[..., None, :], radians.sin()[..., None, :]


def rotate(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """RoPE with precomputed tables: x (B x L x H x d) rotated by halves, computed in float32."""
    x1, x2 = x.float().chunk(2, dim=-1)
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1).to(x.dtype)


_MKL = torch.backends.mkl.is_available() and hasattr(torch.ops.mkl, "_mkl_linear")


def linear(module: torch.nn.Linear, x: Tensor, dtype: torch.dtype | None = None) -> Tensor:
    """module(x.to(weight dtype)), as LeRobot casts before each projection; the output has the weight's
    dtype. Float32 on CPU runs through MKL's packed GEMM (the same products); `dtype` bfloat16 runs a
    float32 weight in bfloat16 (a numerics-changing option). The packed or cast weight is kept on the
    module and remade when the weight changes (another tensor, an in-place update, another row count)."""
    weight = module.weight
    x = x.to(weight.dtype)
    if dtype is not None and dtype != weight.dtype:
        key = (weight.data_ptr(), weight._version, dtype)
        cached = getattr(module, "_retovla_cast", None)
        if cached is None or cached[0] != key:
            bias = None if module.bias is None else module.bias.detach().to(dtype)
            cached = module._retovla_cast = (key, weight.detach().to(dtype), bias)
        return F.linear(x.to(dtype), cached[1], cached[2]).to(weight.dtype)
    if not _MKL or x.device.type != "cpu" or weight.dtype != torch.float32:
        return module(x)
    rows = x.numel() // x.shape[-1]
    key = (weight.data_ptr(), weight._version, rows)
    cached = getattr(module, "_retovla_packed", None)
    if cached is None or cached[0] != key:
        cached = module._retovla_packed = (key, torch.ops.mkl._mkl_reorder_linear_weight(weight.detach(), rows))
    return torch.ops.mkl._mkl_linear(x, cached[1], weight.detach(), module.bias, rows)


def release(model: torch.nn.Module) -> None:
    """Drop the packed / cast weight copies (about the expert's size again); they are remade on demand."""
    for module in model.modules():
        for name in ("_retovla_packed", "_retovla_cast"):
            if hasattr(module, name):
                delattr(module, name)


def mlp(module, x: Tensor, dtype: torch.dtype | None = None) -> Tensor:
    """A transformers Llama MLP, down(act(gate(x)) * up(x)), with `linear`."""
    hidden = module.act_fn(linear(module.gate_proj, x, dtype)) * linear(module.up_proj, x, dtype)
    return linear(module.down_proj, hidden, dtype)


def rms_norm(norm, x: Tensor) -> Tensor:
    """A transformers RMSNorm module (weight, variance_epsilon) through `torch.nn.functional.rms_norm`."""
    out = F.rms_norm(x.float(), (x.shape[-1],), eps=norm.variance_epsilon)
    return norm.weight * out.to(x.dtype)


class ChunkPlan:
    """Everything the flow steps of one chunk share, computed from the filled prefix cache.

    Per expert layer: its kind ("self", or for cross attention (layer, bool mask, K) for the analysis
    recorder), the prefix K/V it attends to (for cross
    layers already through the expert's k/v projections, with the register K/V appended), the
    additive mask, the RoPE tables of the suffix queries (and keys), and with a logit-form gate the
    function giving its log gate from the step's normed hidden states (None otherwise).
    """

    def __init__(self, model, prefix_pad_masks: Tensor, past_key_values, register_kv: dict | None):
        vlm = model.vlm_with_expert
        self.model, self.cache = model, past_key_values
        self.dtype = torch.bfloat16 if model.config.fast_inference_expert_dtype == "bfloat16" else None
        chunk = model.config.chunk_size
        batch, prefix_len = prefix_pad_masks.shape
        expert_layers = vlm.get_model_layers([vlm.get_vlm_model().text_model, vlm.lm_expert])[1]
        head_dim = vlm.config.text_config.head_dim
        device = prefix_pad_masks.device

        # masks and positions as LeRobot's denoise_step builds them (identical for every step)
        suffix_pad = torch.ones(batch, chunk, dtype=torch.bool, device=device)
        suffix_att = torch.ones(batch, chunk, dtype=prefix_pad_masks.dtype, device=device)
        prefix_2d = prefix_pad_masks[:, None, :].expand(batch, chunk, prefix_len)
        full_2d = torch.cat([prefix_2d, make_att_2d_masks(suffix_pad, suffix_att)], dim=2)
        positions = prefix_pad_masks.sum(-1)[:, None] + torch.cumsum(suffix_pad, dim=1) - 1
        self_rope = rope_tables(positions, head_dim)
        cross_rope = rope_tables(positions - positions.min(dim=1, keepdim=True).values, head_dim)

        log_gate = vlm.register_log_gate
        self.layers = []
        for index, layer in enumerate(expert_layers):
            if layer is None:
                self.layers.append(None)
                continue
            keys = past_key_values.layers[index].keys.transpose(1, 2)  # B x L x H_kv x d (post-RoPE)
            values = past_key_values.layers[index].values.transpose(1, 2)
            attn = layer.self_attn
            if self._is_cross(vlm, index):  # the expert's k/v projections of the VLM's K/V, in their dtype
                k = attn.k_proj(keys.to(attn.k_proj.weight.dtype).reshape(batch, prefix_len, -1))
                v = attn.v_proj(values.to(attn.v_proj.weight.dtype).reshape(batch, prefix_len, -1))
                k, v = k.view(batch, prefix_len, -1, head_dim), v.view(batch, prefix_len, -1, head_dim)
                mask, registers = prefix_2d, (register_kv or {}).get(index)
                if registers is not None:
                    k, v, mask = append_registers(k, v, mask, *registers)
                kind = (index, mask, 0 if registers is None else registers[0].shape[1])  # cross: what a recorder sees
                gate = None if registers is None or log_gate is None else functools.partial(log_gate, index)
                plan = (kind, k, v, additive_mask(mask, v.dtype), cross_rope, gate)
            else:  # the suffix's own K/V join these each step: cast once to the dtype torch.cat would give
                keys = keys.to(torch.promote_types(keys.dtype, attn.k_proj.weight.dtype))
                values = values.to(torch.promote_types(values.dtype, attn.v_proj.weight.dtype))
                plan = ("self", keys, values, additive_mask(full_2d, values.dtype), self_rope, None)
            self.layers.append((layer, *plan))

    @staticmethod
    def _is_cross(vlm, index: int) -> bool:
        every = vlm.self_attn_every_n_layers
        return "cross" in vlm.attention_mode and not (every > 0 and index % every == 0)

    def velocity(self, x_t: Tensor, timestep: Tensor) -> Tensor:
        """v_t (B x chunk x max_action_dim, float32) of one flow step: LeRobot's `denoise_step`, planned."""
        model = self.model
        recorder = model.vlm_with_expert.attention_recorder
        hidden, _, _ = model.embed_suffix(x_t, timestep)
        for entry in self.layers:
            if entry is None:  # fewer expert layers than VLM layers: this layer passes through
                continue
            layer, kind, keys, values, bias, (cos, sin), log_gate = entry
            attn = layer.self_attn
            x = rms_norm(layer.input_layernorm, hidden)
            shape = (*x.shape[:2], -1, attn.head_dim)
            q = rotate(linear(attn.q_proj, x, self.dtype).view(shape), cos, sin)
            if kind == "self":  # the suffix attends to the prefix and to itself (causally)
                keys = torch.cat([keys, rotate(linear(attn.k_proj, x, self.dtype).view(shape), cos, sin)], dim=1)
                values = torch.cat([values, linear(attn.v_proj, x, self.dtype).view(shape)], dim=1)
            else:
                index, mask, num_registers = kind
                gate_bias = None if log_gate is None else register_logit_bias(log_gate(x), mask, num_registers)
                if gate_bias is not None:  # the logit-form gate of this step's queries
                    bias = bias + gate_bias[:, None].to(bias.dtype)
                if recorder is not None:  # the analysis hook, as on LeRobot's path (see modeling_retovla)
                    recorder(index, mask, q, keys, values, num_registers, gate_bias)
            out = attend(q, keys, values, bias).reshape(*x.shape[:2], -1)
            # residuals in place, as LeRobot adds them: the stream takes the projections' dtype
            hidden = linear(attn.o_proj, out, self.dtype).add_(hidden)
            hidden = mlp(layer.mlp, rms_norm(layer.post_attention_layernorm, hidden), self.dtype).add_(hidden)
        out = rms_norm(model.vlm_with_expert.lm_expert.norm, hidden)
        return model.action_out_proj(out[:, -model.config.chunk_size :].float())
