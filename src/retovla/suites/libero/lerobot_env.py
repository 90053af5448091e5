"""LeRobot env type `retovla_libero`: LeRobot's `libero` type on this suite's `FastLiberoEnv`, offline.

    lerobot-eval --env.type=retovla_libero --env.task=libero_spatial --env.task_ids=[0,3] --policy.path=CKPT

Everything of LeRobot's `libero` env config is kept (its fields, its simulator settings and observations:
`canonical_observation` rights the images and builds the 8-D state; init states: episode i of a task
starts from LIBERO's fixed init state i, none used up by a reset, since LeRobot's vector envs do not
auto-reset); this type adds what the suite's datasets are recorded with: `fast_render` (no multisampling or
reflections, on by default as in `LiberoOptions`) and the main job's 64 px images
(`--env.observation_height/width`), the suite's default task `libero_spatial`, and `configure()` (bundled
assets, this install's hf-libero config) before hf-libero is imported. `init_state_from_seed` is the
toolkit's: a reset with seed s starts from init state s (`evaluation.vector_env`).

This module is also the type's LeRobot simulator integration (`env_fns`, `canonical_observation`,
`sim_settings`; `lerobot_envs`): LeRobot's LIBERO integration, building `FastLiberoEnv` instead.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from functools import partial

from lerobot.envs.configs import EnvConfig
from lerobot.envs.configs import LiberoEnvConfig as LeRobotLiberoConfig

from ..lerobot_envs import register_integration
from . import env as libero_env
from .env import check_suite, fast_env_class, task_suite


@EnvConfig.register_subclass("retovla_libero")
@dataclass
class LiberoEnvConfig(LeRobotLiberoConfig):
    task: str = "libero_spatial"  # a LIBERO suite, or several comma-separated
    observation_height: int = 64
    observation_width: int = 64
    fast_render: bool = True
    init_state_from_seed: bool = False

    def sim_settings(self) -> dict:
        settings = super().sim_settings()  # LeRobot's LIBERO settings, under this type's name
        settings["kwargs"] |= {"fast_render": self.fast_render, "init_state_from_seed": self.init_state_from_seed}
        return settings


@functools.cache
def _lerobot_libero():
    return libero_env._lerobot_libero()  # configure() once, then LeRobot's LIBERO integration


def canonical_observation(obs) -> dict:
    """LeRobot's LIBERO observation mapping: images upright under the dataset keys, the 8-D state."""
    return _lerobot_libero().canonical_observation(obs)


def sim_settings(task: str, **kwargs) -> dict:
    """LeRobot's LIBERO defaults (fps, control mode, state and action names, robot)."""
    return _lerobot_libero().sim_settings(task, **kwargs)


def env_fns(
    task: str,
    n_envs: int,
    gym_kwargs: dict | None = None,
    fast_render: bool = True,
    init_state_from_seed: bool = False,
    **options,
) -> dict[str, dict[int, list]]:
    """LeRobot's integration entry: {suite: {task id: [n_envs `FastLiberoEnv` factories]}}, env i of a task
    from init state i with LeRobot's stride (as LeRobot's `libero` integration makes its `LiberoEnv`s).
    `options` are LeRobot's LIBERO env arguments (camera_name, init_states, control_mode, episode_length,
    camera_name_mapping, is_libero_plus)."""
    kwargs = dict(gym_kwargs or {})
    selected = kwargs.pop("task_ids", None)
    kwargs |= options | {"fast_render": fast_render, "init_state_from_seed": init_state_from_seed, "n_envs": n_envs}
    out: dict[str, dict[int, list]] = {}
    for suite in [s.strip() for s in str(task).split(",") if s.strip()]:
        total = len(task_suite(check_suite(suite)).tasks)
        ids = list(range(total)) if selected is None else [int(t) for t in selected]
        bad = [t for t in ids if not 0 <= t < total]
        if bad or not ids:
            raise ValueError(f"task_ids {bad or ids} are not tasks of {suite} (0..{total - 1}).")
        out[suite] = {t: [partial(_make_env, suite, t, i, kwargs) for i in range(n_envs)] for t in ids}
    return out


def _make_env(suite: str, task_id: int, episode_index: int, kwargs: dict):
    """One env of a task: LeRobot's `LiberoEnv` arguments (as its LIBERO integration passes them) plus
    `fast_render`; it takes init state `episode_index`, then every `n_envs`-th after."""
    return fast_env_class()(
        task_suite=task_suite(suite), task_id=task_id, task_suite_name=suite, episode_index=episode_index, **kwargs
    )


__all__ = ["LiberoEnvConfig", "canonical_observation", "env_fns", "sim_settings"]
register_integration("retovla_libero", __name__)
