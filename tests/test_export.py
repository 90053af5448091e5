"""ONNX export and the onnxruntime runner (issue 19, part 1): same actions as PyTorch for the same noise."""

import argparse
import json

import numpy as np
import pytest
import torch

from conftest import ACTION_DIM, IMG, STATE_DIM, camera_key, policy_fields
from lerobot_policy_retovla import RetoVLAConfig, make_retovla_pre_post_processors
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy

pytest.importorskip("onnxruntime")

from retovla.export.cli import add_export_parser, load_for_export
from retovla.export.runtime import OnnxPolicy
from retovla.export.writer import check_exportable, example_inputs, export_policy, reference_chunk

TOL = 1e-4  # issue 19: max |delta a| in float32
TASKS = ["pick up the red block and place it in the bowl", "open the drawer", "push the puck to the goal"]


def _stats(seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": {
            "mean": torch.randn(STATE_DIM, generator=g),
            "std": torch.rand(STATE_DIM, generator=g) + 0.5,
        },
        "action": {"mean": torch.randn(ACTION_DIM, generator=g), "std": torch.rand(ACTION_DIM, generator=g) + 0.5},
    }


def _save(policy, pre, post, path):
    policy.save_pretrained(path)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return path


def _cli(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(prog="retovla")
    add_export_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    args.func(args)


def _observation(batch: int, cameras: int, seed: int = 7) -> dict:
    g = torch.Generator().manual_seed(seed)
    obs = {camera_key(i): torch.rand(batch, 3, IMG, IMG, generator=g) for i in range(cameras)}
    obs["observation.state"] = torch.randn(batch, STATE_DIM, generator=g) * 2 + 1
    return obs


@pytest.fixture(scope="module")
def retovla_export(tiny_vlm, tmp_path_factory):
    """A RetoVLA checkpoint (K=2 in every cross-attention layer, 2 cameras, gate away from 0.5), exported by the CLI."""
    config = RetoVLAConfig(**policy_fields(tiny_vlm, cameras=2, register_layers="all", gate_init=1.5))
    torch.manual_seed(0)
    policy = RetoVLAPolicy(config)
    with torch.no_grad():  # registers that move the actions visibly
        policy.model.spatial_aggregator.registers.normal_()
    root = tmp_path_factory.mktemp("export")
    ckpt = _save(policy, *make_retovla_pre_post_processors(config, _stats(1)), root / "pretrained_model")
    out = root / "onnx"
    _cli(["export", str(ckpt), "--out", str(out)])
    return ckpt, out


def test_cli_export_writes_graphs_stats_tokenizer_and_verifies(retovla_export, capsys):
    _, out = retovla_export
    assert {p.name for p in out.iterdir()} >= {
        "prefix.onnx",
        "flow_step.onnx",
        "policy.json",
        "normalization.safetensors",
        "tokenizer.json",
    }
    meta = json.loads((out / "policy.json").read_text())
    assert meta["num_register_tokens"] == 2 and meta["register_layers"] == [1, 3] and meta["register_gate"] == "scalar"
    assert meta["cameras"] == [camera_key(0), camera_key(1)] and meta["tokenizer"]["padding"] == "longest"
    assert meta["processing"]["normalize"] == {"observation.state": "MEAN_STD", "action": "MEAN_STD"}
    assert meta["processing"]["unnormalize"] == {"action": "MEAN_STD"}
    assert meta["verification"]["max_abs_action_difference"] <= TOL


def test_runner_matches_lerobot_pipeline_from_raw_observation(retovla_export):
    """Raw observation + task strings -> LeRobot's preprocessor, policy, postprocessor vs OnnxPolicy end to end:
    batch 3 (the graphs were traced at 2), prompts of different lengths, state and actions (un)normalised."""
    ckpt, out = retovla_export
    policy, pre, post = load_for_export(ckpt)
    runner = OnnxPolicy(out)
    obs = _observation(3, cameras=2)
    noise = torch.randn(
        3, policy.config.chunk_size, policy.config.max_action_dim, generator=torch.Generator().manual_seed(2)
    )
    batch = pre({**obs, "task": list(TASKS)})
    tokens, mask = runner.tokenize(TASKS)  # the prompt as LeRobot tokenises it: task + "\n", padded to the longest
    assert np.array_equal(tokens, batch["observation.language.tokens"].numpy())
    assert np.array_equal(mask, batch["observation.language.attention_mask"].numpy())
    for fast in (True, False):  # RetoVLA's fast path and LeRobot's own code path
        policy.config.fast_inference = fast
        expected = post(policy.predict_action_chunk(batch, noise=noise.clone())).numpy()
        got = runner.predict_action_chunk({k: v.numpy() for k, v in obs.items()}, task=TASKS, noise=noise.numpy())
        assert got.shape == (3, policy.config.chunk_size, ACTION_DIM)
        assert np.abs(got - expected).max() <= TOL, (fast, np.abs(got - expected).max())


def test_runner_matches_with_a_missing_camera_and_one_sample(retovla_export):
    """Model space: a camera masked out for one sample (LeRobot's <camera>_padding_mask), batch 1 and 4."""
    ckpt, out = retovla_export
    policy, _, _ = load_for_export(ckpt)
    runner = OnnxPolicy(out)
    for batch in (1, 4):
        inputs = example_inputs(policy, batch=batch, tokens=5, seed=batch)
        inputs["image_masks"][-1, 0] = False
        noise = torch.randn(batch, policy.config.chunk_size, policy.config.max_action_dim)
        expected = reference_chunk(policy, inputs, noise).numpy()
        got = runner.sample({k: v.numpy() for k, v in inputs.items()}, noise.numpy())
        assert np.abs(got - expected).max() <= TOL


def test_smolvla_checkpoint_exports_as_k0(tiny_vlm, tmp_path):
    """LeRobot's SmolVLAPolicy (one camera): no register K/V in the graphs; same actions."""
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    config = SmolVLAConfig(**policy_fields(tiny_vlm, cameras=1))
    torch.manual_seed(3)
    ckpt = _save(SmolVLAPolicy(config), *make_smolvla_pre_post_processors(config, _stats(2)), tmp_path / "smolvla")
    policy, pre, post = load_for_export(ckpt)
    assert type(policy) is SmolVLAPolicy
    meta = export_policy(policy, tmp_path / "onnx", pre, post, verify=False)
    assert meta["policy_type"] == "smolvla" and meta["num_register_tokens"] == 0 and "verification" not in meta
    runner = OnnxPolicy(tmp_path / "onnx")
    inputs = example_inputs(policy, batch=3, tokens=6)
    cache = runner.prefix_pass({k: v.numpy() for k, v in inputs.items()})
    assert all(kv.shape[1] == cache[0].shape[1] for kv in cache[1:])  # every layer: the prefix's K/V only
    noise = torch.randn(3, config.chunk_size, config.max_action_dim)
    got = runner.sample({k: v.numpy() for k, v in inputs.items()}, noise.numpy())
    assert np.abs(got - reference_chunk(policy, inputs, noise).numpy()).max() <= TOL
    obs = _observation(1, cameras=1)
    expected = post(policy.predict_action_chunk(pre({**obs, "task": TASKS[0]}), noise=noise[:1].clone())).numpy()
    got = runner.predict_action_chunk({k: v[0].numpy() for k, v in obs.items()}, task=TASKS[0], noise=noise[:1].numpy())
    assert np.abs(got - expected).max() <= TOL


def test_query_gate_and_prefix_options_export(tiny_vlm, tmp_path):
    """The per-query gate (its log sigmoid(w . x + b) computed in the flow-step graph), a second camera of another
    size (resized with padding in the graph), an empty camera, image special tokens and prefix_length, together."""
    from lerobot.configs import FeatureType, PolicyFeature

    fields = policy_fields(tiny_vlm, cameras=2, register_gate="query", register_layers="all", empty_cameras=1)
    fields["input_features"][camera_key(1)] = PolicyFeature(FeatureType.VISUAL, (3, 48, 80))
    torch.manual_seed(4)
    policy = RetoVLAPolicy(RetoVLAConfig(**fields, add_image_special_tokens=True, prefix_length=140)).eval()
    with torch.no_grad():
        for proj in policy.model.register_injection.gate.proj.values():
            proj.weight.normal_()
    meta = export_policy(policy, tmp_path, verify=False)
    assert meta["register_gate"] == "query" and meta["tokenizer"] is None
    assert meta["empty_cameras"] == 1 and meta["tokens_fixed"]
    runner = OnnxPolicy(tmp_path)
    inputs = example_inputs(policy, batch=2)
    assert runner.prefix_pass({k: v.numpy() for k, v in inputs.items()})[0].shape[1] == 140
    noise = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim)
    got = runner.sample({k: v.numpy() for k, v in inputs.items()}, noise.numpy())
    assert np.abs(got - reference_chunk(policy, inputs, noise).numpy()).max() <= TOL
    with pytest.raises(ValueError, match="token ids"):
        runner.tokenize("open the drawer")


def test_refuses_what_the_graphs_do_not_reproduce(tiny_vlm):
    policy = RetoVLAPolicy(RetoVLAConfig(**policy_fields(tiny_vlm)))
    policy.model.vlm_with_expert.vlm.to(torch.bfloat16)
    with pytest.raises(ValueError, match="float32"):
        check_exportable(policy)
    policy.float()
    policy.config.adapt_to_pi_aloha = True
    with pytest.raises(ValueError, match="adapt_to_pi_aloha"):
        check_exportable(policy)
