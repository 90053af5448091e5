"""RetoVLA against LeRobot's SmolVLAPolicy, side by side: inference and training speed, memory, FLOPs.

For each shape (the full SmolVLA shape: SmolVLM2-500M config built locally, random weights, 16 VLM
layers, expert width 0.75, 512 px cameras; and the tiny model), camera count and VLM dtype, in one
process, interleaved (the order rotates every repetition), medians over repetitions of:

  new chunk    select_action after reset (10 flow steps, chunk 50)
  queued       select_action from the action queue
  train step   forward + backward + AdamW step at batch 8 (SmolVLA's defaults: expert trained)

for LeRobot's SmolVLAPolicy, RetoVLA K=2 (register_layers "last" and "all") on LeRobot's code path
(`fast_inference=False`: the cost of the registers alone), on the fast path (the default), and with
the expert in bfloat16 (`fast_inference_expert_dtype`, an explicit option), and RetoVLA K=0 on the
fast path (SmolVLA's network: the fast path's own gain and numerical difference).
Ratios are medians of per-repetition ratios (each repetition measures all policies back to back).
Also: actions for the same noise (max |difference|), FLOPs per new chunk (torch's FlopCounterMode),
this machine's matmul throughput and the fraction of it inference reaches, and the peak RSS of a fresh
process per policy (build, one chunk, one training step).

    .venv/bin/python benchmarks/speed_vs_smolvla.py --out runs/bench/speed_vs_smolvla.json
    .venv/bin/python benchmarks/speed_vs_smolvla.py --shapes tiny --reps 10     # a quick look

Run it on an otherwise idle machine; the JSON and the markdown table name the machine and threads.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

from lerobot_policy_retovla import RetoVLAConfig
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy
from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm
from retovla import machine as retovla_machine

CHUNK, STATE, ACTION, TOKENS = 50, 6, 6, 24
SHAPES = {"full": ("smolvlm2-500m-shape", 512), "tiny": ("tiny", 64)}
#: name -> (fast_inference, fast_inference_expert_dtype); None = LeRobot's SmolVLAPolicy
VARIANTS = {
    "smolvla": None,
    "retovla K=2 last, LeRobot path": (False, "float32"),
    "retovla K=2 last": (True, "float32"),
    "retovla K=2 last, bf16 expert": (True, "bfloat16"),
    "retovla K=2 all, LeRobot path": (False, "float32"),
    "retovla K=2 all": (True, "float32"),
    "retovla K=0": (True, "float32"),
}
#: variants that share one model object (only fast_inference differs)
MODEL_OF = {
    "smolvla": "smolvla",
    "retovla K=2 last, LeRobot path": "last",
    "retovla K=2 last": "last",
    "retovla K=2 last, bf16 expert": "last",
    "retovla K=2 all, LeRobot path": "all",
    "retovla K=2 all": "all",
    "retovla K=0": "k0",
}
TRAINED = ("smolvla", "last", "all")  # models whose training step is timed


#: VLM weight layouts: "fp32" everything float32 (load_vlm_weights=false); "pretrained" the layout LeRobot's
#: load_vlm_weights=true gives (VLM and most of the expert bfloat16, the expert's cross-attention k/v
#: projections and the action/state projections float32), made by LeRobot's own loading from a folder of
#: random bfloat16 VLM weights; "bf16" the VLM alone cast to bfloat16 (expert float32), the figures before
#: issue 13 were measured on this one.
DTYPES = ("fp32", "pretrained", "bf16")


def pretrained_vlm(shape: str) -> Path:
    """A VLM folder with weights for `load_vlm_weights=true`: the tiny preset has them; for the full shape,
    random weights (seed 0) are written once in bfloat16 beside the preset folder (about 1 GB)."""
    preset = SHAPES[shape][0]
    folder = ensure_tiny_vlm(preset)
    if (folder / "model.safetensors").is_file() or (folder / "model.safetensors.index.json").is_file():
        return folder
    target = folder.with_name(f"{preset}-random-weights")
    if not (target / "config.json").is_file():
        import shutil

        from transformers import AutoConfig, SmolVLMForConditionalGeneration

        tmp = target.with_name(target.name + f".tmp-{os.getpid()}")
        shutil.copytree(folder, tmp, dirs_exist_ok=True)
        torch.manual_seed(0)
        model = SmolVLMForConditionalGeneration(AutoConfig.from_pretrained(folder)).to(torch.bfloat16)
        model.save_pretrained(tmp)
        (tmp / "config.json").unlink()
        shutil.copy(folder / "config.json", tmp / "config.json")
        tmp.rename(target)
    return target


def fields(shape: str, cameras: int, device: str, dtype: str = "fp32") -> dict:
    preset, image = SHAPES[shape]
    inputs = {
        f"observation.images.cam{i}": PolicyFeature(FeatureType.VISUAL, (3, image, image)) for i in range(cameras)
    }
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (STATE,))
    return dict(
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION,))},
        vlm_model_name=str(pretrained_vlm(shape) if dtype == "pretrained" else ensure_tiny_vlm(preset)),
        load_vlm_weights=dtype == "pretrained",
        resize_imgs_with_padding=(image, image),
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        device=device,
        push_to_hub=False,
    )


def build_models(shape: str, cameras: int, dtype: str, device: str, names=("smolvla", "last", "all", "k0")) -> dict:
    """The policies of one configuration; with SmolVLA among them, every RetoVLA one carries its weights
    (the registers are new). Only the named ones are built (the peak-RSS worker builds one)."""
    torch.manual_seed(0)
    models = {}
    if "smolvla" in names:
        models["smolvla"] = SmolVLAPolicy(SmolVLAConfig(**fields(shape, cameras, device, dtype)))
    settings = {"last": (2, "last"), "all": (2, "all"), "k0": (0, "last")}
    for name in names:
        if name == "smolvla":
            continue
        k, layers = settings[name]
        reto = RetoVLAPolicy(
            RetoVLAConfig(**fields(shape, cameras, device, dtype), num_register_tokens=k, register_layers=layers)
        )
        if "smolvla" in models:
            missing, unexpected = reto.load_state_dict(models["smolvla"].state_dict(), strict=False)
            assert not unexpected and all(m.startswith(("model.spatial_aggregator", "model.register")) for m in missing)
        models[name] = reto
    for model in models.values():
        if dtype == "bf16":  # the VLM alone in bfloat16, the expert float32 (not what LeRobot's loading gives)
            model.model.vlm_with_expert.vlm.to(torch.bfloat16)
        model.to(device)
    return models


def observation(shape: str, cameras: int, batch: int, device: str, with_action: bool, seed: int = 0) -> dict:
    image = SHAPES[shape][1]
    g = torch.Generator().manual_seed(seed)
    out = {f"observation.images.cam{i}": torch.rand(batch, 3, image, image, generator=g) for i in range(cameras)}
    out["observation.state"] = torch.randn(batch, STATE, generator=g)
    out["observation.language.tokens"] = torch.randint(5, 300, (batch, TOKENS), generator=g)
    out["observation.language.attention_mask"] = torch.ones(batch, TOKENS, dtype=torch.bool)
    if with_action:
        out["action"] = torch.randn(batch, CHUNK, ACTION, generator=g)
        out["action_is_pad"] = torch.zeros(batch, CHUNK, dtype=torch.bool)
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in out.items()}


def sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def timed(fn, device: str) -> float:
    sync(device)
    start = time.perf_counter()
    fn()
    sync(device)
    return 1000 * (time.perf_counter() - start)


def set_fast(model, variant: str) -> None:
    spec = VARIANTS[variant]
    if spec is not None:
        model.config.fast_inference, model.config.fast_inference_expert_dtype = spec


def new_chunk_ms(model, variant: str, obs: dict, device: str) -> tuple[float, float]:
    """(new chunk, queued action) latency in ms."""
    model.eval()
    set_fast(model, variant)
    model.reset()
    with torch.no_grad():
        first = timed(lambda: model.select_action(obs), device)
        queued = timed(lambda: model.select_action(obs), device)
    return first, queued


def train_step_ms(model, optimizer, batch: dict, device: str) -> float:
    model.train()

    def step():
        loss, _ = model.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    return timed(step, device)


def params(model) -> dict:
    named = list(model.named_parameters())
    registers = set(model.register_parameter_names()) if isinstance(model, RetoVLAPolicy) else set()
    return {
        "total": sum(p.numel() for _, p in named),
        "trainable": sum(p.numel() for _, p in named if p.requires_grad),
        "registers": sum(p.numel() for n, p in named if n in registers),
    }


def _flop_mapping() -> dict:
    """FLOP formulas torch's counter lacks on CPU: its flash SDPA kernel and MKL's packed linear."""

    def sdpa(query, key, value, *args, out_shape=None, **kwargs):  # QK^T and PV; GQA heads counted per query head
        b, h, s_q, d = query
        return 2 * b * h * s_q * key[-2] * d + 2 * b * h * s_q * key[-2] * value[-1]

    def mkl_linear(x, packed, weight, *args, out_shape=None, **kwargs):
        rows = 1
        for d in x[:-1]:
            rows *= d
        return 2 * rows * weight[0] * weight[1]

    mapping = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: sdpa}
    if hasattr(torch.ops.mkl, "_mkl_linear"):
        mapping[torch.ops.mkl._mkl_linear] = mkl_linear
    return mapping


def chunk_flops(model, variant: str, obs: dict) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    model.eval()
    set_fast(model, variant)
    model.reset()
    trainable = [p for p in model.parameters() if p.requires_grad]
    for p in trainable:  # FlopCounterMode's module tracker hooks autograd on any tensor that requires grad
        p.requires_grad_(False)
    try:
        with torch.no_grad(), FlopCounterMode(display=False, custom_mapping=_flop_mapping()) as counter:
            model.select_action(obs)
    finally:
        for p in trainable:
            p.requires_grad_(True)
    return counter.get_total_flops()


def matmul_gflops(dtype: torch.dtype, device: str, n: int = 2048, seconds: float = 2.0) -> float:
    """Sustained n x n x n matmul throughput of this machine (GFLOP/s)."""
    a, b = torch.randn(n, n, dtype=dtype, device=device), torch.randn(n, n, dtype=dtype, device=device)
    torch.mm(a, b)
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        torch.mm(a, b)
        count += 1
    sync(device)
    return 2 * n**3 * count / (time.perf_counter() - start) / 1e9


def actions_for_noise(model, variant: str, obs: dict, noise: torch.Tensor) -> torch.Tensor:
    model.eval()
    set_fast(model, variant)
    with torch.no_grad():
        return model.predict_action_chunk(obs, noise=noise.clone())


def action_differences(models: dict, obs: dict, device: str) -> dict:
    """Max |a - a_ref| for the same noise, before any training step changes the weights."""
    numerics = {}
    noise = torch.randn(1, CHUNK, models["smolvla"].config.max_action_dim, generator=torch.Generator().manual_seed(5))
    noise = noise.to(device)
    smol = actions_for_noise(models["smolvla"], "smolvla", obs, noise)
    k0 = actions_for_noise(models["k0"], "retovla K=0", obs, noise)
    numerics["max_abs_action_difference"] = {"retovla K=0 fast vs smolvla": (k0 - smol).abs().max().item()}
    for layers in ("last", "all"):
        slow = actions_for_noise(models[layers], f"retovla K=2 {layers}, LeRobot path", obs, noise)
        fast = actions_for_noise(models[layers], f"retovla K=2 {layers}", obs, noise)
        numerics["max_abs_action_difference"][f"retovla K=2 {layers} fast vs LeRobot path"] = (
            (fast - slow).abs().max().item()
        )
    slow = actions_for_noise(models["last"], "retovla K=2 last, LeRobot path", obs, noise)
    bf16 = actions_for_noise(models["last"], "retovla K=2 last, bf16 expert", obs, noise)
    numerics["max_abs_action_difference"]["retovla K=2 last bf16 expert vs LeRobot path"] = (
        (bf16 - slow).abs().max().item()
    )
    numerics["action_scale"] = smol.abs().max().item()

    return numerics


def bench_config(shape: str, cameras: int, dtype: str, reps: int, device: str, inference_only: bool = False) -> dict:
    """Timings of one (shape, cameras, layout); `inference_only` skips the training steps and FLOP counts."""
    started = time.perf_counter()
    models = build_models(shape, cameras, dtype, device)
    build_s = time.perf_counter() - started
    optims = {n: torch.optim.AdamW([p for p in models[n].parameters() if p.requires_grad], lr=1e-5) for n in TRAINED}
    obs = observation(shape, cameras, 1, device, with_action=False)
    numerics = action_differences(models, obs, device)  # first: the timed training steps change weights
    train_batch = observation(shape, cameras, 8, device, with_action=True, seed=1)
    variants = list(VARIANTS)
    samples = {v: {"new_chunk_ms": [], "queued_ms": []} for v in variants}
    train = {n: [] for n in TRAINED}
    for rep in range(reps + 1):  # repetition 0 warms up
        shift = rep % len(variants)
        for variant in variants[shift:] + variants[:shift]:
            first, queued = new_chunk_ms(models[MODEL_OF[variant]], variant, obs, device)
            if rep:
                samples[variant]["new_chunk_ms"].append(first)
                samples[variant]["queued_ms"].append(queued)
        for name in [] if inference_only else TRAINED[rep % 3 :] + TRAINED[: rep % 3]:
            ms = train_step_ms(models[name], optims[name], train_batch, device)
            if rep:
                train[name].append(ms)
    out = {"shape": shape, "cameras": cameras, "dtype": dtype, "reps": reps, "build_s": build_s, "variants": {}}
    out |= numerics
    base_chunk = samples["smolvla"]["new_chunk_ms"]
    for variant in variants:
        s = samples[variant]
        row = {m: statistics.median(v) for m, v in s.items()}
        row["new_chunk_ms_per_rep"] = s["new_chunk_ms"]  # the spread, in measurement order
        row["new_chunk_ratio_to_smolvla"] = statistics.median(
            a / b for a, b in zip(s["new_chunk_ms"], base_chunk, strict=True)
        )
        model = MODEL_OF[variant]
        if train.get(model) and variant in ("smolvla", "retovla K=2 last", "retovla K=2 all"):
            row["train_step_ms"] = statistics.median(train[model])
            row["train_ratio_to_smolvla"] = statistics.median(
                a / b for a, b in zip(train[model], train["smolvla"], strict=True)
            )
        row["params"] = params(models[model])
        out["variants"][variant] = row

    out["flops_per_new_chunk"] = {
        v: None if inference_only else chunk_flops(models[MODEL_OF[v]], v, obs)
        for v in ("smolvla", "retovla K=2 last, LeRobot path", "retovla K=2 last", "retovla K=2 all")
    }
    del models, optims
    return out


def _rss_gib() -> float:
    """This process's peak RSS. VmHWM, not ru_maxrss: Linux carries ru_maxrss over from the parent
    across fork and exec, so a child started by a big parent would report the parent's peak."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def rss_worker(shape: str, cameras: int, dtype: str, model: str, device: str) -> dict:
    """Peak RSS of a fresh process: build one policy, one new chunk, one training step at batch 8
    (the peak after each stage, so the inference footprint is visible apart from training's)."""
    policy = build_models(shape, cameras, dtype, device, names=(model,))[model]
    built = _rss_gib()
    variant = "smolvla" if model == "smolvla" else f"retovla K=2 {model}"
    new_chunk_ms(policy, variant, observation(shape, cameras, 1, device, False), device)
    inference = _rss_gib()
    optimizer = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-5)
    train_step_ms(policy, optimizer, observation(shape, cameras, 8, device, True, seed=1), device)
    return {"after_build_gib": built, "after_new_chunk_gib": inference, "peak_rss_gib": _rss_gib()}


