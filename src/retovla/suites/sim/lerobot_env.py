"""LeRobot env type `retovla_sim`: the sim suite's `SimEnv` behind stock `lerobot-eval`/`lerobot-train`.

    lerobot-eval --env.type=retovla_sim --env.task=all --policy.path=CKPT --seed=1000000
    lerobot-eval --env.type=retovla_sim --env.task=pick_place,stack_by_size --env.cameras=top,side ...

The envs render as the demo recorder does: `--env.task` is the selection (all, or comma-separated task
names), `--env.cameras` empty means each task's Table I cameras with the union observed (missing ones
black), as `--suite sim` with no `cameras` option; otherwise every task must have the listed cameras.
`--seed=1000000` makes episode i start from the suite's held-out seed 1,000,000 + i (`retovla
evaluate`'s). Each comma-separated task is one group of LeRobot's results (`eval_info.json`'s
`per_group`); `all` is one group whose task ids are the tasks in the suite's order. This module is also the
type's LeRobot simulator integration (`env_fns`, `canonical_observation`; `lerobot_envs`): the config
resolves every task's `SimEnv` arguments (`SimSuite.env_kwargs`), the integration only makes the envs.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.sim.integrations.utils import canonical_observation
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from ..lerobot_envs import register_integration
from . import SimSuite
from .control import ACTION_DIM  # neither module imports MuJoCo
from .env import STATE_DIM, SimEnv, check_image_size, settings


@EnvConfig.register_subclass("retovla_sim")
@dataclass
class SimEnvConfig(EnvConfig):
    task: str = "all"  # all, or comma-separated task names
    fps: int = 20
    cameras: str = ""  # empty: Table I's per task; else comma-separated, every task must have them
    image_size: int = 64
    episode_length: int = 0  # 0: each task's own

    def __post_init__(self):
        suite = self._suite()
        size = check_image_size(self.image_size)
        image = PolicyFeature(type=FeatureType.VISUAL, shape=(size, size, 3))
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
        }
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE}
        for cam in suite.cameras:
            self.features[f"pixels/{cam}"] = image
            self.features_map[f"pixels/{cam}"] = f"{OBS_IMAGES}.{cam}"

    def _suite(self):
        selection = "" if self.task in ("", "all") else self.task
        return SimSuite(selection, {"cameras": self.cameras, "episode_length": self.episode_length})

    @property
    def gym_kwargs(self) -> dict:
        return {"image_size": self.image_size}

    def sim_settings(self) -> dict:
        suite = self._suite()
        tasks = suite.tasks()
        if self.task in ("", "all"):
            groups = {"all": {i: suite.env_kwargs(t, self.image_size) for i, t in enumerate(tasks)}}
        else:
            groups = {t: {0: suite.env_kwargs(t, self.image_size)} for t in tasks}
        return settings("all" if self.task in ("", "all") else self.task, groups, self.fps)


def env_fns(task: str, n_envs: int, envs: dict[str, dict[int, dict]]) -> dict[str, dict[int, list]]:
    """LeRobot's integration entry: `n_envs` `SimEnv` factories of every (group, task id) of `envs`."""
    return {
        group: {int(t): [partial(SimEnv, **kwargs)] * n_envs for t, kwargs in ids.items()}
        for group, ids in envs.items()
    }


__all__ = ["SimEnvConfig", "canonical_observation", "env_fns", "settings"]
register_integration("retovla_sim", __name__)
