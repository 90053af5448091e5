"""Meta-World v3 behind the suite contract: `metaworld:<suite or task list>` (default `metaworld:spatial`).

The env (`env.py`: LeRobot's `MetaworldEnv`, fast rendering, one or two cameras), the scripted-expert
demonstrations (`demos.py`) and the held-out seeds are this folder's; the closed-loop loop is the
suite contract's batches (`Suite.evaluate`), each one call of LeRobot's `eval_policy` (`evaluation.py`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from ..base import Batch, DataBudget, EvalRun, OpenEnvs, Suite, names
from ..rollout import identity_processors
from .demos import generate_dataset
from .env import EVAL_SEED_BASE, SHIFTS, SUITES, VALIDATION_SEED_BASE, EnvSettings, suite_tasks
from .presets import PRESETS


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
    eval_start = EVAL_SEED_BASE
    validation_start = VALIDATION_SEED_BASE
    shifts = SHIFTS
    presets = PRESETS
    examples = "metaworld:spatial (or metaworld:push-v3,reach-v3)"
    option_examples = "cameras=corner2,topview episode_length=150"
    summary = "Meta-World's tasks (ML1 task names or the suites of `metaworld/env.py`), the job's default"

    def __init__(self, selection: str = "", options: dict | None = None, tasks: str | None = None):
        super().__init__(selection or "spatial", options, tasks)
        self._tasks = list(suite_tasks(tasks or self.selection))
        self._envs = OpenEnvs()  # the vector envs of the batch being evaluated

    def tasks(self) -> list[str]:
        return list(self._tasks)

    def env_settings(self, image_size: int, episode_length: int | None = None, shift: str | None = None):
        horizon = episode_length or self.options.episode_length
        return EnvSettings(self.options.cameras, image_size, horizon, shift=shift)

    def build_data(self, root: Path, data: DataBudget) -> dict:
        settings = self.env_settings(data.image_size)
        _, report = generate_dataset(root, tuple(self._tasks), data.episodes_per_task, settings, data.action_noise)
        return dataclasses.asdict(report)

    def expert(self):
        from .evaluation import ScriptedExpertPolicy  # heavy: the scripted expert is a LeRobot policy (torch)

        return ScriptedExpertPolicy(), *identity_processors()

    def _settings(self, policy, run: EvalRun):
        from .evaluation import ScriptedExpertPolicy, settings_for_policy  # heavy: LeRobot, torch

        horizon = run.episode_length or self.options.episode_length
        if isinstance(policy, ScriptedExpertPolicy):  # it has no image features: render as the options say
            return self.env_settings(run.image_size or 64, horizon, run.shift)
        return settings_for_policy(policy, horizon, run.shift)

    def rollouts(self, policy, preprocessor, postprocessor, batch: Batch, run: EvalRun) -> list[dict]:
        """One `eval_policy` call on `batch.count` envs of the task (kept open for the next batch of that size)."""
        from .evaluation import bind_expert, vector_env  # heavy: LeRobot, torch

        settings = self._settings(policy, run)
        key = (batch.task, batch.count, dataclasses.astuple(settings))
        vec = self._envs.get(key, lambda: vector_env(batch.task, batch.count, settings))
        bind_expert(policy, vec)  # the scripted expert reads the true object positions from these envs
        return self.seeded_rollouts(policy, preprocessor, postprocessor, vec, batch, run)

    def protocol(self, policy, run: EvalRun) -> dict:
        settings = dataclasses.asdict(self._settings(policy, run))
        start = self.first_start(run)
        return {"env_seeds": f"{start} + i", "episodes_per_task": run.episodes, "batch_size": run.batch_size} | settings

    def gripper_object_distances(self) -> list[float] | None:
        """||tcp_center - p_obj|| per env of the open batch (`FastMetaworldEnv.gripper_object_distance`); None
        when no batch is open."""
        vec = self._envs.current()
        return None if vec is None else [env.unwrapped.gripper_object_distance() for env in vec.envs]

    def close(self) -> None:
        self._envs.close()

    def describe(self, data: DataBudget, run: EvalRun) -> tuple[str, str, str]:
        start = "1,000,000 + i" if run.start is None else f"{run.start:,} + i"
        named = (
            f"the offline Meta-World {self.selection} suite" if self.selection in SUITES else "offline Meta-World tasks"
        )
        return (
            f"SmolVLA vs RetoVLA on {named}",
            f"Suite `{self.selection}` ({', '.join(self._tasks)}); cameras {', '.join(self.options.cameras)} at "
            f"{data.image_size} px; {data.episodes_per_task} scripted demonstrations per task",
            f"{run.episodes} held-out episodes per task (seeds {start}, shared by both policies)",
        )
