"""Closed-loop evaluation on Meta-World, through LeRobot's own rollout loop.

Any LeRobot policy checkpoint folder (RetoVLA, SmolVLA, ...) is loaded with LeRobot's factory and
run by `lerobot.scripts.lerobot_eval.eval_policy` on `FastMetaworldEnv`, which renders exactly as the
dataset generator does. Episode i of every task starts from the held-out seed `EVAL_SEED_BASE + i`.
Results: one record per episode (task, seed, success, reward), saved as JSON, and a table.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy

from ...evaluation import identity_pipeline, summarize_tasks
from .env import EVAL_SEED_BASE, EnvSettings, make_env


@dataclass
class ScriptedExpertConfig(PreTrainedConfig):
    """Config of `ScriptedExpertPolicy` (not registered as a policy type: it cannot be trained)."""

    device: str | None = "cpu"

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self):
        raise NotImplementedError("the scripted expert is not trained")

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        pass


class ScriptedExpertPolicy(PreTrainedPolicy):
    """Meta-World's scripted experts behind LeRobot's policy interface, to check the harness itself.

    It reads the true object positions from the environments it is bound to (never from the
    observation), so it measures what the evaluation loop reports for a known-good controller.
    """

    config_class = ScriptedExpertConfig
    name = "metaworld_scripted_expert"

    def __init__(self, config: ScriptedExpertConfig | None = None):
        super().__init__(config or ScriptedExpertConfig())
        self.envs: list = []

    def reset(self) -> None:
        pass

    def get_optim_params(self) -> dict:
        return {}

    def forward(self, batch):
        raise NotImplementedError("the scripted expert is not trained")

    def predict_action_chunk(self, batch, **kwargs) -> torch.Tensor:
        return self.select_action(batch)[:, None]

    def select_action(self, batch, **kwargs) -> torch.Tensor:
        return torch.from_numpy(np.stack([env.expert_action() for env in self.envs]))


def settings_for_policy(policy, episode_length: int = 200) -> EnvSettings:
    """The env settings a checkpoint was trained for, read off its image features (keys and size)."""
    features = policy.config.image_features
    keys = [k for k in features if "empty_camera" not in k]
    if keys == ["observation.image"]:
        cameras = ("corner2",)
    else:
        cameras = tuple(k.removeprefix("observation.images.") for k in keys)
    sizes = {features[k].shape[-1] for k in keys}
    if len(sizes) != 1:
        raise ValueError(f"the policy's cameras have different sizes {sizes}; the benchmark renders one size.")
    return EnvSettings(cameras=cameras, image_size=sizes.pop(), episode_length=episode_length)


def evaluate(
    policy,
    preprocessor,
    postprocessor,
    tasks: tuple[str, ...],
    episodes: int,
    settings: EnvSettings | None = None,
    batch_size: int = 1,
    videos_dir: str | Path | None = None,
    videos_per_task: int = 0,
    seed: int = EVAL_SEED_BASE,
    progress: str | None = None,
) -> dict:
    """Run `episodes` episodes per task; return {"episodes": [...], "tasks": {...}, ...}.

    Episode i of every task starts from env seed `seed + i` (default: the held-out evaluation seeds;
    a validation range is another base), and the policy's sampling noise is seeded with `seed` at the
    start of every task, so a rerun gives the same episodes.
    """
    import gymnasium as gym
    from lerobot.scripts.lerobot_eval import eval_policy
    from tqdm import tqdm

    settings = settings or EnvSettings()
    records, started = [], time.perf_counter()
    for task in tqdm(tasks, desc=progress, unit="task", disable=progress is None):
        vec = gym.vector.SyncVectorEnv([lambda t=task: make_env(t, settings) for _ in range(batch_size)])
        if isinstance(policy, ScriptedExpertPolicy):
            policy.envs = list(vec.envs)
        out_dir = None if videos_dir is None else Path(videos_dir) / task
        torch.manual_seed(seed)
        with torch.no_grad():
            result = eval_policy(
                env=vec,
                policy=policy,
                env_preprocessor=identity_pipeline(),
                env_postprocessor=identity_pipeline(),
                preprocessor=preprocessor,
                postprocessor=postprocessor,
                n_episodes=episodes,
                max_episodes_rendered=videos_per_task,
                videos_dir=out_dir,
                start_seed=seed,
            )
        vec.close()
        for ep in result["per_episode"]:
            records.append(
                {
                    "task": task,
                    "episode": int(ep["episode_ix"]),
                    "seed": int(ep["seed"]),
                    "success": bool(ep["success"]),
                    "sum_reward": float(ep["sum_reward"]),
                }
            )
    seconds = time.perf_counter() - started
    per_task = summarize_tasks(records, tasks)
    return {
        "episodes": records,
        "tasks": per_task,
        "settings": asdict(settings),
        "seconds": seconds,
        "episodes_per_minute": 60 * len(records) / seconds,
    }
