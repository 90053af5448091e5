"""With K = 0, RetoVLA is LeRobot's SmolVLA: same keys, same loss, same gradients, same actions, bit for bit
(with `fast_inference=False`; the fast inference path is held to a tolerance below)."""

import pytest
import torch
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

from conftest import flow_inputs, make_batch, policy_fields
from lerobot_policy_retovla import RetoVLAConfig
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy


@pytest.fixture(
    params=[(1, False), (2, False), (1, True), (2, True)], ids=["1cam", "2cam", "1cam-vlm-weights", "2cam-vlm-weights"]
)
def pair(request, tiny_vlm):
    """SmolVLA and RetoVLA (K = 0) with the same weights, on both of LeRobot's weight layouts: the VLM built
    from its config (`load_vlm_weights=False`, as a SmolVLA checkpoint is) or loaded from its folder (True)."""
    cams, load_vlm_weights = request.param
    fields = policy_fields(tiny_vlm, cameras=cams, load_vlm_weights=load_vlm_weights)
    torch.manual_seed(0)
    smol = SmolVLAPolicy(SmolVLAConfig(**fields))
    torch.manual_seed(123)  # different init on purpose: the weights come from smol below
    reto = RetoVLAPolicy(RetoVLAConfig(**fields, num_register_tokens=0, fast_inference=False))
    assert list(smol.state_dict()) == list(reto.state_dict())
    reto.load_state_dict(smol.state_dict(), strict=True)
    return smol, reto, cams


def test_same_state_dict_keys_and_shapes(pair):
    smol, reto, _ = pair
    assert {k: v.shape for k, v in smol.state_dict().items()} == {k: v.shape for k, v in reto.state_dict().items()}
    assert reto.register_parameter_names() == []


def _uint8_images(batch: dict) -> dict:
    """The batch with its images as LeRobot 0.7's training loader sends them (uint8, 0-255)."""
    return {k: (v * 255).round().to(torch.uint8) if k.startswith("observation.images") else v for k, v in batch.items()}


@pytest.mark.parametrize("images", ["float", "uint8"])
def test_training_loss_and_gradients_bit_identical(pair, images):
    smol, reto, cams = pair
    noise, time = flow_inputs()
    results = []
    for policy in (smol, reto):
        policy.train()
        policy.zero_grad()
        batch = make_batch(cameras=cams) if images == "float" else _uint8_images(make_batch(cameras=cams))
        loss, info = policy.forward(batch, noise=noise.clone(), time=time.clone())
        loss.backward()
        grads = {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}
        results.append((loss.detach(), info, grads))
    (loss_s, info_s, grads_s), (loss_r, info_r, grads_r) = results
    assert torch.equal(loss_s, loss_r)
    assert info_s == info_r
    assert grads_s.keys() == grads_r.keys() and len(grads_s) > 0
    for name in grads_s:
        assert torch.equal(grads_s[name], grads_r[name]), name


def test_select_action_bit_identical(pair):
    smol, reto, cams = pair
    noise, _ = flow_inputs()
    actions = []
    for policy in (smol, reto):
        policy.eval()
        policy.reset()
        obs = make_batch(cameras=cams, with_action=False)
        chunk = [policy.select_action(obs, noise=noise.clone())]
        chunk += [policy.select_action(obs) for _ in range(3)]  # queued actions
        actions.append(torch.stack(chunk))
    assert torch.equal(actions[0], actions[1])
    # and the check has teeth: a different noise gives different actions
    smol.reset()
    other = smol.select_action(make_batch(cameras=cams, with_action=False), noise=noise + 1)
    assert not torch.equal(other, actions[0][0])


