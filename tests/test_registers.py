"""The paper's modules on their own (torch only): aggregator (eq. 1), gate, injection (eq. 2-3)."""

import math
import re

import pytest
import torch

from lerobot_policy_retovla.registers import (
    QueryGate,
    RegisterGate,
    RegisterInjection,
    SpatialContextAggregator,
    append_registers,
    register_logit_bias,
)


@pytest.mark.parametrize("k", [1, 2, 16])
def test_aggregator_shapes_and_init(k):
    torch.manual_seed(0)
    agg = SpatialContextAggregator(dim=32, num_registers=k, num_heads=4, init_std=0.02)
    assert agg.registers.shape == (k, 32) and agg.num_registers == k
    assert 0.005 < agg.registers.std().item() < 0.06 or k == 1
    out = agg(torch.randn(3, 20, 32))
    assert out.shape == (3, k, 32) and torch.isfinite(out).all()


def test_aggregator_ignores_padded_patches_and_zeroes_empty_samples():
    torch.manual_seed(0)
    agg = SpatialContextAggregator(dim=16, num_registers=2, num_heads=2)
    patches = torch.randn(2, 10, 16)
    valid = torch.ones(2, 10, dtype=torch.bool)
    valid[0, 6:] = False  # second camera of sample 0 is padding
    valid[1] = False  # sample 1 has no camera at all
    out = agg(patches, valid)
    changed = patches.clone()
    changed[0, 6:] = 100 * torch.randn(4, 16)
    changed[1] = torch.randn(10, 16)
    again = agg(changed, valid)
    assert torch.allclose(out[0], again[0], atol=1e-6)
    assert torch.equal(out[1], torch.zeros(2, 16)) and torch.equal(again[1], torch.zeros(2, 16))
    # the valid patches do matter
    changed[0, :6] += torch.randn(6, 16)  # (a constant shift would be normed away)
    assert not torch.allclose(agg(changed, valid)[0], out[0], atol=1e-4)


def test_aggregator_is_attention_over_patches():
    """With one head and identity projections, R_scene is the softmax-weighted mean of the normed patches."""
    torch.manual_seed(0)
    d = 8
    agg = SpatialContextAggregator(dim=d, num_registers=1, num_heads=1)
    with torch.no_grad():
        agg.attn.in_proj_weight.copy_(torch.cat([torch.eye(d)] * 3))
        agg.attn.in_proj_bias.zero_()
        agg.attn.out_proj.weight.copy_(torch.eye(d))
        agg.attn.out_proj.bias.zero_()
    p = torch.randn(1, 5, d)
    kv = agg.norm(p)
    w = torch.softmax(agg.registers @ kv[0].T / math.sqrt(d), dim=-1)
    assert torch.allclose(agg(p)[0], w @ kv[0], atol=1e-5)


def test_heads_must_divide_width():
    with pytest.raises(ValueError, match="must divide"):
        SpatialContextAggregator(dim=30, num_registers=2, num_heads=4)


def test_gate_is_sigmoid_of_g_with_override():
    gate = RegisterGate(init=2.0)
    assert gate().item() == pytest.approx(1 / (1 + math.exp(-2.0)))
    gate.override = 0.25
    assert gate().item() == 0.25
    gate.override = None
    assert gate().item() == pytest.approx(0.8808, abs=1e-4)


def test_injection_scales_by_gate_and_has_one_projection_pair_per_layer():
    torch.manual_seed(0)
    inj = RegisterInjection(dim=16, num_kv_heads=2, head_dim=4, layers=[1, 3], gate_init=0.0)
    r = torch.randn(3, 2, 16)
    kv = inj(r)
    assert sorted(kv) == [1, 3]
    k1, v1 = kv[1]
    assert k1.shape == (3, 2, 2, 4) and v1.shape == (3, 2, 2, 4)
    expected = 0.5 * inj.k_proj["1"](r).view(3, 2, 2, 4)
    assert torch.allclose(k1, expected)
    inj.gate.override = 0.0
    k0, v0 = inj(r)[3]
    assert torch.equal(k0, torch.zeros_like(k0)) and torch.equal(v0, torch.zeros_like(v0))


