"""register_gate (issue 20): the scalar gate of the paper, its logit form and the per-query gate, in the
whole model: exact closure, init equivalence, both code paths, training, saving, the optimiser and the analysis."""

import ast
from pathlib import Path

import pytest
import torch

from conftest import IMG, flow_inputs, make_batch, policy_fields, train_policy
from lerobot_policy_retovla import RetoVLAConfig
from lerobot_policy_retovla.modeling_retovla import REGISTER_PREFIXES, RetoVLAPolicy
from lerobot_policy_retovla.registers import GATES, RegisterGate

MODES = ("scalar", "logit", "query")


def make_policy(vlm, seed=0, **overrides):
    torch.manual_seed(seed)
    return RetoVLAPolicy(RetoVLAConfig(**policy_fields(vlm), **overrides))


def share_weights(source, target):
    """Copy every weight of `source` that `target` has (the register ones only where both have them)."""
    own = target.state_dict()
    shared = {k: v for k, v in source.state_dict().items() if k in own and own[k].shape == v.shape}
    missing = set(own) - set(shared)
    assert all(k.startswith(REGISTER_PREFIXES) for k in missing), sorted(missing)
    target.load_state_dict(shared, strict=False)


def set_gate(policy, offset=0.8, seed=3):
    """g = offset, or for "query" b_l = offset and a random w_l (so that tokens get different gates)."""
    gate = policy.model.register_injection.gate
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        if policy.config.register_gate == "query":
            for proj in gate.proj.values():
                proj.weight.copy_(torch.randn(proj.weight.shape, generator=g))
                proj.bias.fill_(offset)
        else:
            gate.logit.fill_(offset)


def velocities(policy):
    """Every v_t the model computes from now on (action_out_proj outputs), in order."""
    seen = []
    policy.model.action_out_proj.register_forward_hook(lambda m, a, out: seen.append(out.detach().clone()))
    return seen


def chunks(policy, batch, noise):
    """Actions (B x chunk x A) on LeRobot's path and on the fast path."""
    policy.eval()
    out = []
    for fast in (False, True):
        policy.config.fast_inference = fast
        out.append(policy.predict_action_chunk(batch, noise=noise.clone()))
    policy.config.fast_inference = True
    return out


@pytest.mark.parametrize("layers", ["last", "all"])
def test_logit_gate_closed_gives_the_k0_actions(tiny_vlm, layers):
    """g -> -inf (g = -1e4, and the override 0 = log 0 = -inf): the actions and the training loss of a
    K = 0 model with the same weights, on both paths; a scalar gate closed does not (its logits stay 0)."""
    noise, time = flow_inputs()
    batch, obs = make_batch(), make_batch(with_action=False)
    base = make_policy(tiny_vlm, num_register_tokens=0)
    base_loss, _ = base.forward(batch, noise=noise, time=time)
    base_slow, base_fast = chunks(base, obs, noise)
    for mode, gate_init in (("logit", -1e4), ("scalar", -1e4)):
        policy = make_policy(tiny_vlm, seed=1, register_layers=layers, register_gate=mode, gate_init=gate_init)
        share_weights(base, policy)
        loss, _ = policy.forward(batch, noise=noise, time=time)
        slow, fast = chunks(policy, obs, noise)
        if mode == "scalar":  # the paper's gate at sigmoid(g) = 0: not the baseline
            assert (slow - base_slow).abs().max() > 1e-4
            continue
        assert loss.item() == pytest.approx(base_loss.item(), abs=1e-6)
        assert (slow - base_slow).abs().max() <= 1e-6 and (fast - base_fast).abs().max() <= 1e-6
        policy.model.register_injection.gate.logit.data.fill_(2.0)
        policy.model.register_injection.gate.override = 0.0  # the sweep's closed end: bias -inf
        closed_slow, closed_fast = chunks(policy, obs, noise)
        assert (closed_slow - base_slow).abs().max() <= 1e-6 and (closed_fast - base_fast).abs().max() <= 1e-6
        policy.model.register_injection.gate.override = None  # and open, the registers matter
        assert (chunks(policy, obs, noise)[0] - base_slow).abs().max() > 1e-4


