"""The paper-format LIBERO tables and the paired-difference interval, on known inputs (no simulator)."""

from __future__ import annotations

import json

import pytest

from retovla.checkpoint_evaluation import load_results
from retovla.compare import outcomes
from retovla.stats import paired_difference_interval
from retovla.suites.base import episode
from retovla.suites.libero.tables import compare_suite, skill_breakdown, tables_markdown


def _results(suite: str, outcomes: dict[int, list[bool]]) -> dict:
    return {
        "suite": suite,
        "episodes": [
            episode(f"{suite}/{t}", i, s, task_id=t) for t, wins in outcomes.items() for i, s in enumerate(wins)
        ],
    }


def test_paired_interval_brackets_the_change_and_uses_the_pairing():
    a = [True] * 30 + [False] * 20
    b = [True] * 35 + [False] * 15  # b succeeds wherever a does, and on 5 more
    low, high = paired_difference_interval(a, b)
    assert low < 0.10 < high and low >= -1 and high <= 1
    assert low > 0  # 5 discordant pairs, all one way: the paired interval excludes 0
    # the same marginal rates without the pairing structure (discordant both ways) give a wider interval
    shuffled_b = [True] * 20 + [False] * 10 + [True] * 15 + [False] * 5
    low2, high2 = paired_difference_interval(a, shuffled_b)
    assert sum(shuffled_b) == sum(b) and (high2 - low2) > (high - low) and low2 < 0
    # swapping the policies mirrors the interval
    back = paired_difference_interval(b, a)
    assert back == pytest.approx((-high, -low))
    # identical policies: change 0, a proper interval around it
    same = paired_difference_interval(a, a)
    assert same[0] < 0 < same[1]
    with pytest.raises(ValueError, match="equal lengths"):
        paired_difference_interval(a, b[:-1])


def test_table_on_a_known_input():
    base = _results("libero_spatial", {0: [True] * 8 + [False] * 2, 1: [True] * 4 + [False] * 6})
    cand = _results("libero_spatial", {0: [True] * 9 + [False], 1: [True] * 7 + [False] * 3})
    cmp = compare_suite(outcomes([base]), outcomes([cand]), "libero_spatial")
    assert cmp["tasks"][0]["base_rate"] == 0.8 and cmp["tasks"][0]["new_rate"] == 0.9
    assert cmp["tasks"][1]["delta"] == pytest.approx(0.3)
    assert cmp["tasks"][1]["mcnemar"] == {"only_first": 0, "only_second": 3, "pvalue": 0.25}
    m = cmp["msr"]
    assert m["base"] == pytest.approx(0.6) and m["new"] == pytest.approx(0.8)
    assert m["base_se"] == pytest.approx(0.2) and m["delta"] == pytest.approx(0.2)  # SE over 2 tasks: |0.8-0.4|/2
    text = tables_markdown([base], [cand], skills={})
    assert "| LIBERO-Spatial | Single spatial relations | 60.0% | 80.0% | +20.0%p" in text
    assert "| 1 | 40.0% [17, 69] | 70.0% [40, 89] | +30.0%p" in text
    assert "| **MSR** | 60.0% ± 20.0" in text


def test_table_pairs_by_init_state_and_rejects_unrelated_files(tmp_path):
    base = _results("libero_spatial", {0: [True, False, True]})
    cand = _results("libero_object", {0: [True, True, True]})
    with pytest.raises(ValueError, match="share no suite"):
        tables_markdown([base], [cand], skills={})
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_results(bad)
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"tasks": {}}))
    with pytest.raises(ValueError, match="no 'episodes' records"):
        load_results(other)
    with pytest.raises(FileNotFoundError, match="retovla evaluate"):
        load_results(tmp_path / "missing.json")


def test_cli_tables_uses_the_one_comparison_and_adds_the_suites_tables(tmp_path, capsys):
    """`retovla tables`: the report's paired table for any suite, plus LIBERO's appendix-format tables."""
    from retovla.cli import main

    base = _results("libero_spatial", {0: [True] * 8 + [False] * 2, 1: [True] * 4 + [False] * 6})
    cand = _results("libero_spatial", {0: [True] * 9 + [False], 1: [True] * 7 + [False] * 3})
    for name, data in (("base", base), ("cand", cand)):
        (tmp_path / f"{name}.json").write_text(json.dumps({**data, "suite": "libero:libero_spatial"}))
    main(["tables", "--baseline", str(tmp_path / "base.json"), "--candidate", str(tmp_path / "cand.json")])
    text = capsys.readouterr().out
    assert "## libero:libero_spatial" in text and "| libero_spatial/1 | 40.0% [16.8%, 68.7%] |" in text
    msr = "| **MSR** (mean ± SE over tasks, as the paper's Tables III-IV; [95% CI] of all episodes) | 60.0% ± 20.0 ["
    assert msr in text and "| 80.0% ± 10.0 [" in text and "Power: the smallest paired difference these 20" in text
    assert "| LIBERO-Spatial | Single spatial relations | 60.0% | 80.0% | +20.0%p" in text  # the suite's own table


