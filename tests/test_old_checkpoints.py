"""A checkpoint that lerobot-train wrote on LeRobot 0.6.1 (torch 2.11) loads and acts on the current LeRobot.

tests/data/lerobot061_k2 is a 2-step lerobot-train run of RetoVLA (K = 2, two cameras, the tiny VLM) on
the toy task, made with this project's 0.6.1 stack (commit adcdc75); reference.safetensors beside it holds
one raw observation, a fixed noise and the chunk LeRobot 0.6.1 predicted from them on LeRobot's code path
(`fast_inference=False`). Measured on an AMD EPYC with AVX-512 (2026-12-24): the current stack gives that
chunk bit for bit; the test allows 1e-5 for other CPUs' kernels.
"""

import shutil
from pathlib import Path

import pytest
import torch
from lerobot.policies.factory import make_pre_post_processors
from safetensors import safe_open
from safetensors.torch import load_file

from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy

OLD = Path(__file__).parent / "data" / "lerobot061_k2"


@pytest.fixture
def checkpoint(tiny_vlm, tmp_path):
    """A copy of the 0.6.1 checkpoint (its recorded tiny-VLM path resolves to this machine's tiny VLM)."""
    return shutil.copytree(OLD, tmp_path / "lerobot061_k2")


def test_a_lerobot_061_checkpoint_acts_as_it_did_on_061(checkpoint):
    reference = load_file(str(checkpoint / "reference.safetensors"))
    with safe_open(str(checkpoint / "reference.safetensors"), "pt") as f:
        meta = f.metadata()
    assert meta["lerobot"] == "0.6.1"
    policy = RetoVLAPolicy.from_pretrained(checkpoint)
    assert policy.config.num_register_tokens == 2 and policy.model.spatial_aggregator is not None
    assert policy.new_parameter_names == []  # every register weight came from the file
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    obs = {k: v for k, v in reference.items() if k.startswith("observation.")}
    batch = pre({**obs, "task": meta["task"]})
    policy.config.fast_inference = False
    chunk = policy.predict_action_chunk(batch, noise=reference["noise"].clone())
    assert chunk.shape == reference["chunk"].shape
    assert (chunk - reference["chunk"]).abs().max() <= 1e-5
    policy.config.fast_inference = True  # and the default path acts on it too, within its tolerance
    assert (policy.predict_action_chunk(batch, noise=reference["noise"].clone()) - chunk).abs().max() <= 1e-4
    action = post(policy.select_action(batch))
    assert action.shape == (1, 4) and torch.isfinite(action).all()
