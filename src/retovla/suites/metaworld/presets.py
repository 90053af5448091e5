"""The main job's Meta-World presets (`retovla run --preset NAME`; the general `default` and `stats` run the
job's default suite, metaworld:spatial: `retovla.presets`)."""

from __future__ import annotations

from ..base import Preset

PRESETS: dict[str, Preset] = {
    # four Meta-World precision tasks the difficulty map found SmolVLA off the floor on (docs/benchmark.md, "The
    # difficulty map"), with 2.5x the map's demonstrations per task; validation and test run 25 envs at a time
    "precision": Preset(
        "four Meta-World precision tasks where SmolVLA is off the floor: docs/benchmark.md",
        {
            "suite": "metaworld:precision",
            "suite_options": {"episode_length": 200},
            "episodes_per_task": 50,
            "steps": 10000,
            "eval_episodes": 25,
            "val_episodes": 5,
            "eval_batch_size": 25,
        },
    ),
    # the same, 3 training seeds: 300 paired test episodes detect +12%p (Table III's MSR gain) with 80% power at
    # discordance up to psi = 0.55 (tests/test_presets.py checks psi = 0.5)
    "precision-stats": Preset(
        "the same, 3 seeds, 300 paired episodes",
        {
            "suite": "metaworld:precision",
            "suite_options": {"episode_length": 200},
            "seeds": (0, 1, 2),
            "episodes_per_task": 50,
            "steps": 10000,
            "eval_episodes": 25,
            "val_episodes": 5,
            "eval_batch_size": 25,
        },
    ),
    "minimal": Preset(
        "one task, 4 steps: tests",
        {
            "suite": "metaworld:button-press-topdown-v3",
            "suite_options": {"episode_length": 100},
            "episodes_per_task": 1,
            "steps": 4,
            "batch_size": 2,
            "eval_episodes": 2,
            "eval_episode_length": 10,
            "val_episodes": 1,
            "eval_workers": 1,
            "chunk_size": 4,
            "n_action_steps": 4,
        },
    ),
}
