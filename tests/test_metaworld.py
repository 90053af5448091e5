"""The offline Meta-World benchmark: recorded demonstrations, no state leak, and the evaluation harness."""

import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.envs.metaworld import TASK_DESCRIPTIONS

from conftest import IMG, train_policy
from retovla.evaluation import identity_processors, load_checkpoint
from retovla.suites.metaworld.demos import generate_dataset
from retovla.suites.metaworld.env import EVAL_SEED_BASE, SUITES, EnvSettings, make_env, suite_tasks
from retovla.suites.metaworld.evaluation import ScriptedExpertPolicy, evaluate, settings_for_policy
from retovla.training import lerobot_train_command, run_lerobot_train

TASK = "button-press-topdown-v3"
SMALL = EnvSettings(cameras=("corner2", "topview"), image_size=IMG, episode_length=150)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("mw") / "ds"
    _, report = generate_dataset(root, (TASK,), 2, SMALL, progress=False)
    return root, report


def test_generated_dataset_round_trips(dataset):
    root, report = dataset
    ds = LeRobotDataset("local/retovla_metaworld", root=root)
    info = report.tasks[TASK]
    assert ds.num_episodes == 2 == info["successes"] and info["seeds"] == [0, 1]
    assert len(ds) == info["frames"] > 20
    assert set(ds.meta.features) >= {"observation.images.corner2", "observation.images.topview"}
    frame = ds[0]
    assert frame["task"] == TASK_DESCRIPTIONS[TASK]
    # frame 0 is exactly what the env shows (and the expert does) after reset(seed=0)
    env = make_env(TASK, SMALL)
    obs, _ = env.reset(seed=0)
    for cam in SMALL.cameras:
        image = torch.from_numpy(obs["pixels"][cam]).permute(2, 0, 1).float() / 255
        assert torch.allclose(frame[f"observation.images.{cam}"], image, atol=1e-6), cam
    assert torch.allclose(frame["action"], torch.from_numpy(env.expert_action()))
    assert torch.allclose(frame["observation.state"], torch.from_numpy(obs["agent_pos"]).float())
    env.close()


def test_state_is_proprioception_only(dataset):
    root, _ = dataset
    ds = LeRobotDataset("local/retovla_metaworld", root=root)
    observation_keys = {k for k in ds.meta.features if k.startswith("observation.")}
    assert observation_keys == {"observation.state", "observation.images.corner2", "observation.images.topview"}
    assert ds.meta.features["observation.state"]["shape"] == (4,)
    first = [ds[int(i)] for i in ds.meta.episodes["dataset_from_index"]]
    # the object moves between episodes, the starting state does not: the state carries no object position
    assert torch.allclose(first[0]["observation.state"], first[1]["observation.state"], atol=1e-6)
    assert not torch.equal(first[0]["observation.images.topview"], first[1]["observation.images.topview"])
    env = make_env(TASK, SMALL)
    env.reset(seed=0)
    raw = env.last_raw_obs
    env.close()
    assert np.allclose(first[0]["observation.state"].numpy(), raw[:4], atol=1e-6)
    object_pos = raw[4:7]
    assert not np.isclose(first[0]["observation.state"].numpy()[:3], object_pos, atol=1e-3).all()


def test_scripted_expert_through_the_harness_reaches_its_success_rate():
    settings = EnvSettings(cameras=("corner2",), image_size=32, episode_length=150)
    results = evaluate(ScriptedExpertPolicy(), *identity_processors(), (TASK, "drawer-close-v3"), 3, settings)
    assert [r["seed"] for r in results["episodes"][:3]] == [EVAL_SEED_BASE + i for i in range(3)]
    assert results["tasks"][TASK]["successes"] == 3
    assert results["tasks"]["drawer-close-v3"]["successes"] == 3


class Still(ScriptedExpertPolicy):
    def select_action(self, batch, **kwargs):
        return torch.zeros(len(self.envs), 4)


def test_harness_reports_failure_of_a_policy_that_does_nothing():
    settings = EnvSettings(cameras=("corner2",), image_size=32, episode_length=30)
    results = evaluate(Still(), *identity_processors(), (TASK,), 2, settings)
    assert results["tasks"][TASK]["successes"] == 0 and len(results["episodes"]) == 2


