"""A tiny spatial toy task written as a LeRobotDataset, for tests and the quick demo.

Each episode shows a target (a red square) at one of 8 places in the image, jittered; the "hand" starts at
the centre and the expert action moves it toward the target. `observation.state` holds the hand
only, so where to go must be read from the pixels: a spatial task in miniature. The real offline
benchmark (Meta-World scripted experts) lives in `retovla.sim`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..demos import image_features

STATE_DIM = 4  # hand x, hand y, 0, 0
ACTION_DIM = 4  # dx, dy, 0, gripper
TASK = "reach the red square"
#: Target places: the 8 points of a 3 x 3 grid around the (centre) start, jittered per episode.
GRID = np.array([(x, y) for x in (-0.6, 0.0, 0.6) for y in (-0.6, 0.0, 0.6) if (x, y) != (0.0, 0.0)])
JITTER = 0.05


def sample_target(rng: np.random.Generator) -> np.ndarray:
    return GRID[rng.integers(len(GRID))] + rng.uniform(-JITTER, JITTER, size=2)


def features(image_size: int, cameras: tuple[str, ...]) -> dict:
    """LeRobot feature spec of the toy dataset."""
    feats = image_features([f"observation.images.{cam}" for cam in cameras], image_size)
    feats["observation.state"] = {"dtype": "float32", "shape": (STATE_DIM,), "names": None}
    feats["action"] = {"dtype": "float32", "shape": (ACTION_DIM,), "names": None}
    return feats


def render(target: np.ndarray, hand: np.ndarray, image_size: int, flip: bool = False) -> np.ndarray:
    """HxWx3 uint8: grey table, red target square, blue hand dot; positions in [-1, 1]^2."""
    img = np.full((image_size, image_size, 3), 110, dtype=np.uint8)
    half = max(2, image_size // 10)

    def pixel(p):
        xy = ((p + 1) / 2 * (image_size - 1)).round().astype(int)
        return (image_size - 1 - xy[1], xy[0]) if not flip else (xy[1], image_size - 1 - xy[0])

    r, c = pixel(target)
    img[max(0, r - half) : r + half + 1, max(0, c - half) : c + half + 1] = (220, 30, 30)
    r, c = pixel(hand)
    img[max(0, r - 1) : r + 2, max(0, c - 1) : c + 2] = (30, 60, 220)
    return img


def expert_action(target: np.ndarray, hand: np.ndarray, max_step: float = 0.15) -> np.ndarray:
    step = np.clip(target - hand, -max_step, max_step)
    return np.array([step[0], step[1], 0.0, 1.0], dtype=np.float32)


def make_toy_dataset(
    root: str | Path,
    episodes: int = 8,
    frames: int = 12,
    image_size: int = 64,
    cameras: tuple[str, ...] = ("top",),
    seed: int = 0,
    repo_id: str = "local/retovla_toy",
    action_noise: float = 0.05,
):
    """Write the toy task to `root` (must not exist) and return the finalised `LeRobotDataset`.

    The recorded action is the expert's; the executed one adds N(0, action_noise) so that the data
    also covers states off the expert's path (DART-style).
    """
    from lerobot.datasets import LeRobotDataset  # heavy (LeRobot's datasets): loaded when data is written

    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create(
        repo_id, fps=10, features=features(image_size, cameras), root=root, use_videos=False, robot_type="toy"
    )
    for _ in range(episodes):
        target = sample_target(rng)
        hand = np.zeros(2)
        for _ in range(frames):
            action = expert_action(target, hand)
            frame = {
                f"observation.images.{cam}": render(target, hand, image_size, flip=i == 1)
                for i, cam in enumerate(cameras)
            }
            frame["observation.state"] = np.array([hand[0], hand[1], 0.0, 0.0], dtype=np.float32)
            frame["action"] = action
            frame["task"] = TASK
            ds.add_frame(frame)
            hand = hand + action[:2] + rng.normal(0.0, action_noise, size=2)
        ds.save_episode()
    ds.finalize()
    return ds


def rollout_success(
    select_action,
    episodes: int = 20,
    frames: int = 12,
    image_size: int = 64,
    cameras: tuple[str, ...] = ("top",),
    seed: int = 10_000,
    tolerance: float = 0.15,
    progress: bool = True,
) -> list[bool]:
    """Closed-loop success of `select_action(obs) -> action (4,)` on fresh toy episodes.

    `obs` is a raw observation dict (HWC uint8 images as CHW float in [0, 1], state, task), as
    LeRobot's processors expect it. Success: the hand ends within `tolerance` of the target.
    `seed` must differ from the training seed, so that no start is shared with the training data.
    """
    import torch  # torch: loaded when a rollout runs
    from tqdm import tqdm

    rng = np.random.default_rng(seed)
    results = []
    for _ in tqdm(range(episodes), desc="toy rollouts", disable=not progress):
        target = sample_target(rng)
        hand = np.zeros(2)
        for _ in range(frames):
            obs = {
                f"observation.images.{cam}": torch.from_numpy(render(target, hand, image_size, flip=i == 1))
                .permute(2, 0, 1)
                .float()
                / 255.0
                for i, cam in enumerate(cameras)
            }
            obs["observation.state"] = torch.tensor([hand[0], hand[1], 0.0, 0.0], dtype=torch.float32)
            obs["task"] = TASK
            action = np.asarray(select_action(obs), dtype=np.float64).reshape(-1)
            hand = hand + np.clip(action[:2], -0.15, 0.15)
        results.append(bool(np.linalg.norm(hand - target) < tolerance))
    return results
