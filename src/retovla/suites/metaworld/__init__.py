"""Meta-World v3 behind the suite contract: `metaworld:<suite or task list>` (default `metaworld:spatial`).

The env (`env.py`: LeRobot's `MetaworldEnv`, fast rendering, one or two cameras), the scripted-expert
demonstrations (`demos.py`) and the held-out seeds are this folder's; the closed-loop loop is the
toolkit's one (`retovla.evaluation.run_episodes`, LeRobot's `eval_policy`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from ..base import DataBudget, EvalRun, Suite, episode, names


@dataclass(frozen=True)
class MetaWorldOptions:
    """cameras: one or two of corner2, topview; episode_length: the demos' step limit and the default
    evaluation horizon."""

    cameras: tuple[str, ...] = ("corner2",)
    episode_length: int = 150

    def __post_init__(self):
        object.__setattr__(self, "cameras", names(self.cameras))


class MetaWorldSuite(Suite):
    name = "metaworld"
    title = "Meta-World"
    Options = MetaWorldOptions

    def __init__(self, selection: str = "", options: dict | None = None, tasks: str | None = None):
        from .env import suite_tasks

        super().__init__(selection or "spatial", options)
        self._tasks = list(suite_tasks(tasks or self.selection))

    def tasks(self) -> list[str]:
        return list(self._tasks)

    def env_settings(self, image_size: int, episode_length: int | None = None):
        from .env import EnvSettings

        return EnvSettings(self.options.cameras, image_size, episode_length or self.options.episode_length)

    def build_data(self, root: Path, data: DataBudget) -> dict:
        from .demos import generate_dataset

        settings = self.env_settings(data.image_size)
        _, report = generate_dataset(root, tuple(self._tasks), data.episodes_per_task, settings, data.action_noise)
        return dataclasses.asdict(report)

    def expert(self):
        from ...evaluation import identity_processors
        from .evaluation import ScriptedExpertPolicy

        return ScriptedExpertPolicy(), *identity_processors()

    def evaluate(self, policy, preprocessor, postprocessor, run: EvalRun) -> dict:
        from .env import EVAL_SEED_BASE
        from .evaluation import ScriptedExpertPolicy, evaluate, settings_for_policy

        horizon = run.episode_length or self.options.episode_length
        if isinstance(policy, ScriptedExpertPolicy):  # it has no image features: render as the options say
            settings = self.env_settings(run.image_size or 64, horizon)
        else:
            settings = settings_for_policy(policy, horizon)
        start = EVAL_SEED_BASE if run.start is None else run.start
        results = evaluate(
            policy,
            preprocessor,
            postprocessor,
            tuple(self._tasks),
            run.episodes,
            settings,
            batch_size=run.batch_size,
            videos_dir=run.videos_dir,
            videos_per_task=run.videos,
            seed=start,
            progress=run.progress,
        )
        episodes = [
            episode(e["task"], e["seed"], e["success"], sum_reward=e["sum_reward"]) for e in results["episodes"]
        ]
        protocol = {"env_seeds": f"{start} + i", "episodes_per_task": run.episodes, **dataclasses.asdict(settings)}
        return {"suite": self.spec, "episodes": episodes, "protocol": protocol, "seconds": results["seconds"]}

    def describe(self, data: DataBudget, run: EvalRun) -> tuple[str, str, str]:
        start = "1,000,000 + i" if run.start is None else f"{run.start:,} + i"
        return (
            "SmolVLA vs RetoVLA on the offline Meta-World spatial suite",
            f"Suite `{self.selection}` ({', '.join(self._tasks)}); cameras {', '.join(self.options.cameras)} at "
            f"{data.image_size} px; {data.episodes_per_task} scripted demonstrations per task",
            f"{run.episodes} held-out episodes per task (seeds {start}, shared by both policies)",
        )
