"""Where the wrist camera sees the mirror task's eraser at the start, over many starts (docs/sim.md, issue 35
item 6): the pixels the eraser changes with MuJoCo's reflections off (its direct view: none expected) and on
(what the policy gets: the eraser in the mirror), per start and image size.

    .venv/bin/python benchmarks/mirror_view.py --out docs/results/sim_expert/mirror_view_$(date +%F).json

Default starts: training seeds 0-299, validation 500,000-500,099 and held-out 1,000,000-1,000,199 at 64 px;
the first 20 training and 20 held-out at 128 px and 10 of each at 256 px.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from retovla.suites.sim.env import EVAL_SEED_BASE, VALIDATION_SEED_BASE, SimEnv
from retovla.suites.sim.tasks.mirror import eraser_view


def starts(train: int, validation: int, test: int) -> list[int]:
    return [
        *range(train),
        *(VALIDATION_SEED_BASE + i for i in range(validation)),
        *(EVAL_SEED_BASE + i for i in range(test)),
    ]


def measure(size: int, seeds: list[int]) -> dict:
    """Per start: the eraser's pixels in the direct view and in the mirror; and their range."""
    env = SimEnv("mirror", image_size=size)
    began, rows = time.perf_counter(), {}
    try:
        for seed in seeds:
            env.reset(seed=seed)
            direct, in_mirror = eraser_view(env)
            rows[seed] = {"direct": int(direct.sum()), "in_mirror": int(in_mirror.sum())}
    finally:
        env.close()
    counts = sorted(r["in_mirror"] for r in rows.values())
    return {
        "image_size": size,
        "starts": len(seeds),
        "starts_with_direct_view": sum(r["direct"] > 0 for r in rows.values()),
        "in_mirror_min": counts[0],
        "in_mirror_median": counts[len(counts) // 2],
        "in_mirror_max": counts[-1],
        "seconds": time.perf_counter() - began,
        "per_start": rows,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    plan = [(64, starts(300, 100, 200)), (128, starts(20, 0, 20)), (256, starts(10, 0, 10))]
    results = []
    for size, seeds in plan:
        result = measure(size, seeds)
        print({k: v for k, v in result.items() if k != "per_start"}, flush=True)
        results.append(result)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"task": "mirror", "camera": "wrist", "sizes": results}) + "\n")


if __name__ == "__main__":
    main()
