"""Real-time chunking (LeRobot 0.7's RTC, guided mode) works with RetoVLA as it does with SmolVLA.

RTC differentiates each flow step with respect to x_t, so it runs on LeRobot's own sampling path (the
fast path steps aside); with K = 0 the guided chunk is SmolVLA's bit for bit, and with registers the
guidance still pulls the chunk's start towards the previous chunk's leftover actions.
"""

import pytest
import torch
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

from conftest import ACTION_DIM, CHUNK, flow_inputs, make_batch, policy_fields
from lerobot_policy_retovla import RetoVLAConfig
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy

DELAY = 2


def _rtc_fields(tiny_vlm) -> dict:
    return policy_fields(tiny_vlm, rtc_config=RTCConfig(enabled=True, execution_horizon=CHUNK))


def _guided_chunk(policy, leftover: torch.Tensor) -> torch.Tensor:
    policy.eval()
    obs, noise = make_batch(with_action=False), flow_inputs()[0]
    return policy.predict_action_chunk(obs, noise=noise, inference_delay=DELAY, prev_chunk_left_over=leftover)


@pytest.fixture(scope="module")
def leftover() -> torch.Tensor:
    """The previous chunk's unexecuted actions (B x chunk x max_action_dim), as RTC's caller passes them."""
    return torch.randn(2, CHUNK, 32, generator=torch.Generator().manual_seed(5))


def test_k0_guided_chunk_is_smolvlas(tiny_vlm, leftover):
    torch.manual_seed(0)
    smol = SmolVLAPolicy(SmolVLAConfig(**_rtc_fields(tiny_vlm)))
    reto = RetoVLAPolicy(RetoVLAConfig(**_rtc_fields(tiny_vlm), num_register_tokens=0))  # fast_inference on
    reto.load_state_dict(smol.state_dict(), strict=True)
    guided = _guided_chunk(reto, leftover)
    assert torch.equal(guided, _guided_chunk(smol, leftover))
    assert guided.shape == (2, CHUNK, ACTION_DIM)


def test_guidance_pulls_the_registers_chunk_towards_the_leftover(tiny_vlm, leftover):
    torch.manual_seed(0)
    policy = RetoVLAPolicy(RetoVLAConfig(**_rtc_fields(tiny_vlm), num_register_tokens=2, register_layers="all"))
    guided = _guided_chunk(policy, leftover)
    policy.config.rtc_config.enabled = False
    free = _guided_chunk(policy, leftover)
    target = leftover[:, :DELAY, :ACTION_DIM]
    assert torch.isfinite(guided).all()
    assert (guided[:, :DELAY] - target).abs().mean() < (free[:, :DELAY] - target).abs().mean()


def test_select_action_refuses_rtc_as_smolvla_does(tiny_vlm):
    policy = RetoVLAPolicy(RetoVLAConfig(**_rtc_fields(tiny_vlm), num_register_tokens=2))
    with pytest.raises(AssertionError, match="RTC is not supported for select_action"):
        policy.select_action(make_batch(with_action=False))
