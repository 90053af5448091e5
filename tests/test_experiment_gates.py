"""`retovla run --gates` (issue 20 part 3): the arms (K, gate mode), their names, resume, the report, the CLI.

Mostly without training: lerobot-train is replaced by a fake that writes what a run leaves behind, and the
report is built from made-up episodes. One tiny end-to-end run trains two arms (K=0 and K=2 with the query gate).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from retovla import experiment
from retovla.arms import Arm, parse_arm, parse_gates, plan_arms
from retovla.checkpoints import checkpoint_gates
from retovla.experiment import policy_fields, preset, run_experiment, train
from retovla.report import plot_curves, write_report

GATES = ("scalar", "logit", "query")


# ------------------------------------------------------------------------------------- planning, names
def test_each_k_is_trained_once_per_gate_and_k0_once():
    arms = plan_arms((0, 2, 4), GATES)
    assert [a.name for a in arms] == ["k0", "k2", "k2_logit", "k2_query", "k4", "k4_logit", "k4_query"]
    assert [a.name for a in plan_arms((0, 2), ("logit",))] == ["k0", "k2_logit"]
    assert [a.name for a in plan_arms((0, 2, 4), None)] == ["k0", "k2", "k4"]  # no --gates: the names of before


def test_arm_names_keys_and_labels_round_trip():
    for arm in plan_arms((0, 2, 16), GATES):
        assert parse_arm(arm.name) == arm
    assert (Arm(2).key, Arm(2, "logit").key, Arm(0).key) == ("2", "2_logit", "0")
    assert Arm(2, "query").label == "RetoVLA (K=2, query gate)" and Arm(2).label == "RetoVLA (K=2)"
    assert Arm(0).label == "SmolVLA"
    for bad, message in (("k2_scalar", "named k2, without"), ("2_logit", "not an arm's name"), ("k2_x", "unknown")):
        with pytest.raises(ValueError, match=message):
            parse_arm(bad)
    with pytest.raises(ValueError, match="K=0 has no registers"):
        Arm(0, "logit")


def test_parse_gates_rejects_empty_unknown_and_repeated_modes():
    assert parse_gates(" scalar, logit ,query") == GATES
    for bad, message in (
        ("", "an empty mode"),
        ("scalar,,logit", "an empty mode"),
        ("logit,", "an empty mode"),
        ("scalar,flamingo", "unknown gate mode 'flamingo'; choose from scalar, logit, query"),
        ("logit,logit", "'logit' listed twice"),
    ):
        with pytest.raises(ValueError, match=message):
            parse_gates(bad)
    with pytest.raises(ValueError, match="unknown gate mode 'tanh'"):
        preset("minimal", gates=("scalar", "tanh"))  # the Python API checks too, before anything runs


def test_register_gate_in_policy_extra_with_gates_is_an_error():
    with pytest.raises(ValueError, match=r"register_gate is set twice.*Drop register_gate from policy_extra"):
        preset("minimal", gates=("scalar", "logit"), policy_extra={"register_gate": "query"})
    s = preset("minimal", policy_extra={"register_gate": "query"})  # without gates: the passthrough of before
    assert [a.name for a in s.arms()] == ["k0", "k2"]


def test_cli_gates_errors_and_help(capsys):
    from retovla.cli import main

    for value, message in (("bogus", "unknown gate mode 'bogus'"), ("", "an empty mode")):
        with pytest.raises(SystemExit):
            main(["run", "--preset", "minimal", "--gates", value])
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--gates MODE[,MODE...]" in text and "k2_logit" in text and "K=0" in text


# ------------------------------------------------------------------------------ commands, folders, resume
@pytest.fixture
def fake_train(monkeypatch):
    """lerobot-train replaced: each call records its command and writes a `last` checkpoint at step 4."""
    calls = []

    def run(command, log_file, progress, env=None):
        calls.append(command)
        last = Path(log_file).parent / "lerobot" / "checkpoints" / "last"  # the log is <run>/train*.log
        (last / "pretrained_model").mkdir(parents=True, exist_ok=True)
        (last / "pretrained_model" / "train_config.json").write_text("{}")
        (last / "training_state").mkdir(exist_ok=True)
        (last / "training_state" / "training_step.json").write_text(json.dumps({"step": 4}))
        Path(log_file).write_text("")

    monkeypatch.setattr(experiment, "run_lerobot_train", run)
    return calls


def test_scalar_arm_keeps_the_command_of_a_run_without_gates(tmp_path):
    plain, gated = preset("minimal"), preset("minimal", gates=GATES)
    vlm = tmp_path / "vlm"
    assert policy_fields(gated, vlm, 2, "scalar") == policy_fields(plain, vlm, 2)
    assert "register_gate" not in policy_fields(plain, vlm, 2)
    assert policy_fields(gated, vlm, 2, "logit") == {**policy_fields(plain, vlm, 2), "register_gate": "logit"}


def test_arm_folders_reuse_and_resume(tmp_path, fake_train):
    s_plain, s_gates = preset("minimal"), preset("minimal", gates=GATES)
    suite, data, vlm = s_plain.make_suite(), tmp_path / "data", tmp_path / "vlm"
    first = train(s_plain, suite, data, vlm, 0, 2, tmp_path)  # a run without --gates
    last = Path("lerobot", "checkpoints", "last", "pretrained_model")
    assert len(fake_train) == 1 and Path(first["checkpoint"]) == tmp_path / "train" / "seed0" / "k2" / last
    # the same out with --gates: its scalar arm is that finished run, the logit arm a new folder
    assert train(s_gates, suite, data, vlm, 0, 2, tmp_path, gate="scalar") == first and len(fake_train) == 1
    logit = train(s_gates, suite, data, vlm, 0, 2, tmp_path, gate="logit")
    assert len(fake_train) == 2 and "--policy.register_gate=logit" in fake_train[-1]
    folder = tmp_path / "train" / "seed0" / "k2_logit"
    assert Path(logit["checkpoint"]) == folder / last
    assert sorted(p.name for p in (tmp_path / "train" / "seed0").iterdir()) == ["k2", "k2_logit"]
    # killed after its last checkpoint: the logit arm resumes from its own checkpoint, with its own command
    (folder / "done.json").unlink()
    resumed = train(s_gates, suite, data, vlm, 0, 2, tmp_path, gate="logit")
    config = folder / last / "train_config.json"
    assert fake_train[-1][-2:] == [f"--config_path={config}", "--resume=true"]
    assert resumed["command"] == logit["command"] and any(log.endswith("train.resume4.log") for log in resumed["logs"])


# ------------------------------------------------------------------------------------------ the report
def _log(path: Path, gate: bool) -> str:
    """A lerobot-train log of 4 steps; with the gate's value where the arm has registers."""
    lines = [f"INFO step:{i} smpl:{i} loss:{1 / (i + 1):.3f}" for i in range(4)]
    if gate:
        lines = [f"{line} register_gate:{0.5 + 0.01 * i:.3f}" for i, line in enumerate(lines)]
    path.write_text("\n".join(lines) + "\n")
    return str(path)


