"""Evaluation speed-up of worker processes: one process vs `--workers N`, same checkpoints, same grid.

    .venv/bin/python benchmarks/eval_workers.py CKPT [CKPT ...] --suite metaworld:spatial --episodes 4 --reps 2 \
        --out runs/bench/eval_workers_metaworld.json

Each repetition evaluates every checkpoint in turn, as the main job does its test and validation runs, three
ways back to back: serially (one process, torch's default threads), in N workers (cores/N threads each) started
for each evaluation (the main job before issue 33), and in one pool of N workers kept for all of them
(`parallel.EvalPool`, the main job since), and checks that their episode records are identical.
With `--lerobot-async` (and `--batch-size` > 1) it also runs LeRobot 0.7's own parallel evaluation: one
process with the policy, each batch's envs in LeRobot's env worker processes (`LocalVectorEnv`'s
`use_async_envs`, as `lerobot-eval` runs them). Wall times include starting the workers (spawn, imports,
loading the checkpoint), as a user sees them; an untimed one-episode run first loads this process's
modules. Reports min/median/max seconds, episodes per minute and the speed-ups per repetition. Run it alone:
the host has 2 cores.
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

from retovla import machine
from retovla.checkpoint_evaluation import PolicySource, evaluate_checkpoint
from retovla.parallel import EvalPool, default_workers
from retovla.suites import EvalRun, get_suite


def timed(suite, sources: list[PolicySource], run: EvalRun, workers: int, one_pool: bool = False):
    """(seconds, the episodes of each source) of evaluating `sources` in turn."""
    started = time.perf_counter()
    with EvalPool(suite, workers) if one_pool else contextlib.nullcontext() as pool:
        results = [evaluate_checkpoint(suite, source, run, workers, pool=pool)["episodes"] for source in sources]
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
    parser.add_argument("checkpoint", nargs="+", help="checkpoint folders (.../pretrained_model) trained on --suite")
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
    sources = [PolicySource(c, args.n_action_steps) for c in args.checkpoint]
    times: dict[str, list[float]] = {"serial": [], "parallel": [], "one_pool": [], "lerobot_async_envs": []}
    identical = True
    timed(suite, sources[:1], EvalRun(1, episode_length=args.episode_length), 1)  # untimed: imports, first envs
    for _ in range(args.reps):
        s, one = timed(suite, sources, run, 1)
        p, many = timed(suite, sources, run, args.workers)
        o, pooled = timed(suite, sources, run, args.workers, one_pool=True)
        times["serial"] += [s]
        times["parallel"] += [p]
        times["one_pool"] += [o]
        identical &= one == many == pooled
        if args.lerobot_async:
            with lerobot_async_envs():
                a, envs = timed(suite, sources, run, 1)
            times["lerobot_async_envs"] += [a]
            identical &= one == envs
    episodes = args.episodes * len(suite.tasks()) * len(sources)
    result = {
        "suite": suite.spec,
        "checkpoints": args.checkpoint,
        "episodes": episodes,
        "episode_length": args.episode_length,
        "batch_size": args.batch_size,
        "workers": args.workers,
        "cores": default_workers(),
        "machine": machine.describe(),
        "cpu": machine.cpu(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    for mode, seconds in times.items():
        if seconds:
            result[f"{mode}_s"] = spread(seconds)
            result[f"{mode}_episodes_per_min"] = spread([60 * episodes / t for t in seconds])
    result["speedup"] = spread([s / p for s, p in zip(times["serial"], times["parallel"], strict=True)])
    result["one_pool_speedup"] = spread([p / o for p, o in zip(times["parallel"], times["one_pool"], strict=True)])
    if times["lerobot_async_envs"]:
        ratios = zip(times["serial"], times["lerobot_async_envs"], strict=True)
        result["lerobot_async_speedup"] = spread([s / a for s, a in ratios])
    result["identical_episodes"] = identical
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
