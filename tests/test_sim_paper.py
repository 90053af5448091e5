"""The paper's Table III beside a sim run's own rates (the sim suite's extra table in the main job's report)."""

import pytest

from retovla.suites.sim.paper import PAPER_TABLE_III, paper_beside_ours, paper_msr


def _results(task: str, successes: list[bool]) -> list[dict]:
    return [{"episodes": [{"task": task, "start": i, "success": s} for i, s in enumerate(successes)]}]


def test_table_iii_reproduces_the_papers_msr_and_its_standard_error():
    base, base_se, new, new_se = paper_msr(list(PAPER_TABLE_III))
    assert (round(100 * base, 1), round(100 * new, 1)) == (62.8, 74.8)
    # the paper's ± (SE over 5 tasks): 11.57 rounds to its printed 11.56 within a hundredth, 8.80 is exact
    assert 100 * base_se == pytest.approx(11.56, abs=0.015) and 100 * new_se == pytest.approx(8.8, abs=1e-9)


def test_rows_hold_both_the_papers_and_this_runs_rates_for_the_tasks_run():
    base = _results("jenga", [False, False, True, False])
    cand = _results("jenga", [True, False, True, True])
    lines = paper_beside_ours(base, cand)
    rows = [line for line in lines if line.startswith("| Pull and Place")]
    assert len(rows) == 1
    cells = [c.strip() for c in rows[0].split("|")[1:-1]]
    assert cells[1:5] == ["66.0%", "82.0%", "+16.0%p", "25.0%"]
    assert cells[5] == "75.0%" and cells[6].startswith("+50.0%p [")
    assert not any(line.startswith("| Pick and Place") for line in lines)  # a task not run is not shown
    msr = next(line for line in lines if line.startswith("| **MSR**"))
    assert "66.0% ± n/a" in msr  # one task: no SE over tasks


@pytest.mark.parametrize("other", ["metaworld/button-press", "libero_spatial/0"])
def test_a_run_with_no_sim_task_adds_nothing(other):
    assert paper_beside_ours(_results(other, [True]), _results(other, [False])) == []


def test_pick_and_place_row_says_the_paper_prints_6_for_its_8():
    """Table III prints +6.0%p for Pick and Place (88% -> 96%); the table computes +8.0 and says so, only there."""
    lines = paper_beside_ours(_results("pick_place", [True, False]), _results("pick_place", [True, True]))
    row = next(line for line in lines if line.startswith("| Pick and Place"))
    assert [c.strip() for c in row.split("|")[1:-1]][1:4] == ["88.0%", "96.0%", "+8.0%p"]
    assert any("Table III prints +6.0%p for Pick and Place" in line for line in lines)
    jenga = paper_beside_ours(_results("jenga", [True]), _results("jenga", [False]))
    assert not any("prints +6.0%p" in line for line in jenga)
