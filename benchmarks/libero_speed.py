"""LIBERO speed on this machine: env steps/s by image size and rendering, and reset time.

    .venv/bin/python benchmarks/libero_speed.py --out runs/bench/libero_speed.json

One LIBERO-Spatial task; for each image size, an env with LIBERO's standard rendering and one with
`fast_render` (no multisampling, no reflections) are stepped in interleaved blocks of `--steps`
zero actions (`--reps` blocks each, median steps/s), so both see the same machine load. Reset: the
median of hard resets (LeRobot's default), which rebuild the model and renderer.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np

from retovla.suites.libero.env import make_env


def step_rates(size: int, steps: int, reps: int) -> dict:
    envs = {fast: make_env("libero_spatial", 0, image_size=size, fast_render=fast) for fast in (False, True)}
    resets = {fast: [] for fast in envs}
    for fast, env in envs.items():
        for seed in range(2):
            t0 = time.perf_counter()
            env.reset(seed=seed)
            resets[fast].append(time.perf_counter() - t0)
    rates = {fast: [] for fast in envs}
    action = np.zeros(7, dtype=np.float32)
    for _ in range(reps):
        for fast, env in envs.items():
            t0 = time.perf_counter()
            for _ in range(steps):
                env.step(action)
            rates[fast].append(steps / (time.perf_counter() - t0))
    for env in envs.values():
        env.close()
    return {
        "image_size": size,
        "steps_per_s_standard": statistics.median(rates[False]),
        "steps_per_s_fast": statistics.median(rates[True]),
        "fast_over_standard": statistics.median(rates[True]) / statistics.median(rates[False]),
        "hard_reset_s": statistics.median(resets[False] + resets[True]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="64,128,256", help="image sizes (default: 64,128,256)")
    parser.add_argument("--steps", type=int, default=20, help="steps per block (default: 20)")
    parser.add_argument("--reps", type=int, default=3, help="blocks per setting (default: 3)")
    parser.add_argument("--out", default=None, help="also write the results as JSON")
    args = parser.parse_args()
    results = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "rows": [step_rates(int(s), args.steps, args.reps) for s in args.sizes.split(",")],
    }
    print("| image size | steps/s standard | steps/s fast | fast / standard | hard reset (s) |")
    print("|---|---|---|---|---|")
    for r in results["rows"]:
        print(
            f"| {r['image_size']} | {r['steps_per_s_standard']:.1f} | {r['steps_per_s_fast']:.1f} | "
            f"{r['fast_over_standard']:.2f} | {r['hard_reset_s']:.1f} |"
        )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
