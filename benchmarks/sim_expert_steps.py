"""Steps the sim suite's scripted expert takes to success, per seed (docs/sim.md, "The scripted experts"):
`SimEnv` stepped with `expert_action()` (no noise) from `reset(seed)` until the task's predicate holds or
its step limit.

    .venv/bin/python benchmarks/sim_expert_steps.py --tasks mirror --seeds 20 \\
        --out docs/results/sim_expert/mirror_expert_steps_$(date +%F).json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from retovla.suites.sim.env import SimEnv
from retovla.suites.sim.tasks import task_names


def expert_steps(task: str, seeds: list[int], size: int = 16) -> dict:
    """Per seed: steps taken and whether the episode ended in success."""
    env = SimEnv(task, image_size=size)
    rows = {}
    try:
        for seed in seeds:
            env.reset(seed=seed)
            terminated = truncated = False
            while not (terminated or truncated):  # the env truncates at the task's step limit
                _, _, terminated, truncated, _ = env.step(env.expert_action())
            rows[seed] = {"steps": env.steps, "success": bool(terminated)}
    finally:
        env.close()
    steps = [r["steps"] for r in rows.values()]
    return {
        "successes": sum(r["success"] for r in rows.values()),
        "mean_steps": sum(steps) / len(steps),
        "min_steps": min(steps),
        "max_steps": max(steps),
        "per_seed": rows,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="all")
    parser.add_argument("--seeds", type=int, default=20, help="training seeds 0 .. N-1 (default 20)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    results = {}
    for task in task_names(args.tasks):
        results[task] = expert_steps(task, list(range(args.seeds)))
        print(task, {k: v for k, v in results[task].items() if k != "per_seed"}, flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
