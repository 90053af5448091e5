"""The fast inference path on every weight layout LeRobot 0.6.1 produces (issue 13, part 1).

With `load_vlm_weights=true` LeRobot loads the VLM in bfloat16, builds most of the action expert in
bfloat16 too, and rebuilds the expert's cross-attention k_proj/v_proj in float32 (their input width
changes); the projections into the expert and the register modules stay float32. With
`load_vlm_weights=false` everything is float32. Tolerances against LeRobot's own path:
float32 layout: max |a_fast - a_lerobot| <= 1e-5; the bfloat16 layout: no more than LeRobot's own
bfloat16 path differs from the same weights in float32 (measured: fast 1.3e-3 to 2.3e-3, LeRobot's
bf16 rounding 3.9e-3 to 4.7e-3 on actions of size 2.5).
"""

import copy

import pytest
import torch
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

from conftest import flow_inputs, make_batch, policy_fields
from lerobot_policy_retovla import RetoVLAConfig
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy


def dtype_layout(policy) -> dict[str, torch.dtype]:
    """The dtype of a few parameters whose dtypes LeRobot's loading decides."""
    expert = policy.model.vlm_with_expert.lm_expert.layers[1].self_attn  # a cross-attention layer
    return {
        "vlm": policy.model.vlm_with_expert.vlm.model.text_model.layers[0].self_attn.q_proj.weight.dtype,
        "expert q_proj": expert.q_proj.weight.dtype,
        "expert cross k_proj": expert.k_proj.weight.dtype,
        "action_out_proj": policy.model.action_out_proj.weight.dtype,
    }


BF16_LAYOUT = {
    "vlm": torch.bfloat16,
    "expert q_proj": torch.bfloat16,
    "expert cross k_proj": torch.float32,
    "action_out_proj": torch.float32,
}


def chunks(policy, obs: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """(LeRobot's path, fast path) action chunks of one preprocessed batch and one noise."""
    policy.eval()
    batch_size = next(v for k, v in obs.items() if k.startswith("observation.images")).shape[0]
    shape = (batch_size, policy.config.chunk_size, policy.config.max_action_dim)
    noise = torch.randn(shape, generator=torch.Generator().manual_seed(5))
    policy.config.fast_inference = False
    reference = policy.predict_action_chunk(obs, noise=noise.clone())
    policy.config.fast_inference = True
    return reference, policy.predict_action_chunk(obs, noise=noise.clone())


def assert_fast_matches(policy, obs: dict) -> None:
    reference, fast = chunks(policy, obs)
    assert torch.isfinite(fast).all() and fast.dtype == torch.float32
    difference = (fast - reference).abs().max()
    if dtype_layout(policy)["vlm"] == torch.float32:
        assert difference <= 1e-5
        return
    as_float32 = copy.deepcopy(policy).float()  # the same weights, all in float32
    lerobot_rounding = (chunks(as_float32, obs)[0] - reference).abs().max()
    assert 0 < difference <= lerobot_rounding <= 1e-2, (difference, lerobot_rounding)


def observation(cameras: int) -> dict:
    return make_batch(cameras=cameras, with_action=False)


@pytest.mark.parametrize("load_vlm_weights", [True, False], ids=["bf16-vlm-weights", "float32"])
@pytest.mark.parametrize("cameras", [1, 2], ids=["1cam", "2cam"])
@pytest.mark.parametrize("k", [0, 2])
def test_fast_path_on_lerobots_weight_layouts(tiny_vlm, load_vlm_weights, cameras, k):
    fields = policy_fields(tiny_vlm, cameras=cameras, load_vlm_weights=load_vlm_weights)
    torch.manual_seed(0)
    policy = RetoVLAPolicy(RetoVLAConfig(**fields, num_register_tokens=k, register_layers="all"))
    if load_vlm_weights:
        assert dtype_layout(policy) == BF16_LAYOUT  # the layout the fast path used to crash on
    assert_fast_matches(policy, observation(cameras))
    if k == 0:  # and LeRobot's path is SmolVLA bit for bit on this layout too
        smol = SmolVLAPolicy(SmolVLAConfig(**fields))
        smol.load_state_dict(policy.state_dict(), strict=True)
        assert dtype_layout(smol) == dtype_layout(policy)
        smol.eval()
        obs, noise = observation(cameras), flow_inputs()[0]
        policy.config.fast_inference = False
        assert torch.equal(smol.predict_action_chunk(obs, noise=noise), policy.predict_action_chunk(obs, noise=noise))


def test_smolvla_checkpoint_with_vlm_weights_loads_into_retovla(tiny_vlm, tmp_path):
    """A SmolVLA checkpoint trained from pretrained VLM weights, loaded as RetoVLA: same layout, fast path runs."""
    fields = policy_fields(tiny_vlm, cameras=2, load_vlm_weights=True)
    torch.manual_seed(1)
    smol = SmolVLAPolicy(SmolVLAConfig(**fields))
    smol.save_pretrained(tmp_path / "smolvla")
    for k in (0, 2):
        config = RetoVLAConfig(**fields, num_register_tokens=k)
        reto = RetoVLAPolicy.from_pretrained(tmp_path / "smolvla", config=config)
        assert dtype_layout(reto) == BF16_LAYOUT
        assert_fast_matches(reto, observation(2))
    reto = RetoVLAPolicy.from_pretrained(tmp_path / "smolvla")  # K = 2 by default
    assert reto.config.load_vlm_weights and dtype_layout(reto) == BF16_LAYOUT
    assert_fast_matches(reto, observation(2))
