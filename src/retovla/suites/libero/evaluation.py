"""Closed-loop LIBERO evaluation of any LeRobot checkpoint, through LeRobot's own rollout loop.

The protocol, written into every result file:
- episodes per task (LIBERO ships 50 fixed init states per task; the paper does not state its count),
  episode i of a task starting from LIBERO's fixed init state i: the same states for every policy,
  none of them used by the demo recorder;
- replanning: `n_action_steps` actions of each predicted chunk are executed before the policy
  predicts again (SmolVLA's LIBERO results depend strongly on it; it is read from the checkpoint
  unless given);
- the step limit per episode (LeRobot's `TASK_SUITE_MAX_STEPS` unless given), image size and
  rendering (read from the checkpoint's image features; `fast_render` must match the training data);
- the policy's sampling noise is seeded with the first init state of every batch (envs run side by side).

The env side is LeRobot's: `FastLiberoEnv` (LeRobot's `LiberoEnv`) in LeRobot's `LocalVectorEnv` of the
`retovla_libero` env type (LIBERO's observation mapping: images upright, the 8-D state; no auto-reset, so
no init state is used up), and `eval_policy`. The same run is `lerobot-eval --policy.path=CKPT
--env.type=libero --env.task=libero_spatial --eval.n_episodes=50`; this command adds the per-episode
records and the protocol the tables need.
"""

from __future__ import annotations

from ..rollout import eval_batch


def image_size_for_policy(policy) -> int:
    """Square image size the checkpoint was trained on (its first camera feature)."""
    features = {k: v for k, v in policy.config.image_features.items() if "empty_camera" not in k}
    missing = [k for k in ("observation.images.image", "observation.images.image2") if k not in features]
    if missing:
        raise ValueError(
            f"The checkpoint has no LIBERO camera feature(s) {missing} (it has {sorted(features)}); "
            "train it on a LIBERO dataset (LeRobot's layout: observation.images.image and image2)."
        )
    return int(features["observation.images.image"].shape[-1])


def check_init_states(first: int, episodes: int) -> None:
    if not (episodes >= 1 and first >= 0 and first + episodes <= 50):
        raise ValueError(
            f"LIBERO has 50 init states per task; init states {first}..{first + episodes - 1} "
            "do not fit (episodes must be 1..50 from state 0)."
        )


def rollout_batch(
    policy, preprocessor, postprocessor, vec, start: int, env_processors=None, videos: int = 0, videos_dir=None
) -> list[tuple[int, bool]]:
    """`vec.num_envs` episodes (`suites.rollout.eval_batch`), env j reset with seed `start + j`: from init
    state `start + j` (envs made with init states) or from LIBERO's random placement with that seed (the
    validation split), the first `videos` saved under `videos_dir`. `env_processors`: LeRobot's LIBERO env
    processors (identity; None: identity). Returns (the start it really began from, success) per episode."""
    done = eval_batch(policy, preprocessor, postprocessor, vec, start, env_processors, videos, videos_dir)
    envs = [env.unwrapped for env in vec.envs]
    fixed = envs[0].init_states
    states = [env.used_init_states[-1] if fixed else start + j for j, env in enumerate(envs)]
    return [(states[int(ep["episode_ix"])], bool(ep["success"])) for ep in done]


def vector_env(
    suite: str, task_id: int, count: int, image_size: int, fast_render: bool, episode_length: int, fixed: bool = True
):
    """`count` envs of one task stepped together: LeRobot's `LocalVectorEnv` of the `retovla_libero` env type
    (`lerobot_envs.vector_env`). A reset with seed s takes init state s (`init_state_from_seed`), or with
    `fixed=False` LIBERO's random placement of that seed; a finished env is not stepped again until the
    next rollout."""
    # LeRobot's sim and env configs: loaded when envs are made
    from ..lerobot_envs import vector_env as lerobot_vector_env
    from .lerobot_env import LiberoEnvConfig

    config = LiberoEnvConfig(
        task=suite,
        task_ids=[task_id],
        observation_height=image_size,
        observation_width=image_size,
        fast_render=fast_render,
        episode_length=episode_length,
        init_states=fixed,
        init_state_from_seed=True,
    )
    return lerobot_vector_env(config.sim_settings(), count, suite, task_id)