def test_query_gate_starts_at_the_scalar_gates_value(tiny_vlm):
    """At init every token's gate is sigmoid(gate_init), the scalar gate's value, and the model is the
    logit-gate model with g = gate_init (same weights): same loss, same actions on both paths."""
    noise, time = flow_inputs()
    batch, obs = make_batch(), make_batch(with_action=False)
    for gate_init in (0.0, -1.5):
        query = make_policy(tiny_vlm, register_layers="all", register_gate="query", gate_init=gate_init)
        logit = make_policy(tiny_vlm, seed=1, register_layers="all", register_gate="logit", gate_init=gate_init)
        share_weights(query, logit)
        scalar = RegisterGate(gate_init)().item()
        assert query.register_gate.item() == scalar
        injection = query.model.register_injection
        hidden = torch.randn(2, 6, injection.gate.proj["1"].in_features)
        for layer in injection.layers:  # every token, every layer, whatever its hidden state
            assert torch.allclose(injection.log_gate(layer, hidden).exp(), torch.full((2, 6, 1), scalar), atol=1e-7)
        q_loss, info = query.forward(batch, noise=noise, time=time)
        l_loss, _ = logit.forward(batch, noise=noise, time=time)
        assert info["register_gate"] == pytest.approx(scalar) and q_loss.item() == pytest.approx(
            l_loss.item(), abs=1e-6
        )
        for a, b in zip(chunks(query, obs, noise), chunks(logit, obs, noise), strict=True):
            assert (a - b).abs().max() <= 1e-6


@pytest.mark.parametrize("layers", ["last", "all", [1]])
@pytest.mark.parametrize("mode", MODES)
def test_every_gate_trains_and_infers_on_both_paths(tiny_vlm, mode, layers):
    """Forward + backward reaches the gate; the training forward's v_t at t = 1 equals inference's first
    flow step; the fast path gives LeRobot's actions within 1e-5 (the tolerance of test_identity)."""
    policy = make_policy(tiny_vlm, register_layers=layers, register_gate=mode)
    set_gate(policy)
    seen = velocities(policy)
    noise, _ = flow_inputs()
    policy.train()
    loss, info = policy.forward(make_batch(), noise=noise, time=torch.ones(2))
    loss.backward()
    for name, p in policy.model.register_injection.gate.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert 0.0 < info["register_gate"] < 1.0
    slow, fast = chunks(policy, make_batch(with_action=False), noise)
    steps = policy.config.num_steps
    assert len(seen) == 1 + 2 * steps
    assert torch.allclose(seen[0], seen[1], atol=1e-5)  # training path = LeRobot's first flow step
    assert (fast - slow).abs().max() <= 1e-5 and not torch.equal(fast, torch.zeros_like(fast))


def test_biased_eager_attention_is_lerobots_with_a_zero_bias(tiny_vlm):
    vlm = make_policy(tiny_vlm).model.vlm_with_expert
    g = torch.Generator().manual_seed(0)
    q = torch.randn(2, 6, vlm.num_attention_heads, 16, generator=g)
    k, v = (torch.randn(2, 10, vlm.num_key_value_heads, 16, generator=g) for _ in range(2))
    mask = torch.rand(2, 6, 10, generator=g) > 0.3
    ref = vlm.eager_attention_forward(mask, 2, 16, q, k, v)
    assert torch.equal(vlm.eager_attention_with_bias(mask, 2, 16, q, k, v, torch.zeros(2, 6, 10)), ref)


