"""ONNX export of a RetoVLA or SmolVLA policy, and `OnnxPolicy`, its onnxruntime runner (issue 19, part 1).

`export_policy(policy, preprocessor, postprocessor, out)` writes to `out/`:

  prefix.onnx         images + image masks + language token ids + mask + normalised state ->
                      prefix_mask (B x L bool) and, for every action-expert layer i, the keys/values it
                      attends to: k_i, v_i (B x L' x H_kv x d). For a cross-attention layer these are the
                      expert's k/v projections of the VLM's K/V with the register K/V appended (L' = L + K,
                      the gate already applied with register_gate "scalar"); for a self-attention layer the
                      VLM's own K/V (L' = L). That is the VLM pass, the Spatial Context Aggregator (eq. 1),
                      the register injection (eq. 2-3) and what fast_inference.ChunkPlan caches per chunk.
  flow_step.onnx      x_t (B x chunk x max_action_dim), time (B), prefix_mask, k_i, v_i -> v_t: one
                      flow-matching step of the action expert (LeRobot's `denoise_step`).
  policy.json         names, shapes and settings: camera keys and sizes, state and action widths, chunk,
                      num_steps, the tokenizer's settings, normalisation modes, rename map, the register
                      settings, onnx/torch versions.
  normalization.safetensors   the preprocessor's and postprocessor's statistics (`<key>.<stat>`).
  tokenizer.json      the tokenizer as LeRobot's TokenizerProcessorStep runs it (the `tokenizers` library).

The 10-step Euler loop (`x <- x + dt v`, dt = -1/num_steps, t = 1 + step dt) is in `OnnxPolicy.sample`, as
in LeRobot's `euler_integrate`, so a runner can change the step count or add guidance without re-exporting.

Inputs the graphs take, and what happens outside them:
- Images: float32 in [0, 1], B x 3 x H x W at the size the policy's config declares for that camera. The
  graph resizes with padding to `resize_imgs_with_padding` and maps to [-1, 1] (LeRobot's prepare_images).
  `image_masks` (B x cameras, bool) is LeRobot's `<camera>_padding_mask`: False marks a camera that is not
  there (its image tokens are masked out, the registers ignore it). Empty cameras of the config
  (`empty_cameras`) are built inside the graph, as LeRobot builds them.
- Language: token ids and their attention mask (B x T int64 / bool). T is a dynamic axis (LeRobot's
  `pad_language_to="longest"`); with `prefix_length > 0` it is fixed at `tokenizer_max_length`. The
  runner tokenises a task string itself (`OnnxPolicy.tokenize`: the task + "\\n", LeRobot's tokenizer
  settings), or takes token ids as they are.
- State: normalised (the runner normalises with the saved statistics), B x state_dim; padded in the graph.
- Actions: the graph gives max_action_dim wide velocities; the runner cuts to the action width and
  unnormalises.

Weights are exported in float32 (a bfloat16 checkpoint is upcast first: its actions then match the
policy's float32 path, not its bfloat16 one). Batch is a dynamic axis of both graphs. RTC guidance and
LeRobot's `adapt_to_pi_aloha` are not exported (refused). The attention is written as LeRobot's eager
attention (GQA by expanded K/V, float32 logits, masked to the dtype's lowest value), so the graph uses only
standard ONNX ops; numerics differ from PyTorch by float32 rounding only (tested: <= 1e-4).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

FORMAT = "retovla-onnx/1"
PREFIX_FILE, STEP_FILE, META_FILE = "prefix.onnx", "flow_step.onnx", "policy.json"
STATS_FILE, TOKENIZER_FILE = "normalization.safetensors", "tokenizer.json"
OPSET = 18
#: probe prompts whose token ids must agree between LeRobot's tokenizer step and the exported tokenizer
TOKENIZER_PROBES = ("pick up the red block and place it in the bowl", "open the drawer", "", "a " * 80)


# ---------------------------------------------------------------------------------------------- graph pieces
def _rope(positions: Tensor, head_dim: int) -> tuple[Tensor, Tensor]:
    """cos, sin (B x L x 1 x d/2, float32) of LeRobot's RoPE (max wavelength 10 000) for positions B x L."""
    half = head_dim // 2
    exponents = (2.0 / head_dim) * torch.arange(half, dtype=torch.float32, device=positions.device)
    radians = positions[..., None].to(torch.float32) / (10_000**exponents)
    return radians.cos()[..., None, :], radians.sin()[..., None, :]


def _rotate(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """LeRobot's apply_rope with precomputed tables: x (B x L x H x d) rotated by halves."""
    x1, x2 = x.float().chunk(2, dim=-1)
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1).to(x.dtype)


def _attention(query: Tensor, keys: Tensor, values: Tensor, mask: Tensor, bias: Tensor | None = None) -> Tensor:
    """LeRobot's (0.6-0.7) eager attention: query B x Q x H x d, keys/values B x L x H_kv x d, mask B x Q x L bool,
    bias (B x Q x L float32, a logit-form register gate) added to the scaled logits -> B x Q x (H d)."""
    batch, length, kv_heads, head_dim = keys.shape
    heads = query.shape[2]
    groups = heads // kv_heads
    if groups > 1:
        keys = (
            keys[:, :, :, None, :].expand(batch, length, kv_heads, groups, head_dim).reshape(batch, length, heads, -1)
        )
        values = values[:, :, :, None, :].expand(batch, length, kv_heads, groups, head_dim)
        values = values.reshape(batch, length, heads, head_dim)
    q, k = query.float().transpose(1, 2), keys.float().transpose(1, 2)
    logits = torch.matmul(q, k.transpose(2, 3)) * head_dim**-0.5
    if bias is not None:
        logits = logits + bias[:, None]
    logits = torch.where(mask[:, None], logits, torch.finfo(torch.float32).min)
    probs = torch.softmax(logits, dim=-1).to(values.dtype)
    out = torch.matmul(probs, values.permute(0, 2, 1, 3)).permute(0, 2, 1, 3)
    return out.reshape(batch, out.shape[1], heads * head_dim)


