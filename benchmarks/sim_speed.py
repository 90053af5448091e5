"""Speed of the sim suite (docs/sim.md): control steps per second and demos per minute, per task.

    taskset -c 0 env LP_NUM_THREADS=1 .venv/bin/python benchmarks/sim_speed.py --out runs/sim/speed.json

Steps/s: the scripted expert acting on one env, one control step = 50 ms of physics (20 Hz) plus rendering
every camera Table I gives the task, at each image size, from reset to the end of the episode (resets
excluded; the model is compiled before timing). Demos/min:
`SimSuite.build_data` recording demonstrations (expert, DART noise, rendering, LeRobot's dataset writer)
of each task alone at one size. `taskset -c 0` and `LP_NUM_THREADS=1` (Mesa's software renderer) keep
everything on one core.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path


def steps_per_second(task: str, size: int, seeds: list[int]) -> dict:
    from retovla.suites.sim.env import SUBSTEPS, SimEnv

    env = SimEnv(task, image_size=size)
    env.reset(seed=seeds[0])  # builds the model and the renderer
    steps, seconds, physics = 0, 0.0, 0.0
    for seed in seeds:
        env.reset(seed=seed)
        started = time.perf_counter()
        for _ in range(env._max_episode_steps):
            t = time.perf_counter()
            env.osc.set_action(env.expert_action())
            env._physics(SUBSTEPS)
            physics += time.perf_counter() - t
            env.steps += 1
            success = env.spec_task.success(env)
            env._observation()
            steps += 1
            if success:
                break
        seconds += time.perf_counter() - started
    env.close()
    return {
        "steps": steps,
        "steps_per_second": steps / seconds,
        "physics_ms_per_step": 1e3 * physics / steps,
        "render_ms_per_step": 1e3 * (seconds - physics) / steps,
        "cameras": list(env.cameras),
    }


def demos_per_minute(task: str, size: int, episodes: int) -> dict:
    from retovla.suites import DataBudget, get_suite

    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        report = get_suite(f"sim:{task}").build_data(Path(tmp) / "ds", DataBudget(episodes, size))
        seconds = time.perf_counter() - started
    info = report["tasks"][task]
    return {
        "episodes": info["successes"],
        "attempts": info["attempts"],
        "frames": info["frames"],
        "seconds": seconds,
        "demos_per_minute": 60.0 * info["successes"] / seconds,
        "frames_per_second": info["frames"] / seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="all")
    parser.add_argument("--sizes", default="64,96,128")
    parser.add_argument("--seeds", type=int, default=2, help="episodes timed per task and size")
    parser.add_argument("--demos", type=int, default=3, help="demos recorded per task for demos/min (0: skip)")
    parser.add_argument("--demo-size", type=int, default=64)
    parser.add_argument("--out", default="runs/sim/speed.json")
    args = parser.parse_args()
    if args.demos:
        # LeRobot's dataset code (torch, torchvision, triton: LLVM) before the first renderer (Mesa's llvmpipe:
        # its own LLVM): loaded the other way round, triton's import can segfault (google-deepmind/mujoco#644)
        import lerobot.datasets  # noqa: F401
    from retovla import machine
    from retovla.suites.sim.tasks import task_names

    out = {
        "machine": machine.describe(),
        "cpu_affinity": sorted(os.sched_getaffinity(0)),
        "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
        "load_average": os.getloadavg(),
        "tasks": {},
    }
    for task in task_names("" if args.tasks == "all" else args.tasks):
        row = {"steps": {}}
        for size in (int(s) for s in args.sizes.split(",")):
            row["steps"][size] = steps_per_second(task, size, [100 + i for i in range(args.seeds)])
            print(task, size, json.dumps(row["steps"][size]), flush=True)
        if args.demos:
            row["demos"] = demos_per_minute(task, args.demo_size, args.demos)
            print(task, "demos", json.dumps(row["demos"]), flush=True)
        out["tasks"][task] = row
    out["load_average_end"] = os.getloadavg()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
