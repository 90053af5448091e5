"""Closed-loop LIBERO evaluation of any LeRobot checkpoint, through LeRobot's own rollout loop.

The protocol, written into every result file:
- episodes per task (the paper and LeRobot: 50), episode i of a task starting from LIBERO's fixed
  init state i: the same states for every policy, none of them used by the demo recorder;
- replanning: `n_action_steps` actions of each predicted chunk are executed before the policy
  predicts again (SmolVLA's LIBERO results depend strongly on it; it is read from the checkpoint
  unless given);
- the step limit per episode (LeRobot's `TASK_SUITE_MAX_STEPS` unless given), image size and
  rendering (read from the checkpoint's image features; `fast_render` must match the training data);
- the policy's sampling noise is seeded at the start of every task.

The env side is LeRobot's: `FastLiberoEnv` (LeRobot's `LiberoEnv`) in a `SyncVectorEnv`, the env
processor `LiberoProcessorStep` from LeRobot's LIBERO env config, and `eval_policy`. The same run is
`lerobot-eval --policy.path=CKPT --env.type=libero --env.task=libero_spatial --eval.n_episodes=50`;
this command adds the per-episode records and the protocol the tables need.
"""

from __future__ import annotations

import time

import torch

from .env import check_suite, make_env, max_steps, task_suite

EVAL_SEED = 1_000_000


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


def evaluate_libero(
    policy,
    preprocessor,
    postprocessor,
    suite: str,
    task_ids: list[int] | None = None,
    episodes: int = 50,
    image_size: int | None = None,
    fast_render: bool = False,
    episode_length: int | None = None,
    batch_size: int = 1,
    seed: int = EVAL_SEED,
    progress: bool = True,
    first_init_state: int = 0,
) -> dict:
    """Evaluate on `episodes` init states (first_init_state, first_init_state + 1, ...) of each task; return
    per-episode records + protocol."""
    from lerobot.envs.configs import LiberoEnv as LiberoEnvConfig
    from lerobot.scripts.lerobot_eval import eval_policy
    from tqdm import tqdm

    check_suite(suite)
    n_tasks = len(task_suite(suite).tasks)
    task_ids = list(range(n_tasks)) if task_ids is None else list(task_ids)
    bad = [t for t in task_ids if not 0 <= t < n_tasks]
    if bad:
        raise ValueError(f"task ids {bad} are not in {suite} (0..{n_tasks - 1}).")
    if not (episodes >= 1 and first_init_state >= 0 and first_init_state + episodes <= 50):
        raise ValueError(
            f"LIBERO has 50 init states per task; init states {first_init_state}..{first_init_state + episodes - 1} "
            "do not fit (episodes must be 1..50 from state 0)."
        )
    if episodes % batch_size:
        raise ValueError(f"episodes ({episodes}) must be a multiple of batch_size ({batch_size}).")
    image_size = image_size or image_size_for_policy(policy)
    episode_length = episode_length or max_steps(suite)
    env_pre, env_post = LiberoEnvConfig(task=suite).get_env_processors()
    records, languages, started = [], {}, time.perf_counter()
    for task_id in tqdm(task_ids, desc=f"{suite} tasks", unit="task", disable=not progress):
        vec = _vector_env(suite, task_id, batch_size, image_size, fast_render, episode_length, first_init_state)
        languages[task_id] = vec.envs[0].unwrapped.task_description
        torch.manual_seed(seed)
        with torch.no_grad():
            result = eval_policy(
                env=vec,
                policy=policy,
                env_preprocessor=env_pre,
                env_postprocessor=env_post,
                preprocessor=preprocessor,
                postprocessor=postprocessor,
                n_episodes=episodes,
                start_seed=seed,
            )
        used = [env.unwrapped.used_init_states for env in vec.envs]
        vec.close()
        for ep in result["per_episode"]:
            batch, env = divmod(int(ep["episode_ix"]), batch_size)  # eval_policy's order: batch by batch
            state = used[env][batch]  # the init state this episode really started from
            records.append({"suite": suite, "task_id": task_id, "init_state": state, "success": bool(ep["success"])})
    seconds, last = time.perf_counter() - started, first_init_state + episodes - 1
    return {
        "suite": suite,
        "episodes": records,
        "languages": {str(k): v for k, v in languages.items()},
        "protocol": {
            "episodes_per_task": episodes,
            "init_states": f"LIBERO's fixed init states {first_init_state}..{last} of each task",
            "n_action_steps": int(policy.config.n_action_steps),
            "chunk_size": int(policy.config.chunk_size),
            "episode_length": episode_length,
            "image_size": image_size,
            "fast_render": fast_render,
            "policy_seed": seed,
        },
        "seconds": seconds,
        "episodes_per_minute": 60 * len(records) / seconds,
    }


def _vector_env(
    suite: str, task_id: int, batch_size: int, image_size: int, fast_render: bool, episode_length: int, first: int = 0
):
    """`batch_size` envs of one task; env j starts from init states first + j, first + j + batch_size, ...
    (LeRobot's stride).

    Each env is wrapped in LeRobot's `FreezeAfterEpisodeEnd` (lerobot.envs.utils): a finished sub-env is
    neither stepped nor auto-reset until the next rollout (Gymnasium's auto-reset would use up an init state).
    """
    import gymnasium as gym
    from lerobot.envs.utils import FreezeAfterEpisodeEnd

    def factory(i: int):
        env = make_env(suite, task_id, image_size, True, first + i, fast_render, episode_length, n_envs=batch_size)
        return FreezeAfterEpisodeEnd(env)

    factories = [lambda i=i: factory(i) for i in range(batch_size)]
    return gym.vector.SyncVectorEnv(factories, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)