def _mlp_block(layer, hidden: Tensor, attn_out: Tensor) -> Tensor:
    """The residual tail of a Llama layer as LeRobot runs it: o_proj + residual, then MLP + residual, added in
    place (so the stream takes the output projections' dtype, as in LeRobot with mixed dtypes)."""
    out = layer.self_attn.o_proj(attn_out.to(layer.self_attn.o_proj.weight.dtype)).add_(hidden)
    return layer.mlp(layer.post_attention_layernorm(out)).add_(out)


def _is_cross(vlm, index: int) -> bool:
    every = vlm.self_attn_every_n_layers
    return "cross" in vlm.attention_mode and not (every > 0 and index % every == 0)


def _vision_position_ids(embeddings, height: int, width: int) -> Tensor:
    """SmolVLM's vision position ids of a full (unpadded) image of height x width pixels, 1 x N: the same
    fractional-coordinate bucketing as `SmolVLMVisionEmbeddings.forward` with an all-True patch mask."""
    patch, side = embeddings.patch_size, embeddings.num_patches_per_side
    rows, cols = height // patch, width // patch
    boundaries = torch.arange(1 / side, 1.0, 1 / side)
    coords_h = torch.clamp(torch.arange(rows, dtype=torch.float32) * (1.0 / rows), max=1.0 - 1e-6)
    coords_w = torch.clamp(torch.arange(cols, dtype=torch.float32) * (1.0 / cols), max=1.0 - 1e-6)
    bucket_h = torch.bucketize(coords_h, boundaries, right=True)
    bucket_w = torch.bucketize(coords_w, boundaries, right=True)
    return (bucket_h[:, None] * side + bucket_w[None, :]).reshape(1, -1)


