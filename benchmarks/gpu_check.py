"""GPU check (issue 19, part 3): LeRobot's SmolVLA against RetoVLA's paths on one CUDA device, in under 5 minutes.

For 1 and 2 cameras at 512 px, the full SmolVLA shape (SmolVLM2-500M's config, random weights) in the weight
layout LeRobot's `load_vlm_weights=true` gives (VLM and most of the expert bfloat16; the expert's cross-attention
k/v projections and the action/state projections float32), batch 1, chunk 50, 10 flow steps:

  smolvla eager        LeRobot's SmolVLAPolicy (its own code)
  retovla K=2 eager    RetoVLA with fast_inference=false (LeRobot's code path + the registers)
  retovla K=2 fast     RetoVLA's fast path (the default)
  retovla K=0 fast     SmolVLA's network on the fast path (the registers' overhead: K=2 fast / K=0 fast)
  retovla K=2 graph    the exported computation (retovla.export.graphs' PrefixGraph + FlowStepGraph, pure
                       tensor code) with the whole chunk captured in one CUDA graph and replayed
  retovla K=0 graph    the same for K=0 (the registers' overhead on this path)
  retovla K=2 compiled (--compile) those graph modules through torch.compile; compile time and graph breaks are
                       reported, a failure is reported as such (never a silent fall back to eager)

Reported per path: new-chunk latency (median, min, max over --reps after --warmup, CUDA-synchronised), peak
memory while it ran, and the action difference against SmolVLA eager and against the path's own eager code for
the same noise; per model: a training step (forward + backward + AdamW) at --train-batch (64). Targets (issue
19): <= 15 ms per two-camera chunk on an H100, register overhead within 2 %.

    .venv/bin/python benchmarks/gpu_check.py --out runs/bench/gpu_check.json           # on a CUDA machine
    .venv/bin/python benchmarks/gpu_check.py --device cpu --smoke                       # tiny shape, CPU, seconds

`--smoke` runs the tiny model with a few repetitions (on CPU in float32, and the graph paths run their modules
eagerly: CUDA graphs need CUDA), which is how this script is tested without a GPU. Exit status 1 if any path
failed. It has not yet run on a GPU (no device was lent to the session that wrote it).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import traceback
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch

import speed_vs_smolvla as svs

PATHS = (
    "smolvla eager",
    "retovla K=2 eager",
    "retovla K=2 fast",
    "retovla K=0 fast",
    "retovla K=2 graph",
    "retovla K=0 graph",
)
MODEL_OF = {"smolvla": "smolvla", "retovla K=2": "reto2", "retovla K=0": "reto0"}


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def build(shape: str, cameras: int, device: str, layout: str) -> dict:
    """SmolVLA, RetoVLA K=2 (last layer) and K=0, the RetoVLA ones carrying SmolVLA's weights."""
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    from lerobot_policy_retovla import RetoVLAConfig
    from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy

    torch.manual_seed(0)
    fields = svs.fields(shape, cameras, device, layout)
    models = {"smolvla": SmolVLAPolicy(SmolVLAConfig(**fields))}
    for name, k in (("reto2", 2), ("reto0", 0)):
        reto = RetoVLAPolicy(RetoVLAConfig(**fields, num_register_tokens=k))
        missing, unexpected = reto.load_state_dict(models["smolvla"].state_dict(), strict=False)
        assert not unexpected and all(m.startswith(("model.spatial_aggregator", "model.register")) for m in missing)
        models[name] = reto
    for model in models.values():
        if layout == "bf16":
            model.model.vlm_with_expert.vlm.to(torch.bfloat16)
        model.to(device).eval()
    return models


def model_inputs(policy, device: str, batch: int = 1, seed: int = 0) -> dict[str, torch.Tensor]:
    """Preprocessed inputs (images in [0, 1], 24 valid language tokens, normalised state) on `device`."""
    config = policy.config
    g = torch.Generator().manual_seed(seed)
    cameras = list(config.image_features)
    inputs = {
        f"image_{i}": torch.rand(batch, *config.image_features[k].shape, generator=g) for i, k in enumerate(cameras)
    }
    inputs["image_masks"] = torch.ones(batch, len(cameras), dtype=torch.bool)
    inputs["tokens"] = torch.randint(5, 300, (batch, svs.TOKENS), generator=g)
    inputs["token_mask"] = torch.ones(batch, svs.TOKENS, dtype=torch.bool)
    inputs["state"] = torch.randn(batch, config.robot_state_feature.shape[0], generator=g)
    return {k: v.to(device) for k, v in inputs.items()}