def peak_rss(shape: str, cameras: int, dtype: str, threads: int, device: str) -> dict:
    out = {}
    for model in TRAINED:
        cmd = [
            sys.executable,
            __file__,
            "--rss-worker",
            f"{shape},{cameras},{dtype},{model}",
            "--threads",
            str(threads),
        ]
        cmd += ["--device", device]
        done = subprocess.run(cmd, capture_output=True, text=True, check=True)
        stages = json.loads(done.stdout.strip().splitlines()[-1])
        out[model] = stages["peak_rss_gib"]
        out[f"{model} stages"] = stages
    return out


def machine(device: str) -> str:
    return torch.cuda.get_device_name() if device == "cuda" else retovla_machine.describe()


def markdown(result: dict) -> str:
    lines = [
        f"Machine: {result['machine']}; torch {result['torch']}, {result['threads']} threads; "
        f"device {result['device']}.",
        f"Matmul throughput (2048^3): fp32 {result['matmul_gflops']['fp32']:.0f} GFLOP/s, "
        f"bf16 {result['matmul_gflops']['bf16']:.0f} GFLOP/s.",
        "",
        "| shape | cams | VLM dtype | policy | new chunk ms | × SmolVLA | queued ms | train step ms | × SmolVLA "
        "| peak RSS GiB |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in result["configs"]:
        rss = c.get("peak_rss_gib", {})
        for name, v in c["variants"].items():
            train = f"{v['train_step_ms']:.0f} | {v['train_ratio_to_smolvla']:.3f}" if "train_step_ms" in v else "| "
            model = MODEL_OF[name]
            memory = (
                f"{rss[model]:.2f}"
                if model in rss and name in ("smolvla", "retovla K=2 last", "retovla K=2 all")
                else ""
            )
            lines.append(
                f"| {c['shape']} | {c['cameras']} | {c['dtype']} | {name} | {v['new_chunk_ms']:.0f} | "
                f"{v['new_chunk_ratio_to_smolvla']:.3f} | {v['queued_ms']:.3f} | {train} | {memory} |"
            )
    lines += [
        "",
        "| shape | cams | VLM dtype | max abs action difference (same noise) | FLOPs per new chunk | "
        "fraction of matmul peak (fast RetoVLA K=2 last) |",
        "|---|---|---|---|---|---|",
    ]
    for c in result["configs"]:
        diffs = "; ".join(f"{k}: {v:.1e}" for k, v in c["max_abs_action_difference"].items())
        flops = c["flops_per_new_chunk"]["retovla K=2 last"]
        seconds = c["variants"]["retovla K=2 last"]["new_chunk_ms"] / 1000
        peak = result["matmul_gflops"]["fp32" if c["dtype"] == "fp32" else "bf16"]
        counted = "not counted | "
        if flops is not None:
            counted = f"{flops / 1e9:.1f} GFLOP | {flops / seconds / 1e9 / peak:.1%} "
        lines.append(f"| {c['shape']} | {c['cameras']} | {c['dtype']} | {diffs} | {counted}of {peak:.0f} GFLOP/s |")
    lines += [
        "",
        "| shape | policy | total params | trainable (SmolVLA defaults) | registers |",
        "|---|---|---|---|---|",
    ]
    for c in result["configs"]:
        if c["cameras"] != 1 or c["dtype"] != result["configs"][0]["dtype"]:
            continue
        for name in ("smolvla", "retovla K=2 last", "retovla K=2 all"):
            p = c["variants"][name]["params"]
            lines.append(f"| {c['shape']} | {name} | {p['total']:,} | {p['trainable']:,} | {p['registers']:,} |")
    return "\n".join(lines)


def static(configs: list, args) -> None:
    """FLOPs per new chunk (both code paths), parameters and per-stage peak RSS, without timing."""
    rows = []
    for shape, cameras, dtype in configs:
        models = build_models(shape, cameras, dtype, args.device, names=("smolvla", "last"))
        obs = observation(shape, cameras, 1, args.device, with_action=False)
        flops = {
            v: chunk_flops(models[MODEL_OF[v]], v, obs)
            for v in ("smolvla", "retovla K=2 last, LeRobot path", "retovla K=2 last")
        }
        del models
        rss = peak_rss(shape, cameras, dtype, args.threads, args.device)
        rows.append({"shape": shape, "cameras": cameras, "dtype": dtype, "flops_per_new_chunk": flops, "rss": rss})
        print(rows[-1], flush=True)
    out = Path(args.out).with_name(Path(args.out).stem + "_static.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine(args.device), "threads": args.threads, "configs": rows}, indent=2))
    lines = [
        f"Machine: {machine(args.device)}; {args.threads} threads. Peak RSS (VmHWM) of a fresh process per policy.",
        "",
        "| shape | cams | VLM dtype | GFLOP per new chunk: SmolVLA / RetoVLA K=2 (LeRobot path) / (fast path) "
        "| policy | RSS after build GiB | after a new chunk | after a train step (batch 8) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        f = r["flops_per_new_chunk"]
        gf = " / ".join(f"{f[v] / 1e9:.1f}" for v in ("smolvla", "retovla K=2 last, LeRobot path", "retovla K=2 last"))
        for model in TRAINED:
            st = r["rss"][f"{model} stages"]
            lines.append(
                f"| {r['shape']} | {r['cameras']} | {r['dtype']} | {gf} | {model} | {st['after_build_gib']:.2f} | "
                f"{st['after_new_chunk_gib']:.2f} | {st['peak_rss_gib']:.2f} |"
            )
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shapes", default="full,tiny", help="comma-separated: full, tiny (default: both)")
    parser.add_argument("--cameras", default="1,2", help="camera counts of the full shape (default: 1,2)")
    parser.add_argument(
        "--dtypes",
        default="pretrained,fp32",
        help="weight layouts of the full shape: pretrained (what load_vlm_weights=true gives), fp32, bf16 (the VLM "
        "alone in bfloat16) (default: pretrained,fp32)",
    )
    parser.add_argument("--reps", type=int, default=5, help="interleaved repetitions after one warm-up (default: 5)")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads(), help="torch threads")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--no-rss", action="store_true", help="skip the per-policy peak-RSS subprocesses")
    parser.add_argument(
        "--inference-only",
        action="store_true",
        help="time new chunks and queued actions only (no training steps, no FLOP counting): the pretrained "
        "layout's bf16 training step is very slow on CPUs without AVX512-BF16/AMX",
    )
    parser.add_argument("--out", default="runs/bench/speed_vs_smolvla.json", help="results JSON (+ .md beside)")
    parser.add_argument(
        "--static", action="store_true", help="no timing: FLOPs, parameters, peak RSS only (to *_static.json)"
    )
    parser.add_argument("--rss-worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.rss_worker:
        shape, cameras, dtype, model = args.rss_worker.split(",")
        print(json.dumps(rss_worker(shape, int(cameras), dtype, model, args.device)))
        return
    result = {
        "machine": machine(args.device),
        "device": args.device,
        "threads": args.threads,
        "torch": torch.__version__,
        "matmul_gflops": {
            "fp32": matmul_gflops(torch.float32, args.device),
            "bf16": matmul_gflops(torch.bfloat16, args.device),
        },
        "configs": [],
    }
    configs = []
    for shape in args.shapes.split(","):
        if shape == "tiny":
            configs.append(("tiny", 1, "fp32"))
            continue
        dtypes = args.dtypes.split(",")
        if set(dtypes) - set(DTYPES):
            parser.error(f"--dtypes: unknown {sorted(set(dtypes) - set(DTYPES))}; choose from {', '.join(DTYPES)}")
        configs += [(shape, int(c), d) for d in dtypes for c in args.cameras.split(",")]
    if args.static:
        static(configs, args)
        return
    for shape, cameras, dtype in configs:
        print(f"{shape}, {cameras} camera(s), VLM {dtype} ...", flush=True)
        config = bench_config(shape, cameras, dtype, args.reps, args.device, args.inference_only)
        if not args.no_rss:
            config["peak_rss_gib"] = peak_rss(shape, cameras, dtype, args.threads, args.device)
        result["configs"].append(config)
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2))  # after every configuration: a cut run keeps its figures
        out.with_suffix(".md").write_text(markdown(result) + "\n")
    print(markdown(result))


if __name__ == "__main__":
    main()