class PrefixGraph(nn.Module):
    """The per-observation part of a chunk: VLM prefix pass, registers, and the K/V the expert attends to.

    forward(image_0, ..., image_{n-1}, image_masks, tokens, token_mask, state) -> (prefix_mask, k_i, v_i, ...)
    for the expert layers listed in `self.expert_layers` (see the module docstring).
    """

    fixed_args = 0  # forward(*inputs)

    def __init__(self, policy):
        super().__init__()
        model = policy.model
        config = policy.config
        self.model = model
        vlm = model.vlm_with_expert
        self.vlm = vlm
        vision = vlm.get_vlm_model().vision_model
        self.cameras = [k for k in config.image_features if ".empty_camera_" not in k]
        self.empty_cameras = len(config.image_features) - len(self.cameras)
        self.image_shapes = {k: tuple(config.image_features[k].shape) for k in self.cameras}
        self.resize = config.resize_imgs_with_padding  # (width, height), as SmolVLA stores it
        height, width = (self.resize[1], self.resize[0]) if self.resize else self.image_shapes[self.cameras[0]][1:]
        if not self.resize and len({s[1:] for s in self.image_shapes.values()}) > 1:
            raise ValueError("cameras of different sizes need resize_imgs_with_padding to be exported")
        self.height, self.width = height, width
        self.register_buffer("vision_positions", _vision_position_ids(vision.embeddings, height, width), False)
        self.add_special = config.add_image_special_tokens
        self.register_buffer("image_start_ids", model.global_image_start_token.clone(), False)
        self.register_buffer("image_end_ids", model.image_end_token.clone(), False)
        self.prefix_length = config.prefix_length
        self.max_state_dim = config.max_state_dim
        self.head_dim = vlm.config.text_config.head_dim
        self.expert_layers = [
            i
            for i, layer in enumerate(vlm.get_model_layers([vlm.get_vlm_model().text_model, vlm.lm_expert])[1])
            if layer is not None
        ]
        injection = getattr(model, "register_injection", None)
        self.register_layers = [] if injection is None else list(injection.layers)
        self.to(next(model.parameters()).device)  # the buffers above, beside the weights

    def _resize(self, image: Tensor) -> Tensor:
        """LeRobot's resize_with_pad (bilinear, padded on the left and top with 0) at fixed input size."""
        h, w = image.shape[2:]
        if (h, w) == (self.height, self.width):
            return image
        ratio = max(w / self.width, h / self.height)
        rh, rw = int(h / ratio), int(w / ratio)
        resized = F.interpolate(image, size=(rh, rw), mode="bilinear", align_corners=False)
        return F.pad(resized, (max(0, self.width - rw), 0, max(0, self.height - rh), 0), value=0.0)

    def _embed_image(self, pixels: Tensor) -> Tensor:
        """SmolVLM's vision encoder + connector (LeRobot's embed_image) on B x 3 x H x W in [-1, 1]."""
        vision = self.vlm.get_vlm_model().vision_model
        pixels = pixels.to(vision.embeddings.patch_embedding.weight.dtype)
        patches = vision.embeddings.patch_embedding(pixels).flatten(2).transpose(1, 2)
        hidden = patches + vision.embeddings.position_embedding(self.vision_positions)
        hidden = vision.encoder(inputs_embeds=hidden, attention_mask=None).last_hidden_state
        return self.vlm.get_vlm_model().connector(vision.post_layernorm(hidden))

    def _special(self, ids: Tensor, batch: int) -> Tensor:
        return self.vlm.embed_language_tokens(ids)[None].expand(batch, -1, -1)

    def forward(self, *inputs: Tensor):
        images, (image_masks, tokens, token_mask, state) = inputs[: len(self.cameras)], inputs[len(self.cameras) :]
        batch = state.shape[0]
        embs, pads, features, valid = [], [], [], []
        pixels = [self._resize(image) * 2.0 - 1.0 for image in images]
        masks = [image_masks[:, i] for i in range(len(self.cameras))]
        for _ in range(self.empty_cameras):  # LeRobot's padded empty cameras: -1 images, masked out
            pixels.append(torch.ones_like(pixels[0]) * -1)
            masks.append(torch.zeros_like(masks[0]))
        for pixel, mask in zip(pixels, masks, strict=True):
            if self.add_special:
                start = self._special(self.image_start_ids, batch)
                embs.append(start)
                pads.append(torch.ones_like(start[:, :, 0], dtype=torch.bool))
            feature = self._embed_image(pixel)
            features.append(feature)
            embs.append(feature * torch.tensor(feature.shape[-1] ** 0.5, dtype=feature.dtype))
            cam_valid = mask[:, None].expand(batch, feature.shape[1])
            valid.append(cam_valid)
            pads.append(cam_valid)
            if self.add_special:
                end = self._special(self.image_end_ids, batch)
                embs.append(end)
                pads.append(torch.ones_like(end[:, :, 0], dtype=torch.bool))
        lang = self.vlm.embed_language_tokens(tokens)
        embs.append(lang * math.sqrt(lang.shape[-1]))
        pads.append(token_mask.to(torch.bool))
        state = (
            F.pad(state, (0, self.max_state_dim - state.shape[-1])) if state.shape[-1] < self.max_state_dim else state
        )
        embs.append(self.model.state_proj(state)[:, None, :])
        pads.append(torch.ones(batch, 1, dtype=torch.bool, device=state.device))
        embs, pad_mask = torch.cat(embs, dim=1), torch.cat(pads, dim=1)
        # att pattern: 0 for every image and language token, 1 for the state token (a block of its own)
        att = torch.cat(
            [
                torch.zeros_like(pad_mask[:, :-1], dtype=torch.int64),
                torch.ones_like(pad_mask[:, :1], dtype=torch.int64),
            ],
            1,
        )
        if self.prefix_length > embs.shape[1]:  # static: T is fixed when prefix_length is set
            extra = self.prefix_length - embs.shape[1]
            embs = F.pad(embs, (0, 0, 0, extra))
            pad_mask = F.pad(pad_mask, (0, extra), value=False)
            att = F.pad(att, (0, extra))
        cumsum = torch.cumsum(att, dim=1)
        att_2d = (cumsum[:, None, :] <= cumsum[:, :, None]) & (pad_mask[:, None, :] & pad_mask[:, :, None])
        positions = torch.cumsum(pad_mask.to(torch.int64), dim=1) - 1
        cos, sin = _rope(positions, self.head_dim)

        text = self.vlm.get_vlm_model().text_model
        kv = {}
        hidden = embs
        last = len(text.layers) - 1
        for index, layer in enumerate(text.layers):
            x = layer.input_layernorm(hidden).to(layer.self_attn.q_proj.weight.dtype)
            shape = (*x.shape[:2], -1, self.head_dim)
            keys = _rotate(layer.self_attn.k_proj(x).view(shape), cos, sin)
            values = layer.self_attn.v_proj(x).view(shape)
            kv[index] = (keys, values)
            if index == last:  # the last layer's output is never read: only its K/V are
                break
            query = _rotate(layer.self_attn.q_proj(x).view(shape), cos, sin)
            hidden = _mlp_block(layer, hidden, _attention(query, keys, values, att_2d))

        registers = {}
        if self.register_layers:
            patches = torch.cat(features, dim=1)
            registers = self.model.register_injection(
                _aggregate(self.model.spatial_aggregator, patches, torch.cat(valid, 1))
            )
        outputs = [pad_mask]
        expert_layers = self.vlm.get_model_layers([text, self.vlm.lm_expert])[1]
        for index in self.expert_layers:
            keys, values = kv[index]
            if _is_cross(self.vlm, index):  # the expert's k/v projections of the VLM's K/V, once per chunk
                attn = expert_layers[index].self_attn
                b, length = keys.shape[:2]
                keys = attn.k_proj(keys.reshape(b, length, -1).to(attn.k_proj.weight.dtype)).view(
                    b, length, -1, self.head_dim
                )
                values = attn.v_proj(values.reshape(b, length, -1).to(attn.v_proj.weight.dtype)).view(
                    b, length, -1, self.head_dim
                )
                if index in registers:  # eq. 2-3: K_final = [K_vlm ; K_reg], V_final = [V_vlm ; V_reg]
                    reg_k, reg_v = registers[index]
                    keys = torch.cat([keys, reg_k.to(keys.dtype)], dim=1)
                    values = torch.cat([values, reg_v.to(values.dtype)], dim=1)
            outputs += [keys, values]
        return tuple(outputs)


