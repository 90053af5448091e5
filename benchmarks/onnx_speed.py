"""onnxruntime (the `retovla export` graphs) against PyTorch, side by side: new-chunk latency on CPU (issue 19).

For each shape and camera count, in one process, interleaved (the order rotates every repetition; repetition 0
warms up), a new action chunk (batch 1, chunk 50, 10 flow steps) from the same preprocessed inputs:

  smolvla              LeRobot's SmolVLAPolicy in PyTorch (prepare_images, prepare_state, sample_actions)
  retovla fast         RetoVLA K=2 (last layer) on its PyTorch fast path (the default, fast_inference=true)
  retovla onnx         the same RetoVLA exported by `export_policy`, run by `OnnxPolicy.sample` (onnxruntime)
  smolvla onnx         the SmolVLA exported the same way (K = 0)

RetoVLA carries SmolVLA's weights (the registers are new), so the four share everything but the registers.
Reported: min / median / max ms over the repetitions and each one's times in order; the median of per-repetition
ratios to SmolVLA; the actions' max |difference| against PyTorch for the same noise; where onnxruntime's time
goes (prefix graph, one flow step); FLOPs per chunk (torch's FlopCounterMode on the exported computation, and
on LeRobot's path) against this machine's measured 2048^3 matmul rate in torch and in onnxruntime.

    .venv/bin/python benchmarks/onnx_speed.py --shapes tiny --cameras 1,2 --reps 15
    .venv/bin/python benchmarks/onnx_speed.py --shapes full --cameras 1 --reps 3   # 450M parameters: minutes

The JSON and markdown name the machine, the threads and the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
import torch
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

import speed_vs_smolvla as svs
from lerobot_policy_retovla import RetoVLAConfig
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy
from retovla.export.graphs import FlowStepGraph, PrefixGraph
from retovla.export.runtime import OnnxPolicy
from retovla.export.writer import export_policy, reference_chunk

VARIANTS = ("smolvla", "retovla fast", "retovla onnx", "smolvla onnx")


def build(shape: str, cameras: int) -> tuple[SmolVLAPolicy, RetoVLAPolicy]:
    torch.manual_seed(0)
    smol = SmolVLAPolicy(SmolVLAConfig(**svs.fields(shape, cameras, "cpu"))).eval()
    reto = RetoVLAPolicy(RetoVLAConfig(**svs.fields(shape, cameras, "cpu"), num_register_tokens=2)).eval()
    missing, unexpected = reto.load_state_dict(smol.state_dict(), strict=False)
    assert not unexpected and all(m.startswith(("model.spatial_aggregator", "model.register")) for m in missing)
    return smol, reto


def model_inputs(policy, seed: int = 0) -> dict[str, torch.Tensor]:
    """Preprocessed inputs, batch 1: images in [0, 1], 24 language tokens (all valid), normalised state."""
    config = policy.config
    g = torch.Generator().manual_seed(seed)
    cameras = list(config.image_features)
    inputs = {f"image_{i}": torch.rand(1, *config.image_features[k].shape, generator=g) for i, k in enumerate(cameras)}
    inputs["image_masks"] = torch.ones(1, len(cameras), dtype=torch.bool)
    inputs["tokens"] = torch.randint(5, 300, (1, svs.TOKENS), generator=g)
    inputs["token_mask"] = torch.ones(1, svs.TOKENS, dtype=torch.bool)
    inputs["state"] = torch.randn(1, config.robot_state_feature.shape[0], generator=g)
    return inputs


def ms(fn) -> float:
    start = time.perf_counter()
    fn()
    return 1000 * (time.perf_counter() - start)


def ort_matmul_gflops(threads: int, n: int = 2048, seconds: float = 2.0) -> float:
    """onnxruntime's sustained n x n x n float32 MatMul (one-node graph) in GFLOP/s."""
    import onnxruntime as ort
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("MatMul", ["a", "b"], ["c"])],
        "matmul",
        [helper.make_tensor_value_info(x, TensorProto.FLOAT, [n, n]) for x in ("a", "b")],
        [helper.make_tensor_value_info("c", TensorProto.FLOAT, [n, n])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=9)
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    feed = {"a": np.random.rand(n, n).astype(np.float32), "b": np.random.rand(n, n).astype(np.float32)}
    session.run(None, feed)
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        session.run(None, feed)
        count += 1
    return 2 * n**3 * count / (time.perf_counter() - start) / 1e9


