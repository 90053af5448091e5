"""Closed-loop evaluation on the Meta-World suite, through LeRobot's own rollout loop.

Any LeRobot policy checkpoint folder (RetoVLA, SmolVLA, ...) is loaded with LeRobot's factory and
run by `lerobot.scripts.lerobot_eval.eval_policy` on `FastMetaworldEnv`, which renders exactly as the
dataset generator does. Episode i of every task starts from the held-out seed `EVAL_SEED_BASE + i`.
Results: one record per episode (task, seed, success, reward), saved as JSON, and a table.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy

from .sim.metaworld import EVAL_SEED_BASE, EnvSettings, make_env
from .stats import wilson_interval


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


def _identity():
    from lerobot.processor import PolicyProcessorPipeline

    return PolicyProcessorPipeline(steps=[])


def identity_processors():
    """(preprocessor, postprocessor) that pass observations and actions through unchanged."""
    from lerobot.processor import PolicyProcessorPipeline, policy_action_to_transition, transition_to_policy_action

    post = PolicyProcessorPipeline(
        steps=[], to_transition=policy_action_to_transition, to_output=transition_to_policy_action
    )
    return _identity(), post


def load_checkpoint(checkpoint: str | Path, n_action_steps: int | None = None, device: str = "cpu"):
    """(policy, preprocessor, postprocessor) of a LeRobot checkpoint folder, any policy type."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # as lerobot-eval does: plugin policy types (retovla) register themselves
    checkpoint = Path(checkpoint)
    if not (checkpoint / "config.json").is_file():
        raise FileNotFoundError(
            f"{checkpoint} is not a policy checkpoint folder (no config.json); pass a folder such as "
            "outputs/train/<run>/checkpoints/last/pretrained_model."
        )
    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    cfg.device = device
    cfg.pretrained_path = checkpoint
    if n_action_steps is not None:
        if not 1 <= n_action_steps <= cfg.chunk_size:
            raise ValueError(
                f"n_action_steps must be between 1 and the chunk size {cfg.chunk_size}; got {n_action_steps}."
            )
        cfg.n_action_steps = n_action_steps
    policy = get_policy_class(cfg.type).from_pretrained(checkpoint, config=cfg)
    pre, post = make_pre_post_processors(
        cfg, pretrained_path=str(checkpoint), preprocessor_overrides={"device_processor": {"device": device}}
    )
    return policy, pre, post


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
                env_preprocessor=_identity(),
                env_postprocessor=_identity(),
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
    per_task = {}
    for task in tasks:
        wins = [r["success"] for r in records if r["task"] == task]
        low, high = wilson_interval(sum(wins), len(wins))
        per_task[task] = {
            "successes": sum(wins),
            "episodes": len(wins),
            "rate": sum(wins) / len(wins),
            "ci95": [low, high],
        }
    return {
        "episodes": records,
        "tasks": per_task,
        "settings": asdict(settings),
        "seconds": seconds,
        "episodes_per_minute": 60 * len(records) / seconds,
    }


def results_table(results: dict) -> str:
    """Markdown table of per-task success with 95% Wilson intervals."""
    lines = ["| Task | Success | 95% Wilson CI |", "|---|---|---|"]
    for task, r in results["tasks"].items():
        low, high = r["ci95"]
        rate = f"{r['successes']}/{r['episodes']} ({100 * r['rate']:.0f}%)"
        lines.append(f"| {task} | {rate} | [{100 * low:.0f}%, {100 * high:.0f}%] |")
    rates = [r["rate"] for r in results["tasks"].values()]
    lines.append(f"| mean over tasks | {100 * np.mean(rates):.1f}% ± {100 * np.std(rates):.1f} (std) | |")
    return "\n".join(lines)


def save_results(results: dict, path: str | Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(results, indent=2))