def _aggregate(aggregator, patches: Tensor, valid: Tensor) -> Tensor:
    """SpatialContextAggregator.forward (eq. 1) with nn.MultiheadAttention written out (its fused inference
    kernel has no ONNX form): R_init attends to the layer-normed patches, padded cameras masked out, a
    sample without any valid patch gets R_scene = 0."""
    attn = aggregator.attn
    dtype = aggregator.registers.dtype
    kv = aggregator.norm(patches.to(dtype))
    batch, length, dim = kv.shape
    heads = attn.num_heads
    head_dim = dim // heads
    w_q, w_k, w_v = attn.in_proj_weight.chunk(3)
    b_q, b_k, b_v = attn.in_proj_bias.chunk(3)
    query = F.linear(aggregator.registers, w_q, b_q)[None].expand(batch, -1, -1)
    k, v = F.linear(kv, w_k, b_k), F.linear(kv, w_v, b_v)
    q = query.reshape(batch, -1, heads, head_dim).transpose(1, 2)
    k = k.reshape(batch, length, heads, head_dim).transpose(1, 2)
    v = v.reshape(batch, length, heads, head_dim).transpose(1, 2)
    empty = ~valid.any(dim=1)
    ignore = ~valid & ~empty[:, None]  # an empty sample attends to all patches, then is zeroed
    logits = torch.matmul(q * head_dim**-0.5, k.transpose(2, 3))
    logits = logits.masked_fill(ignore[:, None, None, :], float("-inf"))
    out = torch.matmul(torch.softmax(logits, dim=-1), v).transpose(1, 2).reshape(batch, -1, dim)
    out = attn.out_proj(out)
    return out.masked_fill(empty[:, None, None], 0.0)


