"""The main job's toy preset (`retovla run --preset demo`, `retovla demo`)."""

from __future__ import annotations

from ..base import Preset

PRESETS: dict[str, Preset] = {
    # the toy spatial task (target seen only in the image): SmolVLA vs RetoVLA in minutes
    "demo": Preset(
        "the toy task, minutes",
        {
            "suite": "toy",
            "episodes_per_task": 40,
            "action_noise": 0.05,
            "eval_episodes": 40,
            "val_episodes": 10,
            "chunk_size": 4,
            "n_action_steps": 4,
            "policy_extra": {"num_steps": 10},
        },
    ),
}
