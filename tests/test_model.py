"""RetoVLA inside SmolVLA: where the registers go, what trains, and cache vs no-cache agreement."""

import pytest
import torch

from conftest import CHUNK, camera_key, flow_inputs, make_batch, policy_fields
from lerobot_policy_retovla import RetoVLAConfig, fast_inference
from lerobot_policy_retovla import modeling_retovla as mr
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy


def make_policy(vlm, cameras=1, seed=0, **overrides):
    torch.manual_seed(seed)
    fields = policy_fields(vlm, cameras=cameras)
    fields.update(overrides)
    return RetoVLAPolicy(RetoVLAConfig(**fields))


@pytest.fixture
def record_injections(monkeypatch):
    """Records (layer-agnostic) every register concatenation: the key length before and after."""
    calls = []
    original = mr.append_registers

    def spy(keys, values, mask, reg_keys, reg_values):
        out = original(keys, values, mask, reg_keys, reg_values)
        calls.append((keys.shape[1], out[0].shape[1], reg_keys.shape[1]))
        return out

    monkeypatch.setattr(mr, "append_registers", spy)
    monkeypatch.setattr(fast_inference, "append_registers", spy)
    return calls


@pytest.mark.parametrize("k", [0, 1, 2, 16])
def test_register_count_sets_parameters_and_keys(tiny_vlm, k, record_injections):
    policy = make_policy(tiny_vlm, num_register_tokens=k)
    policy.forward(make_batch())
    if k == 0:
        assert policy.register_parameter_names() == [] and record_injections == []
        return
    assert policy.model.spatial_aggregator.registers.shape == (k, 64)
    # tiny VLM: 4 layers, cross-attention at 1 and 3; default "last" -> layer 3 only, K extra keys
    assert policy.model.register_injection.layers == [3]
    assert len(record_injections) == 1
    before, after, added = record_injections[0]
    assert after == before + k and added == k


@pytest.mark.parametrize(("layers", "expected"), [("last", [3]), ("all", [1, 3]), ([1], [1]), ("1,3", [1, 3])])
def test_register_layers_choose_where_registers_enter(tiny_vlm, layers, expected, record_injections):
    policy = make_policy(tiny_vlm, register_layers=layers)
    assert policy.model.register_injection.layers == expected
    assert sorted(policy.model.register_injection.k_proj) == [str(i) for i in expected]
    policy.forward(make_batch())
    assert len(record_injections) == len(expected)  # training: once per injected layer
    record_injections.clear()
    policy.eval()
    policy.config.fast_inference = False
    policy.predict_action_chunk(make_batch(with_action=False))
    assert len(record_injections) == len(expected) * policy.config.num_steps  # LeRobot's path: every flow step
    record_injections.clear()
    policy.config.fast_inference = True
    policy.predict_action_chunk(make_batch(with_action=False))
    assert len(record_injections) == len(expected)  # the fast path: once per chunk, shared by the flow steps


def test_gradients_reach_registers_and_frozen_vlm_stays(tiny_vlm):
    # SmolVLA's defaults: VLM frozen, expert trained
    policy = make_policy(tiny_vlm, train_expert_only=True, freeze_vision_encoder=True)
    before = {n: p.detach().clone() for n, p in policy.named_parameters()}
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-2)
    policy.train()
    loss, _ = policy.forward(make_batch(batch_size=3))
    loss.backward()
    new = policy.register_parameter_names()
    assert {n.split(".")[1] for n in new} == {"spatial_aggregator", "register_injection"}
    for name, p in policy.named_parameters():
        if name in new:
            assert p.requires_grad and p.grad is not None and p.grad.abs().sum() > 0, name
    opt.step()
    after = dict(policy.named_parameters())
    for name in ("model.spatial_aggregator.registers", "model.register_injection.gate.logit"):
        assert not torch.equal(before[name], after[name]), name
    frozen = [n for n, p in policy.named_parameters() if not p.requires_grad]
    assert any(n.startswith("model.vlm_with_expert.vlm.") for n in frozen)
    for name in frozen:
        assert torch.equal(before[name], after[name]), name


