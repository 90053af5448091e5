"""Closed-loop evaluation of the sim suite through LeRobot's rollout loop, and the scripted expert as a policy.

One batch of the grid is one `eval_policy` call (`suites.rollout.eval_batch`) on `batch.count` envs
of a task: env j starts from seed `start + j`, the policy's noise is seeded with `start`. The envs are
LeRobot's vectorisation (`lerobot_envs.vector_env`: a `LocalVectorEnv` of the `retovla_sim` env type, in which a
finished env is not stepped until the next rollout), so a batch costs its longest episode.
"""

from __future__ import annotations

from ..expert_policy import ExpertPolicy, ScriptedExpertConfig, bind_expert  # one config for every scripted expert
from .env import settings

__all__ = [
    "ScriptedExpertConfig",
    "SimExpertPolicy",
    "bind_expert",
    "check_policy_cameras",
    "policy_image_size",
    "vector_env",
]


class SimExpertPolicy(ExpertPolicy):
    """The tasks' scripted experts behind LeRobot's policy interface, to check the evaluation harness.

    It reads object poses from the envs it is bound to (`envs`, set by the suite for each batch), never
    from the observation, so it measures what the harness reports for a known-good controller."""

    name = "sim_scripted_expert"


def policy_image_size(policy) -> int:
    """The image size a checkpoint was trained on (every camera the same size)."""
    sizes = {int(f.shape[-1]) for k, f in policy.config.image_features.items() if "empty_camera" not in k}
    if len(sizes) != 1:
        raise ValueError(f"the policy's cameras have sizes {sorted(sizes)}; the sim suite renders one size.")
    return sizes.pop()


def check_policy_cameras(policy, keys: tuple[str, ...]) -> None:
    """The checkpoint's image inputs must be the suite's observation keys (same cameras as its training data)."""
    have = tuple(k for k in policy.config.image_features if "empty_camera" not in k)
    if set(have) != set(keys):
        raise ValueError(
            f"the policy takes images {', '.join(have)} but this sim selection observes {', '.join(keys)}; "
            "evaluate with the suite options (cameras) and tasks the policy was trained with."
        )


def vector_env(count: int, **env_kwargs):
    """`count` envs of one task (`SimEnv(**env_kwargs)`), stepped together (LeRobot's vectorisation,
    `lerobot_envs.vector_env`)."""
    from ..lerobot_envs import vector_env as lerobot_vector_env  # LeRobot's sim: loaded when envs are made

    task = env_kwargs["task"]
    return lerobot_vector_env(settings(task, {task: {0: env_kwargs}}), count)
