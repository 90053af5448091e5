"""Closed-loop evaluation on Meta-World, through LeRobot's own rollout loop.

Any LeRobot policy checkpoint folder (RetoVLA, SmolVLA, ...) is loaded with LeRobot's factory and
run by `lerobot.scripts.lerobot_eval.eval_policy` on `FastMetaworldEnv`, which renders exactly as the
dataset generator does. One batch of the suite's grid (`MetaWorldSuite.rollouts`) is one `eval_policy`
call (`suites.rollout.eval_batch`): env j of the batch starts from seed `start + j`, the policy's
noise is seeded with `start`.
"""

from __future__ import annotations

from ..expert_policy import ExpertPolicy, ScriptedExpertConfig, bind_expert
from .env import EnvSettings

__all__ = ["ScriptedExpertConfig", "ScriptedExpertPolicy", "bind_expert", "settings_for_policy", "vector_env"]


class ScriptedExpertPolicy(ExpertPolicy):
    """Meta-World's scripted experts behind LeRobot's policy interface, to check the harness itself.

    It reads the true object positions from the environments it is bound to (never from the
    observation), so it measures what the evaluation loop reports for a known-good controller.
    """

    name = "metaworld_scripted_expert"


def settings_for_policy(policy, episode_length: int = 200, shift: str | None = None) -> EnvSettings:
    """The env settings a checkpoint was trained for, read off its image features (keys and size), under
    `shift` (env.SHIFTS) when given."""
    features = policy.config.image_features
    keys = [k for k in features if "empty_camera" not in k]
    if keys == ["observation.image"]:
        cameras = ("corner2",)
    else:
        cameras = tuple(k.removeprefix("observation.images.") for k in keys)
    sizes = {features[k].shape[-1] for k in keys}
    if len(sizes) != 1:
        raise ValueError(f"the policy's cameras have different sizes {sizes}; the benchmark renders one size.")
    return EnvSettings(cameras=cameras, image_size=sizes.pop(), episode_length=episode_length, shift=shift)


def vector_env(task: str, count: int, settings: EnvSettings):
    """`count` envs of one task stepped together: LeRobot's `LocalVectorEnv` of the `retovla_metaworld` env
    type (`lerobot_envs.vector_env`), env j reset with seed j of the rollout's seeds, a finished env not
    stepped again until the next rollout."""
    # LeRobot's sim and env configs: loaded when envs are made
    from ..lerobot_envs import vector_env as lerobot_vector_env
    from .lerobot_env import MetaWorldEnvConfig

    config = MetaWorldEnvConfig(
        task=task,
        cameras=",".join(settings.cameras),
        image_size=settings.image_size,
        episode_length=settings.episode_length,
        fast_render=settings.fast_render,
        shift=settings.shift or "",
    )
    return lerobot_vector_env(config.sim_settings(), count, task, 0)
