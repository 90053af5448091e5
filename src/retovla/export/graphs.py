"""The two exported graphs as torch modules, `PrefixGraph` (once per observation) and `FlowStepGraph` (one
flow-matching step), and the pieces of LeRobot's computation they rewrite in standard ONNX ops (eager attention,
RoPE, SmolVLM's vision position ids, the Spatial Context Aggregator without MultiheadAttention's fused kernel)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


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
    for the expert layers listed in `self.expert_layers` (see the package docstring, retovla.export).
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