def graph_flops(policy, inputs: dict[str, torch.Tensor]) -> int:
    """FLOPs of the exported computation: the prefix graph once and the flow-step graph num_steps times."""
    from torch.utils.flop_counter import FlopCounterMode

    prefix = PrefixGraph(policy).eval()
    step = FlowStepGraph(policy, prefix.expert_layers).eval()
    names = [*[f"image_{i}" for i in range(len(prefix.cameras))], "image_masks", "tokens", "token_mask", "state"]
    noise = torch.randn(1, policy.config.chunk_size, policy.config.max_action_dim)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        cache = prefix(*(inputs[n] for n in names))
        for _ in range(policy.config.num_steps):
            step(noise, torch.ones(1), *cache)
    return counter.get_total_flops()


def lerobot_flops(policy, variant: str, shape: str, cameras: int) -> int | None:
    try:
        return svs.chunk_flops(policy, variant, svs.observation(shape, cameras, 1, "cpu", with_action=False))
    except Exception as err:  # the counter is an aid, not the measurement
        print(f"FLOP count of {variant} failed: {err}", flush=True)
        return None


def spread(values: list[float]) -> dict:
    return {"min": min(values), "median": statistics.median(values), "max": max(values), "per_rep": values}


def bench(shape: str, cameras: int, reps: int, threads: int, workdir: Path) -> dict:
    started = time.perf_counter()
    smol, reto = build(shape, cameras)
    build_s = time.perf_counter() - started
    exports = {}
    runners = {}
    for name, policy in (("retovla onnx", reto), ("smolvla onnx", smol)):
        folder = workdir / f"{shape}-{cameras}-{name.split()[0]}"
        started = time.perf_counter()
        meta = export_policy(policy, folder, verify=False, log=lambda *_: None)
        exported = time.perf_counter() - started
        started = time.perf_counter()
        runners[name] = OnnxPolicy(folder, threads=threads)
        exports[name] = {
            "export_s": exported,
            "session_s": time.perf_counter() - started,
            "onnx_mb": sum(f.stat().st_size for f in folder.iterdir()) / 2**20,
            "exporter": meta["exporter"],
        }
        print(f"  exported {name}: {exports[name]}", flush=True)
    inputs = model_inputs(reto)
    np_inputs = {k: v.numpy() for k, v in inputs.items()}
    noise = torch.randn(
        1, reto.config.chunk_size, reto.config.max_action_dim, generator=torch.Generator().manual_seed(5)
    )
    reto.config.fast_inference = True
    calls = {
        "smolvla": lambda: reference_chunk(smol, inputs, noise),
        "retovla fast": lambda: reference_chunk(reto, inputs, noise),
        "retovla onnx": lambda: runners["retovla onnx"].sample(np_inputs, noise.numpy()),
        "smolvla onnx": lambda: runners["smolvla onnx"].sample(np_inputs, noise.numpy()),
    }
    actions = {name: np.asarray(call()) for name, call in calls.items()}  # also a first warm-up
    reto.config.fast_inference = False
    reto_lerobot = reference_chunk(reto, inputs, noise).numpy()
    reto.config.fast_inference = True
    differences = {
        "retovla onnx vs retovla fast (PyTorch)": float(
            np.abs(actions["retovla onnx"] - actions["retovla fast"]).max()
        ),
        "retovla onnx vs retovla LeRobot path (PyTorch)": float(np.abs(actions["retovla onnx"] - reto_lerobot).max()),
        "smolvla onnx vs smolvla (LeRobot, PyTorch)": float(np.abs(actions["smolvla onnx"] - actions["smolvla"]).max()),
        "action_scale": float(np.abs(actions["smolvla"]).max()),
    }
    samples = {name: [] for name in VARIANTS}
    for rep in range(reps + 1):  # repetition 0 warms up
        shift = rep % len(VARIANTS)
        for name in VARIANTS[shift:] + VARIANTS[:shift]:
            t = ms(calls[name])
            if rep:
                samples[name].append(t)
    runner = runners["retovla onnx"]
    cache = runner.prefix_pass(np_inputs)
    feed = {"prefix_mask": cache[0], **dict(zip(runner.meta["kv_names"], cache[1:], strict=True))}
    feed |= {"x_t": noise.numpy(), "time": np.ones(1, dtype=np.float32)}
    split = {
        "prefix_graph_ms": statistics.median(ms(lambda: runner.prefix_pass(np_inputs)) for _ in range(3)),
        "flow_step_ms": statistics.median(ms(lambda: runner.step.run(None, feed)) for _ in range(5)),
    }
    base = samples["smolvla"]
    variants = {}
    for name in VARIANTS:
        row = spread(samples[name])
        row["ratio_to_smolvla"] = statistics.median(a / b for a, b in zip(samples[name], base, strict=True))
        variants[name] = row
    flops = {
        "exported graphs (retovla)": graph_flops(reto, inputs),
        "exported graphs (smolvla)": graph_flops(smol, inputs),
        "smolvla (LeRobot path)": lerobot_flops(smol, "smolvla", shape, cameras),
        "retovla fast (PyTorch)": lerobot_flops(reto, "retovla K=2 last", shape, cameras),
    }
    return {
        "shape": shape,
        "cameras": cameras,
        "reps": reps,
        "build_s": build_s,
        "exports": exports,
        "variants": variants,
        "onnx_split": split,
        "max_abs_action_difference": differences,
        "flops_per_chunk": flops,
    }