def test_tables_record_each_sides_execution_horizon():
    """Table II and the appendix table carry the protocol's n_action_steps; different horizons are flagged."""
    base = _results("libero_spatial", {0: [True, False]}) | {"protocol": {"n_action_steps": 10}}
    cand = _results("libero_spatial", {0: [True, True]}) | {"protocol": {"n_action_steps": 50}}
    text = tables_markdown([base], [cand], skills={})
    assert "| n_action_steps (SmolVLA / RetoVLA) |" in text and "| 10 / 50 |" in text
    assert "**LIBERO-Spatial** (n_action_steps SmolVLA / RetoVLA: 10 / 50;" in text
    assert "different execution horizons on LIBERO-Spatial" in text
    same = tables_markdown([base], [cand | {"protocol": {"n_action_steps": 10}}], skills={})
    assert "| 10 / 10 |" in same and "different execution horizons" not in same
    bare = [_results("libero_spatial", {0: [True]})]
    assert "| not recorded / not recorded |" in tables_markdown(bare, bare, skills={})


def test_skill_breakdown_on_a_known_input(tmp_path):
    """Per category: its evaluated tasks' mean success, the change, the pooled paired interval and McNemar."""
    from retovla.suites.libero.skills import PRECISION, SINGLE, SPATIAL, WORKING_MEMORY

    base = [
        _results("libero_spatial", {0: [True] * 8 + [False] * 2, 1: [True] * 4 + [False] * 6}),
        _results("libero_goal", {0: [True] * 5 + [False] * 5}),
    ]
    cand = [
        _results("libero_spatial", {0: [True] * 9 + [False], 1: [True] * 7 + [False] * 3}),
        _results("libero_goal", {0: [False] * 5 + [True] * 5}),  # same rate, every episode discordant
    ]
    skills = {
        "libero_spatial/0": (SPATIAL,),
        "libero_spatial/1": (SPATIAL, PRECISION),
        "libero_goal/0": (WORKING_MEMORY,),
        "libero_goal/9": (SINGLE,),  # not evaluated: no row
    }
    rows = skill_breakdown(outcomes(base), outcomes(cand), skills)
    assert list(rows) == [WORKING_MEMORY, SPATIAL, PRECISION]
    spatial = rows[SPATIAL]["msr"]
    assert (spatial["tasks"], spatial["n"]) == (2, 20)
    assert spatial["base"] == pytest.approx(0.6) and spatial["new"] == pytest.approx(0.8)
    assert spatial["delta"] == pytest.approx(0.2) and spatial["mcnemar"]["pvalue"] == pytest.approx(0.125)
    pooled_base = [True] * 8 + [False] * 2 + [True] * 4 + [False] * 6
    pooled_cand = [True] * 9 + [False] + [True] * 7 + [False] * 3
    assert spatial["delta_ci"] == pytest.approx(paired_difference_interval(pooled_base, pooled_cand))
    memory = rows[WORKING_MEMORY]["msr"]
    assert memory["delta"] == 0 and memory["mcnemar"]["only_first"] == memory["mcnemar"]["only_second"] == 5
    text = tables_markdown(base, cand, skills=skills, plot=tmp_path / "skills.png")
    assert "| Global & 3D Spatial Reasoning | 2 | 60.0% | 80.0% | +20.0%p [" in text and "| 0.125 | 20 |" in text
    assert "| Local Precision | 1 | 40.0% | 70.0% | +30.0%p [" in text and "| Single pick-and-place |" not in text
    assert "![change in success per skill category](skills.png)" in text
    assert (tmp_path / "skills.png").stat().st_size > 5000


def test_cli_tables_puts_the_four_suites_in_one_table_ii(tmp_path, capsys):
    """Files of two LIBERO suites per side: one Table II with both rows, one skill breakdown over all their tasks."""
    from retovla.cli import main

    for side, wins in (("base", [True, False, False, False]), ("cand", [True, True, False, False])):
        for suite in ("libero_spatial", "libero_goal"):
            data = _results(suite, {0: wins, 1: wins}) | {"suite": f"libero:{suite}"}
            (tmp_path / f"{side}_{suite}.json").write_text(json.dumps(data))
    files = lambda side: [str(tmp_path / f"{side}_{s}.json") for s in ("libero_spatial", "libero_goal")]  # noqa: E731
    main(["tables", "--baseline", *files("base"), "--candidate", *files("cand"), "--out", str(tmp_path / "t.md")])
    text = capsys.readouterr().out
    assert text.count("| Category | Task Characteristics |") == 1
    assert "| LIBERO-Spatial | Single spatial relations | 25.0% | 50.0% |" in text
    assert "| LIBERO-Goal | Goal-directed, global placement | 25.0% | 50.0% |" in text
    assert text.count("**Skill breakdown**") == 1 and (tmp_path / "libero_skills.png").is_file()
    page = (tmp_path / "t.html").read_text()  # the same tables as a page, its figure beside it
    assert "<td>LIBERO-Spatial</td>" in page and 'src="libero_skills.png"' in page
    # the rule on these four tasks: spatial/0 and /1 and goal/0 ("open the middle drawer") locate by place, goal/0
    # opens a drawer, goal/1 ("put the bowl on the stove") is a single pick-and-place
    for row in ("| Global & 3D Spatial Reasoning | 3 |", "| Local Precision | 1 |", "| Single pick-and-place | 1 |"):
        assert row in text, row
    assert "| Working Memory |" not in text
