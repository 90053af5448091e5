"""Scripted-expert demonstrations on Meta-World -> a LeRobotDataset (v3, LeRobot's own writer).

Per task, episodes start from the training seeds (`TRAIN_SEED_BASE + i`); only successful episodes
are kept, trying further training seeds until `episodes` successes or `2 * episodes` attempts. The
recorded action is the expert's; the executed action adds N(0, action_noise) (DART-style), so the
data covers states off the expert's path. `observation.state` is LeRobot's `agent_pos`: hand
position (3) and gripper opening (1), never object or goal positions.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import numpy as np

from ..demos import check_request, expert_episode, image_features, record_successes
from .env import TRAIN_SEED_BASE, VALIDATION_SEED_BASE, EnvSettings, camera_keys, make_env

FPS = 80  # LeRobot's Meta-World env config
META_FILE = "retovla_generation.json"


@dataclass
class GenerationReport:
    tasks: dict[str, dict]  # task -> {"seeds": [...], "attempts": n, "successes": n, "frames": n}
    settings: dict
    seconds: float

    @property
    def episodes(self) -> int:
        return sum(t["successes"] for t in self.tasks.values())


def dataset_features(settings: EnvSettings) -> dict:
    """LeRobot features of the demos: each camera's (size, size, 3) image, the state (4) and the action (4)."""
    feats = image_features(camera_keys(tuple(settings.cameras)), settings.image_size)
    feats["observation.state"] = {"dtype": "float32", "shape": (4,), "names": ["hand_x", "hand_y", "hand_z", "gripper"]}
    feats["action"] = {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "gripper"]}
    return feats


def _frame(obs: dict, action: np.ndarray, task: str, settings: EnvSettings) -> dict:
    pixels = obs["pixels"]
    images = [pixels] if len(settings.cameras) == 1 else [pixels[c] for c in settings.cameras]
    frame = dict(zip(camera_keys(tuple(settings.cameras)), images, strict=True))
    frame["observation.state"] = np.asarray(obs["agent_pos"], dtype=np.float32)
    frame["action"] = action.astype(np.float32)
    frame["task"] = task
    return frame


def record_episode(env, seed: int, settings: EnvSettings, action_noise: float) -> tuple[list[dict], bool]:
    """One expert episode from `seed` (its noise from `default_rng(seed)`): its frames and whether it succeeded."""
    rng = np.random.default_rng(seed)
    return expert_episode(env, seed, rng, settings.episode_length, action_noise, partial(_frame, settings=settings))


def generate_dataset(
    root: str | Path,
    tasks: tuple[str, ...],
    episodes: int,
    settings: EnvSettings | None = None,
    action_noise: float = 0.1,
    repo_id: str = "local/retovla_metaworld",
    progress: bool = True,
):
    """Write scripted-expert demonstrations of `tasks` to `root` (must not exist); return (dataset, report)."""
    from lerobot.datasets import LeRobotDataset  # heavy (LeRobot's datasets): loaded when data is written
    from tqdm import tqdm

    settings = settings or EnvSettings()
    check_request(root, episodes, TRAIN_SEED_BASE, VALIDATION_SEED_BASE)
    started = time.perf_counter()
    ds = LeRobotDataset.create(
        repo_id, fps=FPS, features=dataset_features(settings), root=root, use_videos=False, robot_type="sawyer"
    )
    report: dict[str, dict] = {}
    bar = tqdm(total=episodes * len(tasks), desc="expert episodes", unit="ep", disable=not progress)
    for task in tasks:
        env = make_env(task, settings)
        record = partial(record_episode, env, settings=settings, action_noise=action_noise)
        kept, attempts, frames = record_successes(ds, record, episodes, TRAIN_SEED_BASE, bar)
        env.close()
        if not kept:
            raise RuntimeError(
                f"The scripted expert solved none of {attempts} episodes of {task} within "
                f"{settings.episode_length} steps; raise the episode length (the experts need 50-100 steps)."
            )
        report[task] = {"seeds": kept, "attempts": attempts, "successes": len(kept), "frames": frames}
    bar.close()
    ds.finalize()
    result = GenerationReport(
        tasks=report,
        settings={**asdict(settings), "action_noise": action_noise, "episodes_per_task": episodes},
        seconds=time.perf_counter() - started,
    )
    (Path(root) / META_FILE).write_text(json.dumps(asdict(result), indent=2))
    return ds, result
