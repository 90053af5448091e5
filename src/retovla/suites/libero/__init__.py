"""LIBERO behind the suite contract: `libero:<suite>` (libero_spatial, libero_object, libero_goal, libero_10).

Offline setup (`setup.py`: bundled assets, this install's config), LeRobot's LIBERO env with fast
rendering (`env.py`), the scripted pick-and-place expert (`expert.py`), its demos in LeRobot's LIBERO
layout (`demos.py`), the evaluation on LIBERO's fixed init states (`evaluation.py`) and the paper's
appendix tables (`tables.py`) are this folder's. `configure()` runs when a suite object is made, before
hf-libero is first imported, never at import time.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from ..base import DataBudget, EvalRun, Suite, episode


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

    def __init__(self, selection: str = "", options: dict | None = None, tasks: str | None = None):
        from .setup import configure

        configure()  # before hf-libero is imported: offline assets, this install's config.yaml
        from .env import check_suite

        super().__init__(check_suite(selection or "libero_spatial"), options)
        self.task_ids = task_ids(tasks)

    def tasks(self) -> list[str]:
        ids = self.task_ids if self.task_ids is not None else range(10)
        return [task_name(self.selection, t) for t in ids]

    def build_data(self, root: Path, data: DataBudget) -> dict:
        from .demos import LiberoDemoSettings, generate_libero_dataset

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

    def evaluate(self, policy, preprocessor, postprocessor, run: EvalRun) -> dict:
        """`run.episodes` init states per task from `run.start` (default 0); the image size is read from the
        checkpoint unless `run.image_size` gives it."""
        from .evaluation import evaluate_libero

        results = evaluate_libero(
            policy,
            preprocessor,
            postprocessor,
            self.selection,
            self.task_ids,
            run.episodes,
            image_size=run.image_size,
            fast_render=self.options.fast_render,
            episode_length=run.episode_length,
            batch_size=run.batch_size,
            first_init_state=run.start or 0,
            progress=run.progress is not None,
        )
        episodes = [
            episode(task_name(e["suite"], e["task_id"]), e["init_state"], e["success"], task_id=e["task_id"])
            for e in results["episodes"]
        ]
        extra = {k: results[k] for k in ("languages", "protocol")}
        return {"suite": self.spec, "episodes": episodes, **extra, "seconds": results["seconds"]}

    def describe(self, data: DataBudget, run: EvalRun) -> tuple[str, str, str]:
        first = run.start or 0
        render = ", fast rendering" if self.options.fast_render else ""
        return (
            f"SmolVLA vs RetoVLA on {self.selection} (scripted demonstrations, offline)",
            f"Tasks {', '.join(self.tasks())}; LeRobot's LIBERO layout (agentview + wrist camera) at "
            f"{data.image_size} px{render}; {data.episodes_per_task} scripted demonstrations per task "
            "(LIBERO's random placement, training seeds)",
            f"{run.episodes} episodes per task on LIBERO's fixed init states {first}..{first + run.episodes - 1} "
            "(shared by both policies, never seen in training)",
        )

    def extra_tables(self, baseline: list[dict], candidate: list[dict]) -> list[str]:
        from .tables import tables_markdown

        return ["### In the paper's format (LIBERO appendix tables)", "", tables_markdown(baseline, candidate)]
