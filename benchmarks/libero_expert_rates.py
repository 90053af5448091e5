"""The scripted LIBERO expert's success per task, by LIBERO's own predicate, without writing a dataset.

    .venv/bin/python benchmarks/libero_expert_rates.py libero_goal:0:0,1,2 libero_10:3:0,1 > rates.jsonl

Each argument is `suite:task:seeds`. Every episode runs through the generator's own path
(`demos.run_expert_episode`: LIBERO's random placement from the training seed, never a benchmark init
state) at 64 px with fast rendering; one JSON line per episode gives `success` (LeRobot's `is_success`,
i.e. LIBERO's `check_success()`), `predicate_at_end` (`check_success()` asked again after the episode),
the steps, or `refused` with the expert's reason.
"""

from __future__ import annotations

import json
import os
import sys
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from retovla.suites.libero.demos import run_expert_episode
from retovla.suites.libero.env import make_env
from retovla.suites.libero.expert import UnsupportedTaskError


def episodes(spec: str):
    suite, task, seeds = spec.split(":")
    env = make_env(suite, int(task), image_size=64, init_states=False, fast_render=True)
    try:
        for seed in map(int, seeds.split(",")):
            started, row = time.perf_counter(), {"suite": suite, "task": int(task), "seed": seed}
            try:
                _, _, success, steps = run_expert_episode(env, seed)
                row.update(success=bool(success), predicate_at_end=bool(env.problem._check_success()), steps=steps)
            except UnsupportedTaskError as why:
                row["refused"] = str(why)
            row.update(language=env.task_description, seconds=round(time.perf_counter() - started, 1))
            yield row
    finally:
        env.close()


if __name__ == "__main__":
    for spec in sys.argv[1:]:
        for row in episodes(spec):
            print(json.dumps(row), flush=True)
