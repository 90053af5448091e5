"""LeRobot env type `retovla_metaworld`: this suite's `FastMetaworldEnv` behind stock `lerobot-eval`/`lerobot-train`.

    lerobot-eval --env.type=retovla_metaworld --env.task=spatial --policy.path=CKPT --seed=1000000
    lerobot-train ... --env.type=retovla_metaworld --env.task=button-press-topdown-v3 --env_eval_freq=1000

Unlike LeRobot's `metaworld` type (480 px corner2 images, 500-step episodes), the envs render as the
demo recorder does (`env.py`): the cameras, size and fast rendering of `EnvSettings`, so the
observation keys are the dataset's (`observation.image` for one camera, `observation.images.<camera>`
for two) and the images the ones the policy was trained on. The defaults are the main job's (corner2,
64 px, 150 steps). `--seed=1000000` makes episode i start from the suite's held-out seed 1,000,000 + i
(`retovla evaluate`'s); LeRobot's default seed 1000 is another range no training seed reaches.
`--env.task` is a suite name (spatial, spatial-96, spatial-mini) or comma-separated v3 task names, each a
group of LeRobot's results (`eval_info.json`'s `per_group`); a suite's tasks are its group's task ids
0, 1, ... in the suite's order (`SUITES`), as LeRobot's own Meta-World difficulty groups are. This module
is also the type's LeRobot simulator integration (`env_fns`, `canonical_observation`; `lerobot_envs`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.sim.integrations.utils import canonical_observation
from lerobot.utils.constants import ACTION, OBS_STATE

from ..lerobot_envs import parse_cameras, register_integration, suite_settings
from .env import CAMERAS, EnvSettings, camera_keys, make_env, suite_tasks

#: What the 4 numbers of the state and of an action are (LeRobot's Meta-World names).
STATE_NAMES = ("eef.x", "eef.y", "eef.z", "gripper.opening")
ACTION_NAMES = ("eef.delta.x", "eef.delta.y", "eef.delta.z", "gripper.command")


@EnvConfig.register_subclass("retovla_metaworld")
@dataclass
class MetaWorldEnvConfig(EnvConfig):
    task: str = "spatial"
    fps: int = 80  # LeRobot's Meta-World env config and the datasets
    cameras: str = "corner2"  # one or two of corner2, topview, comma-separated
    image_size: int = 64
    episode_length: int = 150
    fast_render: bool = True
    shift: str = ""  # an evaluation away from the training distribution (env.SHIFTS: placement, camera)

    def __post_init__(self):
        cameras = parse_cameras(self.cameras, CAMERAS, most=2)
        if self.image_size < 8 or self.episode_length < 1:
            raise ValueError(
                f"image_size must be >= 8 and episode_length >= 1; got {self.image_size}, {self.episode_length}."
            )
        self.settings()  # an unknown shift fails here
        image = PolicyFeature(type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3))
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(4,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(4,)),
        }
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE}
        for camera, key in zip(cameras, camera_keys(cameras), strict=True):
            name = "pixels" if len(cameras) == 1 else f"pixels/{camera}"
            self.features[name] = image
            self.features_map[name] = key

    def settings(self) -> EnvSettings:
        return EnvSettings(
            cameras=parse_cameras(self.cameras, CAMERAS, most=2),
            image_size=self.image_size,
            episode_length=self.episode_length,
            fast_render=self.fast_render,
            shift=self.shift or None,
        )

    @property
    def gym_kwargs(self) -> dict:
        return {"settings": dataclasses.asdict(self.settings())}

    def sim_settings(self) -> dict:
        names = {"state_names": STATE_NAMES, "action_names": ACTION_NAMES, "robot_type": "sawyer"}
        return suite_settings(self, **self.gym_kwargs) | names


def env_fns(task: str, n_envs: int, settings: dict) -> dict[str, dict[int, list]]:
    """LeRobot's integration entry: {group: {task id: [n_envs `FastMetaworldEnv` factories]}}, a group per
    comma-separated part of `task` (a suite: its tasks in order; a v3 task name: that task)."""
    env_settings = EnvSettings(**settings)
    groups = [g.strip() for g in task.split(",") if g.strip()]
    return {
        group: {i: [partial(make_env, name, env_settings)] * n_envs for i, name in enumerate(suite_tasks(group))}
        for group in groups
    }


__all__ = ["MetaWorldEnvConfig", "canonical_observation", "env_fns"]
register_integration("retovla_metaworld", __name__)