class FlowStepGraph(nn.Module):
    """One flow step: forward(x_t, time, prefix_mask, k_i, v_i, ...) -> v_t (B x chunk x max_action_dim)."""

    fixed_args = 3  # forward(x_t, timestep, prefix_mask, *kv)

    def __init__(self, policy, expert_layers: list[int]):
        super().__init__()
        self.model = policy.model
        vlm = self.model.vlm_with_expert
        self.vlm = vlm
        self.chunk = policy.config.chunk_size
        self.head_dim = vlm.config.text_config.head_dim
        self.expert_layers = expert_layers
        injection = getattr(self.model, "register_injection", None)
        self.injection = injection
        self.register_counts = {}
        if injection is not None:
            k = self.model.spatial_aggregator.num_registers
            self.register_counts = dict.fromkeys(injection.layers, k)
        device = next(self.model.parameters()).device
        causal = torch.ones(self.chunk, self.chunk, dtype=torch.bool, device=device).tril()
        self.register_buffer("causal", causal, False)  # the suffix's own mask: each action token sees the earlier
        # LeRobot's create_sinusoidal_pos_embedding, its time-independent part (float64, as LeRobot computes it)
        config, width = policy.config, vlm.expert_hidden_size
        fraction = torch.linspace(0.0, 1.0, width // 2, dtype=torch.float64)
        period = config.min_period * (config.max_period / config.min_period) ** fraction
        self.register_buffer("time_scale", (1.0 / period * 2 * math.pi).to(device), False)

    def embed_suffix(self, x_t: Tensor, timestep: Tensor) -> Tensor:
        """LeRobot's VLAFlowMatching.embed_suffix (action + sinusoidal time embedding through the time MLP),
        without its host-built tensors (so a CUDA graph can capture it)."""
        model = self.model
        action = model.action_in_proj(x_t)
        angle = self.time_scale[None, :] * timestep[:, None]
        time_emb = torch.cat([torch.sin(angle), torch.cos(angle)], dim=1).to(action.dtype)
        hidden = torch.cat([action, time_emb[:, None, :].expand_as(action)], dim=2)
        return model.action_time_mlp_out(F.silu(model.action_time_mlp_in(hidden)))

    def forward(self, x_t: Tensor, timestep: Tensor, prefix_mask: Tensor, *kv: Tensor) -> Tensor:
        model, vlm, chunk = self.model, self.vlm, self.chunk
        batch, prefix_len = prefix_mask.shape
        hidden = self.embed_suffix(x_t, timestep)
        prefix_2d = prefix_mask[:, None, :].expand(batch, chunk, prefix_len)
        full_2d = torch.cat([prefix_2d, self.causal[None].expand(batch, chunk, chunk)], dim=2)
        offsets = torch.arange(chunk, device=x_t.device)[None]
        self_rope = _rope(prefix_mask.to(torch.int64).sum(-1, keepdim=True) + offsets, self.head_dim)
        cross_rope = _rope(offsets, self.head_dim)
        layers = vlm.get_model_layers([vlm.get_vlm_model().text_model, vlm.lm_expert])[1]
        for n, index in enumerate(self.expert_layers):
            layer = layers[index]
            keys, values = kv[2 * n], kv[2 * n + 1]
            attn = layer.self_attn
            x = layer.input_layernorm(hidden).to(attn.q_proj.weight.dtype)
            shape = (*x.shape[:2], -1, self.head_dim)
            bias = None
            if _is_cross(vlm, index):
                cos, sin = cross_rope
                mask = prefix_2d
                registers = self.register_counts.get(index, 0)
                if registers:  # the registers are seen by every query
                    mask = torch.cat([mask, torch.ones_like(mask[:, :, :registers])], dim=2)
                    log_gate = self.injection.log_gate(index, x)
                    if log_gate is not None:  # logit-form gate: log sigmoid added to the register logits
                        gate = log_gate.float().expand(batch, chunk, registers)
                        bias = torch.cat([torch.zeros_like(mask[:, :, :prefix_len], dtype=torch.float32), gate], 2)
            else:  # the suffix attends to the prefix and, causally, to itself
                cos, sin = self_rope
                mask = full_2d
                keys = torch.cat([keys, _rotate(attn.k_proj(x).view(shape), cos, sin).to(keys.dtype)], dim=1)
                values = torch.cat([values, attn.v_proj(x).view(shape).to(values.dtype)], dim=1)
            query = _rotate(attn.q_proj(x).view(shape), cos, sin)
            hidden = _mlp_block(layer, hidden, _attention(query, keys, values, mask, bias))
        out = vlm.lm_expert.norm(hidden)
        return model.action_out_proj(out[:, -chunk:].to(torch.float32))


# ---------------------------------------------------------------------------------------------- export
def _step_of(pipeline, name: str):
    for step in getattr(pipeline, "steps", []):
        if type(step).__name__ == name or any(c.__name__ == name for c in type(step).__mro__):
            return step
    return None


def _processing(config, preprocessor, postprocessor) -> tuple[dict, dict[str, np.ndarray]]:
    """(policy.json's "processing" section, statistics as numpy arrays) from LeRobot's pipelines."""
    stats: dict[str, np.ndarray] = {}
    info: dict = {"rename_map": {}, "newline": False, "normalize": {}, "unnormalize": {}, "eps": 1e-8}
    if preprocessor is None:
        return info, stats
    rename = _step_of(preprocessor, "RenameObservationsProcessorStep")
    if rename is not None:
        info["rename_map"] = dict(rename.rename_map)
    info["newline"] = _step_of(preprocessor, "NewLineTaskProcessorStep") is not None
    for section, pipeline, cls in (
        ("normalize", preprocessor, "NormalizerProcessorStep"),
        ("unnormalize", postprocessor, "UnnormalizerProcessorStep"),
    ):
        step = _step_of(pipeline, cls)
        if step is None:
            continue
        info["eps"] = float(step.eps)
        for key, feature in step.features.items():
            mode = step.norm_map.get(feature.type)
            if mode is None or mode.value == "IDENTITY" or key not in (step.stats or {}):
                continue
            info[section][key] = mode.value
            for stat, value in step.stats[key].items():
                array = value.detach().cpu().numpy() if isinstance(value, Tensor) else np.asarray(value)
                stats[f"{section}/{key}/{stat}"] = np.ascontiguousarray(array, dtype=np.float32)
    return info, stats


def _tokenizer_info(preprocessor, out: Path) -> dict | None:
    """Save LeRobot's tokenizer (as its step runs it) to tokenizer.json; None when there is none or it cannot
    be reproduced with the `tokenizers` library on the probe prompts (then the runner needs token ids)."""
    step = _step_of(preprocessor, "TokenizerProcessorStep") if preprocessor is not None else None
    if step is None:
        return None
    hf = step.input_tokenizer
    backend = getattr(hf, "backend_tokenizer", None)
    if backend is None:
        return None
    info = {
        "file": TOKENIZER_FILE,
        "max_length": int(step.max_length),
        "padding": step.padding,
        "padding_side": step.padding_side,
        "truncation": bool(step.truncation),
        "pad_id": int(hf.pad_token_id if hf.pad_token_id is not None else 0),
        "pad_token": hf.pad_token,
    }
    backend.save(str(out / TOKENIZER_FILE))
    probes = [t + "\n" for t in TOKENIZER_PROBES]
    expected = hf(
        probes,
        max_length=step.max_length,
        truncation=step.truncation,
        padding=step.padding,
        padding_side=step.padding_side,
        return_tensors="pt",
    )
    tokens, mask = _tokenize(_load_tokenizer(out / TOKENIZER_FILE), info, probes)
    if not (
        np.array_equal(tokens, expected["input_ids"].numpy())
        and np.array_equal(mask, expected["attention_mask"].numpy().astype(bool))
    ):
        (out / TOKENIZER_FILE).unlink()
        return None
    return info


def _load_tokenizer(path: Path):
    from tokenizers import Tokenizer

    return Tokenizer.from_file(str(path))


def _tokenize(tokenizer, info: dict, texts: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """LeRobot's TokenizerProcessorStep with the `tokenizers` library: truncation at max_length, padding to the
    longest prompt (or max_length), on the configured side. -> ids B x T int64, mask B x T bool."""
    tokenizer.no_padding()
    tokenizer.no_truncation()
    if info["truncation"]:
        tokenizer.enable_truncation(max_length=info["max_length"])
    length = info["max_length"] if info["padding"] == "max_length" else None
    tokenizer.enable_padding(
        direction=info["padding_side"], pad_id=info["pad_id"], pad_token=info["pad_token"] or "[PAD]", length=length
    )
    encoded = tokenizer.encode_batch(list(texts))
    ids = np.array([e.ids for e in encoded], dtype=np.int64)
    mask = np.array([e.attention_mask for e in encoded], dtype=bool)
    return ids, mask


def check_exportable(policy) -> None:
    """Refuse what the graphs do not reproduce."""
    config = policy.config
    if getattr(config, "adapt_to_pi_aloha", False):
        raise ValueError("adapt_to_pi_aloha=true is not exported (its state/action transforms are not in the graphs)")
    if not config.use_cache:
        raise ValueError("use_cache=false is not exported (the flow step reads the prefix K/V cache)")
    if config.rtc_config is not None and config.rtc_config.enabled:
        raise ValueError("RTC guidance is not exported; export with rtc_config disabled")
    if not config.image_features:
        raise ValueError("the policy has no camera")
    bad = sorted({str(p.dtype) for p in policy.parameters() if p.dtype != torch.float32})
    if bad:
        raise ValueError(f"export needs float32 weights (found {bad}); cast first: policy.float()")


def example_inputs(policy, batch: int = 2, tokens: int = 8, seed: int = 0) -> dict[str, Tensor]:
    """Random prefix-graph inputs of the policy's shapes (images in [0, 1], normalised state)."""
    config = policy.config
    g = torch.Generator().manual_seed(seed)
    cameras = [k for k in config.image_features if ".empty_camera_" not in k]
    inputs = {
        f"image_{i}": torch.rand(batch, *config.image_features[k].shape, generator=g) for i, k in enumerate(cameras)
    }
    inputs["image_masks"] = torch.ones(batch, len(cameras), dtype=torch.bool)
    if config.prefix_length > 0:
        tokens = config.tokenizer_max_length
    inputs["tokens"] = torch.randint(5, 50, (batch, tokens), generator=g)
    mask = torch.ones(batch, tokens, dtype=torch.bool)
    mask[0, tokens // 2 :] = False
    inputs["token_mask"] = mask
    inputs["state"] = torch.randn(batch, config.robot_state_feature.shape[0], generator=g)
    return inputs


def export_policy(
    policy,
    out: str | Path,
    preprocessor=None,
    postprocessor=None,
    opset: int = OPSET,
    exporter: str = "torchscript",
    verify: bool = True,
    log=print,
) -> dict:
    """Write the two graphs, policy.json, the statistics and the tokenizer to `out`; return policy.json's dict.

    `policy`: a RetoVLAPolicy or LeRobot SmolVLAPolicy with float32 weights (any device; exported on CPU).
    `preprocessor`/`postprocessor`: LeRobot's pipelines of the checkpoint (for statistics, rename map and
    tokenizer); None exports the model alone. With `verify`, the runner is checked against the PyTorch
    policy on random inputs (max |delta v| of a flow step and of a whole chunk, recorded in policy.json).
    """
    import onnx

    check_exportable(policy)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    policy = policy.to("cpu").eval()
    config = policy.config
    prefix = PrefixGraph(policy).eval()
    step = FlowStepGraph(policy, prefix.expert_layers).eval()
    inputs = example_inputs(policy)
    camera_names = [f"image_{i}" for i in range(len(prefix.cameras))]
    prefix_inputs = [*camera_names, "image_masks", "tokens", "token_mask", "state"]
    kv_names = [n for i in prefix.expert_layers for n in (f"k_{i}", f"v_{i}")]
    dynamic = {name: {0: "batch"} for name in prefix_inputs}
    if config.prefix_length <= 0:
        dynamic["tokens"] = dynamic["token_mask"] = {0: "batch", 1: "tokens"}
    prefix_dynamic = {"prefix_mask": {0: "batch", 1: "prefix"}}
    for i in prefix.expert_layers:
        prefix_dynamic[f"k_{i}"] = prefix_dynamic[f"v_{i}"] = {0: "batch", 1: f"keys_{i}"}
    started = time.perf_counter()
    with torch.no_grad():
        args = tuple(inputs[n] for n in prefix_inputs)
        outputs = prefix(*args)
        _export(
            prefix,
            args,
            out / PREFIX_FILE,
            prefix_inputs,
            ["prefix_mask", *kv_names],
            {**dynamic, **prefix_dynamic},
            opset,
            exporter,
        )
        noise = torch.randn(2, config.chunk_size, config.max_action_dim, generator=torch.Generator().manual_seed(1))
        step_args = (noise, torch.full((2,), 0.7), *outputs)
        step_names = ["x_t", "time", "prefix_mask", *kv_names]
        step_dynamic = {"x_t": {0: "batch"}, "time": {0: "batch"}, **prefix_dynamic}
        _export(step, step_args, out / STEP_FILE, step_names, ["v_t"], step_dynamic, opset, exporter)
    export_s = time.perf_counter() - started
    for name in (PREFIX_FILE, STEP_FILE):
        onnx.checker.check_model(str(out / name))

    processing, stats = _processing(config, preprocessor, postprocessor)
    if stats:
        from safetensors.numpy import save_file

        save_file(stats, str(out / STATS_FILE))
    tokenizer = _tokenizer_info(preprocessor, out)
    if preprocessor is not None and tokenizer is None:
        log("export: the tokenizer could not be reproduced with `tokenizers`; OnnxPolicy needs token ids")
    injection = getattr(policy.model, "register_injection", None)
    meta = {
        "format": FORMAT,
        "policy_type": config.type,
        "cameras": prefix.cameras,
        "camera_shapes": {k: list(v) for k, v in prefix.image_shapes.items()},
        "empty_cameras": prefix.empty_cameras,
        "state_key": "observation.state",
        "state_dim": int(config.robot_state_feature.shape[0]),
        "action_dim": int(config.action_feature.shape[0]),
        "max_action_dim": int(config.max_action_dim),
        "chunk_size": int(config.chunk_size),
        "n_action_steps": int(config.n_action_steps),
        "num_steps": int(config.num_steps),
        "tokens_fixed": config.prefix_length > 0,
        "tokenizer_max_length": int(config.tokenizer_max_length),
        "prefix_inputs": prefix_inputs,
        "kv_names": kv_names,
        "expert_layers": prefix.expert_layers,
        "num_register_tokens": 0 if injection is None else int(policy.model.spatial_aggregator.num_registers),
        "register_layers": [] if injection is None else list(injection.layers),
        "register_gate": None if injection is None else injection.mode,
        "processing": processing,
        "statistics": STATS_FILE if stats else None,
        "tokenizer": tokenizer,
        "dtype": "float32",
        "opset": opset,
        "exporter": exporter,
        "versions": _versions(),
        "export_seconds": round(export_s, 1),
    }
    (out / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    if verify:
        meta["verification"] = verify_export(policy, out)
        (out / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    return meta


EXPORTERS = ("torchscript", "dynamo")


def _export(module, args, path: Path, input_names, output_names, dynamic_axes, opset: int, exporter: str) -> None:
    """torch.onnx.export of one graph. "torchscript" (default): torch's tracing exporter, about 10x faster
    than "dynamo" on these graphs (tiny model: 4 s against 130 s on 2 cores) with the same actions; "dynamo":
    torch.export + onnxscript, the exporter torch keeps developing (the TorchScript one is deprecated)."""
    import warnings

    if exporter not in EXPORTERS:
        raise ValueError(f"exporter must be one of {EXPORTERS}; got {exporter!r}")
    kwargs = {"dynamic_axes": dynamic_axes, "do_constant_folding": True}
    if exporter == "dynamo":  # dynamic_shapes follow forward's signature: fixed arguments, then *varargs
        from torch.export import Dim

        specs = [{axis: Dim.DYNAMIC for axis in dynamic_axes.get(n, {})} or None for n in input_names]
        fixed = module.fixed_args
        kwargs = {"dynamic_shapes": (*specs[:fixed], tuple(specs[fixed:]))}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            args,
            str(path),
            input_names=list(input_names),
            output_names=list(output_names),
            opset_version=opset,
            dynamo=exporter == "dynamo",
            **kwargs,
        )


def _versions() -> dict:
    import lerobot
    import onnx

    versions = {"torch": torch.__version__, "onnx": onnx.__version__, "lerobot": getattr(lerobot, "__version__", "?")}
    try:
        import onnxruntime

        versions["onnxruntime"] = onnxruntime.__version__
    except ImportError:
        pass
    return versions


def reference_chunk(policy, inputs: dict[str, Tensor], noise: Tensor) -> Tensor:
    """The PyTorch policy's chunk (B x chunk x max_action_dim, model space) for prefix-graph inputs and noise:
    `policy.model.sample_actions`, as `predict_action_chunk` calls it after the preprocessor."""
    config = policy.config
    cameras = [k for k in config.image_features if ".empty_camera_" not in k]
    batch = {k: inputs[f"image_{i}"] for i, k in enumerate(cameras)}
    for i, k in enumerate(cameras):
        batch[f"{k}_padding_mask"] = inputs["image_masks"][:, i]
    batch["observation.state"] = inputs["state"]
    with torch.no_grad():
        images, img_masks = policy.prepare_images(batch)
        state = policy.prepare_state(batch)
        return policy.model.sample_actions(
            images, img_masks, inputs["tokens"], inputs["token_mask"], state, noise=noise
        )


def verify_export(policy, out: str | Path, batch: int = 2, seed: int = 3) -> dict:
    """max |a_onnx - a_torch| of whole chunks (same inputs and noise) on random inputs, for the record."""
    runner = OnnxPolicy(out)
    inputs = example_inputs(policy, batch=batch, seed=seed)
    noise = torch.randn(
        batch, policy.config.chunk_size, policy.config.max_action_dim, generator=torch.Generator().manual_seed(seed)
    )
    expected = reference_chunk(policy, inputs, noise).numpy()
    got = runner.sample({k: v.numpy() for k, v in inputs.items()}, noise.numpy())
    return {
        "max_abs_action_difference": float(np.abs(got - expected).max()),
        "batch": batch,
        "max_abs_action": float(np.abs(expected).max()),
    }


# ---------------------------------------------------------------------------------------------- runner
class OnnxPolicy:
    """Runs an exported policy with onnxruntime: `predict_action_chunk(observation, task)` for raw observations
    (LeRobot's pre/post-processing from the saved statistics and tokenizer), `sample(inputs, noise)` in model
    space (the graphs and the Euler loop only)."""

    def __init__(self, directory: str | Path, providers: Sequence[str] | None = None, threads: int | None = None):
        import onnxruntime as ort

        self.directory = Path(directory)
        self.meta = json.loads((self.directory / META_FILE).read_text())
        if self.meta.get("format") != FORMAT:
            raise ValueError(f"{self.directory}: not a {FORMAT} export (format {self.meta.get('format')!r})")
        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = threads
        providers = list(providers or ["CPUExecutionProvider"])
        self.prefix = ort.InferenceSession(str(self.directory / PREFIX_FILE), options, providers=providers)
        self.step = ort.InferenceSession(str(self.directory / STEP_FILE), options, providers=providers)
        self.stats = {}
        if self.meta.get("statistics"):
            from safetensors.numpy import load_file

            self.stats = load_file(str(self.directory / self.meta["statistics"]))
        info = self.meta.get("tokenizer")
        self._tokenizer = _load_tokenizer(self.directory / info["file"]) if info else None

    # model space -------------------------------------------------------------------------------------------
    def prefix_pass(self, inputs: dict[str, np.ndarray]) -> list[np.ndarray]:
        """The prefix graph: [prefix_mask, k_i, v_i, ...] for inputs named as in policy.json's prefix_inputs."""
        feed = {name: np.ascontiguousarray(inputs[name]) for name in self.meta["prefix_inputs"]}
        return self.prefix.run(None, feed)

    def sample(
        self, inputs: dict[str, np.ndarray], noise: np.ndarray | None = None, num_steps: int | None = None, rng=None
    ) -> np.ndarray:
        """A chunk in model space (B x chunk x max_action_dim, normalised actions) by forward Euler from noise
        (t = 1) to t = 0, as LeRobot's euler_integrate; noise N(0, I) from `rng` when not given."""
        cache = self.prefix_pass(inputs)
        batch = cache[0].shape[0]
        if noise is None:
            rng = rng or np.random.default_rng()
            noise = rng.standard_normal((batch, self.meta["chunk_size"], self.meta["max_action_dim"]), dtype=np.float32)
        feed = {"prefix_mask": cache[0], **dict(zip(self.meta["kv_names"], cache[1:], strict=True))}
        steps = num_steps or self.meta["num_steps"]
        dt = -1.0 / steps
        x_t = np.asarray(noise, dtype=np.float32)
        for i in range(steps):
            t = np.full((batch,), 1.0 + i * dt, dtype=np.float32)
            (v_t,) = self.step.run(None, {**feed, "x_t": x_t, "time": t})
            x_t = x_t + np.float32(dt) * v_t
        return x_t

    # raw observations ---------------------------------------------------------------------------------------
    def tokenize(self, tasks: str | Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Token ids and mask of task prompts, as LeRobot's preprocessor makes them (the task + "\\n")."""
        if self._tokenizer is None:
            raise ValueError("this export has no tokenizer (see policy.json); pass token ids: tokens=, token_mask=")
        tasks = [tasks] if isinstance(tasks, str) else list(tasks)
        if self.meta["processing"].get("newline", True):
            tasks = [t if t.endswith("\n") else t + "\n" for t in tasks]
        return _tokenize(self._tokenizer, self.meta["tokenizer"], tasks)

    def _normalise(self, key: str, value: np.ndarray, section: str = "normalize") -> np.ndarray:
        mode = self.meta["processing"][section].get(key)
        if mode is None:
            return value
        s = {
            stat: self.stats[f"{section}/{key}/{stat}"]
            for stat in ("mean", "std", "min", "max", "q01", "q99", "q10", "q90")
            if f"{section}/{key}/{stat}" in self.stats
        }
        eps = np.float32(self.meta["processing"]["eps"])
        inverse = section == "unnormalize"
        if mode == "MEAN_STD":
            return value * s["std"] + s["mean"] if inverse else (value - s["mean"]) / (s["std"] + eps)
        low, high = {"MIN_MAX": ("min", "max"), "QUANTILES": ("q01", "q99"), "QUANTILE10": ("q10", "q90")}[mode]
        denom = s[high] - s[low]
        denom = np.where(denom == 0, eps, denom).astype(np.float32)
        if not inverse:
            return 2.0 * (value - s[low]) / denom - 1.0
        if mode == "MIN_MAX":  # LeRobot's order of operations, mode by mode
            return (value + 1) / 2 * denom + s[low]
        return (value + 1.0) * denom / 2.0 + s[low]

    def model_inputs(
        self, observation: dict, task: str | Sequence[str] | None = None, tokens=None, token_mask=None
    ) -> dict[str, np.ndarray]:
        """Prefix-graph inputs from a raw observation (policy key names, or the names the rename map takes):
        images float32 [0, 1] (3 x H x W or B x 3 x H x W), `<camera>_padding_mask` optional, state, and the task
        (or token ids)."""
        meta = self.meta
        rename = meta["processing"].get("rename_map", {})
        obs = {rename.get(k, k): v for k, v in observation.items()}
        state = np.asarray(obs[meta["state_key"]], dtype=np.float32)
        single = state.ndim == 1
        state = state[None] if single else state
        batch = state.shape[0]
        inputs = {}
        masks = np.ones((batch, len(meta["cameras"])), dtype=bool)
        if state.shape[-1] != meta["state_dim"]:
            raise ValueError(f"{meta['state_key']}: {state.shape[-1]} wide; this policy takes {meta['state_dim']}")
        for i, key in enumerate(meta["cameras"]):
            if key not in obs:
                raise ValueError(
                    f"missing camera {key!r}; pass it (a black image with {key}_padding_mask=False if absent)"
                )
            image = np.asarray(obs[key], dtype=np.float32)
            image = image[None] if image.ndim == 3 else image
            if list(image.shape[1:]) != meta["camera_shapes"][key] or image.shape[0] != batch:
                raise ValueError(
                    f"{key}: shape {list(image.shape)}; expected B x {meta['camera_shapes'][key]} with B = {batch}"
                )
            inputs[f"image_{i}"] = self._normalise(key, image)
            if f"{key}_padding_mask" in obs:
                masks[:, i] = np.asarray(obs[f"{key}_padding_mask"], dtype=bool).reshape(batch)
        inputs["image_masks"] = masks
        if tokens is None:
            if task is None:
                task = obs.get("task")
            if task is None:
                raise ValueError("give the task (a string, or one per sample) or token ids")
            tasks = [task] * batch if isinstance(task, str) else list(task)
            tokens, token_mask = self.tokenize(tasks)
        tokens = np.asarray(tokens, dtype=np.int64).reshape(batch, -1)
        token_mask = (
            np.ones_like(tokens, dtype=bool)
            if token_mask is None
            else np.asarray(token_mask, dtype=bool).reshape(batch, -1)
        )
        if meta["tokens_fixed"]:  # prefix_length set: the graph takes exactly tokenizer_max_length tokens
            length = meta["tokenizer_max_length"]
            tokens, token_mask = tokens[:, :length], token_mask[:, :length]
            extra = length - tokens.shape[1]
            tokens = np.pad(tokens, ((0, 0), (0, extra)))
            token_mask = np.pad(token_mask, ((0, 0), (0, extra)))
        inputs["tokens"], inputs["token_mask"] = tokens, token_mask
        inputs["state"] = self._normalise(meta["state_key"], state)
        return inputs

    def predict_action_chunk(
        self,
        observation: dict,
        task: str | Sequence[str] | None = None,
        noise=None,
        rng=None,
        tokens=None,
        token_mask=None,
    ) -> np.ndarray:
        """Actions (B x chunk x action_dim, unnormalised: the robot's units) for a raw observation."""
        inputs = self.model_inputs(observation, task, tokens, token_mask)
        chunk = self.sample(inputs, noise, rng=rng)[:, :, : self.meta["action_dim"]]
        return self._normalise("action", chunk, "unnormalize")
