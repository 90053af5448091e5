"""The suite contract: what every benchmark answers, so nothing outside `suites/` asks which one runs.

A suite is a named set of tasks with scripted demonstrations and a closed-loop evaluation:

  Suite.tasks()                               the task names the report's rows use
  Suite.build_data(root, data)                scripted-expert demos -> a LeRobotDataset at `root`
  Suite.rollouts(policy, pre, post, batch, run)  one batch of the evaluation grid -> [episode]
  Suite.evaluate(policy, pre, post, run)      every batch, in order -> {"episodes": [episode], "protocol": {...}}
  Suite.describe(data, run)                   what the report says about the benchmark (title, data, evaluation)
  Suite.extra_tables(baseline, candidate)     tables a suite adds (LIBERO: the paper's appendix format)
  Suite.gripper_object_distances()            optional: gripper-to-object distance per env now (default None)
  Suite.gpu_target()                          optional: the paper-scale GPU comparison's data and evaluation
                                              (`retovla recipe`; default None: the suite has none)
  Suite.shifts                                optional: named evaluation conditions off the training
                                              distribution (`EvalRun.shift`; default none)
  Suite.paper_data                            the paper's side of the report's data row (default None: the
                                              paper's benchmark's, the suite whose `paper_benchmark` is True)
  Suite.paper_evaluation                      the paper's side of its evaluation row (default None: the same)
  Suite.presets                               the main job's presets of this suite (`retovla run --preset`)
  Suite.add_cli(sub), examples, option_examples, tasks_help, summary
                                              the suite's own commands and its lines of the `retovla` help

An evaluation is a grid of batches (`Suite.batches`): per task, `run.batch_size` episodes starting from
consecutive start ids, the policy's sampling noise seeded with the batch's first start id. A batch depends
on nothing evaluated before it, so any subset of the grid, in any process, gives the same episodes as the
whole run (parallel workers and shards: `retovla.checkpoint_evaluation.evaluate_checkpoint`).

Every episode record has one shape (`episode`): task, start (the env seed or init state it started
from; the pair (task, start) identifies an episode across policies, so comparisons pair on it),
success, and anything suite-specific under `extra`. Settings of one suite live in its own `Options`
dataclass (`Suite.options`); the general budget lives in `DataBudget` and `EvalRun`.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from .rollout import eval_batch

#: The file a finished demo generation writes last (its presence marks the dataset done).
GENERATION_FILE = "retovla_generation.json"


@dataclass(frozen=True)
class DataBudget:
    """How much training data a suite records: demos per task, image size, DART-style action noise."""

    episodes_per_task: int = 10
    image_size: int = 64
    action_noise: float = 0.1


@dataclass(frozen=True)
class EvalRun:
    """One evaluation: episodes per task, the first start id (env seed or init state; None: the first of
    the split's range), the step limit and image size (None: the suite's own / the checkpoint's), envs
    stepped together, videos per task (where the suite records them), a progress-bar label, and the split:
    "test" (the held-out starts every report's numbers use) or "validation" (another held-out range, for
    choosing a checkpoint; it never meets the test or training starts); and `shift`, one of the suite's
    `shifts` (None: the training distribution), on the same starts."""

    episodes: int = 10
    start: int | None = None
    episode_length: int | None = None
    image_size: int | None = None
    batch_size: int = 1
    videos: int = 0
    videos_dir: str | None = None
    progress: str | None = None
    split: str = "test"
    shift: str | None = None

    def __post_init__(self):
        if self.split not in ("test", "validation"):
            raise ValueError(f"EvalRun.split is 'test' or 'validation'; got {self.split!r}.")
        if self.episodes < 1 or self.batch_size < 1:
            raise ValueError(f"episodes and batch_size must be >= 1; got {self.episodes} and {self.batch_size}.")


@dataclass(frozen=True)
class Batch:
    """One cell of the evaluation grid: episodes start, start + 1, ..., start + count - 1 of `task`."""

    task: str
    start: int
    count: int


def names(value: str | tuple | list) -> tuple[str, ...]:
    """A tuple of names from "a,b" (a command line's --option) or a sequence."""
    parts = value.split(",") if isinstance(value, str) else value
    return tuple(str(p).strip() for p in parts if str(p).strip())


def episode(task: str, start: int, success: bool, **extra) -> dict:
    """One evaluated episode in the shape every suite returns."""
    return {"task": task, "start": int(start), "success": bool(success), "extra": extra}


def spec_key(payload: dict) -> str:
    """A short stable hash of settings (cache folder names)."""
    return hashlib.sha1(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:10]


class OpenEnvs:
    """The vector envs a suite keeps open between batches: those of one key at a time (task, count, settings),
    made again (the others closed first) when a batch needs another key."""

    def __init__(self) -> None:
        self._envs: dict = {}

    def get(self, key, make: Callable[[], object]):
        """The open envs of `key`, or those `make()` builds after closing the open ones."""
        if key not in self._envs:
            self.close()
            self._envs[key] = make()
        return self._envs[key]

    def current(self):
        """The open vector envs (those of the batch being evaluated), or None."""
        return next(iter(self._envs.values()), None)

    def close(self) -> None:
        for vec in self._envs.values():
            vec.close()
        self._envs.clear()


@dataclass(frozen=True)
class Preset:
    """A named budget of the main job, `retovla run --preset NAME`: `settings` are `ExperimentSettings` fields
    (the suite's spec among them; results folders are keyed by them), `help` what `retovla run --help` says."""

    help: str
    settings: dict


@dataclass(frozen=True)
class GpuTarget:
    """Where a suite's paper-scale comparison gets its demonstrations and what it evaluates.

    suite: the registry name, `retovla evaluate --suite`'s and the output names' prefix (outputs/<suite>_...);
    dataset: lerobot-train's `--dataset.*` arguments; selections: evaluated one result file each as
    `<suite>:<selection>` (empty: the whole suite, one file); episodes: per task; prepare: shell commands
    run first (making the demonstrations); evaluate_options: more `retovla evaluate` arguments; docs: where
    the choices are stated."""

    suite: str
    dataset: tuple[str, ...]
    episodes: int
    docs: str
    selections: tuple[str, ...] = ()
    prepare: tuple[str, ...] = ()
    evaluate_options: tuple[str, ...] = ()

    @property
    def specs(self) -> tuple[str, ...]:
        """The `--suite` spellings evaluated."""
        return tuple(f"{self.suite}:{s}" for s in self.selections) or (self.suite,)


class Suite(ABC):
    """A benchmark behind the contract. `name` is the registry key; `selection` picks its tasks (for
    example a Meta-World suite name, or a LIBERO suite); `options` holds the suite's own settings."""

    name: str = ""
    title: str = ""
    Options: type = dataclasses.make_dataclass("Options", [])

    #: the first start id of the held-out test range and of the validation range (EvalRun.start = None)
    eval_start: int = 0
    validation_start: int = 0
    #: evaluation conditions away from the training distribution (`EvalRun.shift`): name -> what changes
    shifts: ClassVar[dict[str, str]] = {}
    #: what the paper trained and evaluated on, for the report's "Distance to the paper's scale", where the suite
    #: reproduces one of its experiments; None (the default): the paper's benchmark's (`paper_benchmark`)
    paper_data: ClassVar[str | None] = None
    #: how the paper evaluated that benchmark, the report's "evaluation" row beside `paper_data`
    paper_evaluation: ClassVar[str | None] = None
    #: True for the paper's own benchmark (one suite of the registry): its paper text and its GPU recipe stand in
    #: the report of a suite that has none of its own
    paper_benchmark: ClassVar[bool] = False
    #: the main job's presets of this suite, `retovla run --preset NAME` (names unique over the registry)
    presets: ClassVar[dict[str, Preset]] = {}
    #: the `retovla` help's lines of this suite: `--suite` spellings (default: the name), `--option KEY=VALUE`
    #: examples, what `--tasks` takes when it is not task names, and what the suite is (one line)
    examples: ClassVar[str] = ""
    option_examples: ClassVar[str] = ""
    tasks_help: ClassVar[str] = ""
    summary: ClassVar[str] = ""

    @classmethod
    def add_cli(cls, sub: argparse._SubParsersAction) -> None:
        """Add the suite's own `retovla` commands to `sub` (`retovla libero check`); the default adds none."""
        return None

    def __init__(self, selection: str = "", options: dict | None = None, tasks: str | None = None):
        self.selection = selection
        self.options = self.Options(**(options or {}))
        self.task_filter = tasks

    def recipe(self) -> tuple[str, dict, str | None]:
        """(spec, options, tasks): what `get_suite` needs to build this suite again (in a worker process)."""
        return self.spec, dataclasses.asdict(self.options), self.task_filter

    @property
    def spec(self) -> str:
        """The one spelling of this suite on every command line: `<name>:<selection>`."""
        return f"{self.name}:{self.selection}" if self.selection else self.name

    @abstractmethod
    def tasks(self) -> list[str]:
        """Task names, as the report's rows and the episode records name them."""

    @abstractmethod
    def build_data(self, root: Path, data: DataBudget) -> dict:
        """Record scripted demonstrations into a new LeRobotDataset at `root`; return the generation
        report (written to `root / GENERATION_FILE` last)."""

    def first_start(self, run: EvalRun) -> int:
        if run.start is not None:
            return run.start
        return self.validation_start if run.split == "validation" else self.eval_start

    def batches(self, run: EvalRun) -> list[Batch]:
        """The evaluation grid, task by task: `run.episodes` episodes per task in batches of `run.batch_size`."""
        if run.shift is not None and run.shift not in self.shifts:
            offered = ", ".join(self.shifts) or "none"
            raise ValueError(f"The {self.name} suite has no shift {run.shift!r}; it offers: {offered}.")
        first, last = self.first_start(run), self.first_start(run) + run.episodes
        size = max(1, run.batch_size)
        return [Batch(t, s, min(size, last - s)) for t in self.tasks() for s in range(first, last, size)]

    @abstractmethod
    def rollouts(self, policy, preprocessor, postprocessor, batch: Batch, run: EvalRun) -> list[dict]:
        """The `batch.count` episodes of one batch (`episode(...)` records, in start order). The policy's
        sampling noise is seeded with `batch.start` first, so the batch does not depend on earlier ones."""

    def seeded_rollouts(self, policy, preprocessor, postprocessor, vec, batch: Batch, run: EvalRun) -> list[dict]:
        """`batch` on the envs `vec` in one LeRobot `eval_policy` call (`suites.rollout.eval_batch`: env j
        from seed `batch.start + j`), saving the task's first `run.videos` episodes under
        `<run.videos_dir or videos>/<task>/start<start>`; `episode` records with the seed and sum_reward."""
        done = eval_batch(policy, preprocessor, postprocessor, vec, batch.start, None, *self.batch_videos(batch, run))
        return [episode(batch.task, e["seed"], e["success"], sum_reward=float(e["sum_reward"])) for e in done]

    def batch_videos(self, batch: Batch, run: EvalRun) -> tuple[int, Path | None]:
        """(videos, folder) of `batch` for LeRobot's `eval_policy`: how many of its episodes are among the task's
        first `run.videos`, saved under `<run.videos_dir or videos>/<task>/start<start>` (None: no videos)."""
        index = batch.start - self.first_start(run)  # this batch's first episode within its task
        videos = min(batch.count, max(0, run.videos - index))
        return videos, None if not videos else Path(run.videos_dir or "videos") / batch.task / f"start{batch.start}"

    @abstractmethod
    def protocol(self, policy, run: EvalRun) -> dict:
        """How the evaluation runs (start ids, horizon, rendering ...), written into every result file."""

    def evaluate(self, policy, preprocessor, postprocessor, run: EvalRun, batches: list[Batch] | None = None) -> dict:
        """Closed-loop episodes of every batch of the grid (or of `batches`), in order:
        {"suite", "tasks", "episodes": [episode(...)], "protocol", "seconds"}."""
        from tqdm import tqdm  # 0.2 s: loaded when an evaluation runs, not with the registry

        started, episodes = time.perf_counter(), []
        batches = self.batches(run) if batches is None else batches
        try:
            for batch in tqdm(batches, desc=run.progress, unit="batch", disable=run.progress is None):
                episodes += self.rollouts(policy, preprocessor, postprocessor, batch, run)
        finally:
            self.close()
        return self.result(episodes, self.protocol(policy, run), time.perf_counter() - started)

    def result(self, episodes: list[dict], protocol: dict, seconds: float) -> dict:
        """An evaluation result file's content (what `evaluate` returns and `merge` rebuilds)."""
        return {"suite": self.spec, "tasks": self.tasks(), "episodes": episodes, "protocol": protocol} | {
            "seconds": seconds
        }

    def close(self) -> None:
        """Release what `rollouts` keeps between batches (open environments)."""
        return None

    @abstractmethod
    def describe(self, data: DataBudget, run: EvalRun) -> tuple[str, str, str]:
        """(report title, what the training data is, how the evaluation runs): the report's setup lines."""

    def expert(self):
        """(policy, preprocessor, postprocessor) of the suite's scripted expert behind LeRobot's policy
        interface, to check the evaluation harness itself; suites without one say so."""
        raise ValueError(f"the {self.name} suite has no scripted expert policy to evaluate.")

    @classmethod
    def gpu_target(cls) -> GpuTarget | None:
        """Where the paper-scale comparison on this suite gets its demonstrations and what it evaluates
        (`retovla recipe --suite NAME` prints it); None (the default): the suite has no such recipe."""
        return None

    def gripper_object_distances(self) -> list[float] | None:
        """The distance from the gripper to the task's object in each env of the batch being evaluated, at the
        current step (the observation the policy is about to act on), from the simulator's privileged state;
        None where the suite cannot say (the default). Read by the analysis's gate trace (`retovla analyze
        --rollouts`), never by the policy."""
        return None

    def extra_tables(self, baseline: list[dict], candidate: list[dict], plot: Path | None = None) -> list[str]:
        """Markdown lines of tables this suite adds to a comparison (evaluation results of each side, any of the
        suite's selections); a figure they link to (by file name) is drawn at `plot` when given."""
        return []

    def data_key(self, data: DataBudget) -> str:
        """The cache key of a dataset: everything that changes what `build_data` records."""
        payload = {"spec": self.spec, "data": dataclasses.asdict(data), "options": dataclasses.asdict(self.options)}
        return f"{self.name}_{spec_key(payload)}"
