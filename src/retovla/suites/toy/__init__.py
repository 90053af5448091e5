"""The toy spatial task behind the suite contract: `toy` (one task: move the hand to a target seen only in
the image; `task.py`). No simulator: it runs in seconds, for the quick demo and for tests.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from ..base import GENERATION_FILE, Batch, DataBudget, EvalRun, Suite, episode, names
from .presets import PRESETS
from .task import make_toy_dataset, rollout_success

#: Episode i of an evaluation starts from seed EVAL_SEED_BASE + i (validation: VALIDATION_SEED_BASE + i);
#: training data uses seed 0.
EVAL_SEED_BASE = 10_000
VALIDATION_SEED_BASE = 5_000


@dataclass(frozen=True)
class ToyOptions:
    """frames: steps per episode; cameras: toy camera names (a second camera sees the scene flipped)."""

    frames: int = 12
    cameras: tuple[str, ...] = ("top",)

    def __post_init__(self):
        object.__setattr__(self, "cameras", names(self.cameras))


class ToySuite(Suite):
    name = "toy"
    title = "toy spatial task"
    Options = ToyOptions
    eval_start = EVAL_SEED_BASE
    validation_start = VALIDATION_SEED_BASE
    presets = PRESETS
    option_examples = "frames=12"
    summary = "the toy spatial task (the target seen only in the image)"

    def __init__(self, selection: str = "", options: dict | None = None, tasks: str | None = None):
        if selection or tasks:
            raise ValueError(f"the toy suite has one task and no selection; got {selection or tasks!r}.")
        super().__init__("", options)

    def tasks(self) -> list[str]:
        return ["toy"]

    def build_data(self, root: Path, data: DataBudget) -> dict:
        started = time.perf_counter()
        frames, cameras = self.options.frames, self.options.cameras
        make_toy_dataset(root, data.episodes_per_task, frames, data.image_size, cameras, action_noise=data.action_noise)
        report = {"episodes": data.episodes_per_task, "seconds": time.perf_counter() - started}
        (root / GENERATION_FILE).write_text(json.dumps(report, indent=2))
        return report

    def rollouts(self, policy, preprocessor, postprocessor, batch: Batch, run: EvalRun) -> list[dict]:
        """The batch's episodes one after another (seeds start, start + 1, ...), the action queue reset between."""
        import torch  # torch: loaded when a rollout runs

        def act(obs):
            with torch.no_grad():
                return postprocessor(policy.select_action(preprocessor(obs)))[0].numpy()

        size, episodes = self._image_size(policy), []
        torch.manual_seed(batch.start)  # the flow-matching noise: a rerun gives the same rollouts
        for seed in range(batch.start, batch.start + batch.count):
            policy.reset()
            won = rollout_success(act, 1, self.options.frames, size, self.options.cameras, seed, progress=False)
            episodes.append(episode("toy", seed, won[0]))
        return episodes

    def protocol(self, policy, run: EvalRun) -> dict:
        size = self._image_size(policy)
        return {"seeds": f"{self.first_start(run)} + i", "frames": self.options.frames, "image_size": size}

    @staticmethod
    def _image_size(policy) -> int:
        return int(next(iter(policy.config.image_features.values())).shape[-1])

    def describe(self, data: DataBudget, run: EvalRun) -> tuple[str, str, str]:
        start = self.first_start(run)
        return (
            "SmolVLA vs RetoVLA on the toy spatial task (quick demo)",
            f"{data.episodes_per_task} scripted episodes of {self.options.frames} frames at {data.image_size} px",
            f"{run.episodes} held-out starts (seeds {start} + i, shared by both policies); a smoke-scale run, "
            "not the paper's benchmark",
        )