def test_evaluation_seed_sets_where_episodes_start():
    """`seed` is the first episode's env seed (a validation range is another base), not only the policy noise:
    the episodes start from seed, seed + 1, ... and the scene differs from the default range (issue 14)."""

    class FirstFrames(Still):  # the first image of every episode
        def reset(self):
            self.frames, self.first = getattr(self, "frames", []), True

        def select_action(self, batch, **kwargs):
            if self.first:
                self.frames.append(batch["observation.image"].clone())
                self.first = False
            return super().select_action(batch)

    settings = EnvSettings(cameras=("corner2",), image_size=32, episode_length=2)
    base, other = FirstFrames(), FirstFrames()
    base_results = evaluate(base, *identity_processors(), (TASK,), 2, settings)
    other_results = evaluate(other, *identity_processors(), (TASK,), 2, settings, seed=EVAL_SEED_BASE + 50)
    assert [r["seed"] for r in base_results["episodes"]] == [EVAL_SEED_BASE, EVAL_SEED_BASE + 1]
    assert [r["seed"] for r in other_results["episodes"]] == [EVAL_SEED_BASE + 50, EVAL_SEED_BASE + 51]
    assert len(base.frames) == len(other.frames) == 2
    assert not torch.equal(base.frames[0], other.frames[0])  # another scene: the seed reached the env


def test_trained_checkpoint_evaluates_without_renaming(dataset, tiny_vlm, tmp_path):
    root, _ = dataset
    policy = train_policy(tiny_vlm, chunk=5)
    repo = "local/retovla_metaworld"
    args = lerobot_train_command(root, tmp_path / "out", policy, repo_id=repo, steps=2, batch_size=2)
    ckpt = run_lerobot_train(args, log_file=tmp_path / "train.log")
    policy, pre, post = load_checkpoint(ckpt, n_action_steps=2)
    assert policy.config.n_action_steps == 2
    settings = settings_for_policy(policy, episode_length=12)
    assert settings.cameras == ("corner2", "topview") and settings.image_size == IMG
    results = evaluate(policy, pre, post, (TASK,), 1, settings)
    assert len(results["episodes"]) == 1 and results["episodes"][0]["seed"] == EVAL_SEED_BASE


def test_bad_inputs_are_clear_errors(tmp_path, dataset):
    with pytest.raises(ValueError, match=r"Unknown Meta-World task\(s\) \['push-v2'\]"):
        suite_tasks("push-v2")
    assert suite_tasks("spatial") == SUITES["spatial"]
    with pytest.raises(ValueError, match="cameras must be one or two of"):
        make_env(TASK, EnvSettings(cameras=("nope",)))
    root, _ = dataset
    with pytest.raises(FileExistsError, match="exists; choose a new folder"):
        generate_dataset(root, (TASK,), 1, SMALL, progress=False)
    with pytest.raises(FileNotFoundError, match="not a policy checkpoint folder"):
        load_checkpoint(tmp_path)


def test_cli_evaluates_a_checkpoint_in_a_fresh_process_with_video(dataset, tiny_vlm, tmp_path):
    """`retovla evaluate` finds the plugin policy type on its own (as lerobot-eval does) and saves videos."""
    import json
    import subprocess
    import sys

    root, _ = dataset
    policy = train_policy(tiny_vlm, chunk=5)
    args = lerobot_train_command(
        root, tmp_path / "out", policy, repo_id="local/retovla_metaworld", steps=1, batch_size=2
    )
    ckpt = run_lerobot_train(args, log_file=tmp_path / "train.log")
    out = tmp_path / "eval" / "eval.json"
    cmd = [
        sys.executable,
        "-m",
        "retovla.cli",
        "evaluate",
        str(ckpt),
        "--suite",
        f"metaworld:{TASK}",
        "--episodes",
        "1",
    ]
    cmd += ["--episode-length", "10", "--videos", "1", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"| {TASK} | 0/1" in done.stdout or f"| {TASK} | 1/1" in done.stdout
    results = json.loads(out.read_text())
    assert results["checkpoint"] == str(ckpt) and len(results["episodes"]) == 1
    assert list((tmp_path / "eval" / "videos" / TASK).glob("*.mp4"))
