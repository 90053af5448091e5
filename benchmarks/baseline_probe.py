"""Does SmolVLA (K=0) learn a suite at a budget? The main job's own phases, for the baseline alone.

    .venv/bin/python benchmarks/baseline_probe.py --suite sim:pick_place --episodes 30 --steps 3000 \\
        --eval-episodes 10 --horizons 5,1,10 --out runs/probe_pick

Before a comparison is worth its hours, its baseline has to get off zero: this trains K=0 once
(`experiment.build_data` and `experiment.train`, so the data, the lerobot-train command and the resume
rules are the main job's) and evaluates the last checkpoint on the suite's held-out test starts at each
execution horizon (`n_action_steps`; the policy replans after that many actions), reusing finished phases
under `--out` as the main job does. Prints one JSON line per horizon: successes and episodes per task,
the training seconds and the last logged loss.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", required=True, help="<suite>[:<selection>], e.g. sim:pick_place, libero:libero_spatial")
    p.add_argument("--tasks", default=None, help="a subset of the suite's tasks (LIBERO: indices, e.g. 0)")
    p.add_argument("--preset", default="default", help="the main job's preset the other settings start from")
    p.add_argument("--episodes", type=int, default=None, help="training demonstrations per task")
    p.add_argument("--steps", type=int, default=None, help="training steps")
    p.add_argument("--image-size", type=int, default=None, help="camera image size in px")
    p.add_argument("--eval-episodes", type=int, default=None, help="held-out test episodes per task")
    p.add_argument(
        "--horizons", default=None, help="n_action_steps values to evaluate, e.g. 5,1,10 (default: the preset's)"
    )
    p.add_argument("--out", required=True, help="the probe's folder (finished phases in it are reused)")
    return p.parse_args(argv)


def settings(args: argparse.Namespace):
    from retovla.experiment import preset

    given = {"episodes_per_task": args.episodes, "steps": args.steps, "image_size": args.image_size}
    given |= {"eval_episodes": args.eval_episodes}
    overrides = {key: value for key, value in given.items() if value is not None}
    return preset(args.preset, suite=args.suite, tasks=args.tasks, val_episodes=0, **overrides)


def last_loss(record: dict) -> float | None:
    from retovla.report import training_curves

    loss = training_curves(record).get("loss", {})
    return loss[max(loss)] if loss else None


def probe(args: argparse.Namespace) -> list[dict]:
    from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm
    from retovla.evaluation import summarize_tasks
    from retovla.experiment import build_data, evaluate_run, train

    s, out = settings(args), Path(args.out).resolve()
    suite = s.make_suite()
    data = build_data(s, suite, out)
    record = train(s, suite, data, ensure_tiny_vlm("tiny"), 0, 0, out)  # training seed 0, K = 0
    horizons = [int(h) for h in args.horizons.split(",")] if args.horizons else [s.n_action_steps]
    rows = []
    for horizon in horizons:
        at = replace(s, n_action_steps=horizon)
        path = out / "eval" / f"k0_horizon{horizon}.json"
        results = evaluate_run(at, suite, record["checkpoint"], record, path, at.eval_run(f"eval horizon {horizon}"))
        per_task = summarize_tasks(results["episodes"], suite.tasks())
        rows.append(
            {
                "suite": suite.spec,
                "n_action_steps": horizon,
                "per_task": {task: f"{r['successes']}/{r['episodes']}" for task, r in per_task.items()},
                "training_seconds": round(record["seconds"], 1),
                "last_loss": last_loss(record),
            }
        )
    return rows


if __name__ == "__main__":
    for row in probe(parse_args()):
        print(json.dumps(row), flush=True)
