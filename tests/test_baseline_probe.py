"""benchmarks/baseline_probe.py on the minimal preset: K=0 trained once by the main job's phases, evaluated at
each asked execution horizon, and reused on a second call."""

import importlib.util
import json
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def test_probe_trains_the_baseline_once_and_evaluates_each_horizon(tmp_path):
    spec = importlib.util.spec_from_file_location("baseline_probe", BENCH / "baseline_probe.py")
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    argv = ["--suite", "metaworld:button-press-topdown-v3", "--preset", "minimal", "--eval-episodes", "3"]
    args = probe.parse_args([*argv, "--horizons", "4,2", "--out", str(tmp_path)])
    rows = probe.probe(args)
    assert [r["n_action_steps"] for r in rows] == [4, 2]
    assert all(r["per_task"]["button-press-topdown-v3"].endswith("/3") for r in rows)
    assert rows[0]["last_loss"] is not None and rows[0]["last_loss"] > 0
    assert sorted(p.name for p in (tmp_path / "train" / "seed0").iterdir()) == ["k0"]  # the baseline alone
    for horizon in (4, 2):  # each horizon's evaluation loaded the checkpoint at that horizon
        spec = json.loads((tmp_path / "eval" / f"k0_horizon{horizon}.json").read_text())["spec"]
        assert spec["n_action_steps"] == horizon and spec["split"] == "test"
    done = tmp_path / "train" / "seed0" / "k0" / "done.json"
    before = done.stat().st_mtime_ns
    assert probe.probe(args) == rows and done.stat().st_mtime_ns == before  # finished phases are reused


def test_probe_on_validation_starts_with_an_earlier_checkpoint_makes_the_map(tmp_path):
    spec = importlib.util.spec_from_file_location("baseline_probe", BENCH / "baseline_probe.py")
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    argv = ["--suite", "metaworld:button-press-topdown-v3", "--preset", "minimal", "--eval-episodes", "2"]
    argv += ["--split", "validation", "--earlier-episodes", "1", "--eval-workers", "1", "--horizons", "4,2"]
    rows = probe.probe(probe.parse_args([*argv, "--out", str(tmp_path / "p")]))
    assert [(r["step"], r["n_action_steps"]) for r in rows] == [(4, 4), (4, 2), (2, 4), (2, 2)]
    assert {r["split"] for r in rows} == {"validation"}
    assert [r["per_task"]["button-press-topdown-v3"][-2:] for r in rows] == ["/2", "/2", "/1", "/1"]
    for step, episodes in ((4, 2), (2, 1)):  # the main job's validation names, its starts
        results = json.loads((tmp_path / "p" / "eval" / f"k0_validation_step{step}.json").read_text())
        assert results["spec"]["split"] == "validation" and results["spec"]["episodes"] == episodes
        assert min(e["start"] for e in results["episodes"]) == 500_000
    record = tmp_path / "map.jsonl"
    text = probe.table([str(tmp_path / "p")], str(record))
    (row,) = [json.loads(line) for line in record.read_text().splitlines()]
    assert row["task"] == "button-press-topdown-v3" and row["episodes"] == 2 and row["steps"] == 4
    assert row["earlier"] == {"2": rows[2]["per_task"]["button-press-topdown-v3"]}
    assert row["other_horizons"] == {"2": rows[1]["per_task"]["button-press-topdown-v3"]}
    low, high = row["wilson95"]
    assert 0 <= low <= row["successes"] / 2 <= high <= 1
    assert f"| p | button-press-topdown-v3 | 1 | 4 | 64 | 4 | {row['successes']}/2 " in text
    assert f"| {rows[1]['per_task']['button-press-topdown-v3']} at 2 | " in text