#: success probability per arm in the made-up episodes: the logit arm always succeeds, the scalar one never
RATES = {"k0": 0.5, "k2": 0.0, "k2_logit": 1.0, "k2_query": 0.5}


@pytest.fixture(scope="module")
def gates_report(tmp_path_factory):
    """write_report on made-up runs: two seeds, two tasks, K=0 and K=2 under three gate modes, with validation."""
    out = tmp_path_factory.mktemp("gates_report")
    s = preset("minimal", suite="metaworld:spatial-mini", registers=(0, 2), gates=GATES, seeds=(0, 1))
    suite, rng, runs = s.make_suite(), np.random.default_rng(0), []
    for seed in s.seeds:
        for arm in s.arms():
            episodes = [
                {"task": t, "start": 1_000_000 + i, "success": bool(rng.random() < RATES[arm.name])}
                for t in suite.tasks()
                for i in range(10)
            ]
            result = {"episodes": episodes, "seconds": 1.0}
            record = {
                "seconds": 60.0,
                "log_freq": 1,
                "logs": [_log(out / f"log_s{seed}_{arm.name}.txt", bool(arm.k))],
                "command": ["-m", "lerobot.scripts.lerobot_train", f"--policy.num_register_tokens={arm.k}"],
                "checkpoint": str(out / "no/checkpoints/last/pretrained_model"),
            }
            validation = {1: {**result, "episodes": episodes[:2]}, 2: {**result, "episodes": episodes[2:4]}}
            runs.append(
                {"seed": seed, "k": arm.k, "gate": arm.gate, "train": record, "eval": result}
                | {"validation": validation, "best": {"step": 2, "last_step": 2, "eval": result}}
            )
    (out / "data").mkdir()
    report = write_report(s, suite, runs, out / "report", 60.0, "retovla run --gates scalar,logit,query", out / "data")
    return report, runs


def test_report_compares_every_arm_with_k0(gates_report):
    report, _ = gates_report
    text, folder = report.read_text(), report.parent
    for label in ("RetoVLA (K=2)", "RetoVLA (K=2, logit gate)", "RetoVLA (K=2, query gate)"):
        assert f"## Success rates: SmolVLA vs {label}\n" in text, label
        assert f"| Task | SmolVLA (SR) [95% CI] | {label} (SR) [95% CI] |" in text, label
        assert f"### Best on validation: SmolVLA vs {label}, test starts" in text, label
        # every best checkpoint is the last here: its comparison is said to be the one above, not printed twice
        assert text.count(f"| Task | SmolVLA (SR) [95% CI] | {label} (SR) [95% CI] |") == 1, label
        assert f"| {label} | 0 |" in text, label  # the validation table, per arm and seed
    assert text.count("Both policies' best checkpoint is their last: the comparison is the one above.") == 3
    assert "Gate modes compared (`--gates`, docs/gates.md): scalar (the paper's), logit, query." in text
    for png in ("success_k2.png", "success_k2_logit.png", "success_k2_query.png", "ablation.png", "gate.png"):
        assert (folder / png).stat().st_size > 5000, png
    summary = json.loads((folder / "summary.json").read_text())
    assert set(summary["comparisons"]) == set(summary["comparisons_best_on_validation"]) == {"2", "2_logit", "2_query"}
    # each arm's own episodes: the scalar arm never succeeds, the logit arm always, both against the same K=0
    overall = {key: cmp["rows"]["overall"] for key, cmp in summary["comparisons"].items()}
    assert (overall["2"]["new_rate"], overall["2_logit"]["new_rate"]) == (0.0, 1.0)
    assert overall["2"]["base_rate"] == overall["2_logit"]["base_rate"] == overall["2_query"]["base_rate"]
    assert overall["2"]["n"] == 2 * 2 * 10  # paired over 2 seeds x 2 tasks x 10 starts