class GraphChunk:
    """A whole new chunk (prefix graph + num_steps Euler steps of the flow-step graph) on static buffers.

    On CUDA it is captured once in a CUDA graph and `__call__` replays it (one launch per chunk); elsewhere, or
    with `capture=False`, the same modules run eagerly. With `compile_mode` the two modules go through
    torch.compile first."""

    def __init__(self, policy, inputs: dict, noise: torch.Tensor, capture: bool, compile_mode: str | None = None):
        from retovla.export.graphs import FlowStepGraph, PrefixGraph

        self.prefix = PrefixGraph(policy).eval()
        self.step = FlowStepGraph(policy, self.prefix.expert_layers).eval()
        self.names = [*[f"image_{i}" for i in range(len(self.prefix.cameras))], "image_masks", "tokens"]
        self.names += ["token_mask", "state"]
        self.inputs = {k: v.clone() for k, v in inputs.items()}
        self.noise = noise.clone()
        steps = policy.config.num_steps
        self.dt = -1.0 / steps
        batch = noise.shape[0]
        self.times = [
            torch.full((batch,), 1.0 + i * self.dt, dtype=torch.float32, device=noise.device) for i in range(steps)
        ]
        self.prefix_fn, self.step_fn = self.prefix, self.step
        if compile_mode:
            self.prefix_fn = torch.compile(self.prefix, mode=compile_mode)
            self.step_fn = torch.compile(self.step, mode=compile_mode)
        self.graph = None
        if capture:
            stream = torch.cuda.Stream()
            stream.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(stream), torch.no_grad():
                for _ in range(2):  # warm-up on a side stream, as torch.cuda.graphs asks
                    self._run()
            torch.cuda.current_stream().wait_stream(stream)
            self.graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(self.graph), torch.no_grad():
                self.out = self._run()

    def _run(self) -> torch.Tensor:
        cache = self.prefix_fn(*(self.inputs[n] for n in self.names))
        x_t = self.noise
        for t in self.times:
            x_t = x_t + self.dt * self.step_fn(x_t, t, *cache)
        return x_t

    def __call__(self) -> torch.Tensor:
        if self.graph is None:
            with torch.no_grad():
                return self._run()
        self.graph.replay()
        return self.out


def chunk_call(path: str, models: dict, inputs: dict, noise: torch.Tensor, device: str, compile_mode=None):
    """(callable returning the chunk, setup seconds, notes) for one path."""
    from retovla.export.writer import reference_chunk

    name, _, kind = path.rpartition(" ")
    policy = models[MODEL_OF[name]]
    started = time.perf_counter()
    notes = {}
    if kind in ("eager", "fast"):
        if hasattr(policy.config, "fast_inference"):
            policy.config.fast_inference = kind == "fast"

        def call():
            if hasattr(policy.config, "fast_inference"):
                policy.config.fast_inference = kind == "fast"
            return reference_chunk(policy, inputs, noise)

        return call, 0.0, notes
    cuda = device.startswith("cuda")
    if kind == "compiled":
        import torch._dynamo

        torch._dynamo.reset()
        graph = GraphChunk(policy, inputs, noise, capture=False, compile_mode=compile_mode)
        graph()  # the compilation happens here
        notes["graph_breaks"] = sum(torch._dynamo.utils.counters["graph_break"].values())
    else:
        graph = GraphChunk(policy, inputs, noise, capture=cuda)
        notes["cuda_graph"] = cuda
        if not cuda:
            notes["note"] = "no CUDA: the graph modules ran eagerly"
    sync(device)
    return graph, time.perf_counter() - started, notes


def peak_memory_reset(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()


def peak_memory_gib(device: str) -> float:
    if device.startswith("cuda"):
        return torch.cuda.max_memory_allocated() / 2**30
    for line in Path("/proc/self/status").read_text().splitlines():  # CPU: the process's peak RSS
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 2**20
    return float("nan")


def time_path(call, device: str, warmup: int, reps: int) -> list[float]:
    for _ in range(warmup):
        call()
    sync(device)
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        call()
        sync(device)
        times.append(1000 * (time.perf_counter() - start))
    return times


def train_step(policy, batch: dict, device: str, steps: int) -> dict:
    """Median ms of forward + backward + AdamW step (after one untimed step) and the peak memory."""
    policy.train()
    optimizer = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-5)
    peak_memory_reset(device)
    times = []
    for i in range(steps + 1):
        sync(device)
        start = time.perf_counter()
        loss, _ = policy.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        sync(device)
        if i:
            times.append(1000 * (time.perf_counter() - start))
    policy.eval()
    del optimizer
    return {"median_ms": statistics.median(times), "per_step_ms": times, "peak_memory_gib": peak_memory_gib(device)}