def markdown(result: dict) -> str:
    peaks = result["matmul_gflops"]
    lines = [
        f"Machine: {result['machine']}; torch {result['torch']} ({result['threads']} threads), onnxruntime "
        f"{result['onnxruntime']} ({result['threads']} intra-op threads); load average before "
        f"{result['load_before']}, after {result['load_after']}.",
        f"Matmul throughput (2048^3 float32): torch {peaks['torch']:.0f} GFLOP/s, onnxruntime "
        f"{peaks['onnxruntime']:.0f} GFLOP/s.",
        "",
        "| shape | cams | path | new chunk ms: min / median / max | x SmolVLA (median of per-rep ratios) "
        "| GFLOP per chunk | fraction of its matmul peak (median) |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in result["configs"]:
        f = c["flops_per_chunk"]
        counted = {
            "smolvla": (f["smolvla (LeRobot path)"], peaks["torch"]),
            "retovla fast": (f["retovla fast (PyTorch)"], peaks["torch"]),
            "retovla onnx": (f["exported graphs (retovla)"], peaks["onnxruntime"]),
            "smolvla onnx": (f["exported graphs (smolvla)"], peaks["onnxruntime"]),
        }
        for name, v in c["variants"].items():
            flops, peak = counted[name]
            frac = "" if flops is None else f"{flops / 1e9:.2f} | {flops / (v['median'] / 1000) / 1e9 / peak:.1%}"
            lines.append(
                f"| {c['shape']} | {c['cameras']} | {name} | {v['min']:.1f} / {v['median']:.1f} / {v['max']:.1f} | "
                f"{v['ratio_to_smolvla']:.3f} | {frac or ' | '} |"
            )
    lines += [
        "",
        "| shape | cams | max abs action difference (same noise) | onnxruntime: prefix graph ms, one flow "
        "step ms | export s, session s, files MB (retovla) |",
        "|---|---|---|---|---|",
    ]
    for c in result["configs"]:
        d = c["max_abs_action_difference"]
        diffs = "; ".join(f"{k}: {v:.1e}" for k, v in d.items() if k != "action_scale")
        diffs += f" (actions up to {d['action_scale']:.2f})"
        s, e = c["onnx_split"], c["exports"]["retovla onnx"]
        lines.append(
            f"| {c['shape']} | {c['cameras']} | {diffs} | {s['prefix_graph_ms']:.1f}, {s['flow_step_ms']:.2f} | "
            f"{e['export_s']:.1f}, {e['session_s']:.1f}, {e['onnx_mb']:.1f} |"
        )
    return "\n".join(lines)


def main() -> None:
    import onnxruntime

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shapes", default="tiny", help="comma-separated: tiny, full (default: tiny)")
    parser.add_argument("--cameras", default="1,2", help="camera counts (default: 1,2)")
    parser.add_argument("--reps", type=int, default=15, help="interleaved repetitions after a warm-up (default: 15)")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads(), help="torch and onnxruntime threads")
    parser.add_argument("--out", default="runs/bench/onnx_speed.json", help="results JSON (+ .md beside)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    result = {
        "machine": svs.machine("cpu"),
        "threads": args.threads,
        "torch": torch.__version__,
        "onnxruntime": onnxruntime.__version__,
        "load_before": [round(x, 2) for x in os.getloadavg()],
        "matmul_gflops": {
            "torch": svs.matmul_gflops(torch.float32, "cpu"),
            "onnxruntime": ort_matmul_gflops(args.threads),
        },
        "configs": [],
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="onnx-speed-") as workdir:
        for shape in args.shapes.split(","):
            for cameras in (int(c) for c in args.cameras.split(",")):
                print(f"{shape}, {cameras} camera(s) ...", flush=True)
                result["configs"].append(bench(shape, cameras, args.reps, args.threads, Path(workdir)))
                result["load_after"] = [round(x, 2) for x in os.getloadavg()]
                out.write_text(json.dumps(result, indent=2))  # after every configuration
                out.with_suffix(".md").write_text(markdown(result) + "\n")
    print(markdown(result))


if __name__ == "__main__":
    main()