def test_append_registers_concatenates_after_vlm_and_unmasks_registers():
    keys, values = torch.randn(2, 5, 2, 4), torch.randn(2, 5, 2, 4)
    mask = torch.zeros(2, 3, 5, dtype=torch.bool)
    mask[:, :, :2] = True
    rk, rv = torch.randn(2, 2, 2, 4), torch.randn(2, 2, 2, 4)
    k, v, m = append_registers(keys, values, mask, rk, rv)
    assert k.shape == (2, 7, 2, 4) and m.shape == (2, 3, 7)
    assert torch.equal(k[:, :5], keys) and torch.equal(k[:, 5:], rk) and torch.equal(v[:, 5:], rv)
    assert torch.equal(m[:, :, :5], mask) and m[:, :, 5:].all()


def test_logit_form_of_the_scalar_gate():
    gate = RegisterGate(init=1.0)
    assert gate.log().item() == pytest.approx(math.log(1 / (1 + math.exp(-1.0))))
    assert RegisterGate(init=-1e4).log().item() == -1e4  # finite, and exp() of it is 0 in float32
    gate.override = 0.25
    assert gate.log().item() == pytest.approx(math.log(0.25))
    gate.override = 0.0
    assert gate.log().item() == -math.inf  # closed exactly


@pytest.mark.parametrize("init", [0.0, -2.0])
def test_query_gate_starts_at_the_scalar_gate_and_is_per_token(init):
    gate = QueryGate(dim=8, layers=[1, 3], init=init)
    x = torch.randn(2, 5, 8)
    for layer in (1, 3):
        assert torch.allclose(gate.log(layer, x).exp(), torch.full((2, 5, 1), RegisterGate(init)().item()), atol=1e-7)
    assert gate().item() == pytest.approx(RegisterGate(init)().item())
    with torch.no_grad():
        gate.proj["3"].weight.normal_()
    z = x @ gate.proj["3"].weight[0] + init  # w . x_i + b, one per token
    assert torch.allclose(gate.log(3, x)[..., 0], torch.nn.functional.logsigmoid(z), atol=1e-6)
    assert gate.log(3, x).std() > 0.1 and torch.equal(gate.log(1, x), gate.log(1, x * 0))  # layer 1 untouched
    # the sweep replaces b_l, keeping w_l . x_i; 0 and 1 close and open every token
    gate.override = 0.3
    expected = torch.nn.functional.logsigmoid(z - init + math.log(0.3 / 0.7))
    assert torch.allclose(gate.log(3, x)[..., 0], expected, atol=1e-5)
    gate.override = 0.0
    assert (gate.log(3, x) == -math.inf).all()
    gate.override = 1.0
    assert torch.equal(gate.log(3, x), torch.zeros(2, 5, 1))


@pytest.mark.parametrize("mode", ["logit", "query"])
def test_logit_form_injection_leaves_register_kv_unscaled(mode):
    torch.manual_seed(0)
    inj = RegisterInjection(dim=16, num_kv_heads=2, head_dim=4, layers=[1, 3], gate_init=-1.0, gate=mode, expert_dim=12)
    r = torch.randn(3, 2, 16)
    k, v = inj(r)[1]
    assert torch.equal(k, inj.k_proj["1"](r).view(3, 2, 2, 4)) and torch.equal(v, inj.v_proj["1"](r).view(3, 2, 2, 4))
    log_gate = inj.log_gate(1, torch.randn(3, 7, 12))
    assert log_gate.shape == (() if mode == "logit" else (3, 7, 1))
    assert torch.allclose(log_gate.exp(), torch.tensor(1 / (1 + math.e)))
    assert RegisterInjection(16, 2, 4, [1], gate="scalar").log_gate(1, torch.randn(3, 7, 12)) is None
    with pytest.raises(ValueError, match="gate must be one of"):
        RegisterInjection(16, 2, 4, [1], gate="tanh")


