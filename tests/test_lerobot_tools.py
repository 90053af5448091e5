"""LeRobot's own tools with the plugin: lerobot-train --policy.type=retovla, then load and predict."""

import json

import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors

from conftest import IMG, train_policy
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy
from retovla.suites.toy.task import make_toy_dataset
from retovla.training import lerobot_train_command, run_lerobot_train
from test_dtypes import BF16_LAYOUT, assert_fast_matches, dtype_layout


@pytest.fixture(scope="module")
def toy_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "toy"
    make_toy_dataset(root, episodes=3, frames=8, image_size=IMG, cameras=("top", "side"))
    return root


@pytest.mark.parametrize(
    ("k", "load_vlm_weights"), [(0, False), (2, False), (2, True)], ids=["k0", "k2", "k2-bf16-vlm-weights"]
)
def test_lerobot_train_saves_a_checkpoint_that_predicts(toy_dataset, tiny_vlm, tmp_path, k, load_vlm_weights):
    """lerobot-train, reload, predict through the saved processors on the default (fast) path; with
    `load_vlm_weights=true` the checkpoint keeps LeRobot's mixed bfloat16 / float32 layout (issue 13)."""
    policy = train_policy(tiny_vlm, num_register_tokens=k, load_vlm_weights=load_vlm_weights)
    args = lerobot_train_command(toy_dataset, tmp_path / "out", policy, steps=3, batch_size=4, log_freq=1)
    ckpt = run_lerobot_train(args, log_file=tmp_path / "train.log")
    log = (tmp_path / "train.log").read_text()
    assert "step:3" in log, log[-2000:]
    config = json.loads((ckpt / "config.json").read_text())
    assert config["type"] == "retovla" and config["num_register_tokens"] == k

    policy = RetoVLAPolicy.from_pretrained(ckpt)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    frame = LeRobotDataset("local/retovla_toy", root=toy_dataset)[0]
    obs = {key: value for key, value in frame.items() if key.startswith("observation.")}
    obs["task"] = frame["task"]
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 4) and torch.isfinite(action).all()
    if load_vlm_weights:
        assert dtype_layout(policy) == BF16_LAYOUT
        assert_fast_matches(policy, pre(obs))
    if k:
        trained = policy.register_gate.item()
        assert trained != pytest.approx(0.5, abs=1e-7)  # the gate moved during training


def test_lerobot_train_starts_retovla_from_a_smolvla_checkpoint(toy_dataset, tiny_vlm, tmp_path):
    """`--policy.type=retovla --policy.pretrained_path=<SmolVLA checkpoint>`: SmolVLA weights in, registers new."""
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from safetensors.torch import load_file

    base_policy = train_policy(tiny_vlm, type="smolvla")
    base_args = lerobot_train_command(toy_dataset, tmp_path / "base", base_policy, steps=1, batch_size=2)
    base = run_lerobot_train(base_args, log_file=tmp_path / "base.log")
    assert json.loads((base / "config.json").read_text())["type"] == "smolvla"
    assert isinstance(SmolVLAPolicy.from_pretrained(base).config, SmolVLAConfig)

    policy = train_policy(tiny_vlm, pretrained_path=str(base), optimizer_lr=1e-12)
    args = lerobot_train_command(toy_dataset, tmp_path / "reto", policy, steps=1, batch_size=2, log_freq=1)
    ckpt = run_lerobot_train(args, log_file=tmp_path / "reto.log")
    log = (tmp_path / "reto.log").read_text()
    assert "new register parameters" in log and "model.spatial_aggregator.registers" in log
    before, after = load_file(base / "model.safetensors"), load_file(ckpt / "model.safetensors")
    assert set(after) - set(before) == {
        k for k in after if k.startswith(("model.spatial_aggregator.", "model.register_injection."))
    }
    for key in before:  # lr 1e-12: every SmolVLA weight came through (a fresh init would differ by ~1e-2)
        assert torch.allclose(before[key], after[key], atol=1e-8), key


