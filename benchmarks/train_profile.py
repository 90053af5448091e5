"""Where a training step of the main job goes, and what the optimizer's implementations cost and change.

    .venv/bin/python benchmarks/train_profile.py --data-root <a main job's dataset> --out runs/bench/train_profile.json

Part 1, the step: the main job's lerobot-train command for RetoVLA K = `--registers` (through the frame cache,
`OMP_NUM_THREADS` = `--threads`) with torch.profiler around LeRobot's `update_policy` for steps
`--skip`..`--skip + --steps` (forward, backward, clipping, AdamW): the ops taking most CPU time, op calls per
step, and the share of the step outside any op (`update_policy`'s self time: Python and dispatch).
Part 2, AdamW: torch's three implementations on the tiny RetoVLA's trainable parameters with the main job's
hyper-parameters: ms per step (median of 30) and whether the parameters after 30 steps (same gradients) equal
the for-loop implementation's (torch's default on CPU, what LeRobot's AdamWConfig builds) bit for bit.
Part 3, threads: the same command for `--threads-steps` steps at OMP_NUM_THREADS 1 (twice) and 2: whether the
saved weights are equal bit for bit, and the largest difference (the matmuls' reductions split differently).
Run it alone on an idle machine; the JSON names it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
MARK = "PROFILE-JSON "


def child(skip: int, steps: int) -> None:
    """Inside lerobot-train: profile update_policy calls skip..skip+steps, print the summary as one JSON line."""
    import torch
    from lerobot.scripts import lerobot_train

    from retovla import frame_cache

    update, calls = lerobot_train.update_policy, [0]
    profiler = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU])

    def profiled(*args, **kwargs):
        calls[0] += 1
        if calls[0] == skip:
            profiler.__enter__()
        if not skip <= calls[0] < skip + steps:
            return update(*args, **kwargs)
        with torch.profiler.record_function("update_policy"):
            result = update(*args, **kwargs)
        if calls[0] == skip + steps - 1:
            profiler.__exit__(None, None, None)
            print(MARK + json.dumps(summary(profiler.key_averages(), steps)), flush=True)
        return result

    lerobot_train.update_policy = profiled
    frame_cache.main()


def summary(events, steps: int) -> dict:
    rows = {e.key: e for e in events}
    step = rows["update_policy"]
    top = sorted((e for e in events if e.key != "update_policy"), key=lambda e: -e.self_cpu_time_total)[:15]
    return {
        "step_ms": step.cpu_time_total / 1e3 / steps,
        "outside_ops_ms": step.self_cpu_time_total / 1e3 / steps,
        "op_calls_per_step": sum(e.count for e in events if e.key.startswith("aten::")) / steps,
        "top_self_cpu": [
            {"op": e.key, "self_ms_per_step": e.self_cpu_time_total / 1e3 / steps, "calls_per_step": e.count / steps}
            for e in top
        ],
    }


def profile_step(args, tmp: Path) -> dict:
    from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm
    from retovla.experiment import ExperimentSettings, policy_fields
    from retovla.training import lerobot_train_command

    s = ExperimentSettings(steps=args.skip + args.steps + 1)
    train = lerobot_train_command(
        args.data_root, tmp / "out", policy_fields(s, ensure_tiny_vlm(), args.registers), steps=s.steps,
        batch_size=s.batch_size, log_freq=s.steps, repo_id="local/retovla_profile",
    )  # fmt: skip
    cmd = [sys.executable, __file__, "--child", str(args.skip), str(args.steps), *train[3:]]
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    lines = [line for line in done.stdout.splitlines() if line.startswith(MARK)]
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"the profiled run failed:\n{(done.stdout + done.stderr)[-3000:]}")
    return json.loads(lines[0][len(MARK) :])


def threads(args, tmp: Path) -> dict:
    """The weights after `args.threads_steps` steps at 1, 1 and 2 threads: equal, and the largest difference."""
    import torch
    from safetensors.torch import load_file

    from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm
    from retovla.experiment import ExperimentSettings, policy_fields
    from retovla.training import lerobot_train_command, run_lerobot_train

    s, weights = ExperimentSettings(steps=args.threads_steps), []
    for i, count in enumerate((1, 1, 2)):
        out = tmp / f"threads{i}"
        train = lerobot_train_command(
            args.data_root, out, policy_fields(s, ensure_tiny_vlm(), args.registers), steps=s.steps,
            batch_size=s.batch_size, log_freq=s.steps, repo_id="local/retovla_profile",
        )  # fmt: skip
        run_lerobot_train(train, log_file=out.with_suffix(".log"), env={"OMP_NUM_THREADS": str(count)})
        weights.append(load_file(out / "checkpoints/last/pretrained_model/model.safetensors"))

    def gap(a, b) -> float:
        return max((a[k].double() - b[k].double()).abs().max().item() for k in a)

    return {
        "steps": args.threads_steps,
        "one_thread_twice_bit_equal": all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0]),
        "one_vs_two_threads_bit_equal": all(torch.equal(weights[0][k], weights[2][k]) for k in weights[0]),
        "one_vs_two_threads_max_abs_difference": gap(weights[0], weights[2]),
    }


def adamw(data: Path, registers: int) -> dict:
    """AdamW implementations on the tiny policy's trainable parameters (for `data`'s features): ms per step,
    bit-equal to the for-loop."""
    import torch
    from lerobot.configs import FeatureType
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_policy_retovla.configuration_retovla import RetoVLAConfig
    from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy
    from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm
    from retovla.experiment import ExperimentSettings, policy_fields

    fields = policy_fields(ExperimentSettings(), ensure_tiny_vlm(), registers)
    fields = {k: v for k, v in fields.items() if k != "type"} | {"resize_imgs_with_padding": (64, 64)}
    features = dataset_to_policy_features(LeRobotDatasetMetadata("local/retovla_profile", root=data).features)
    fields["output_features"] = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    fields["input_features"] = {k: f for k, f in features.items() if f.type is not FeatureType.ACTION}
    config = RetoVLAConfig(**fields)
    params = [p for p in RetoVLAPolicy(config).parameters() if p.requires_grad]
    preset = config.get_optimizer_preset()
    generator = torch.Generator().manual_seed(0)
    grads = [[torch.randn(p.shape, generator=generator) for p in params] for _ in range(3)]
    finals, out = {}, {"tensors": len(params), "parameters": sum(p.numel() for p in params)}
    for name, kwargs in (("for-loop", {"foreach": False}), ("foreach", {"foreach": True}), ("fused", {"fused": True})):
        copies = [p.detach().clone().requires_grad_() for p in params]
        hyper = {"lr": preset.lr, "betas": preset.betas, "eps": preset.eps, "weight_decay": preset.weight_decay}
        optimizer, times = torch.optim.AdamW(copies, **hyper, **kwargs), []
        for i in range(30):
            for p, g in zip(copies, grads[i % 3], strict=True):
                p.grad = g
            start = time.perf_counter()
            optimizer.step()
            times.append(time.perf_counter() - start)
        finals[name] = copies
        same = all(torch.equal(a, b) for a, b in zip(finals["for-loop"], copies, strict=True))
        gap = max((a - b).abs().max().item() for a, b in zip(finals["for-loop"], copies, strict=True))
        out[name] = {"ms_per_step": 1e3 * statistics.median(times), "bit_equal": same, "max_abs_difference": gap}
    return out


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        skip, steps = int(sys.argv[2]), int(sys.argv[3])
        sys.argv = [sys.argv[0], *sys.argv[4:]]
        child(skip, steps)
        return
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-root", type=Path, required=True, help="a dataset folder (the main job's data)")
    parser.add_argument("--registers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="OMP_NUM_THREADS of the profiled run (default 1)")
    parser.add_argument("--skip", type=int, default=30, help="steps before the profile starts")
    parser.add_argument("--steps", type=int, default=30, help="steps profiled")
    parser.add_argument("--threads-steps", type=int, default=30, help="steps of part 3 (0: skip it)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    from retovla import machine

    with tempfile.TemporaryDirectory(prefix="train-profile-") as tmp:
        step = profile_step(args, Path(tmp))
        numerics = threads(args, Path(tmp)) if args.threads_steps else None
    result = {"machine": machine.describe(), "cpu": machine.cpu(), "date": time.strftime("%Y-%m-%d %H:%M UTC")}
    result |= {
        "data": str(args.data_root),
        "threads": args.threads,
        "step": step,
        "adamw": adamw(args.data_root, args.registers),
    }
    print(f"Machine: {result['machine']}")
    print(f"step {step['step_ms']:.1f} ms under the profiler, {step['outside_ops_ms']:.1f} ms outside ops, ")
    print(f"{step['op_calls_per_step']:.0f} aten op calls per step; top ops by self CPU time per step:")
    for row in step["top_self_cpu"]:
        print(f"  {row['op']:<60} {row['self_ms_per_step']:7.2f} ms  {row['calls_per_step']:7.0f} calls")
    for name in ("for-loop", "foreach", "fused"):
        a = result["adamw"][name]
        print(
            f"AdamW {name}: {a['ms_per_step']:.2f} ms/step, bit-equal {a['bit_equal']}, "
            f"max diff {a['max_abs_difference']:.2e}"
        )
    print(f"threads: {numerics}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
