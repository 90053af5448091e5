"""bfloat16 weights on a CPU without bfloat16 instructions: one warning with the fix, and `--float32`."""

import logging

import pytest
import torch
from torch import nn

from conftest import ACTION_DIM, STATE_DIM, make_batch, policy_fields
from lerobot_policy_retovla import RetoVLAConfig, cpu_bfloat16
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy
from lerobot_policy_retovla.processor_retovla import make_retovla_pre_post_processors

LOGGER = "lerobot_policy_retovla.modeling_retovla"


@pytest.fixture
def no_bf16_cpu(monkeypatch):
    monkeypatch.setattr(cpu_bfloat16, "native_bfloat16_cpu", lambda: False)


def test_message_only_for_bfloat16_weights_on_a_cpu_without_bfloat16(no_bf16_cpu, monkeypatch):
    mixed = nn.Sequential(nn.Linear(4, 4).bfloat16(), nn.Linear(4, 1))  # 20 of 25 weights bfloat16
    message = cpu_bfloat16.slow_bfloat16_message(mixed, "cpu")
    assert message and "80% of this policy's weights are bfloat16" in message and "policy.float()" in message
    assert cpu_bfloat16.slow_bfloat16_message(mixed.float(), "cpu") is None
    assert cpu_bfloat16.slow_bfloat16_message(mixed.bfloat16(), "cuda") is None
    monkeypatch.setattr(cpu_bfloat16, "native_bfloat16_cpu", lambda: True)
    assert cpu_bfloat16.slow_bfloat16_message(mixed, "cpu") is None


def test_a_load_vlm_weights_policy_warns_once_and_float_silences_it(tiny_vlm, no_bf16_cpu, caplog):
    config = RetoVLAConfig(**policy_fields(tiny_vlm, load_vlm_weights=True), num_register_tokens=2)
    policy = RetoVLAPolicy(config).eval()
    obs = make_batch(with_action=False)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        policy.predict_action_chunk(obs)
        policy.predict_action_chunk(obs)
    warnings = [r for r in caplog.records if "bfloat16 instructions" in r.getMessage()]
    assert len(warnings) == 1
    caplog.clear()
    as_float32 = RetoVLAPolicy(config).float().eval()
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        as_float32.predict_action_chunk(obs)
    assert not [r for r in caplog.records if "bfloat16 instructions" in r.getMessage()]


def _bfloat16_checkpoint(tiny_vlm, path):
    """A K=2 checkpoint saved in LeRobot's load_vlm_weights=true layout (most weights bfloat16)."""
    config = RetoVLAConfig(**policy_fields(tiny_vlm, load_vlm_weights=True), num_register_tokens=2)
    torch.manual_seed(0)
    RetoVLAPolicy(config).save_pretrained(path)
    stats = {
        "observation.state": {"mean": torch.zeros(STATE_DIM), "std": torch.ones(STATE_DIM)},
        "action": {"mean": torch.zeros(ACTION_DIM), "std": torch.ones(ACTION_DIM)},
    }
    for processor in make_retovla_pre_post_processors(config, stats):
        processor.save_pretrained(path)
    return path


def test_load_checkpoint_float32_casts_every_weight_exactly(tiny_vlm, tmp_path):
    from retovla.checkpoint_evaluation import load_checkpoint

    _bfloat16_checkpoint(tiny_vlm, tmp_path)
    saved, _, _ = load_checkpoint(tmp_path)
    cast, _, _ = load_checkpoint(tmp_path, float32=True)
    assert any(p.dtype == torch.bfloat16 for p in saved.parameters())  # LeRobot's loading kept bfloat16
    saved_weights = dict(saved.named_parameters())
    for name, weight in cast.named_parameters():
        assert weight.dtype == torch.float32 and torch.equal(weight, saved_weights[name].float()), name


def test_serve_float32_casts_the_policies_it_loads(tiny_vlm, tmp_path):
    from retovla.cli import build_parser
    from retovla.serving.server import serve

    _bfloat16_checkpoint(tiny_vlm, tmp_path)
    dtypes = {}
    for float32 in (False, True):
        server = serve(tmp_path, port=0, max_clients=1, float32=float32)
        try:
            dtypes[float32] = {p.dtype for p in server.slots[0].worker.runner.policy.parameters()}
        finally:
            server.stop()
    assert torch.bfloat16 in dtypes[False] and dtypes[True] == {torch.float32}
    assert build_parser().parse_args(["serve", str(tmp_path), "--float32"]).float32
