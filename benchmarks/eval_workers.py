"""Evaluation speed-up of worker processes: one process vs `--workers N`, same checkpoint, same grid.

    .venv/bin/python benchmarks/eval_workers.py CKPT --suite metaworld:spatial --episodes 4 --reps 2 \
        --out runs/bench/eval_workers_metaworld.json

Each repetition runs the serial evaluation (one process, torch's default threads) and the parallel one
(N workers, cores/N threads each) back to back, and checks that their episode records are identical.
With `--lerobot-async` (and `--batch-size` > 1) it also runs LeRobot 0.7's own parallel evaluation: one
process with the policy, each batch's envs in LeRobot's env worker processes (`LocalVectorEnv`'s
`use_async_envs`, as `lerobot-eval` runs them). Wall times include starting the workers (spawn, imports,
loading the checkpoint), as a user sees them; an untimed one-episode run first loads this process's
modules. Reports min/median/max seconds and the speed-up per repetition. Run it alone: the host has 2 cores.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from retovla.evaluation import PolicySource, default_workers, evaluate_checkpoint
from retovla.suites import EvalRun, get_suite


def timed(suite, source: PolicySource, run: EvalRun, workers: int) -> tuple[float, dict]:
    started = time.perf_counter()
    results = evaluate_checkpoint(suite, source, run, workers)
    return time.perf_counter() - started, results


@contextlib.contextmanager
def lerobot_async_envs():
    """The suites' vector envs with each env in a LeRobot worker process (`lerobot_envs.vector_env`)."""
    from retovla.suites import lerobot_envs

    original = lerobot_envs.vector_env
    lerobot_envs.vector_env = functools.partial(original, use_async_envs=True)
    try:
        yield
    finally:
        lerobot_envs.vector_env = original


def spread(values: list[float]) -> dict:
    return {"min": min(values), "median": statistics.median(values), "max": max(values)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", help="a checkpoint folder (.../pretrained_model) trained on --suite")
    parser.add_argument("--suite", default="metaworld:spatial", help="suite spec (default: metaworld:spatial)")
    parser.add_argument("--tasks", default=None, help="a subset of the suite's tasks")
    parser.add_argument("--option", action="append", default=[], help="suite option KEY=VALUE (repeatable)")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per task (default: 4)")
    parser.add_argument("--episode-length", type=int, default=None, help="step limit (default: the suite's)")
    parser.add_argument("--n-action-steps", type=int, default=5, help="actions executed per chunk (default: 5)")
    parser.add_argument("--workers", type=int, default=default_workers(), help="parallel workers (default: cores)")
    parser.add_argument("--batch-size", type=int, default=1, help="envs stepped together (default: 1)")
    parser.add_argument("--lerobot-async", action="store_true", help="also time LeRobot's async env workers")
    parser.add_argument("--reps", type=int, default=2, help="repetitions of the serial/parallel pair (default: 2)")
    parser.add_argument("--out", default="runs/bench/eval_workers.json", help="result JSON")
    args = parser.parse_args()
    options = dict(pair.split("=", 1) for pair in args.option)
    suite = get_suite(args.suite, options, args.tasks)
    run = EvalRun(args.episodes, episode_length=args.episode_length, batch_size=args.batch_size)
    source = PolicySource(args.checkpoint, args.n_action_steps)
    serial, parallel, lerobot, identical = [], [], [], True
    timed(suite, source, EvalRun(1, episode_length=args.episode_length), 1)  # untimed: imports, first envs
    for _ in range(args.reps):
        s, one = timed(suite, source, run, 1)
        p, many = timed(suite, source, run, args.workers)
        serial.append(s)
        parallel.append(p)
        identical &= one["episodes"] == many["episodes"]
        if args.lerobot_async:
            with lerobot_async_envs():
                a, envs = timed(suite, source, run, 1)
            lerobot.append(a)
            identical &= one["episodes"] == envs["episodes"]
    result = {
        "suite": suite.spec,
        "checkpoint": args.checkpoint,
        "episodes": args.episodes * len(suite.tasks()),
        "episode_length": args.episode_length,
        "batch_size": args.batch_size,
        "workers": args.workers,
        "cores": default_workers(),
        "serial_s": spread(serial),
        "parallel_s": spread(parallel),
        "speedup": spread([s / p for s, p in zip(serial, parallel, strict=True)]),
        **(
            {
                "lerobot_async_envs_s": spread(lerobot),
                "lerobot_async_speedup": spread([s / a for s, a in zip(serial, lerobot, strict=True)]),
            }
            if lerobot
            else {}
        ),
        "identical_episodes": identical,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
