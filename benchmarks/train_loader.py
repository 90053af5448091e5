"""lerobot-train's data loader on this machine: `--num_workers` 0/1/2, persistent workers on or off.

    .venv/bin/python benchmarks/train_loader.py --data metaworld --steps 60 --workers 0,1,2 --reps 2 \
        --out runs/bench/train_loader.json

Each run is the main job's training command (`retovla.training.lerobot_train_command`, the default
`ExperimentSettings`: RetoVLA K=2 on the tiny VLM, batch 16, 64 px) for `--steps` steps on a small dataset of
the suite (`--data metaworld`: `metaworld:spatial-mini`, 2 demos per task; `toy`: the toy task), with LeRobot
0.7's loader options `--num_workers`, `--persistent_workers` and its default `prefetch_factor` (4) and
`dataloader_multiprocessing_context` (spawn). It reads lerobot-train's own log lines (`data_s`, `updt_s`,
`step_s`: averages over each `--log_freq` window) and prints, per setting, the median over repetitions of:
steps/s over the windows after the first (1 / step_s, the steady rate), data_s and updt_s of those windows,
the first window's step_s (worker start-up and the first batches) and the wall time of the whole command
(start-up, dataset and model loading, training, saving). Runs interleave settings within a repetition. Run it
alone: the host has 2 cores, and anything else running shifts every figure. Prints the machine (`retovla.machine`).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import tempfile
import time
from pathlib import Path

from retovla import machine

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

#: One logged window of lerobot-train (`MetricsTracker`'s line): the averages since the last one.
WINDOW = re.compile(r" step:(\S+) smpl:.* data_s:([\d.]+) prep_s:([\d.]+) updt_s:([\d.]+) step_s:([\d.]+)")


def dataset(kind: str, root: Path, image_size: int) -> Path:
    if kind == "toy":
        from retovla.suites.toy.task import make_toy_dataset

        make_toy_dataset(root, episodes=8, frames=12, image_size=image_size, cameras=("top",))
        return root
    from retovla.suites import DataBudget, get_suite

    get_suite("metaworld:spatial-mini").build_data(root, DataBudget(episodes_per_task=2, image_size=image_size))
    return root


def windows(log: str) -> list[dict]:
    rows = []
    for step, data_s, prep_s, updt_s, step_s in WINDOW.findall(log):
        rows.append({"step": step, "data_s": float(data_s), "prep_s": float(prep_s), "updt_s": float(updt_s)})
        rows[-1]["step_s"] = float(step_s)
    return rows


def one_run(data: Path, out: Path, workers: int, persistent: bool, steps: int, log_freq: int, repo: str) -> dict:
    from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm
    from retovla.experiment import ExperimentSettings, policy_fields
    from retovla.training import lerobot_train_command, run_lerobot_train

    settings = ExperimentSettings(steps=steps)
    extra = {"persistent_workers": persistent}
    policy = policy_fields(settings, ensure_tiny_vlm(), k=2)
    args = lerobot_train_command(
        data, out, policy, repo_id=repo, steps=steps, batch_size=settings.batch_size, save_freq=steps,
        log_freq=log_freq, num_workers=workers, extra=extra,
    )  # fmt: skip
    log_file = out.with_suffix(".log")
    started = time.perf_counter()
    run_lerobot_train(args, log_file=log_file)
    wall = time.perf_counter() - started
    rows = windows(log_file.read_text(errors="ignore"))
    if len(rows) < 2:
        raise RuntimeError(f"{log_file}: fewer than two logged windows; raise --steps or lower --log-freq")
    steady = rows[1:]
    return {
        "steps_per_s": 1 / statistics.mean(r["step_s"] for r in steady),
        "data_s": statistics.mean(r["data_s"] for r in steady),
        "updt_s": statistics.mean(r["updt_s"] for r in steady),
        "first_window_step_s": rows[0]["step_s"],
        "wall_s": wall,
        "command": " ".join(args[1:]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", choices=("metaworld", "toy"), default="metaworld")
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--log-freq", type=int, default=10)
    parser.add_argument("--workers", default="0,1,2", help="comma-separated --num_workers values")
    parser.add_argument("--persistent", default="true,false", help="persistent_workers values (workers > 0)")
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    args = parser.parse_args()

    print(f"Machine: {machine.describe()}")
    persistent = [p.strip() == "true" for p in args.persistent.split(",")]
    settings = [(w, p) for w in map(int, args.workers.split(",")) for p in (persistent if w > 0 else [False])]
    results: dict[str, list[dict]] = {f"workers={w} persistent={str(p).lower()}": [] for w, p in settings}
    with tempfile.TemporaryDirectory(prefix="train-loader-") as tmp:
        data = dataset(args.data, Path(tmp) / "data", args.image_size)
        repo = f"local/retovla_{args.data}"
        for rep in range(args.reps):
            for workers, persistent in settings:
                out = Path(tmp) / f"run-{rep}-{workers}-{persistent}"
                run = one_run(data, out, workers, persistent, args.steps, args.log_freq, repo)
                results[f"workers={workers} persistent={str(persistent).lower()}"].append(run)
                print(f"rep {rep} workers={workers} persistent={persistent}: {run['steps_per_s']:.2f} steps/s")
    print(f"\n{args.data} data, {args.steps} steps, log every {args.log_freq}; medians of {args.reps} repetitions")
    print("| setting | steps/s (after 1st window) | data_s | updt_s | 1st window step_s | wall s |")
    print("|---|---|---|---|---|---|")
    summary = {}
    for name, runs in results.items():
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0] if k != "command"}
        summary[name] = med | {"runs": runs}
        print(
            f"| {name} | {med['steps_per_s']:.2f} | {med['data_s']:.3f} | {med['updt_s']:.3f} | "
            f"{med['first_window_step_s']:.2f} | {med['wall_s']:.0f} |"
        )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "machine": machine.describe(),
            "cpu": machine.cpu(),
            "stack": machine.stack(),
            "data": args.data,
            "steps": args.steps,
            "log_freq": args.log_freq,
            "results": summary,
        }
        args.out.write_text(json.dumps(payload, indent=2))


if __name__ == "__main__":
    main()
