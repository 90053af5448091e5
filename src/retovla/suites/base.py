"""The suite contract: what every benchmark answers, so nothing outside `suites/` asks which one runs.

A suite is a named set of tasks with scripted demonstrations and a closed-loop evaluation:

  Suite.tasks()                               the task names the report's rows use
  Suite.build_data(root, data)                scripted-expert demos -> a LeRobotDataset at `root`
  Suite.evaluate(policy, pre, post, run)      closed-loop episodes -> {"episodes": [Episode], "protocol": {...}}
  Suite.describe(data, run)                   what the report says about the benchmark (title, data, evaluation)
  Suite.extra_tables(baseline, candidate)     tables a suite adds (LIBERO: the paper's appendix format)

Every episode record has one shape (`episode`): task, start (the env seed or init state it started
from; the pair (task, start) identifies an episode across policies, so comparisons pair on it),
success, and anything suite-specific under `extra`. Settings of one suite live in its own `Options`
dataclass (`Suite.options`); the general budget lives in `DataBudget` and `EvalRun`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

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
    """One evaluation: episodes per task, the first start id (env seed or init state; None: the suite's
    held-out range), the step limit and image size (None: the suite's own / the checkpoint's), envs
    stepped together, videos per task (where the suite records them) and a progress-bar label."""

    episodes: int = 10
    start: int | None = None
    episode_length: int | None = None
    image_size: int | None = None
    batch_size: int = 1
    videos: int = 0
    videos_dir: str | None = None
    progress: str | None = None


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


class Suite(ABC):
    """A benchmark behind the contract. `name` is the registry key; `selection` picks its tasks (for
    example a Meta-World suite name, or a LIBERO suite); `options` holds the suite's own settings."""

    name: str = ""
    title: str = ""
    Options: type = dataclasses.make_dataclass("Options", [])

    def __init__(self, selection: str = "", options: dict | None = None):
        self.selection = selection
        self.options = self.Options(**(options or {}))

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

    @abstractmethod
    def evaluate(self, policy, preprocessor, postprocessor, run: EvalRun) -> dict:
        """Closed-loop episodes of every task: {"episodes": [episode(...)], "protocol": {...}, "seconds": s}."""

    @abstractmethod
    def describe(self, data: DataBudget, run: EvalRun) -> tuple[str, str, str]:
        """(report title, what the training data is, how the evaluation runs): the report's setup lines."""

    def expert(self):
        """(policy, preprocessor, postprocessor) of the suite's scripted expert behind LeRobot's policy
        interface, to check the evaluation harness itself; suites without one say so."""
        raise ValueError(f"the {self.name} suite has no scripted expert policy to evaluate.")

    def extra_tables(self, baseline: list[dict], candidate: list[dict]) -> list[str]:
        """Markdown lines of tables this suite adds to a comparison (evaluation results of each side)."""
        return []

    def data_key(self, data: DataBudget) -> str:
        """The cache key of a dataset: everything that changes what `build_data` records."""
        payload = {"spec": self.spec, "data": dataclasses.asdict(data), "options": dataclasses.asdict(self.options)}
        return f"{self.name}_{spec_key(payload)}"
