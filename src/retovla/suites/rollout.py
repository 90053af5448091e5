"""One batch of a suite's evaluation grid through LeRobot's `eval_policy` (`eval_batch`, what every suite's
`Suite.rollouts` runs), and the identity processors of a suite or an expert without processors of its own.

Below `retovla.checkpoint_evaluation` (the grid in worker processes or shards, checkpoints, result files),
which runs the suites, so that the suites never import it. LeRobot and torch are imported when a batch runs, not here.
"""

from __future__ import annotations

from pathlib import Path


def identity_pipeline():
    """A LeRobot processor pipeline that passes observations through unchanged (env side of eval_policy)."""
    from lerobot.processor import PolicyProcessorPipeline  # heavy (LeRobot, torch): see the module docstring

    return PolicyProcessorPipeline(steps=[])


def identity_processors():
    """(preprocessor, postprocessor) that pass observations and actions through unchanged."""
    # heavy (LeRobot, torch): see the module docstring
    from lerobot.processor import PolicyProcessorPipeline, policy_action_to_transition, transition_to_policy_action

    post = PolicyProcessorPipeline(
        steps=[], to_transition=policy_action_to_transition, to_output=transition_to_policy_action
    )
    return identity_pipeline(), post


def eval_batch(
    policy, preprocessor, postprocessor, vec, start: int, env_processors=None, videos: int = 0, videos_dir=None
) -> list[dict]:
    """One batch of the grid through LeRobot's `eval_policy`: `vec.num_envs` episodes, env j reset with seed
    `start + j`, the policy's sampling noise seeded with `start`, the first `videos` saved under `videos_dir`.
    `env_processors`: LeRobot's (env preprocessor, env postprocessor) of the suite (None: identity).

    Returns LeRobot's per-episode records ({"episode_ix", "seed", "success", "sum_reward", ...})."""
    import torch  # heavy (torch, LeRobot's eval script): see the module docstring
    from lerobot.scripts.lerobot_eval import eval_policy

    env_pre, env_post = env_processors or (identity_pipeline(), identity_pipeline())
    torch.manual_seed(start)
    with torch.no_grad():
        result = eval_policy(
            env=vec,
            policy=policy,
            env_preprocessor=env_pre,
            env_postprocessor=env_post,
            preprocessor=preprocessor,
            postprocessor=postprocessor,
            n_episodes=vec.num_envs,
            max_episodes_rendered=videos,
            videos_dir=None if videos <= 0 else Path(videos_dir),
            start_seed=start,
        )
    return result["per_episode"]
