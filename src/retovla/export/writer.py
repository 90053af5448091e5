"""`export_policy`: a RetoVLA or SmolVLA policy traced into the two graphs (graphs.py), written as an export
folder (files.py) and checked against the PyTorch policy with the runtime (runtime.py); the package docstring
says what the folder holds."""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

import lerobot
import numpy as np
import torch
from safetensors.numpy import save_file
from torch import Tensor

from .files import (
    EXPORTERS,
    FORMAT,
    META_FILE,
    OPSET,
    PREFIX_FILE,
    STATS_FILE,
    STEP_FILE,
    TOKENIZER_FILE,
    load_tokenizer,
    tokenize,
)
from .graphs import FlowStepGraph, PrefixGraph
from .runtime import OnnxPolicy

#: probe prompts whose token ids must agree between LeRobot's tokenizer step and the exported tokenizer
TOKENIZER_PROBES = ("pick up the red block and place it in the bowl", "open the drawer", "", "a " * 80)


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
    tokens, mask = tokenize(load_tokenizer(out / TOKENIZER_FILE), info, probes)
    if not (
        np.array_equal(tokens, expected["input_ids"].numpy())
        and np.array_equal(mask, expected["attention_mask"].numpy().astype(bool))
    ):
        (out / TOKENIZER_FILE).unlink()
        return None
    return info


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
    import onnx  # optional (the `export` extra): this module loads without it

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


def _export(module, args, path: Path, input_names, output_names, dynamic_axes, opset: int, exporter: str) -> None:
    """torch.onnx.export of one graph. "torchscript" (default): torch's tracing exporter, about 10x faster
    than "dynamo" on these graphs (tiny model: 4 s against 130 s on 2 cores) with the same actions; "dynamo":
    torch.export + onnxscript, the exporter torch keeps developing (the TorchScript one is deprecated)."""
    if exporter not in EXPORTERS:
        raise ValueError(f"exporter must be one of {EXPORTERS}; got {exporter!r}")
    kwargs = {"dynamic_axes": dynamic_axes, "do_constant_folding": True}
    if exporter == "dynamo":  # dynamic_shapes follow forward's signature: fixed arguments, then *varargs
        from torch.export import Dim  # torch.export (dynamo's tracer): loaded for the dynamo exporter only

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
    import onnx  # optional (the `export` extra)

    versions = {"torch": torch.__version__, "onnx": onnx.__version__, "lerobot": getattr(lerobot, "__version__", "?")}
    try:
        import onnxruntime  # optional (the `export` extra)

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
