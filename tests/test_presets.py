"""The named budgets: each builds (suite, tasks, arms) before anything runs, and each `*-stats` preset has the
paired episodes to detect the paper's simulation effect (+12%p, Table III) with 80% power at discordance up to
psi = 0.5 (not at any: psi = 1 needs 543 pairs; Table III's per-task rates allow psi up to 0.54, docs/benchmark.md)."""

import pytest

from retovla.experiment import preset
from retovla.presets import presets
from retovla.report import PAPER_SIM_GAIN
from retovla.stats import mcnemar_minimum_detectable_difference


def paired_episodes(name: str) -> int:
    s = preset(name)
    return len(s.make_suite().tasks()) * s.eval_episodes * len(s.seeds)


@pytest.mark.parametrize("name", sorted(presets()))
def test_every_preset_builds_its_suite_and_arms(name):
    s = preset(name)
    assert s.make_suite().tasks() and s.arms()


@pytest.mark.parametrize("name", [n for n in presets() if n.endswith("stats")])
def test_stats_presets_detect_the_papers_simulation_gain_up_to_half_discordance(name):
    n = paired_episodes(name)
    assert mcnemar_minimum_detectable_difference(n, 0.5) <= PAPER_SIM_GAIN, (name, n)
    assert len(preset(name).seeds) >= 3 and preset(name).val_episodes > 0  # seed spread, checkpoint choice


def test_the_sim_presets_pair_what_docs_benchmark_says():
    assert paired_episodes("sim") == 40 and paired_episodes("sim-stats") == 450