@pytest.mark.parametrize(
    ("state_dim", "message"), [(7, "the dataset's observation.state is 4 wide, the policy's input feature 7")]
)
def test_a_dataset_that_does_not_fit_the_checkpoint_is_refused_before_training(
    toy_dataset, tiny_vlm, tmp_path, state_dim, message
):
    """lerobot-train's make_policy with --policy.pretrained_path and a dataset of another state width: a clear
    error when the policy is built, not a shape error at the first step (issue 13)."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    from conftest import policy_fields
    from lerobot_policy_retovla import RetoVLAConfig
    from lerobot_policy_retovla.validation import BatchError

    fields = policy_fields(tiny_vlm)
    fields["input_features"] = {"observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, IMG, IMG))}
    fields["input_features"]["observation.images.side"] = PolicyFeature(FeatureType.VISUAL, (3, IMG, IMG))
    fields["input_features"]["observation.state"] = PolicyFeature(FeatureType.STATE, (state_dim,))
    RetoVLAPolicy(RetoVLAConfig(**fields)).save_pretrained(tmp_path / "ckpt")
    config = RetoVLAConfig.from_pretrained(tmp_path / "ckpt")
    config.pretrained_path = tmp_path / "ckpt"
    meta = LeRobotDatasetMetadata("local/retovla_toy", root=toy_dataset)
    with pytest.raises(BatchError, match=message):
        make_policy(config, ds_meta=meta)
    fields["input_features"]["observation.state"] = PolicyFeature(FeatureType.STATE, (4,))
    RetoVLAPolicy(RetoVLAConfig(**fields)).save_pretrained(tmp_path / "fits")
    config = RetoVLAConfig.from_pretrained(tmp_path / "fits")
    config.pretrained_path = tmp_path / "fits"
    assert isinstance(make_policy(config, ds_meta=meta), RetoVLAPolicy)


def test_two_process_data_parallel_training_on_cpu(toy_dataset, tiny_vlm, tmp_path):
    """`retovla run --gpus N`'s launch (torchrun, LeRobot 0.7's) with 2 CPU processes over gloo: both ranks train
    on their shard (LeRobot reports 2 dp workers, 2 x 4 samples a step), rank 0 saves a checkpoint that acts.
    What it shows: the multi-process path of RetoVLA (DDP wrap, the per-rank noise stream, the rank-0 save)
    works; not the speed or numerics of a GPU run."""
    from retovla.training import launcher

    policy = train_policy(tiny_vlm, num_register_tokens=2)
    args = lerobot_train_command(toy_dataset, tmp_path / "out", policy, steps=3, batch_size=4, log_freq=1)
    ckpt = run_lerobot_train(launcher(2) + args[1:], log_file=tmp_path / "train.log")
    log = (tmp_path / "train.log").read_text()
    assert "Effective batch size: 4 x 2 dp workers" in log and "step:3 smpl:24" in log, log[-2000:]
    assert not list(ckpt.parent.glob("**/.partial"))  # the atomic save finished on rank 0
    policy = RetoVLAPolicy.from_pretrained(ckpt)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    frame = LeRobotDataset("local/retovla_toy", root=toy_dataset)[0]
    obs = {key: value for key, value in frame.items() if key.startswith("observation.")}
    action = post(policy.select_action(pre({**obs, "task": frame["task"]})))
    assert action.shape == (1, 4) and torch.isfinite(action).all()


def test_each_data_parallel_rank_draws_its_own_noise_stream(tiny_vlm, monkeypatch):
    """LeRobot seeds every rank alike; the policy's noise stream adds the rank, at build and after a resume."""
    from conftest import policy_fields
    from lerobot_policy_retovla import RetoVLAConfig
    from lerobot_policy_retovla import modeling_retovla as mr

    torch.manual_seed(7)
    rank0 = RetoVLAPolicy(RetoVLAConfig(**policy_fields(tiny_vlm))).training_rng_state
    monkeypatch.setattr(mr, "_rank", lambda: 1)
    torch.manual_seed(7)
    rank1 = RetoVLAPolicy(RetoVLAConfig(**policy_fields(tiny_vlm))).training_rng_state
    assert not torch.equal(rank0, rank1)
    resumed = mr._rank_stream(rank0)  # rank 1 resuming from rank 0's saved stream
    assert not torch.equal(resumed, rank0) and torch.equal(resumed, mr._rank_stream(rank0))
    monkeypatch.setattr(mr, "_rank", lambda: 0)
    assert torch.equal(mr._rank_stream(rank0), rank0)  # rank 0 (and a single process) resumes exactly
