"""ONNX export of a RetoVLA or SmolVLA policy, and `OnnxPolicy`, its onnxruntime runner (issue 19, part 1).

graphs.py   the two graphs as torch modules, PrefixGraph and FlowStepGraph: LeRobot's computation rewritten
            in standard ONNX ops (eager attention, RoPE, the aggregator without MultiheadAttention's kernel)
writer.py   `export_policy`: traces the graphs, writes the export folder, verifies it against PyTorch
runtime.py  `OnnxPolicy`: runs an export folder with onnxruntime (numpy only, no torch)
files.py    the export folder's format tag and file names, and its tokenizer as the runtime runs it
cli.py      `retovla export CKPT --out DIR`: the parser, the checkpoint loader and what it runs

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
