"""The suite registry: one spelling of a benchmark for every command, `<suite>[:<selection>]`.

    metaworld:spatial            Meta-World's spatial suite (or metaworld:push-v3,reach-v3)
    libero:libero_spatial        a LIBERO suite (with --tasks 0,3 for some of its tasks)
    toy                          the toy spatial task
    sim:pick_place               the paper's simulation tasks (sim: all five)

A new benchmark is one folder here with a `Suite` subclass, and one line in `SUITES`: the commands' help, the
main job's presets, `retovla recipe` and LeRobot's env types ask the registry (`suite_classes`) for the rest.
"""

from __future__ import annotations

import dataclasses
import importlib

from .base import DataBudget, EvalRun, GpuTarget, Preset, Suite, episode

#: name -> "module:class" (imported on use, so that importing the registry loads no simulator)
SUITES: dict[str, str] = {
    "metaworld": "retovla.suites.metaworld:MetaWorldSuite",
    "libero": "retovla.suites.libero:LiberoSuite",
    "toy": "retovla.suites.toy:ToySuite",
    "sim": "retovla.suites.sim:SimSuite",
}


def suite_class(spec: str) -> type[Suite]:
    """The `Suite` subclass of `spec`'s name (`name[:selection]`), imported on use."""
    name = spec.partition(":")[0]
    if name not in SUITES:
        raise ValueError(
            f"Unknown suite {name!r} in {spec!r}: choose one of {', '.join(SUITES)} (e.g. metaworld:spatial)."
        )
    module, cls = SUITES[name].split(":")
    return getattr(importlib.import_module(module), cls)


def suite_classes() -> dict[str, type[Suite]]:
    """{name: `Suite` subclass} of every suite of the registry, in its order (each imported now)."""
    return {name: suite_class(name) for name in SUITES}


def paper_benchmark() -> type[Suite]:
    """The suite that declares itself the paper's benchmark (`Suite.paper_benchmark`): exactly one does."""
    found = [cls for cls in suite_classes().values() if cls.paper_benchmark]
    if len(found) != 1:
        raise ValueError(f"exactly one suite of the registry is the paper's benchmark; found {len(found)}.")
    return found[0]


def suite_presets() -> dict[str, Preset]:
    """Every suite's presets of the main job (`Suite.presets`), by name; a name two suites use is an error."""
    found: dict[str, Preset] = {}
    for name, cls in suite_classes().items():
        twice = sorted(set(found) & set(cls.presets))
        if twice:
            raise ValueError(f"the {name} suite's presets {', '.join(twice)} have names another suite uses.")
        found |= cls.presets
    return found


def get_suite(spec: str, options: dict | None = None, tasks: str | None = None) -> Suite:
    """The suite named by `spec` (`name[:selection]`), with its own `options` and a `tasks` filter."""
    suite_cls, selection = suite_class(spec), spec.partition(":")[2]
    try:
        return suite_cls(selection, options, tasks=tasks)
    except TypeError as err:  # an option the suite does not have
        fields = ", ".join(f.name for f in dataclasses.fields(suite_cls.Options))
        raise ValueError(f"{spec}: {err}; this suite's options are: {fields or 'none'}.") from None


__all__ = [
    "SUITES",
    "DataBudget",
    "EvalRun",
    "GpuTarget",
    "Preset",
    "Suite",
    "episode",
    "get_suite",
    "paper_benchmark",
    "suite_class",
    "suite_classes",
    "suite_presets",
]
