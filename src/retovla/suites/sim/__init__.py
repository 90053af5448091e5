"""The paper's five simulation tasks (Table I; results in Table III) in MuJoCo, behind the suite contract:
`sim` (all five) or `sim:<task>[,<task>...]` with tasks pick_place, stack_by_size, jenga, domino_line, mirror.

A robosuite Panda with its parallel gripper under operational-space control (`scene.py`, `control.py`),
the tasks' layouts, success predicates and scripted experts (`tasks/`), the env in LeRobot's layout
(`env.py`), demonstrations (`demos.py`) and LeRobot's rollout loop for evaluation (`evaluation.py`).
Thresholds, frames and speeds: docs/sim.md.

Cameras: by default each task renders the cameras Table I gives it, and the observation carries the
union over the selected tasks (a task's missing cameras as black frames), so one dataset and one policy
cover tasks with different views. `--option cameras=top,side` renders only those, and every selected
task must have them (a camera a task lacks is an error).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ..base import GENERATION_FILE, Batch, DataBudget, EvalRun, GpuTarget, OpenEnvs, Suite, names
from ..rollout import identity_processors
from .demos import generate_dataset
from .env import EVAL_SEED_BASE, VALIDATION_SEED_BASE, check_cameras
from .presets import PRESETS
from .scene import CAMERAS
from .tasks import get_task, task_names

#: the paper-scale recipe's demonstrations (docs/sim.md, "GPU recipe"): our choices, the paper states none
RECIPE_DATA, RECIPE_BUDGET = "data/sim", DataBudget(episodes_per_task=50, image_size=256, action_noise=0.1)


@dataclass(frozen=True)
class SimOptions:
    """cameras: empty = each task's Table I cameras (the union observed), or a list every task must have;
    episode_length: 0 = each task's own step limit (the demos' and the default evaluation horizon)."""

    cameras: tuple[str, ...] = ()
    episode_length: int = 0

    def __post_init__(self):
        object.__setattr__(self, "cameras", names(self.cameras))
        object.__setattr__(self, "episode_length", int(self.episode_length))
        if self.episode_length < 0:
            raise ValueError(f"episode_length must be >= 0 (0: each task's own); got {self.episode_length}.")


class SimSuite(Suite):
    name = "sim"
    title = "RetoVLA simulation tasks"
    Options = SimOptions
    eval_start = EVAL_SEED_BASE
    validation_start = VALIDATION_SEED_BASE
    paper_data = (
        'its own simulation, which "digitally replicated our real-world setup using Unity\'s MuJoCo engine" '
        '(section IV-A, "Custom Simulation Environment"), the five tasks of Table III; how many demonstrations, '
        "how they were made and the image size are not stated"
    )
    paper_evaluation = (
        "trials per task not stated (every rate in Table III is a multiple of 2%, as 50 trials give); how the "
        "starts were drawn is not stated"
    )
    presets = PRESETS
    examples = "sim:pick_place (sim: all five)"
    option_examples = "cameras=top,wrist episode_length=0"
    summary = "the paper's five simulation tasks, Table III"

    def __init__(self, selection: str = "", options: dict | None = None, tasks: str | None = None):
        super().__init__(selection, options, tasks)
        self._tasks = list(task_names(tasks or selection))
        specs = [get_task(t) for t in self._tasks]
        if self.options.cameras:
            for spec in specs:
                check_cameras(spec, self.options.cameras)
            self.cameras = tuple(c for c in CAMERAS if c in self.options.cameras)
        else:
            self.cameras = tuple(c for c in CAMERAS if any(c in s.cameras for s in specs))
        self._lengths = {s.name: self.options.episode_length or s.episode_length for s in specs}
        self._envs = OpenEnvs()  # the vector envs of the batch being evaluated

    @classmethod
    def gpu_target(cls) -> GpuTarget:
        """The five tasks' scripted demonstrations made first (`RECIPE_BUDGET`) into a local dataset, then 50
        held-out episodes per task (seeds 1,000,000 + i)."""
        b = RECIPE_BUDGET
        generate = (
            f"retovla generate --suite {cls.name} --episodes {b.episodes_per_task} --image-size {b.image_size} "
            f"--action-noise {b.action_noise} --out {RECIPE_DATA}"
        )
        return GpuTarget(
            suite=cls.name,
            dataset=(f"--dataset.repo_id=local/retovla_{cls.name}", f"--dataset.root={RECIPE_DATA}"),
            episodes=50,
            docs="docs/sim.md",
            prepare=(generate,),
        )

    def tasks(self) -> list[str]:
        return list(self._tasks)

    @property
    def observation_keys(self) -> tuple[str, ...]:
        return tuple(f"observation.images.{c}" for c in self.cameras)

    def env_kwargs(self, task: str, image_size: int, episode_length: int | None = None) -> dict:
        """`SimEnv` arguments of one task as this selection renders it."""
        return {
            "task": task,
            "image_size": image_size,
            "cameras": self.options.cameras or None,
            "blank_cameras": self.cameras,
            "episode_length": episode_length or self._lengths[task],
        }

    def build_data(self, root: Path, data: DataBudget) -> dict:
        kwargs = {t: self.env_kwargs(t, data.image_size) for t in self._tasks}
        _, report = generate_dataset(root, kwargs, data.episodes_per_task, data.action_noise)
        (Path(root) / GENERATION_FILE).write_text(json.dumps(report, indent=2))
        return report

    def expert(self):
        from .evaluation import SimExpertPolicy  # heavy: the scripted expert is a LeRobot policy (torch)

        return SimExpertPolicy(), *identity_processors()

    def _image_size(self, policy, run: EvalRun) -> int:
        from .evaluation import SimExpertPolicy, check_policy_cameras, policy_image_size  # heavy: LeRobot, torch

        if isinstance(policy, SimExpertPolicy):  # no image inputs: render as the run says
            return run.image_size or 64
        check_policy_cameras(policy, self.observation_keys)
        return policy_image_size(policy)

    def rollouts(self, policy, preprocessor, postprocessor, batch: Batch, run: EvalRun) -> list[dict]:
        """One `eval_policy` call on `batch.count` envs of the task (kept open for the next batch of that size)."""
        from .evaluation import bind_expert, vector_env  # heavy: LeRobot, torch

        kwargs = self.env_kwargs(batch.task, self._image_size(policy, run), run.episode_length)
        key = (batch.count, tuple(sorted((k, str(v)) for k, v in kwargs.items())))
        vec = self._envs.get(key, lambda: vector_env(batch.count, **kwargs))
        bind_expert(policy, vec)
        return self.seeded_rollouts(policy, preprocessor, postprocessor, vec, batch, run)

    def protocol(self, policy, run: EvalRun) -> dict:
        start = self.first_start(run)
        lengths = {t: run.episode_length or n for t, n in self._lengths.items()}
        return {
            "env_seeds": f"{start} + i",
            "episodes_per_task": run.episodes,
            "batch_size": run.batch_size,
            "image_size": self._image_size(policy, run),
            "cameras": list(self.cameras),
            "task_cameras": "as given" if self.options.cameras else "Table I (others black)",
            "episode_length": lengths,
            "fps": 20,
        }

    def gripper_object_distances(self) -> list[float] | None:
        """Grip site to the nearest object the task picks up, per env of the open batch
        (`SimEnv.gripper_object_distance`); None when no batch is open."""
        vec = self._envs.current()
        return None if vec is None else [env.unwrapped.gripper_object_distance() for env in vec.envs]

    def close(self) -> None:
        self._envs.close()

    def extra_tables(self, baseline: list[dict], candidate: list[dict], plot: Path | None = None) -> list[str]:
        from .paper import paper_beside_ours  # scipy (the paired statistics): loaded for the tables

        return paper_beside_ours(baseline, candidate)

    def describe(self, data: DataBudget, run: EvalRun) -> tuple[str, str, str]:
        start = self.first_start(run)
        views = "each task's Table I cameras" if not self.options.cameras else "cameras " + ", ".join(self.cameras)
        return (
            "SmolVLA vs RetoVLA on the paper's simulation tasks (offline MuJoCo, Table III)",
            f"Tasks {', '.join(self._tasks)}; {views} (observed: {', '.join(self.cameras)}) at {data.image_size} px; "
            f"{data.episodes_per_task} scripted demonstrations per task (DART noise {data.action_noise})",
            f"{run.episodes} held-out episodes per task (seeds {start:,} + i, shared by both policies)",
        )
