"""The main job's presets of the paper's five simulation tasks (`retovla run --preset NAME`)."""

from __future__ import annotations

from ..base import Preset

PRESETS: dict[str, Preset] = {
    # the paper's five simulation tasks (suites/sim, Table I cameras): 77 min on the 2-core AMD machine, where
    # both policies solve none of its 40 episodes (docs/results/sim_preset): a check of the pipeline
    "sim": Preset(
        "the paper's five simulation tasks, about 80 min here",
        {
            "suite": "sim",
            "episodes_per_task": 10,
            "action_noise": 0.1,
            "steps": 3000,
            "eval_episodes": 8,
            "val_episodes": 0,
        },
    ),
    # the meaningful run on the same five tasks: 450 paired test episodes (5 tasks x 30 x 3 training seeds)
    # detect +12%p (Table III's MSR gain) at discordance up to psi = 0.5 (docs/benchmark.md, "Power"); 5-8.5 h on 2
    # CPU cores, most of it simulation (computed: docs/performance.md, "Training throughput")
    "sim-stats": Preset(
        "the same, 3 seeds, 450 paired episodes: a GPU run",
        {
            "suite": "sim",
            "seeds": (0, 1, 2),
            "episodes_per_task": 50,
            "action_noise": 0.1,
            "steps": 10000,
            "eval_episodes": 30,
            "val_episodes": 5,
        },
    ),
}
