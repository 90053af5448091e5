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
