"""The main job's LIBERO presets (`retovla run --preset NAME`)."""

from __future__ import annotations

from ..base import Preset

PRESETS: dict[str, Preset] = {
    # one LIBERO-Spatial task, the budget where SmolVLA learns on 2 CPU cores in about 2 h (docs/libero.md, "The
    # `libero` preset: a CPU budget where SmolVLA learns"): 50 scripted demos at 64 px, 4000 steps; test on init
    # states 0-19
    "libero": Preset(
        "libero:libero_spatial, see README for its time",
        {
            "suite": "libero:libero_spatial",
            "tasks": "0",
            "episodes_per_task": 50,
            "action_noise": 0.0,
            "steps": 4000,
            "eval_episodes": 20,
            "eval_episode_length": 280,
            "val_episodes": 5,
        },
    ),
    "libero-stats": Preset(
        "LIBERO-Spatial's ten tasks, 3 seeds, 50 held-out episodes per task",
        {
            "suite": "libero:libero_spatial",
            "episodes_per_task": 20,
            "action_noise": 0.0,
            "steps": 6000,
            "eval_episodes": 50,
            "eval_episode_length": 280,
            "seeds": (0, 1, 2),
        },
    ),
    "libero-minimal": Preset(
        "one task, 2 steps: tests",
        {
            "suite": "libero:libero_spatial",
            "tasks": "0",
            "episodes_per_task": 1,
            "action_noise": 0.0,
            "steps": 2,
            "batch_size": 2,
            "eval_episodes": 1,
            "eval_episode_length": 5,
            "val_episodes": 1,
            "eval_workers": 1,
            "chunk_size": 4,
            "n_action_steps": 4,
        },
    ),
}