def check_config(args, cameras: int, deadline: float) -> dict:
    shape = "tiny" if args.smoke else "full"
    started = time.perf_counter()
    models = build(shape, cameras, args.device, args.layout)
    out = {"shape": shape, "cameras": cameras, "layout": args.layout, "build_s": time.perf_counter() - started}
    inputs = model_inputs(models["smolvla"], args.device)
    config = models["smolvla"].config
    noise = torch.randn(1, config.chunk_size, config.max_action_dim, generator=torch.Generator().manual_seed(5))
    noise = noise.to(args.device)
    paths = list(PATHS) + (["retovla K=2 compiled"] if args.compile else [])
    results, actions = {}, {}
    for path in paths:
        if time.monotonic() > deadline:
            results[path] = {"status": "skipped: time budget (--budget-s) spent"}
            continue
        call = None
        try:
            peak_memory_reset(args.device)
            call, setup_s, notes = chunk_call(path, models, inputs, noise, args.device, args.compile_mode)
            actions[path] = call().float().clone()
            times = time_path(call, args.device, args.warmup, args.reps)
            results[path] = {
                "status": "ok",
                "median_ms": statistics.median(times),
                "min_ms": min(times),
                "max_ms": max(times),
                "per_rep_ms": times,
                "setup_s": setup_s,
                "peak_memory_gib": peak_memory_gib(args.device),
                **notes,
            }
        except Exception as err:  # loud: a path that fails is a finding, never silently dropped
            results[path] = {"status": f"FAILED: {type(err).__name__}: {err}", "traceback": traceback.format_exc()}
            print(f"FAILED {path} ({cameras} camera(s)): {type(err).__name__}: {err}", flush=True)
        del call  # a captured graph holds its buffers
    for path, a in actions.items():
        row = results[path]
        if "smolvla eager" in actions:
            row["max_abs_diff_vs_smolvla_eager"] = (a - actions["smolvla eager"]).abs().max().item()
        own = path.rpartition(" ")[0] + " eager"
        if own in actions and own != path:
            row[f"max_abs_diff_vs_{own.replace(' ', '_')}"] = (a - actions[own]).abs().max().item()
    out["action_scale"] = actions["smolvla eager"].abs().max().item() if "smolvla eager" in actions else None
    out["paths"] = results
    for kind in ("fast", "graph"):
        k2, k0 = results.get(f"retovla K=2 {kind}", {}), results.get(f"retovla K=0 {kind}", {})
        if k2.get("status") == "ok" and k0.get("status") == "ok":
            ratios = [a / b for a, b in zip(k2["per_rep_ms"], k0["per_rep_ms"], strict=True)]
            out[f"register_overhead_{kind}"] = statistics.median(ratios) - 1
    out["train"] = {}
    batch = svs.observation(shape, cameras, args.train_batch, args.device, with_action=True, seed=1)
    for name in ("smolvla", "reto2"):
        if time.monotonic() > deadline:
            out["train"][name] = {"status": "skipped: time budget (--budget-s) spent"}
            continue
        try:
            out["train"][name] = {"status": "ok", **train_step(models[name], batch, args.device, args.train_steps)}
        except Exception as err:
            out["train"][name] = {"status": f"FAILED: {type(err).__name__}: {err}"}
            print(f"FAILED training step {name} ({cameras} camera(s)): {err}", flush=True)
    del models
    if args.device.startswith("cuda"):
        torch.cuda.empty_cache()
    return out


def device_name(device: str) -> str:
    if device.startswith("cuda"):
        return torch.cuda.get_device_name()
    return svs.machine("cpu")