def test_report_ablation_has_a_gate_column(gates_report):
    text = gates_report[0].read_text()
    assert "## Register-count and gate-mode ablation" in text and "## Register-count ablation\n" not in text
    assert "| Model | # Register Tokens | Gate | MSR | 95% CI (all episodes) | Δ vs K=0 | McNemar p |" in text
    assert "| SmolVLA (baseline) | 0 | none |" in text
    for gate in GATES:
        assert f"| RetoVLA | 2 | {gate} |" in text, gate
    assert "| RetoVLA | 2 | logit | 100.0% |" in text and "| RetoVLA | 2 | scalar | 0.0% |" in text


def test_gate_plot_shows_every_arm_with_a_gate(gates_report, tmp_path):
    report, runs = gates_report
    drawn = plot_curves(runs, tmp_path / "gate.png", "register_gate", "sigmoid(g)", "gate")
    assert sorted(drawn) == sorted(f"{Arm(2, g).label}, seed {s}" for g in GATES for s in (0, 1))
    text = report.read_text()
    assert "- RetoVLA (K=2, query gate), seed 1: " in text and "mean over layers of sigmoid(b_l)" in text


def test_checkpoint_gates_reads_the_scalar_and_the_query_gate(tmp_path):
    import torch
    from safetensors.torch import save_file

    def checkpoint(name: str, tensors: dict) -> dict:
        folder = tmp_path / name / "checkpoints"
        (folder / "000004" / "pretrained_model").mkdir(parents=True)
        save_file(tensors, str(folder / "000004" / "pretrained_model" / "model.safetensors"))
        return {"checkpoint": str(folder / "last" / "pretrained_model")}

    g = "model.register_injection.gate"
    scalar = checkpoint("scalar", {f"{g}.logit": torch.tensor(1.0)})
    query = checkpoint(
        "query",
        {f"{g}.proj.3.bias": torch.tensor([0.0]), f"{g}.proj.5.bias": torch.tensor([2.0]),
         f"{g}.proj.3.weight": torch.ones(1, 8), f"{g}.proj.5.weight": torch.ones(1, 8)},
    )  # fmt: skip
    sigmoid = lambda x: 1 / (1 + np.exp(-x))  # noqa: E731
    assert checkpoint_gates(scalar) == {4: pytest.approx(sigmoid(1.0))}
    assert checkpoint_gates(query) == {4: pytest.approx((sigmoid(0.0) + sigmoid(2.0)) / 2)}
    assert checkpoint_gates(checkpoint("k0", {"model.other": torch.zeros(1)})) == {}


# ------------------------------------------------------------------------------------ end to end, tiny
def test_main_job_with_the_query_gate_end_to_end(tmp_path):
    """K=0 and K=2 with the query gate through lerobot-train, evaluation and the report."""
    settings = preset("minimal", gates=("query",), eval_episodes=1, val_episodes=0)
    report = run_experiment(settings, tmp_path, command="retovla run --preset minimal --gates query")
    assert sorted(p.name for p in (tmp_path / "train" / "seed0").iterdir()) == ["k0", "k2_query"]
    evals = sorted(p.name for p in (tmp_path / "eval" / "seed0").iterdir())  # with the report page's video pairs
    assert evals == ["k0.json", "k0_videos.json", "k2_query.json", "k2_query_videos.json"]
    run = tmp_path / "train" / "seed0" / "k2_query"
    saved = json.loads((run / "lerobot" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert saved["register_gate"] == "query" and saved["num_register_tokens"] == 2
    commands = (report.parent / "commands.txt").read_text().splitlines()
    assert sum("--policy.register_gate=query" in line for line in commands) == 1  # K=0 trained without a gate
    text = report.read_text()
    assert "## Success rates: SmolVLA vs RetoVLA (K=2, query gate)" in text
    assert "## Checkpoints: the last only" in text and "## Checkpoints: last and best" not in text  # val_episodes 0
    assert json.loads((report.parent / "summary.json").read_text())["comparisons"].keys() == {"2_query"}
    gates = checkpoint_gates(json.loads((run / "done.json").read_text()))
    assert sorted(gates) == [1, 2, 3, 4] and all(0 < g < 1 for g in gates.values())
    assert "- RetoVLA (K=2, query gate), seed 0: step 1: " in text
