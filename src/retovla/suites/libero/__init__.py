"""LIBERO behind the suite contract: `libero:<suite>` (libero_spatial, libero_object, libero_goal, libero_10).

Offline setup (`setup.py`: bundled assets, this install's config), LeRobot's LIBERO env with fast
rendering (`env.py`), the scripted expert (`expert/`), its demos in LeRobot's LIBERO
layout (`demos.py`), the evaluation on LIBERO's fixed init states (`evaluation.py`) and the paper's
appendix tables (`tables.py`) are this folder's. `configure()` runs when a suite object is made, before
hf-libero is first imported, never at import time.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path

from ..base import Batch, DataBudget, EvalRun, GpuTarget, OpenEnvs, Suite, episode
from .cli import add_libero_parser
from .demos import LiberoDemoSettings, generate_libero_dataset
from .env import SUITES, check_suite, max_steps, task_languages
from .evaluation import check_init_states, image_size_for_policy, rollout_batch, vector_env
from .presets import PRESETS
from .setup import configure


@dataclass(frozen=True)
class LiberoOptions:
    """fast_render: no multisampling or reflections (2.4x faster), for demos and evaluation alike; hub-trained
    checkpoints are evaluated without it."""

    fast_render: bool = True


def task_ids(text: str | None) -> list[int] | None:
    """`--tasks 0,3,9` -> [0, 3, 9] (None: all ten)."""
    if text is None:
        return None
    try:
        return [int(t) for t in str(text).split(",") if t.strip()]
    except ValueError:
        raise ValueError(f"--tasks takes comma-separated LIBERO task indices such as 0,3,9; got {text!r}.") from None


def task_name(suite: str, task_id: int) -> str:
    return f"{suite}/{task_id}"


class LiberoSuite(Suite):
    name = "libero"
    title = "LIBERO"
    Options = LiberoOptions
    validation_start = 500_000  # random-placement seeds (training demos use 0, 1, ...; tests the fixed states)
    paper_benchmark = True  # the paper's benchmark (Sec. IV-A): its text stands where a suite has none of its own
    paper_data = (
        "LIBERO Spatial, Object, Goal and 10; image size not stated (SmolVLA's default in LeRobot pads to 512 px)"
    )
    paper_evaluation = (
        "trials per task not stated (every per-task rate in the appendix tables is a multiple of 2%, as "
        "50 trials give; LIBERO has 50 fixed init states per task)"
    )
    presets = PRESETS
    examples = "libero:libero_spatial"
    option_examples = "fast_render=false"
    tasks_help = "indices such as 0,3"
    summary = "the paper's benchmark, its four suites"

    @classmethod
    def add_cli(cls, sub: argparse._SubParsersAction) -> None:
        """`retovla libero check` and `retovla libero skills`."""
        add_libero_parser(sub)

    def __init__(self, selection: str = "", options: dict | None = None, tasks: str | None = None):
        configure()  # before hf-libero is imported: offline assets, this install's config.yaml
        super().__init__(check_suite(selection or "libero_spatial"), options, tasks)
        self.task_ids = task_ids(tasks)
        bad = [t for t in self.task_ids or [] if not 0 <= t < 10]
        if bad:
            raise ValueError(f"task ids {bad} are not in {self.selection} (0..9).")
        self._envs = OpenEnvs()  # the vector envs of the batch being evaluated

    @classmethod
    def gpu_target(cls) -> GpuTarget:
        """LeRobot's `lerobot/libero` (the four suites in one dataset), each suite evaluated on its 50 fixed init
        states (one episode per state) without fast rendering, as hub-trained checkpoints are (docs/libero.md)."""
        return GpuTarget(
            suite=cls.name,
            dataset=("--dataset.repo_id=lerobot/libero", "--dataset.video_backend=torchcodec"),
            episodes=50,
            docs="docs/libero.md",
            selections=tuple(SUITES),
            evaluate_options=("--option=fast_render=false",),
        )

    def tasks(self) -> list[str]:
        ids = self.task_ids if self.task_ids is not None else range(10)
        return [task_name(self.selection, t) for t in ids]

    def build_data(self, root: Path, data: DataBudget) -> dict:
        settings = LiberoDemoSettings(
            suite=self.selection,
            task_ids=self.task_ids,
            episodes=data.episodes_per_task,
            image_size=data.image_size,
            fast_render=self.options.fast_render,
            action_noise=data.action_noise,
        )
        _, report = generate_libero_dataset(root, settings)
        return dataclasses.asdict(report)

    def _horizon(self, policy, run: EvalRun) -> tuple[int, int]:
        """(image size, step limit): the checkpoint's size and LeRobot's per-suite limit unless `run` gives them."""
        return run.image_size or image_size_for_policy(policy), run.episode_length or max_steps(self.selection)

    def rollouts(self, policy, preprocessor, postprocessor, batch: Batch, run: EvalRun) -> list[dict]:
        """One `eval_policy` call on `batch.count` envs of the task, from init states start, start + 1, ..., the
        task's first `run.videos` episodes saved as videos (`Suite.batch_videos`: LeRobot renders the first camera)."""
        fixed = run.split == "test"  # validation: random placement seeds, never the benchmark's init states
        if fixed:
            check_init_states(self.first_start(run), run.episodes)
        task_id = int(batch.task.rpartition("/")[2])
        key = (task_id, batch.count, *self._horizon(policy, run), fixed)
        fast = self.options.fast_render
        vec = self._envs.get(key, lambda: vector_env(self.selection, task_id, batch.count, key[2], fast, key[3], fixed))
        videos = self.batch_videos(batch, run)
        done = rollout_batch(policy, preprocessor, postprocessor, vec, batch.start, None, *videos)
        return [episode(batch.task, state, won, task_id=task_id) for state, won in done]

    def protocol(self, policy, run: EvalRun) -> dict:
        first, (image_size, episode_length) = self.first_start(run), self._horizon(policy, run)
        last = first + run.episodes - 1
        starts = f"LIBERO's fixed init states {first}..{last} of each task"
        if run.split == "validation":
            starts = f"LIBERO's random placement, seeds {first}..{last} (validation: not the fixed init states)"
        return {
            "episodes_per_task": run.episodes,
            "init_states": starts,
            "n_action_steps": int(policy.config.n_action_steps),
            "chunk_size": int(policy.config.chunk_size),
            "episode_length": episode_length,
            "image_size": image_size,
            "fast_render": self.options.fast_render,
            "batch_size": run.batch_size,
            "policy_seed": "the first init state of each batch",
            "languages": {t: task_languages(self.selection)[int(t.rpartition("/")[2])] for t in self.tasks()},
        }

    def close(self) -> None:
        self._envs.close()

    def describe(self, data: DataBudget, run: EvalRun) -> tuple[str, str, str]:
        first = self.first_start(run)
        render = ", fast rendering" if self.options.fast_render else ""
        return (
            f"SmolVLA vs RetoVLA on {self.selection} (scripted demonstrations, offline)",
            f"Tasks {', '.join(self.tasks())}; LeRobot's LIBERO layout (agentview + wrist camera) at "
            f"{data.image_size} px{render}; {data.episodes_per_task} scripted demonstrations per task "
            "(LIBERO's random placement, training seeds)",
            f"{run.episodes} episodes per task on LIBERO's fixed init states {first}..{first + run.episodes - 1} "
            "(shared by both policies, never seen in training)",
        )

    def extra_tables(self, baseline: list[dict], candidate: list[dict], plot: Path | None = None) -> list[str]:
        from .tables import tables_markdown  # scipy (the paired statistics), matplotlib: loaded for the tables

        title = "### In the paper's format (LIBERO appendix tables)"  # Table II, appendix tables, Fig. 6's skills
        return [title, "", tables_markdown(baseline, candidate, plot=plot)]
