"""The main job's presets, `retovla run --preset NAME`: the general ones here, each suite's in its folder.

`default` and `stats` are budgets of the job's default suite (`ExperimentSettings.suite`, metaworld:spatial)
and name no suite; every other preset is a suite's (`Suite.presets`, e.g. `suites/metaworld/presets.py`),
found through the registry. A preset's settings key its results folders, so they never change under a name.
"""

from __future__ import annotations

from .suites import Preset, suite_presets

#: "default" takes about 10 minutes on 2 CPU cores (9.1 min, docs/performance.md); "stats" is the statistically
#: meaningful run (3 training seeds, 50 held-out episodes per task).
GENERAL: dict[str, Preset] = {
    "default": Preset("metaworld:spatial, about 10 min on 2 CPU cores", {}),
    "stats": Preset(
        "3 seeds, 50 held-out episodes per task",
        {"seeds": (0, 1, 2), "eval_episodes": 50, "episodes_per_task": 20, "steps": 4000, "val_episodes": 10},
    ),
}


def presets() -> dict[str, Preset]:
    """Every preset: the general ones, then each suite's (the registry's order); a name used twice is an error."""
    suites = suite_presets()
    twice = sorted(set(GENERAL) & set(suites))
    if twice:
        raise ValueError(f"suite presets {', '.join(twice)} have the names of general presets.")
    return GENERAL | suites


def preset_settings(name: str) -> dict:
    """The settings of the preset `name` (`ExperimentSettings` fields), a clear error for an unknown one."""
    known = presets()
    if name not in known:
        raise ValueError(f"Unknown preset {name!r}; choose one of {sorted(known)}.")
    return known[name].settings


def presets_help() -> str:
    """`retovla run --preset`'s help: each preset's name and what it is."""
    return ", ".join(f"{name} ({p.help})" for name, p in presets().items())
