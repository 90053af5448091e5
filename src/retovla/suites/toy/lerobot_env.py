"""LeRobot env type `retovla_toy`: the toy spatial task (`task.py`) as a gym env for stock `lerobot-eval`/`-train`.

    lerobot-eval --env.type=retovla_toy --policy.path=CKPT --env.cameras=top --seed=10000

This module is also the type's LeRobot simulator integration (`env_fns`, `canonical_observation`;
`lerobot_envs`): one group `toy` with one task.

`ToyEnv` is `task.rollout_success` step by step: `reset(seed=s)` draws the target as episode 0 of
`rollout_success(seed=s)` does, the hand starts at the centre and moves by the clipped action, and the
episode succeeds when the hand ends (after `frames` steps) within `tolerance` of the target. With
`--seed=10000` LeRobot's episode i is `retovla evaluate --suite toy`'s episode i (seed 10,000 + i).
Observations are the dataset's: `observation.images.<camera>` (a second camera sees the scene
flipped) and `observation.state` (hand x, y, 0, 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.sim.integrations.utils import canonical_observation
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from ..lerobot_envs import parse_cameras, register_integration, suite_settings
from .task import ACTION_DIM, STATE_DIM, TASK, render, sample_target

MAX_STEP = 0.15  # the hand moves at most this far per step and axis (as in `rollout_success`)


class ToyEnv(gym.Env):
    """The toy task: a target seen only in the image, a hand to move there."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        cameras: tuple[str, ...] = ("top",),
        image_size: int = 64,
        frames: int = 12,
        tolerance: float = 0.15,
    ):
        super().__init__()
        self.cameras, self.image_size, self.tolerance = tuple(cameras), image_size, tolerance
        self._max_episode_steps = frames
        self.task, self.task_description = "toy", TASK
        self.render_mode = "rgb_array"
        image = spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Dict({cam: image for cam in self.cameras}),
                "agent_pos": spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float64),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.target, self.hand, self.steps = np.zeros(2), np.zeros(2), 0

    def _observation(self) -> dict:
        pixels = {
            cam: render(self.target, self.hand, self.image_size, flip=i == 1) for i, cam in enumerate(self.cameras)
        }
        return {"pixels": pixels, "agent_pos": np.array([self.hand[0], self.hand[1], 0.0, 0.0])}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.target = sample_target(np.random.default_rng(seed))
        self.hand, self.steps = np.zeros(2), 0
        return self._observation(), {"is_success": False}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        self.hand = self.hand + np.clip(action[:2], -MAX_STEP, MAX_STEP)
        self.steps += 1
        done = self.steps >= self._max_episode_steps
        success = bool(done and np.linalg.norm(self.hand - self.target) < self.tolerance)
        return self._observation(), float(success), False, done, {"is_success": success}

    def render(self) -> np.ndarray:
        return render(self.target, self.hand, self.image_size)


@EnvConfig.register_subclass("retovla_toy")
@dataclass
class ToyEnvConfig(EnvConfig):
    task: str = "toy"  # the toy suite has one task
    fps: int = 10  # the toy dataset's
    cameras: str = "top"  # comma-separated; the dataset's cameras (`--option cameras=...`)
    image_size: int = 64
    frames: int = 12  # steps per episode; success is judged after the last
    tolerance: float = 0.15

    def __post_init__(self):
        cameras = parse_cameras(self.cameras, ())
        if self.task != "toy":
            raise ValueError(f"the toy suite has one task, 'toy'; got {self.task!r}.")
        image = PolicyFeature(type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3))
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
        }
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE}
        for cam in cameras:
            self.features[f"pixels/{cam}"] = image
            self.features_map[f"pixels/{cam}"] = f"{OBS_IMAGES}.{cam}"

    @property
    def gym_kwargs(self) -> dict:
        return {
            "cameras": parse_cameras(self.cameras, ()),
            "image_size": self.image_size,
            "frames": self.frames,
            "tolerance": self.tolerance,
        }

    def sim_settings(self) -> dict:
        return suite_settings(self, **self.gym_kwargs)


def env_fns(task: str, n_envs: int, **kwargs) -> dict[str, dict[int, list]]:
    """LeRobot's integration entry: `n_envs` `ToyEnv` factories of the one task, {"toy": {0: [...]}}."""
    if task != "toy":
        raise ValueError(f"the toy suite has one task, 'toy'; got {task!r}.")
    return {"toy": {0: [partial(ToyEnv, **kwargs)] * n_envs}}


__all__ = ["ToyEnv", "ToyEnvConfig", "canonical_observation", "env_fns"]
register_integration("retovla_toy", __name__)
