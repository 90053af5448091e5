"""Meta-World benchmark speed: rendering with/without the fast settings, generation and evaluation rates.

    .venv/bin/python benchmarks/metaworld_speed.py --out runs/bench/metaworld_speed.json

Rendering: one env, step + render, fast_render on and off interleaved (`--reps` blocks of 30 frames),
median frames/s. Generation: scripted-expert episodes/min into a LeRobotDataset. Evaluation:
episodes/min through LeRobot's rollout loop, for the scripted expert and for an untrained tiny
RetoVLA (chunk 10, n_action_steps 5), whose episodes run to the step limit (the worst case).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch

from retovla.suites import EvalRun, get_suite
from retovla.suites.metaworld.demos import generate_dataset
from retovla.suites.metaworld.env import EnvSettings, camera_keys, make_env, suite_tasks
from retovla.suites.metaworld.evaluation import ScriptedExpertPolicy
from retovla.suites.rollout import identity_processors


def per_minute(policy, pre, post, tasks, episodes: int, settings: EnvSettings) -> float:
    """Episodes per minute of the suite's serial evaluation (in this process)."""
    suite = get_suite("metaworld:" + ",".join(tasks), {"cameras": settings.cameras})
    run = EvalRun(episodes, episode_length=settings.episode_length, image_size=settings.image_size)
    results = suite.evaluate(policy, pre, post, run)
    return 60 * len(results["episodes"]) / results["seconds"]


def render_fps(size: int, reps: int) -> dict:
    envs = {fast: make_env("drawer-close-v3", EnvSettings(image_size=size, fast_render=fast)) for fast in (True, False)}
    for env in envs.values():
        env.reset(seed=0)
    rates = {True: [], False: []}
    for _ in range(reps):
        for fast, env in envs.items():
            t0 = time.perf_counter()
            for _ in range(30):
                env.step(np.zeros(4, dtype=np.float32))
            rates[fast].append(30 / (time.perf_counter() - t0))
    for env in envs.values():
        env.close()
    return {"fast_fps": statistics.median(rates[True]), "default_fps": statistics.median(rates[False])}


def tiny_policy(settings: EnvSettings):
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_policy_retovla import RetoVLAConfig, make_retovla_pre_post_processors
    from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy
    from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm

    size = settings.image_size
    inputs = {k: PolicyFeature(FeatureType.VISUAL, (3, size, size)) for k in camera_keys(settings.cameras)}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (4,))
    cfg = RetoVLAConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        vlm_model_name=str(ensure_tiny_vlm()),
        resize_imgs_with_padding=(size, size),
        chunk_size=10,
        n_action_steps=5,
        device="cpu",
        push_to_hub=False,
    )
    stats = {k: {"mean": torch.zeros(4), "std": torch.ones(4)} for k in ("observation.state", "action")}
    pre, post = make_retovla_pre_post_processors(cfg, stats)
    return RetoVLAPolicy(cfg), pre, post


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--out", default="runs/bench/metaworld_speed.json")
    args = parser.parse_args()
    result = {"threads": torch.get_num_threads(), "cpus": os.cpu_count()}
    result["render"] = {size: render_fps(size, args.reps) for size in (64, 128)}
    tasks = suite_tasks(args.suite)
    tmp = Path(tempfile.mkdtemp())
    for cams in (("corner2",), ("corner2", "topview")):
        settings = EnvSettings(cameras=cams, image_size=64)
        name = "+".join(cams)
        _, report = generate_dataset(tmp / name, tasks, 2, settings, progress=False)
        result[f"generation_{name}"] = {
            "episodes": report.episodes,
            "per_minute": 60 * report.episodes / report.seconds,
        }
        expert = per_minute(ScriptedExpertPolicy(), *identity_processors(), tasks, 2, settings)
        result[f"eval_expert_{name}"] = {"per_minute": expert}
        short = EnvSettings(cameras=cams, image_size=64, episode_length=100)
        learned = per_minute(*tiny_policy(short), tasks[:1], 2, short)
        result[f"eval_tiny_retovla_{name}"] = {"per_minute": learned, "episode_steps": 100}
    shutil.rmtree(tmp)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