# the float32 layout; the bfloat16 one has its own tolerance: test_dtypes.test_fast_path_on_lerobots_weight_layouts
@pytest.mark.parametrize("pair", [(1, False), (2, False)], ids=["1cam", "2cam"], indirect=True)
@pytest.mark.parametrize("k", [0, 2])
def test_fast_inference_matches_lerobots_path(pair, k, monkeypatch):
    """The fast path (SDPA, per-chunk plan) against LeRobot's eager path: same actions within 1e-5 on the
    tiny model (float32), for SmolVLA itself (K=0) and with registers in every cross-attention layer."""
    from lerobot_policy_retovla import fast_inference

    smol, _, cams = pair
    torch.manual_seed(7)
    fields = policy_fields(smol.config.vlm_model_name, cameras=cams)
    policy = RetoVLAPolicy(RetoVLAConfig(**fields, num_register_tokens=k, register_layers="all"))
    if k == 0:
        policy.load_state_dict(smol.state_dict(), strict=True)
    policy.eval()
    obs, noise = make_batch(cameras=cams, with_action=False), flow_inputs()[0]
    steps = []
    monkeypatch.setattr(fast_inference.ChunkPlan, "velocity", _counting(fast_inference.ChunkPlan.velocity, steps))
    policy.config.fast_inference = False
    slow = smol.predict_action_chunk(obs, noise=noise.clone()) if k == 0 else None
    reference = policy.predict_action_chunk(obs, noise=noise.clone())
    assert not steps
    policy.config.fast_inference = True
    fast = policy.predict_action_chunk(obs, noise=noise.clone())
    assert len(steps) == policy.config.num_steps  # every flow step ran on the plan
    assert (fast - reference).abs().max() <= 1e-5 and not torch.equal(fast, torch.zeros_like(fast))
    if slow is not None:
        assert torch.equal(slow, reference) and (fast - slow).abs().max() <= 1e-5
    policy.train()  # training never takes the fast path
    loss, _ = policy.forward(make_batch(cameras=cams))
    assert len(steps) == policy.config.num_steps and loss.requires_grad


def _counting(function, calls):
    def wrapped(*args, **kwargs):
        calls.append(1)
        return function(*args, **kwargs)

    return wrapped


def test_fast_path_follows_weight_updates_and_the_bf16_option(tiny_vlm):
    """Packed / cast weights are remade when the weights change (an optimizer step, a load), and the
    bfloat16 expert option changes the actions by a bounded amount only when asked for."""
    from lerobot_policy_retovla.fast_inference import linear

    torch.manual_seed(3)
    policy = RetoVLAPolicy(RetoVLAConfig(**policy_fields(tiny_vlm, cameras=2), register_layers="all"))
    obs, noise = make_batch(cameras=2, with_action=False), flow_inputs()[0]

    def actions(fast, dtype="float32"):
        policy.config.fast_inference, policy.config.fast_inference_expert_dtype = fast, dtype
        return policy.predict_action_chunk(obs, noise=noise.clone())

    assert (actions(True) - actions(False)).abs().max() <= 1e-5
    optimizer = torch.optim.SGD(policy.parameters(), lr=0.5)
    policy.train()
    assert not any(hasattr(m, "_retovla_packed") for m in policy.modules())  # training frees the packed copies
    policy.forward(make_batch(cameras=2))[0].backward()
    optimizer.step()  # in-place weight update: the packed copies are stale now
    after_fast, after_slow = actions(True), actions(False)
    assert (after_fast - after_slow).abs().max() <= 1e-5
    bf16 = actions(True, "bfloat16")
    assert 0 < (bf16 - after_slow).abs().max() <= 5e-2
    layer = torch.nn.Linear(8, 4)
    x = torch.randn(3, 8)
    assert torch.allclose(linear(layer, x), layer(x), atol=1e-6)
    with torch.no_grad():
        layer.weight.mul_(2)
    assert torch.allclose(linear(layer, x), layer(x), atol=1e-6)
    with pytest.raises(ValueError, match="fast_inference_expert_dtype"):
        RetoVLAConfig(**policy_fields(tiny_vlm), fast_inference_expert_dtype="float16")
