"""The toolkit around the policy: toy data, statistics, CLI and the quick demo at a minimal budget."""

import json

import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset

from retovla import synthetic
from retovla.cli import build_parser, main
from retovla.demo import DemoSettings, run_demo
from retovla.stats import wilson_interval


def test_toy_dataset_round_trips_and_state_holds_no_target(tmp_path):
    synthetic.make_toy_dataset(tmp_path / "ds", episodes=2, frames=5, cameras=("top", "side"), seed=3)
    ds = LeRobotDataset("local/retovla_toy", root=tmp_path / "ds")
    assert ds.num_episodes == 2 and len(ds) == 10
    frame = ds[0]
    assert frame["observation.images.top"].shape == (3, 64, 64)
    assert frame["task"] == synthetic.TASK
    assert torch.equal(frame["observation.state"], torch.zeros(4))  # hand starts at the centre; no target
    # the target is in the pixels: red pixels exist and differ between episodes
    red = [(ds[i]["observation.images.top"][0] > 0.8) & (ds[i]["observation.images.top"][1] < 0.2) for i in (0, 5)]
    assert red[0].any() and red[1].any() and not torch.equal(red[0], red[1])


def test_scripted_expert_solves_the_toy_task():
    def expert(obs):  # reads the target back from the rendered image, as a policy would have to
        img = obs["observation.images.top"]
        ys, xs = torch.nonzero((img[0] > 0.8) & (img[1] < 0.2), as_tuple=True)
        size = img.shape[-1] - 1
        target = np.array([xs.float().mean() / size * 2 - 1, 1 - ys.float().mean() / size * 2])
        return synthetic.expert_action(target, obs["observation.state"][:2].numpy())

    assert sum(synthetic.rollout_success(expert, episodes=10, progress=False)) >= 9

    def still(obs):
        return np.zeros(4)

    assert sum(synthetic.rollout_success(still, episodes=10, progress=False)) <= 2


def test_wilson_interval():
    low, high = wilson_interval(5, 10)
    assert low == pytest.approx(0.2366, abs=1e-3) and high == pytest.approx(0.7634, abs=1e-3)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_cli_help_explains_commands(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["demo", "--help"])
    out = capsys.readouterr().out
    assert "--steps" in out and "report.md" in out


def test_cli_tiny_vlm_prints_its_stable_path(capsys, tiny_vlm):
    main(["tiny-vlm"])
    assert capsys.readouterr().out.strip() == str(tiny_vlm)


def test_demo_runs_end_to_end_and_reuses_finished_phases(tmp_path, tiny_vlm):
    settings = DemoSettings(out=tmp_path / "demo", steps=4, batch_size=4, episodes=2, frames=6, eval_episodes=2)
    report = run_demo(settings)
    text = report.read_text()
    assert "| SmolVLA | 0 |" in text and "| RetoVLA | 2 |" in text and "95% Wilson CI" in text
    results = json.loads((tmp_path / "demo" / "results.json").read_text())
    assert [row["K"] for row in results["rows"]] == [0, 2]
    assert all(row["episodes"] == 2 for row in results["rows"])
    first = {row["K"]: row["train_s"] for row in results["rows"]}
    run_demo(settings)  # a rerun with the same settings reuses the checkpoints
    again = json.loads((tmp_path / "demo" / "results.json").read_text())
    assert {row["K"]: row["train_s"] for row in again["rows"]} == first
    assert again["wall_s"] < results["wall_s"]


def test_register_noise_needs_registers(capsys):
    with pytest.raises(SystemExit):
        main(["evaluate", "expert", "--suite", "button-press-topdown-v3", "--register-noise", "1.0"])
    assert "--register-noise needs a RetoVLA checkpoint with registers" in capsys.readouterr().err
