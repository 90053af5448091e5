"""What the suites' scripted-expert demo recorders share (Meta-World, sim; the toy task's image features).

A request is checked before anything is written (`check_request`); an episode is the expert's actions
recorded while their DART-style noisy version is executed (`expert_episode`); a task's episodes are its
training seeds in order, only successful ones kept, until enough successes or twice as many attempts
(`record_successes`). The image features are LeRobot's image entries, one per camera key (`image_features`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np


def check_request(root: str | Path, episodes: int, train_seed_base: int, validation_seed_base: int) -> None:
    """Fail before writing anything: `episodes` successes need up to 2 * episodes training seeds, all below
    the validation range; `root` must not exist yet."""
    if episodes < 1 or 2 * episodes > validation_seed_base - train_seed_base:
        most = (validation_seed_base - train_seed_base) // 2
        raise ValueError(f"episodes must be between 1 and {most}; got {episodes}.")
    if Path(root).exists():
        raise FileExistsError(f"{root} exists; choose a new folder (nothing there was changed).")


def image_features(keys, image_size: int) -> dict[str, dict]:
    """LeRobot feature entries of square RGB images, one per key: {key: image of (size, size, 3)}."""
    return {
        key: {"dtype": "image", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]}
        for key in keys
    }


def expert_episode(
    env, seed: int, rng: np.random.Generator, steps: int, action_noise: float, to_frame: Callable
) -> tuple[list[dict], bool]:
    """One expert episode from `env.reset(seed=seed)`: frames `to_frame(obs, action, task)` of the expert's
    action (shape (action_dim,)), while the env executes it plus N(0, action_noise) from `rng`, clipped to
    [-1, 1]. It ends at success, termination, truncation or after `steps` steps; returns (frames, success)."""
    obs, _ = env.reset(seed=seed)
    frames = []
    for _ in range(steps):
        action = env.expert_action()
        frames.append(to_frame(obs, action, env.task_description))
        noisy = np.clip(action + rng.normal(0.0, action_noise, size=np.shape(action)), -1.0, 1.0)
        obs, _, terminated, truncated, info = env.step(noisy.astype(np.float32))
        if info.get("is_success") or terminated or truncated:
            return frames, bool(info.get("is_success"))
    return frames, False


def record_successes(
    dataset, record: Callable[[int], tuple[list[dict], bool]], episodes: int, first_seed: int, bar=None
) -> tuple[list[int], int, int]:
    """Episodes `record(seed)` from `first_seed` on until `episodes` successes or `2 * episodes` attempts; each
    success's frames become one episode of `dataset` (and a step of the progress `bar`). Returns (kept seeds,
    attempts, frames kept)."""
    kept, attempts, frame_count, seed = [], 0, 0, first_seed
    while len(kept) < episodes and attempts < 2 * episodes:
        frames, success = record(seed)
        attempts += 1
        if success:
            for frame in frames:
                dataset.add_frame(frame)
            dataset.save_episode()
            kept.append(seed)
            frame_count += len(frames)
            if bar is not None:
                bar.update(1)
        seed += 1
    return kept, attempts, frame_count