@pytest.mark.parametrize("mode", ["logit", "query"])
def test_gates_are_saved_and_loaded(tiny_vlm, tmp_path, mode):
    policy = make_policy(tiny_vlm, register_layers="all", register_gate=mode, register_gate_lr_scale=30.0)
    set_gate(policy)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = RetoVLAPolicy.from_pretrained(tmp_path / "ckpt")
    assert (loaded.config.register_gate, loaded.config.register_gate_lr_scale) == (mode, 30.0)
    assert loaded.new_parameter_names == []
    ref, got = policy.state_dict(), loaded.state_dict()
    assert ref.keys() == got.keys() and all(torch.equal(ref[k], got[k]) for k in ref)
    obs, noise = make_batch(with_action=False), flow_inputs()[0]
    for a, b in zip(chunks(policy, obs, noise), chunks(loaded, obs, noise), strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("mode", MODES)
def test_gate_lr_scale_through_lerobots_optimizer_preset(tiny_vlm, mode):
    """get_optim_params -> SmolVLA's AdamW preset and cosine schedule: the gate's offset gets scale x the
    lr at every step; scale 1 is SmolVLA's single group."""
    policy = make_policy(tiny_vlm, register_gate=mode)
    assert policy.get_optim_params() is not None and len(list(policy.get_optim_params())) == len(
        list(policy.parameters())
    )
    policy = make_policy(tiny_vlm, register_gate=mode, register_gate_lr_scale=30.0)
    offsets = policy.gate_offset_parameters()
    assert len(offsets) == 1  # g, or b_l of the one injected layer ("last")
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = policy.config.get_scheduler_preset().build(optimizer, num_training_steps=100)
    rest, gate = optimizer.param_groups
    assert [id(p) for p in gate["params"]] == [id(p) for p in offsets]
    assert len(rest["params"]) + len(offsets) == len(list(policy.parameters()))
    for _ in range(3):
        policy.forward(make_batch())[0].backward()
        optimizer.step()
        scheduler.step()
        assert gate["lr"] == pytest.approx(30.0 * rest["lr"])
    assert rest["lr"] < policy.config.optimizer_lr  # still warming up, both groups alike


@pytest.mark.parametrize("mode", MODES)
def test_analysis_records_the_gate_mode(tiny_vlm, mode):
    from retovla.analysis.attention import attention_masses, capture_cross_attention
    from retovla.analysis.run import analyze

    policy = make_policy(tiny_vlm, register_layers="all", register_gate=mode)
    set_gate(policy, offset=0.0)  # sigmoid(0) = 0.5 is on the sweep's grid: the model as it is
    result = analyze(policy, make_batch(with_action=False))
    assert result["gate_mode"] == mode and result["gate"] == 0.5
    sweep = result["action_delta"]["gate_sweep"]
    assert sweep[0.5] == pytest.approx(0.0, abs=1e-6) and sweep[0.0] > 1e-4 and sweep[1.0] > 1e-4
    closed = result["closed_gate"]
    if mode == "scalar":
        assert closed["M_reg"] > 0.01 and "gate" not in result["masses"]
        return
    # a logit-form gate closed is exact: no register mass, the actions of the model without registers
    assert closed["M_reg"] == 0.0
    assert closed["action_delta"] == pytest.approx(result["action_delta"]["no_registers"], abs=1e-6)
    assert 0.0 < result["masses"]["gate"] < 1.0 and result["masses"]["M_reg"] > 0
    # the attention the recorder sees is the same on both inference paths
    policy.eval()
    obs, noise = make_batch(with_action=False), flow_inputs()[0]
    masses = []
    for fast in (False, True):
        policy.config.fast_inference = fast
        with capture_cross_attention(policy) as records:
            policy.predict_action_chunk(obs, noise=noise)
        masses.append(attention_masses(records))
    for name in ("M_reg", "M_img", "gate"):
        assert masses[0][name] == pytest.approx(masses[1][name], abs=1e-6)
    if mode == "query":  # tokens differ in their gates
        gates = torch.cat([r["gate"] for r in records])
        assert gates.std() > 1e-3


def test_lerobot_train_applies_the_gate_lr_scale(tiny_vlm, tmp_path):
    """lerobot-train with the policy's preset: after one AdamW step (a sign step: |delta| = lr exactly
    for a coordinate with a gradient) b_l moved optimizer_lr * scale, w_l (init 0) optimizer_lr."""
    from safetensors.torch import load_file

    from retovla.suites.toy.task import make_toy_dataset
    from retovla.training import lerobot_train_command, run_lerobot_train

    root = tmp_path / "toy"
    make_toy_dataset(root, episodes=2, frames=6, image_size=IMG, cameras=("top",))
    fields = train_policy(tiny_vlm, register_gate="query", register_gate_lr_scale=50.0, optimizer_lr=1e-3)
    args = lerobot_train_command(root, tmp_path / "out", fields, steps=1, batch_size=2, log_freq=1)
    weights = load_file(run_lerobot_train(args, log_file=tmp_path / "train.log") / "model.safetensors")
    b = weights["model.register_injection.gate.proj.3.bias"]
    w = weights["model.register_injection.gate.proj.3.weight"]
    assert b.abs().item() == pytest.approx(50 * 1e-3, rel=1e-3)  # one step at 50 x lr (1 step: no warmup; eps)
    moved = w[w != 0].abs()
    assert len(moved) > 0 and torch.allclose(moved, torch.full_like(moved, 1e-3), rtol=1e-3)


def test_no_module_but_registers_asks_which_gate_mode_it_has():
    """A gate mode is one class (issue 36 item 4): outside registers.py no code compares a value with a mode's
    name (`== "query"`, `in ("logit", "query")`); it asks the class (`GATES[mode].in_values`, `per_token`, ...)."""
    src = Path(__file__).resolve().parents[1] / "src"
    found = []
    for path in sorted(src.rglob("*.py")):
        if path.name == "registers.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Compare):
                names = {c.value for c in ast.walk(node) if isinstance(c, ast.Constant) and isinstance(c.value, str)}
                if names & set(GATES):
                    found.append(f"{path.relative_to(src)}:{node.lineno}")
    assert not found, found
