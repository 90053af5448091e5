"""A suite owns everything about itself (issue 36, item 2): its presets, its lines of the `retovla` help, its
commands, its paper text, its GPU recipe and its LeRobot env type all come from its folder through the registry.

The proof: a throwaway suite, one folder written here plus one line in `SUITES`, is found in `retovla --help`,
`retovla run --help` and `run --preset`, `retovla recipe`, its own command, and LeRobot's env types.
"""

from __future__ import annotations

import importlib
import json
import re
import sys
import textwrap
from pathlib import Path

import pytest

from retovla import cli, presets, suites
from retovla.experiment import preset
from retovla.suites import SUITES, paper_benchmark, suite_classes
from retovla.suites.lerobot_envs import register_env_types

ROOT = Path(__file__).resolve().parents[1]
#: `experiment.PRESETS` as it was before the presets moved into the suites' folders (main at afe04fa), each
#: tuple and list tagged (`_tagged`): a preset's settings key its results folders, so none may change.
BEFORE = ROOT / "tests" / "data" / "presets_before_issue36.json"


def _tagged(value):
    """`value` as JSON that keeps a tuple apart from a list (ExperimentSettings' fields are tuples)."""
    if isinstance(value, tuple | list):
        return {type(value).__name__: [_tagged(v) for v in value]}
    if isinstance(value, dict):
        return {k: _tagged(v) for k, v in value.items()}
    return value


def test_the_presets_are_those_of_before_they_moved():
    now = {name: _tagged(p.settings) for name, p in presets.presets().items()}
    assert now == json.loads(BEFORE.read_text())


def test_the_tag_tells_a_tuple_from_a_list():
    assert _tagged({"seeds": (0, 1)}) != _tagged({"seeds": [0, 1]})


def test_each_suite_preset_lives_in_its_suite_and_runs_it():
    for name, cls in suite_classes().items():
        for key, p in cls.presets.items():
            assert p.settings["suite"].partition(":")[0] == name, key
    assert set(presets.GENERAL) == {"default", "stats"}
    assert all("suite" not in p.settings for p in presets.GENERAL.values())


def test_a_preset_name_used_twice_is_an_error(monkeypatch):
    monkeypatch.setattr(suites.suite_class("toy"), "presets", {"minimal": suites.Preset("again", {"suite": "toy"})})
    with pytest.raises(ValueError, match="minimal"):
        presets.presets()


def test_the_paper_text_is_the_paper_benchmarks():
    """LIBERO, the paper's benchmark, carries the paper's text; a suite of the paper's own experiment (sim) its
    own; the others none (the report then quotes the paper's benchmark's)."""
    assert paper_benchmark() is suites.suite_class("libero")
    assert suites.Suite.paper_data is None and suites.Suite.paper_evaluation is None
    assert "LIBERO" in paper_benchmark().paper_data
    assert suites.suite_class("sim").paper_data and suites.suite_class("metaworld").paper_data is None


def test_the_env_plugins_words_name_every_env_type_of_the_registry():
    """The env plugin's docstring and its distribution's description say which types importing it registers."""
    types = {
        f"retovla_{n}" for n, t in SUITES.items() if importlib.util.find_spec(f"{t.partition(':')[0]}.lerobot_env")
    }
    plugin = ROOT / "packages" / "lerobot_env_retovla"
    doc = (plugin / "src" / "lerobot_env_retovla" / "__init__.py").read_text().splitlines()[0]
    assert set(re.findall(r"\bretovla_\w+", doc)) == types
    assert set(re.findall(r"\bretovla_\w+", (plugin / "pyproject.toml").read_text())) == types


# ------------------------------------------------------------------------------------ a throwaway suite
SUITE_PACKAGE = '''
"""A throwaway suite: one folder, written by tests/test_suite_registry.py."""

from dataclasses import dataclass

from retovla.suites.base import GpuTarget, Preset, Suite


@dataclass(frozen=True)
class ThrowawayOptions:
    colour: str = "red"


class ThrowawaySuite(Suite):
    name = "throwaway"
    title = "throwaway tasks"
    Options = ThrowawayOptions
    presets = {"throwaway-minimal": Preset("the throwaway suite in seconds", {"suite": "throwaway", "steps": 3})}
    examples = "throwaway:one (or throwaway: both)"
    option_examples = "colour=blue"
    tasks_help = "letters such as a,b"
    summary = "a suite a test wrote"

    def tasks(self):
        return ["one"]

    def build_data(self, root, data):
        raise NotImplementedError

    def rollouts(self, policy, preprocessor, postprocessor, batch, run):
        return []

    def protocol(self, policy, run):
        return {}

    def describe(self, data, run):
        return "throwaway", "no data", "no evaluation"

    @classmethod
    def gpu_target(cls):
        return GpuTarget(suite=cls.name, dataset=("--dataset.repo_id=local/throwaway",), episodes=3, docs="docs/t.md")

    @classmethod
    def add_cli(cls, sub):
        sub.add_parser("throwaway", help="the throwaway suite's own command").set_defaults(
            func=lambda args: print("thrown away")
        )
'''
LEROBOT_ENV = """
from dataclasses import dataclass

from lerobot.envs.configs import EnvConfig


@EnvConfig.register_subclass("retovla_throwaway")
@dataclass
class ThrowawayEnvConfig(EnvConfig):
    task: str | None = "one"
"""


@pytest.fixture
def throwaway(tmp_path, monkeypatch):
    """The throwaway suite's folder on sys.path and its line in `SUITES`; the registry, the modules and
    LeRobot's env types as they were afterwards."""
    folder = tmp_path / "throwaway_suite"
    folder.mkdir()
    (folder / "__init__.py").write_text(textwrap.dedent(SUITE_PACKAGE))
    (folder / "lerobot_env.py").write_text(textwrap.dedent(LEROBOT_ENV))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(SUITES, "throwaway", "throwaway_suite:ThrowawaySuite")  # the one registry line
    from lerobot.envs.configs import EnvConfig  # heavy: LeRobot (the env types' registry)

    yield
    EnvConfig.get_known_choices().pop("retovla_throwaway", None)
    for name in [m for m in sys.modules if m == "throwaway_suite" or m.startswith("throwaway_suite.")]:
        del sys.modules[name]


def _help(capsys, *argv: str) -> str:
    with pytest.raises(SystemExit):
        cli.main([*argv, "--help"])
    return capsys.readouterr().out


def test_a_throwaway_suite_is_everywhere_from_one_folder_and_one_line(throwaway, capsys):
    top = _help(capsys)
    assert re.search(r"throwaway\s+a suite a test wrote", top) and "the throwaway suite's own command" in top
    run = " ".join(_help(capsys, "run").split())
    assert "throwaway:one (or throwaway: both)" in run and "throwaway: letters such as a,b" in run
    assert "throwaway colour=blue" in run and "throwaway-minimal (the throwaway suite in seconds)" in run
    s = preset("throwaway-minimal")
    assert (s.suite, s.steps) == ("throwaway", 3) and s.make_suite().tasks() == ["one"]
    assert "throwaway (a suite a test wrote)" in " ".join(_help(capsys, "recipe").split())
    cli.main(["recipe", "--suite", "throwaway"])
    assert "local/throwaway" in capsys.readouterr().out
    cli.main(["throwaway"])
    assert capsys.readouterr().out == "thrown away\n"
    assert "retovla_throwaway" in register_env_types()


def test_the_throwaway_suite_is_gone_afterwards():
    assert "throwaway" not in SUITES and "throwaway-minimal" not in presets.presets()
    assert "retovla_throwaway" not in register_env_types()