def test_logit_bias_multiplies_the_register_weights_by_the_gate():
    """softmax(s + bias): register weights gate * exp(s_j) / Z, renormalised; gate 0 is the softmax without them."""
    mask = torch.ones(1, 2, 5, dtype=torch.bool)
    logits = torch.randn(1, 2, 5)
    gate = torch.tensor([[[0.2], [0.0]]])  # query 0: 0.2; query 1: closed
    bias = register_logit_bias(gate.log(), mask, num_registers=2)
    assert bias.shape == (1, 2, 5) and torch.equal(bias[..., :3], torch.zeros(1, 2, 3))
    weights = (logits + bias).softmax(-1)
    unnormalised = torch.cat([logits[..., :3].exp(), gate * logits[..., 3:].exp()], -1)
    assert torch.allclose(weights, unnormalised / unnormalised.sum(-1, keepdim=True), atol=1e-6)
    assert torch.allclose(weights[0, 1, :3], logits[0, 1, :3].softmax(-1), atol=1e-7) and (weights[0, 1, 3:] == 0).all()
    assert torch.equal(register_logit_bias(torch.tensor(-0.5), mask, 2)[..., 3:], torch.full((1, 2, 2), -0.5))


def test_a_gate_mode_is_one_class_registered_in_gates(monkeypatch):
    """Issue 36 item 4: a new mode is its class in GATES; the injection, the config, the arms and a checkpoint's
    gate reading take it from there (here sigmoid(g) / 2 in K_reg, V_reg)."""
    from lerobot_policy_retovla import RetoVLAConfig
    from lerobot_policy_retovla.registers import GATES
    from retovla.arms import Arm
    from retovla.checkpoints import gate_offset_names

    class HalfGate(RegisterGate):
        mode = "half"

        def forward(self):
            return super().forward() / 2

    monkeypatch.setitem(GATES, "half", HalfGate)
    torch.manual_seed(0)
    injection = RegisterInjection(8, num_kv_heads=2, head_dim=4, layers=[0, 2], gate="half")
    r_scene = torch.randn(3, 2, 8)
    out = injection(r_scene)
    k = injection.k_proj["2"](r_scene).view(3, 2, 2, 4)
    assert injection.mode == "half" and isinstance(injection.gate, HalfGate)
    assert torch.allclose(out[2][0], 0.25 * k)  # sigmoid(0) / 2
    assert injection.log_gate(2, torch.randn(3, 5, 8)) is None  # in K_reg, V_reg: no logit bias
    assert injection.gate.offset_parameters() == [injection.gate.logit]
    assert RetoVLAConfig(register_gate="half").register_gate == "half"
    assert Arm(2, "half").name == "k2_half"
    assert gate_offset_names().fullmatch("model.register_injection.gate.logit")
    monkeypatch.delitem(GATES, "half")
    with pytest.raises(ValueError, match="register_gate must be one of"):
        RetoVLAConfig(register_gate="half")


@pytest.mark.parametrize("mode", ["scalar", "logit", "query"])
def test_each_gate_modes_class_says_how_it_acts(mode):
    """in_values: eq. 2-3 (K_reg, V_reg scaled, no logit bias); per_token: a gate per query token; the offset
    parameters are found by the class's OFFSET_NAMES in the injection's state dict."""
    from lerobot_policy_retovla.registers import GATES

    injection = RegisterInjection(8, num_kv_heads=2, head_dim=4, layers=[1, 3], gate=mode, expert_dim=6)
    gate = injection.gate
    assert type(gate) is GATES[mode] and gate.in_values == (mode == "scalar") and gate.per_token == (mode == "query")
    bias = injection.log_gate(3, torch.randn(2, 5, 6))
    assert (bias is None) == gate.in_values
    if bias is not None:
        assert bias.shape == ((2, 5, 1) if gate.per_token else ())
    names = {n for n, p in gate.named_parameters() if any(p is q for q in gate.offset_parameters())}
    assert names == {n for n, _ in gate.named_parameters() if re.fullmatch(GATES[mode].OFFSET_NAMES, n)}
    assert names == ({"proj.1.bias", "proj.3.bias"} if mode == "query" else {"logit"})
