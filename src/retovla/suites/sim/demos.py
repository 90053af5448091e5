"""Scripted-expert demonstrations of the sim tasks -> a LeRobotDataset (v3, LeRobot's own writer).

Per task, episodes start from the training seeds (TRAIN_SEED_BASE + i); only successful episodes are
kept, trying further training seeds until `episodes` successes or `2 * episodes` attempts. The recorded
action is the expert's; the executed action adds N(0, action_noise) to each of its 5 numbers
(DART-style, as the Meta-World demos), so the data covers states off the expert's path.

Features: `observation.images.<camera>` for every camera of the selection (a task's cameras rendered,
other tasks' cameras black: `env.py`), `observation.state` = the arm's proprioception (6: grip site
x, y, z, yaw, two fingers; no object pose), `action` (5), and the task's Table I instruction as the
frame's task.
"""

from __future__ import annotations

import time
from functools import partial
from pathlib import Path

import numpy as np

from ..demos import check_request, expert_episode, image_features, record_successes
from .control import ACTION_DIM, ACTION_NAMES
from .env import FPS, STATE_DIM, STATE_NAMES, TRAIN_SEED_BASE, VALIDATION_SEED_BASE, SimEnv


def dataset_features(cameras: tuple[str, ...], image_size: int) -> dict:
    """LeRobot features of the demos: each camera's (size, size, 3) image, the state (6) and the action (5)."""
    feats = image_features([f"observation.images.{cam}" for cam in cameras], image_size)
    feats["observation.state"] = {"dtype": "float32", "shape": (STATE_DIM,), "names": list(STATE_NAMES)}
    feats["action"] = {"dtype": "float32", "shape": (ACTION_DIM,), "names": list(ACTION_NAMES)}
    return feats


def frame(obs: dict, action: np.ndarray, task: str) -> dict:
    out = {f"observation.images.{cam}": img for cam, img in obs["pixels"].items()}
    out["observation.state"] = np.asarray(obs["agent_pos"], dtype=np.float32)
    out["action"] = np.asarray(action, dtype=np.float32)
    out["task"] = task
    return out


def record_episode(env: SimEnv, seed: int, action_noise: float) -> tuple[list[dict], bool]:
    """One expert episode from `seed`: its frames and whether the task's predicate said success."""
    rng = np.random.default_rng([seed, 7])  # the noise stream: not the layout's stream of this seed
    return expert_episode(env, seed, rng, env._max_episode_steps, action_noise, frame)


def generate_dataset(
    root: str | Path,
    env_kwargs: dict[str, dict],
    episodes: int,
    action_noise: float = 0.1,
    repo_id: str = "local/retovla_sim",
    progress: bool = True,
) -> tuple[object, dict]:
    """Write expert demos of every task of `env_kwargs` ({task: SimEnv keyword arguments}) to `root` (must
    not exist); return (dataset, report). Every task must observe the same cameras at the same size."""
    from lerobot.datasets import LeRobotDataset  # heavy (LeRobot's datasets): loaded when data is written
    from tqdm import tqdm

    check_request(root, episodes, TRAIN_SEED_BASE, VALIDATION_SEED_BASE)
    envs = {task: SimEnv(**kwargs) for task, kwargs in env_kwargs.items()}
    shapes = {(env.observed_cameras, env.image_size) for env in envs.values()}
    if len(shapes) != 1:
        raise ValueError(f"the tasks observe different cameras or sizes {shapes}; one dataset needs one layout.")
    cameras, size = shapes.pop()
    started = time.perf_counter()
    ds = LeRobotDataset.create(
        repo_id, fps=FPS, features=dataset_features(cameras, size), root=root, use_videos=False, robot_type="panda"
    )
    report: dict[str, dict] = {}
    bar = tqdm(total=episodes * len(envs), desc="expert episodes", unit="ep", disable=not progress)
    try:
        for task, env in envs.items():
            task_started = time.perf_counter()
            record = partial(record_episode, env, action_noise=action_noise)
            kept, attempts, frame_count = record_successes(ds, record, episodes, TRAIN_SEED_BASE, bar)
            if not kept:
                raise RuntimeError(
                    f"The scripted expert solved none of {attempts} episodes of {task} within "
                    f"{env._max_episode_steps} steps; raise the episode length."
                )
            seconds = time.perf_counter() - task_started
            report[task] = {
                "seeds": kept,
                "attempts": attempts,
                "successes": len(kept),
                "frames": frame_count,
                "seconds": seconds,
                "demos_per_minute": 60.0 * len(kept) / seconds,
                "steps_per_second": frame_count / seconds,
            }
    finally:
        bar.close()
        for env in envs.values():
            env.close()
    ds.finalize()
    total = time.perf_counter() - started
    settings = {"cameras": list(cameras), "image_size": size, "action_noise": action_noise, "fps": FPS}
    settings |= {"episodes_per_task": episodes, "episode_length": {t: e._max_episode_steps for t, e in envs.items()}}
    return ds, {
        "tasks": report,
        "settings": settings,
        "seconds": total,
        "episodes": sum(len(r["seeds"]) for r in report.values()),
    }