def _velocity_recorder(policy):
    seen = []
    policy.model.action_out_proj.register_forward_hook(lambda mod, args, out: seen.append(out.detach().clone()))
    return seen


@pytest.mark.parametrize("layers", ["last", "all"])
def test_training_path_and_cached_inference_path_agree(tiny_vlm, layers):
    """v_t at t=1 from the training forward (no cache) equals the first flow step of inference (cache)."""
    policy = make_policy(tiny_vlm, register_layers=layers, num_steps=1, gate_init=2.0)
    v = _velocity_recorder(policy)
    noise, _ = flow_inputs()
    batch = make_batch()
    policy.train()
    policy.forward(batch, noise=noise, time=torch.ones(2))
    kv_train = {i: (k.detach(), w.detach()) for i, (k, w) in policy.model.vlm_with_expert.register_kv.items()}
    policy.eval()
    policy.predict_action_chunk(make_batch(with_action=False), noise=noise)
    kv_infer = policy.model.vlm_with_expert.register_kv
    assert kv_train.keys() == kv_infer.keys()
    for i in kv_train:
        assert torch.allclose(kv_train[i][0], kv_infer[i][0], atol=1e-6)
        assert torch.allclose(kv_train[i][1], kv_infer[i][1], atol=1e-6)
    assert torch.allclose(v[0], v[1], atol=1e-5)
    # the registers are in that velocity: closing the gate changes it
    policy.model.register_injection.gate.override = 0.0
    policy.predict_action_chunk(make_batch(with_action=False), noise=noise)
    assert not torch.allclose(v[1], v[2], atol=1e-4)


def test_register_kv_computed_once_per_observation(tiny_vlm, monkeypatch):
    policy = make_policy(tiny_vlm, num_steps=4)
    calls = []
    policy.model.spatial_aggregator.register_forward_hook(lambda *a: calls.append(1))
    policy.eval()
    policy.reset()
    obs = make_batch(with_action=False)
    for _ in range(CHUNK + 1):  # one new chunk, CHUNK - 1 queued actions, one new chunk
        policy.select_action(obs)
    assert len(calls) == 2


def test_two_cameras_and_a_padded_camera(tiny_vlm):
    """A missing camera (SmolVLA's empty_cameras padding) is masked out of the registers' keys."""
    policy = make_policy(tiny_vlm, cameras=1, empty_cameras=1)
    agg = policy.model.spatial_aggregator
    seen = []
    agg.register_forward_hook(lambda mod, args, out: seen.append((args, out)))
    policy.eval()
    policy.predict_action_chunk(make_batch(with_action=False))
    (patches, valid), r_scene = seen[0]
    n = patches.shape[1] // 2
    assert patches.shape[1] == 2 * n and valid[:, :n].all() and not valid[:, n:].any()
    alone = agg(patches[:, :n], valid[:, :n])
    assert torch.allclose(alone, r_scene, atol=1e-6)

    two = make_policy(tiny_vlm, cameras=2)
    seen2 = []
    two.model.spatial_aggregator.register_forward_hook(lambda mod, args, out: seen2.append(args))
    batch = make_batch(cameras=2, with_action=False)
    two.eval()
    out = two.predict_action_chunk(batch, noise=flow_inputs()[0])
    assert seen2[0][0].shape[1] == 2 * n and seen2[0][1].all()
    batch[camera_key(1)] = torch.rand_like(batch[camera_key(1)])  # the second camera is used
    assert not torch.allclose(out, two.predict_action_chunk(batch, noise=flow_inputs()[0]), atol=1e-5)


def test_gate_state_reported(tiny_vlm):
    policy = make_policy(tiny_vlm, gate_init=-2.0)
    assert policy.register_gate.item() == pytest.approx(0.1192, abs=1e-4)
    assert make_policy(tiny_vlm, num_register_tokens=0).register_gate is None


def test_loss_dict_reports_the_gate_for_training_logs(tiny_vlm):
    _, info = make_policy(tiny_vlm, gate_init=1.0).forward(make_batch())
    assert info["register_gate"] == pytest.approx(0.7311, abs=1e-4)
    _, info = make_policy(tiny_vlm, num_register_tokens=0).forward(make_batch())
    assert "register_gate" not in info