def markdown(result: dict) -> str:
    lines = [
        f"Device: {result['device_name']} ({result['device']}); torch {result['torch']}; layout {result['layout']}; "
        f"{result['reps']} reps after {result['warmup']} warm-up; total {result['seconds']:.0f} s.",
        "",
        "| cams | path | new chunk ms: median (min-max) | peak memory GiB | max abs diff vs SmolVLA eager "
        "| vs own eager | notes |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in result["configs"]:
        for path, r in c["paths"].items():
            if r["status"] != "ok":
                lines.append(f"| {c['cameras']} | {path} | {r['status']} | | | | |")
                continue
            own = next((v for k, v in r.items() if k.startswith("max_abs_diff_vs_") and "smolvla" not in k), None)
            notes = ", ".join(f"{k}={r[k]}" for k in ("cuda_graph", "graph_breaks", "note") if k in r)
            lines.append(
                f"| {c['cameras']} | {path} | {r['median_ms']:.1f} ({r['min_ms']:.1f}-{r['max_ms']:.1f}) | "
                f"{r['peak_memory_gib']:.2f} | {r.get('max_abs_diff_vs_smolvla_eager', float('nan')):.1e} | "
                f"{'' if own is None else f'{own:.1e}'} | {notes} setup {r['setup_s']:.1f} s |"
            )
    lines += [
        "",
        "| cams | register overhead (K=2 / K=0 - 1): fast path, graph path | training step ms (batch "
        f"{result['train_batch']}): smolvla, retovla K=2 | its peak memory GiB |",
        "|---|---|---|---|",
    ]
    for c in result["configs"]:
        over = ", ".join(
            f"{c[f'register_overhead_{k}']:+.1%}" if f"register_overhead_{k}" in c else "n/a" for k in ("fast", "graph")
        )
        train = c["train"]
        ms = ", ".join(
            f"{train[n]['median_ms']:.0f}" if train[n]["status"] == "ok" else train[n]["status"] for n in train
        )
        mem = ", ".join(f"{train[n]['peak_memory_gib']:.2f}" if train[n]["status"] == "ok" else "" for n in train)
        lines.append(f"| {c['cameras']} | {over} | {ms} | {mem} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda", help="cuda (default) or cpu")
    parser.add_argument("--smoke", action="store_true", help="tiny shape, few repetitions: a test of the script")
    parser.add_argument(
        "--cameras", default="2,1", help="camera counts, in order (default: 2,1: the target's two cameras first)"
    )
    parser.add_argument(
        "--layout",
        default=None,
        choices=svs.DTYPES,
        help="weight layout (default: pretrained; with --smoke on CPU fp32, since bf16 is emulated without AMX)",
    )
    parser.add_argument("--reps", type=int, default=None, help="timed new chunks per path (default: 50; smoke: 3)")
    parser.add_argument("--warmup", type=int, default=None, help="untimed chunks first (default: 5; smoke: 1)")
    parser.add_argument("--train-batch", type=int, default=None, help="training-step batch (default: 64; smoke: 4)")
    parser.add_argument("--train-steps", type=int, default=None, help="timed training steps (default: 3; smoke: 1)")
    parser.add_argument("--compile", action="store_true", help="also the torch.compile path (adds compile time)")
    parser.add_argument("--compile-mode", default="max-autotune-no-cudagraphs", help="torch.compile mode")
    parser.add_argument("--budget-s", type=float, default=270, help="skip what is left after this many seconds")
    parser.add_argument("--out", default="runs/bench/gpu_check.json", help="results JSON (+ .md beside)")
    args = parser.parse_args()
    if args.layout is None:
        args.layout = "fp32" if args.smoke and args.device == "cpu" else "pretrained"
    defaults = {"reps": (50, 3), "warmup": (5, 1), "train_batch": (64, 4), "train_steps": (3, 1)}
    for key, (full, smoke) in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, smoke if args.smoke else full)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error("no CUDA device here; use --device cpu (with --smoke for a quick test of the script)")
    started = time.monotonic()
    deadline = started + args.budget_s
    result = {
        "device": args.device,
        "device_name": device_name(args.device),
        "host": platform.node(),
        "torch": torch.__version__,
        "layout": args.layout,
        "smoke": args.smoke,
        "reps": args.reps,
        "warmup": args.warmup,
        "train_batch": args.train_batch,
        "configs": [],
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for cameras in (int(c) for c in args.cameras.split(",")):
        print(f"{cameras} camera(s) ...", flush=True)
        result["configs"].append(check_config(args, cameras, deadline))
        result["seconds"] = time.monotonic() - started
        out.write_text(json.dumps(result, indent=2))
        out.with_suffix(".md").write_text(markdown(result) + "\n")
    print(markdown(result))
    failed = [
        (c["cameras"], p)
        for c in result["configs"]
        for p, r in [*c["paths"].items(), *c["train"].items()]
        if r["status"].startswith("FAILED")
    ]
    if failed:
        print(f"FAILED: {failed}", file=sys.stderr)
        raise SystemExit(1)


if __name__ == "__main__":
    main()
