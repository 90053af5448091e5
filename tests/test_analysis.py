"""The paper's analytical metrics on cases with known answers (issue 6, first part: capture and metrics)."""

import json

import pytest
import torch

from conftest import ACTION_DIM, CHUNK, camera_key, flow_inputs, make_batch, policy_fields
from lerobot_policy_retovla import RetoVLAConfig
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy
from retovla.analysis.attention import (
    action_delta,
    attention_masses,
    attention_weights,
    capture_cross_attention,
    gate_override,
    velocity,
    without_registers,
)
from retovla.register_noise import register_noise


def make_policy(vlm, **overrides):
    torch.manual_seed(0)
    return RetoVLAPolicy(RetoVLAConfig(**policy_fields(vlm), **overrides))


@pytest.mark.parametrize("k", [0, 2])
def test_capture_changes_no_action(tiny_vlm, k):
    policy = make_policy(tiny_vlm, num_register_tokens=k, register_layers="all")
    policy.eval()
    noise = flow_inputs()[0]
    obs = make_batch(with_action=False)
    off = policy.predict_action_chunk(obs, noise=noise)
    with capture_cross_attention(policy) as records:
        on = policy.predict_action_chunk(obs, noise=noise)
    again = policy.predict_action_chunk(obs, noise=noise)
    assert torch.equal(off, on) and torch.equal(off, again)
    # every cross-attention layer (1 and 3 of the tiny VLM), every flow step
    assert sorted({r["layer"] for r in records}) == [1, 3]
    assert len(records) == 2 * policy.config.num_steps
    assert policy.model.vlm_with_expert.attention_recorder is None
    # the fast inference path (default) records the same attention as LeRobot's path
    policy.config.fast_inference = False
    with capture_cross_attention(policy) as slow_records:
        policy.predict_action_chunk(obs, noise=noise)
    fast, slow = attention_masses(records), attention_masses(slow_records)
    for layer in (1, 3):
        for name in ("M_reg", "M_img", "M_rest"):
            assert fast["layers"][layer][name] == pytest.approx(slow["layers"][layer][name], abs=1e-6)


def test_weights_match_the_attention_actually_used(tiny_vlm):
    """alpha recomputed by the recorder reproduces the attention output LeRobot computes."""
    policy = make_policy(tiny_vlm)
    vlm = policy.model.vlm_with_expert
    seen = []

    def recorder(layer, mask, query, keys, values, num_registers, logit_bias):
        alpha = attention_weights(mask, query, keys, vlm.num_attention_heads, logit_bias)
        groups = vlm.num_attention_heads // values.shape[2]
        out = torch.einsum("bhql,blhd->bqhd", alpha, values.float().repeat_interleave(groups, dim=2))
        ref = vlm.eager_attention_forward(mask, query.shape[0], query.shape[-1], query, keys, values)
        seen.append((out.flatten(2), ref))

    vlm.attention_recorder = recorder
    try:
        policy.forward(make_batch())
    finally:
        vlm.attention_recorder = None
    assert seen and all(torch.allclose(a, b, atol=1e-5) for a, b in seen)


def test_masses_sum_to_one_and_registers_hold_mass(tiny_vlm):
    policy = make_policy(tiny_vlm, register_layers="all", gate_init=3.0)
    with capture_cross_attention(policy) as records:
        policy.forward(make_batch())
    masses = attention_masses(records)
    assert sorted(masses["layers"]) == [1, 3]
    for m in [masses, *masses["layers"].values()]:
        assert m["M_reg"] + m["M_img"] + m["M_rest"] == pytest.approx(1.0, abs=1e-5)
        assert 0 < m["M_reg"] < 1 and 0 < m["M_img"] < 1 and m["M_rest"] > 0
    baseline = make_policy(tiny_vlm, num_register_tokens=0)
    with capture_cross_attention(baseline) as records:
        baseline.forward(make_batch())
    base = attention_masses(records)
    assert base["M_reg"] == 0.0 and base["M_img"] + base["M_rest"] == pytest.approx(1.0, abs=1e-5)
    # renormalising over the non-register keys changes nothing without registers and raises M_img with them
    assert base["M_img_renorm"] == pytest.approx(base["M_img"], abs=1e-6)
    assert masses["M_img_renorm"] > masses["M_img"]


def test_image_mask_marks_exactly_the_image_tokens(tiny_vlm):
    policy = make_policy(tiny_vlm)
    with capture_cross_attention(policy) as records:
        policy.forward(make_batch())
    mask = records[0]["image_mask"]
    assert mask[:16].all() and not mask[16:].any()  # 16 tokens per 64 px camera, then language and state


def test_closed_gate_adds_nothing_to_values_but_keeps_mass(tiny_vlm):
    policy = make_policy(tiny_vlm, gate_init=2.0)
    batch = make_batch()
    noise, time = flow_inputs()
    with gate_override(policy, 0.0), capture_cross_attention(policy) as records:
        v_closed = velocity(policy, batch, noise, time)
        reg_values = policy.model.vlm_with_expert.register_kv[3][1]
    assert torch.equal(reg_values, torch.zeros_like(reg_values))  # sigmoid(g) V_reg = 0: no value added
    assert attention_masses(records)["M_reg"] > 0.01  # logits 0, not -inf: the registers keep mass
    with without_registers(policy):
        v_removed = velocity(policy, batch, noise, time)
    assert not torch.allclose(v_closed, v_removed, atol=1e-6)  # renormalised weights: not the baseline
    assert v_closed.shape == (2, CHUNK, ACTION_DIM)  # the trained action dims only, not max_action_dim


def test_gate_sweep_action_delta(tiny_vlm):
    policy = make_policy(tiny_vlm, gate_init=0.0)
    batch, (noise, time) = make_batch(), flow_inputs()
    reference = velocity(policy, batch, noise, time)
    deltas = {}
    for value in (0.0, 0.5, 1.0):
        with gate_override(policy, value):
            deltas[value] = action_delta(reference, velocity(policy, batch, noise, time))
    assert deltas[0.5] == pytest.approx(0.0, abs=1e-6)  # sigmoid(0) = 0.5 is the learned gate here
    assert deltas[0.0] > 1e-4 and deltas[1.0] > 1e-4
    with pytest.raises(ValueError, match="must lie in"), gate_override(policy, 1.5):
        pass


def test_register_noise(tiny_vlm):
    policy = make_policy(tiny_vlm, gate_init=2.0)
    batch, (noise, time) = make_batch(), flow_inputs()
    reference = velocity(policy, batch, noise, time)
    with register_noise(policy, scale=0.0):
        assert torch.equal(velocity(policy, batch, noise, time), reference)
    with register_noise(policy, scale=1.0):
        noisy = velocity(policy, batch, noise, time)
    assert action_delta(reference, noisy) > 1e-4
    assert torch.equal(velocity(policy, batch, noise, time), reference)  # the hook is gone


@pytest.mark.parametrize("fast", [True, False])
def test_flow_steps_follow_lerobots_euler_loop(tiny_vlm, fast):
    """Every step of the policy's own sampling: x_1 = noise, x_(t+dt) = x_t + dt v_t, t = 1, 2/3, 1/3, the
    chunk a_0 the last step gives, each step's own attention records; on both inference paths."""
    from retovla.analysis.attention import flow_steps

    policy = make_policy(tiny_vlm, register_layers="all", fast_inference=fast)
    obs, noise = make_batch(with_action=False), flow_inputs()[0]
    with flow_steps(policy) as steps:
        actions = policy.predict_action_chunk(obs, noise=noise)
    n = policy.config.num_steps
    assert len(steps) == n and [s["time"] for s in steps] == pytest.approx([1.0, 2 / 3, 1 / 3])
    assert torch.equal(steps[0]["x_t"], noise)
    for now, after in zip(steps, [*steps[1:], None], strict=True):
        x = now["x_t"] + (-1.0 / n) * now["v_t"]  # LeRobot's update, dt = -1/n
        assert torch.equal(x, after["x_t"]) if after else torch.equal(x[..., :ACTION_DIM], actions)
        assert sorted(r["layer"] for r in now["records"]) == [1, 3]  # one record per cross-attention layer
    assert "denoise_step" not in vars(policy.model) and policy.model.vlm_with_expert.attention_recorder is None
    assert torch.equal(policy.predict_action_chunk(obs, noise=noise), actions)  # recording changed nothing


def _analyze_noises(monkeypatch) -> list:
    """Patches run.sample to keep the noise x_1 of every sampling run `analyze` makes."""
    from retovla.analysis import run

    noises, sample = [], run.sample

    def recording(policy, batch, noise, size):
        noises.append(noise.clone())
        return sample(policy, batch, noise, size)

    monkeypatch.setattr(run, "sample", recording)
    return noises


def test_analyze_reports_every_metric_along_the_sampling(tiny_vlm, monkeypatch):
    from retovla.analysis.run import GATE_VALUES, analyze

    noises = _analyze_noises(monkeypatch)
    policy, obs = make_policy(tiny_vlm, gate_init=0.0), make_batch(batch_size=3, with_action=False)
    result = analyze(policy, obs, batch_size=2)  # two parts of 2 and 1 frames
    n = policy.config.num_steps
    # the same x_1 for the policy, the 7 gate values, R_scene -> noise and no registers
    assert len(noises) == 1 + len(GATE_VALUES) + 2 and all(torch.equal(x, noises[0]) for x in noises)
    assert result["num_steps"] == n and result["flow_times"] == pytest.approx([1.0, 2 / 3, 1 / 3])
    for key in ("masses_by_step", "maps_by_step", "velocity_norm_by_step", "action_delta_by_step"):
        assert len(result[key]) == n, key
    by_step, mean = result["action_delta_by_step"], result["action_delta"]
    assert [d["step"] for d in by_step] == list(range(n)) and [d["time"] for d in by_step] == result["flow_times"]
    # the averaged figures are the means of the per-step ones
    for name in ("noise", "no_registers", "velocity_norm"):
        assert mean[name] == pytest.approx(sum(d[name] for d in by_step) / n, rel=1e-12)
        assert mean["all_dims"][name] == pytest.approx(sum(d["all_dims"][name] for d in by_step) / n, rel=1e-12)
    assert mean["gate_sweep"][0.0] == pytest.approx(sum(d["gate_sweep"][0.0] for d in by_step) / n, rel=1e-12)
    assert result["velocity_norm"] == pytest.approx(sum(result["velocity_norm_by_step"]) / n, rel=1e-12)
    steps = result["masses_by_step"]
    for layer in (None, 3):
        for name in ("M_reg", "M_img", "M_img_renorm", "M_rest"):
            pick = (lambda m: m[name]) if layer is None else (lambda m: m["layers"][layer][name])  # noqa: B023
            assert pick(result["masses"]) == pytest.approx(sum(pick(m) for m in steps) / n, abs=1e-6)
    for key in ("maps", "maps_renorm"):
        per_step = torch.tensor([m[key][camera_key(0)]["mean"] for m in result["maps_by_step"]])
        assert result[key][camera_key(0)]["mean"] == pytest.approx(per_step.mean(0).tolist(), abs=1e-6)
    assert len(result["per_frame"]["M_img"]) == 3
    assert sum(result["per_frame"]["M_img"]) / 3 == pytest.approx(result["masses"]["M_img"], abs=1e-6)
    # the steps differ (x_t moves), and the interventions change v_t and the sampled chunk
    assert len({m["M_img"] for m in steps}) == n and len({d["noise"] for d in by_step}) == n
    assert set(mean["gate_sweep"]) == set(GATE_VALUES) and mean["gate_sweep"][0.5] == 0.0  # the learned sigmoid(g)
    assert mean["noise"] > 0 and mean["no_registers"] > 0 and result["masses"]["M_reg"] > 0
    final = result["final_action_delta"]
    assert final["action_norm"] > 0 and final["noise"] > 0 and final["gate_sweep"][0.5] == 0.0
    assert result["closed_gate"]["action_delta"] == mean["gate_sweep"][0.0] and result["closed_gate"]["M_reg"] > 0
    reto_noise = noises.pop(0)
    noises.clear()
    base = analyze(make_policy(tiny_vlm, num_register_tokens=0), obs)
    assert base["masses"]["M_reg"] == 0.0 and "action_delta" not in base and len(base["masses_by_step"]) == n
    assert len(noises) == 1 and torch.equal(noises[0], reto_noise)  # the baseline samples from the same x_1


def test_analyze_is_reproducible_and_ignores_the_action_target(tiny_vlm):
    """With the same noise two calls agree exactly; batch["action"] (the old t-slice's x_t) changes nothing."""
    from retovla.analysis.run import analyze

    policy, obs = make_policy(tiny_vlm, gate_init=1.0), make_batch(with_action=False)
    first = analyze(policy, obs)
    assert analyze(policy, obs) == first
    for action in (torch.zeros(2, CHUNK, ACTION_DIM), 5 * torch.randn(2, CHUNK, ACTION_DIM)):
        assert analyze(policy, obs | {"action": action}) == first
    assert analyze(policy, obs, seed=1)["action_delta"] != first["action_delta"]  # other noise, other numbers


def test_rollout_masses_per_episode_and_by_outcome(tiny_vlm):
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_policy_retovla import make_retovla_pre_post_processors
    from retovla.analysis.run import rollout_masses
    from retovla.suites import EvalRun, get_suite

    fields = policy_fields(tiny_vlm)
    fields["input_features"] = {
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
        "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
    }
    torch.manual_seed(0)
    cfg = RetoVLAConfig(**fields)
    policy = RetoVLAPolicy(cfg)
    stats = {k: {"mean": torch.zeros(4), "std": torch.ones(4)} for k in ("observation.state", "action")}
    pre, post = make_retovla_pre_post_processors(cfg, stats)
    suite = get_suite("metaworld:button-press-topdown-v3")
    result = rollout_masses(policy, pre, post, suite, EvalRun(episodes=2, episode_length=8))
    assert len(result["episodes"]) == 2
    for ep in result["episodes"]:
        assert ep["M_reg"] + ep["M_img"] + ep["M_rest"] == pytest.approx(1.0, abs=1e-5) and ep["M_reg"] > 0
    assert result["by_outcome"]["failure"]["episodes"] == 2  # 8 steps: an untrained policy cannot succeed
    assert "reset" not in vars(policy)  # the episode marker is removed again
    trace = result["gate_trace"]  # the scalar gate per chunk, with Meta-World's gripper-object distance
    assert trace["mode"] == "scalar" and trace["distance_available"]
    assert [[c["step"] for c in e["chunks"]] for e in trace["episodes"]] == [[0, CHUNK]] * 2
    assert all(0 < c["distance"] < 1 for e in trace["episodes"] for c in e["chunks"])


def test_analysis_plots(tiny_vlm, tmp_path):
    from retovla.analysis.plots import plot_analysis
    from retovla.analysis.run import analyze

    result = analyze(make_policy(tiny_vlm, register_layers="all"), make_batch(with_action=False))
    result["rollouts"] = {
        "by_outcome": {
            "failure": {"episodes": 2, "M_reg_mean": 0.1, "M_reg_std": 0.01, "M_img_mean": 0.5, "M_img_std": 0.05}
        }
    }
    paths = plot_analysis(result, tmp_path)
    assert [p.name for p in paths] == ["masses.png", "gate_sweep.png", "outcome.png"]
    assert all(p.stat().st_size > 5000 for p in paths)
    base = analyze(make_policy(tiny_vlm, num_register_tokens=0), make_batch(with_action=False))
    assert [p.name for p in plot_analysis(base, tmp_path / "base")] == ["masses.png"]


def test_patch_maps_split_the_image_mass_by_camera(tiny_vlm):
    """Two cameras: each camera's map covers its own 16 patches, and the maps sum to each frame's M_img."""
    from retovla.analysis.attention import patch_attention, sample_masses

    torch.manual_seed(0)
    policy = RetoVLAPolicy(RetoVLAConfig(**policy_fields(tiny_vlm, cameras=2), register_layers="all"))
    batch = make_batch(batch_size=3, cameras=2)
    with capture_cross_attention(policy) as records:
        policy.forward(batch)
    camera = records[0]["camera_index"]
    assert (camera == 0).sum() == 16 and (camera == 1).sum() == 16 and (camera[:16] == 0).all()
    maps = patch_attention(records)
    assert [m.shape for m in maps] == [(3, 16), (3, 16)]
    per_frame = sample_masses(records)
    assert torch.allclose(maps[0].sum(1) + maps[1].sum(1), per_frame["M_img"], atol=1e-5)
    assert torch.allclose(per_frame["M_reg"] + per_frame["M_img"] + per_frame["M_rest"], torch.ones(3), atol=1e-5)
    assert per_frame["M_img"].mean().item() == pytest.approx(attention_masses(records)["M_img"], abs=1e-6)
    # the frames differ, so their masses do: per-frame values are not a broadcast of the batch mean
    assert per_frame["M_img"].std() > 0


def test_difference_maps_and_top_patches():
    from retovla.analysis.maps import difference_maps, grid_side

    base = {"cam": {"grid": 2, "mean": [0.1, 0.2, 0.3, 0.4]}}
    reto = {"cam": {"grid": 2, "mean": [0.15, 0.1, 0.3, 0.5]}}
    diff = difference_maps(reto, base, top=3)["cam"]
    assert diff["difference"] == pytest.approx([0.05, -0.1, 0.0, 0.1])
    # only patches that gained attention, largest first, with their grid position
    assert [(p["patch"], p["row"], p["col"]) for p in diff["top_patches"]] == [(3, 1, 1), (0, 0, 0)]
    assert grid_side(16) == 4 and grid_side(12) is None
    with pytest.raises(ValueError, match="different patch grids"):
        difference_maps({"cam": {"grid": 3, "mean": [0.0] * 9}}, base)


def test_delta_image_mass_per_episode():
    """Delta M_img = M_img(baseline) - M_img(RetoVLA), per frame and averaged per episode."""
    from retovla.analysis.run import compare_with_baseline

    def result(m_img):
        mean = {"M_img": sum(m_img) / len(m_img), "M_img_renorm": sum(m_img) / len(m_img), "M_reg": 0.0}
        maps = {"cam": {"grid": 1, "mean": [mean["M_img"]]}}
        return {
            "masses": {**mean, "layers": {3: mean}},
            "per_frame": {"M_img": m_img, "M_img_renorm": m_img},
            "per_frame_layers": {3: {"M_img": m_img, "M_img_renorm": m_img}},
            "maps": maps,
            "maps_renorm": maps,
        }

    base, reto = result([0.6, 0.6, 0.5, 0.5, 0.4]), result([0.5, 0.55, 0.55, 0.45, 0.3])
    c = compare_with_baseline(reto, base, episode_index=[0, 0, 1, 1, 2])
    assert c["per_frame"] == pytest.approx([0.1, 0.05, -0.05, 0.05, 0.1])
    assert [(e["episode"], e["frames"]) for e in c["per_episode"]] == [(0, 2), (1, 2), (2, 1)]
    assert [e["delta_M_img"] for e in c["per_episode"]] == pytest.approx([0.075, 0.0, 0.1])
    assert c["episodes_positive"] == 2 and c["delta_M_img"] == pytest.approx(0.05)
    assert c["layers"][3] == pytest.approx(0.05) and 0 < c["wilcoxon_p"] <= 1
    # one layer: its own episode test is the overall one
    t = c["layer_tests"][3]
    assert t["delta_M_img"] == c["layers"][3] and t["wilcoxon_p"] == c["wilcoxon_p"]
    assert t["per_episode"] == c["per_episode"] and t["episodes_positive"] == 2


def test_action_delta_ignores_the_untrained_action_rows(tiny_vlm, monkeypatch):
    """LeRobot's loss trains the first A = action_feature dims only; Delta A must not read the other rows of
    action_out_proj (they keep their random init), but must see a change of a real row. Along the sampling
    those rows still move x_t's padded dims, which the next step reads: from step 1 on the policy acts otherwise."""
    from retovla.analysis import run
    from retovla.analysis.run import action_deltas

    monkeypatch.setattr(run, "GATE_VALUES", (0.0,))  # one gate value is enough here (speed)
    policy = make_policy(tiny_vlm, gate_init=1.0)
    batch, noise = make_batch(), flow_inputs()[0]
    before = action_deltas(policy, batch, noise, size=2)
    proj = policy.model.action_out_proj
    with torch.no_grad():
        proj.weight[ACTION_DIM:] = 10 * torch.randn_like(proj.weight[ACTION_DIM:])
        proj.bias[ACTION_DIM:] = 10 * torch.randn_like(proj.bias[ACTION_DIM:])
    padded = action_deltas(policy, batch, noise, size=2)
    first, first_padded = before["by_step"][0], padded["by_step"][0]  # at x_1 = noise: the same inputs
    for key in ("velocity_norm", "gate_sweep", "noise", "no_registers"):
        assert first_padded[key] == first[key]  # bit-identical
    assert first_padded["all_dims"]["noise"] != first["all_dims"]["noise"]  # the old measure saw them
    assert padded["by_step"][1]["noise"] != before["by_step"][1]["noise"]  # x_t's padded dims feed step 1
    with torch.no_grad():
        proj.weight[0] += 0.5 * torch.randn_like(proj.weight[0])
    changed = action_deltas(policy, batch, noise, size=2)["by_step"][0]
    assert changed["noise"] != first_padded["noise"] and changed["gate_sweep"][0.0] != first_padded["gate_sweep"][0.0]


def _constructed(image: list[float], registers: list[float], k: int) -> dict:
    """Analysis result of frames with a constructed attention pattern: per frame, 4 image keys share
    `image`, 2 other keys share 1 - image - registers, k register keys share `registers`."""
    from retovla.analysis.attention import (
        attention_masses,
        attention_record,
        patch_attention,
        sample_layer_masses,
        sample_masses,
    )
    from retovla.analysis.maps import mean_maps

    rows = []
    for img, reg in zip(image, registers, strict=True):
        rest = 1 - img - reg
        rows.append([img / 4] * 4 + [rest / 2] * 2 + ([reg / k] * k if k else []))
    alpha = torch.tensor(rows)[:, None, None, :]  # B x H x Q x L
    record = attention_record(3, alpha, k, torch.tensor([0, 0, 0, 0, -1, -1]))
    maps = {c: mean_maps({"cam": patch_attention([record], c)[0]}) for c in (False, True)}
    per_frame = {name: v.tolist() for name, v in sample_masses([record]).items()}
    per_layer = {layer: {n: v.tolist() for n, v in m.items()} for layer, m in sample_layer_masses([record]).items()}
    return {
        "masses": attention_masses([record]),
        "per_frame": per_frame,
        "per_frame_layers": per_layer,
        "maps": maps[False],
        "maps_renorm": maps[True],
    }


def test_renormalised_image_mass_separates_the_softmax_share():
    """Registers that only join the softmax scale every weight by (1 - M_reg): the raw Delta M_img is
    positive, the renormalised one is 0. Registers that also take the image's share: both positive."""
    from retovla.analysis.analysis_report import reading
    from retovla.analysis.run import compare_with_baseline

    image = [0.6, 0.5, 0.7, 0.55, 0.65, 0.45]
    reg = [0.10, 0.20, 0.05, 0.15, 0.10, 0.12]
    base = _constructed(image, [0.0] * 6, k=0)
    softmax_only = _constructed([i * (1 - r) for i, r in zip(image, reg, strict=True)], reg, k=2)
    c = compare_with_baseline(softmax_only, base, episode_index=list(range(6)))
    assert c["per_frame"] == pytest.approx([i * r for i, r in zip(image, reg, strict=True)])
    assert c["episodes_positive"] == 6 and c["wilcoxon_p"] < 0.05
    assert c["renorm"]["per_frame"] == pytest.approx([0.0] * 6, abs=1e-6)
    assert c["renorm"]["delta_M_img"] == pytest.approx(0.0, abs=1e-6)
    # the expectation from layer means, M_img(base) x (1 - M_reg), is near the measured mean of products
    assert c["softmax_only_M_img"][3] == pytest.approx(softmax_only["masses"]["M_img"], abs=5e-3)
    # every patch loses raw attention, none loses renormalised attention
    assert all(d < 0 for d in c["maps"]["cam"]["difference"])
    assert c["maps_renorm"]["cam"]["difference"] == pytest.approx([0.0] * 4, abs=1e-6)
    assert "does not support the paper's reading" in reading(c, [3])

    taken = _constructed([i * (1 - r) - 0.05 for i, r in zip(image, reg, strict=True)], reg, k=2)
    c = compare_with_baseline(taken, base, episode_index=list(range(6)))
    assert c["renorm"]["episodes_positive"] == 6 and c["renorm"]["wilcoxon_p"] < 0.05
    assert 0 < c["renorm"]["delta_M_img"] < c["delta_M_img"]
    assert "which is what the paper's reading needs" in reading(c, [3])


def test_analysis_report_states_both_measures(tiny_vlm, tmp_path):
    from retovla.analysis.analysis_report import write_analysis_report
    from retovla.analysis.plots import plot_analysis
    from retovla.analysis.run import analyze, compare_with_baseline

    batch = make_batch(batch_size=3, with_action=False)
    result = analyze(make_policy(tiny_vlm, gate_init=1.0), batch)
    base = analyze(make_policy(tiny_vlm, num_register_tokens=0), batch)
    result |= {"checkpoint": "reto", "registers": 2, "baseline": base | {"checkpoint": "base", "registers": 0}}
    c = result["comparison"] = compare_with_baseline(result, base, episode_index=[0, 1, 2])
    # same seed, so the same weights but for the registers: the raw Delta is the softmax's share alone
    assert abs(c["renorm"]["delta_M_img"]) < 1e-5 < c["delta_M_img"]
    # per flow step: the baseline's M_img minus RetoVLA's, both sampled on the same steps
    assert [d["time"] for d in c["by_step"]] == result["flow_times"] == base["flow_times"]
    for d, b, r in zip(c["by_step"], base["masses_by_step"], result["masses_by_step"], strict=True):
        assert d["delta_M_img"] == b["M_img"] - r["M_img"]
        assert d["delta_M_img_renorm"] == b["M_img_renorm"] - r["M_img_renorm"]
    text = write_analysis_report(result, plot_analysis(result, tmp_path), tmp_path).read_text()
    assert "along the policy's own sampling" in text and "LeRobot's 3 Euler steps" in text and "t = 0.5" not in text
    assert "ΔA, mean over the 3 flow steps" in text and "||a_0 - â_0||, the sampled chunks" in text
    assert "Per flow step, ΔM_img (renormalised) over the layer average: t = 1: " in text
    step_rows = [line for line in text.splitlines() if line.startswith(("| 0 | 1 |", "| 1 | 0.667 |", "| 2 | 0.333 |"))]
    assert len(step_rows) == 6  # a row per step in the mass table and in the Delta A table
    assert "Does ΔM_img support the paper's reading?" in text
    assert "Renormalised ΔM_img" in text and f"the {ACTION_DIM} action dimensions" in text
    # register_layers "last": the reading judges layer 3 on its own episode test, beside layer 1 without registers
    assert set(result["per_frame_layers"]) == {1, 3} and set(c["renorm"]["layer_tests"]) == {1, 3}
    assert "Where the registers enter, the renormalised ΔM_img per layer is layer 3: " in text
    assert "(K = 0, so its two image masses agree)" in text
    assert "A closed gate is not the baseline." in text  # the scalar gate: M_reg > 0 closed
    saved = json.loads(json.dumps(result))  # analysis.json: the layers' keys become strings
    assert set(saved["comparison"]["renorm"]["layer_tests"]) == {"1", "3"} and "3" in saved["per_frame_layers"]


class _StepSuite:
    """A suite stand-in for the gate trace: 2 episodes of 8 select_action calls on tiny preprocessed
    observations, a made-up gripper-object distance per step, and the hidden states the query gate saw
    during each call (`seen`, grouped by call) to recompute the gate from the module directly."""

    steps = 8

    def __init__(self, policy):
        self.step, self.calls, self.seen = 0, [], []
        gate = policy.model.register_injection.gate
        original = gate.log

        def log(layer, hidden):  # x_i of every flow step and injected layer, as the gate receives them
            self.seen.append((layer, hidden.detach().clone()))
            return original(layer, hidden)

        gate.log = log

    def gripper_object_distances(self):
        return [0.5 - 0.01 * self.step]

    def evaluate(self, policy, preprocessor, postprocessor, run):
        episodes = []
        for e in range(2):
            policy.reset()
            for step in range(self.steps):
                self.step, before = step, len(self.seen)
                policy.select_action(make_batch(batch_size=1, seed=10 * e + step, with_action=False))
                self.calls.append(self.seen[before:])
            episodes.append({"task": "fake", "start": e, "success": False, "extra": {}})
        return {"episodes": episodes}


def _traced(policy):
    from retovla.analysis.run import rollout_masses
    from retovla.suites import EvalRun

    policy.eval()
    suite = _StepSuite(policy)
    return suite, rollout_masses(policy, None, None, suite, EvalRun(episodes=2))


def test_gate_trace_records_the_query_gate_of_each_chunk(tiny_vlm):
    policy = make_policy(tiny_vlm, register_gate="query", register_layers="all")
    gate = policy.model.register_injection.gate
    with torch.no_grad():
        for proj in gate.proj.values():  # a gate that differs per token (w_l = 0 at init)
            proj.weight.normal_(0.0, 0.3, generator=torch.Generator().manual_seed(1))
    suite, result = _traced(policy)
    trace = result["gate_trace"]
    assert trace["mode"] == "query" and not trace["constant"] and trace["distance_available"]
    assert "select_action" not in vars(policy)  # the tracer is removed again
    chunk_calls = [c for c in suite.calls if c]  # the calls that predicted a chunk: steps 0 and 6 of each episode
    chunks = [c for e in trace["episodes"] for c in e["chunks"]]
    assert [c["step"] for c in chunks] == [0, CHUNK] * 2 and len(chunk_calls) == 4
    assert [c["distance"] for c in chunks] == pytest.approx([0.5, 0.5 - 0.01 * CHUNK] * 2)
    spread = []
    for chunk, calls in zip(chunks, chunk_calls, strict=True):
        assert set(chunk["layers"]) == set(trace["layers"]) and len(trace["layers"]) > 1
        for layer in trace["layers"]:
            proj = gate.proj[str(layer)]
            # s_i^l = sigmoid(w_l . x_i + b_l) from the module's weights, every flow step
            with torch.no_grad():
                s = torch.stack([torch.sigmoid(h[0] @ proj.weight[0] + proj.bias) for i, h in calls if i == layer])
            assert s.shape == (policy.config.num_steps, CHUNK)
            got, want = chunk["layers"][layer], [s.mean().item(), s.min().item(), s.max().item()]
            assert [got["mean"], got["min"], got["max"]] == pytest.approx(want, abs=1e-6)
            spread.append(float(s.max() - s.min()))
    assert min(spread) > 0.01  # the tokens' gates really differ, so the reductions are tested
    assert trace["vs_distance"]["chunks"] == 4 and len(trace["vs_distance"]["bins"]) == 4


@pytest.mark.parametrize("mode", ["scalar", "logit"])
def test_gate_trace_of_a_constant_gate_is_sigmoid_g(tiny_vlm, mode):
    policy = make_policy(tiny_vlm, register_gate=mode, gate_init=0.7)
    _, result = _traced(policy)
    trace = result["gate_trace"]
    expected = torch.sigmoid(torch.tensor(0.7)).item()
    assert trace["constant"] and trace["layers"] == policy.model.register_injection.layers
    for c in (c for e in trace["episodes"] for c in e["chunks"]):
        values = [v for layer in c["layers"].values() for v in layer.values()] + list(c["gate"].values())
        assert values == pytest.approx([expected] * len(values), abs=1e-6)
    assert trace["vs_distance"]["spearman_rho"] is None  # undefined for a constant gate


def test_gate_vs_distance_spearman_and_bins():
    from retovla.analysis.gate_trace import gate_vs_distance

    def chunk(distance, gate):
        return {"distance": distance, "gate": {"mean": gate}, "layers": {3: {"mean": gate}}}

    # the gate falls as the distance grows, except one swapped pair: rho = 1 - 6 * 2 / (6 * 35) = 0.9429, negated
    distances, gates = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6], [0.9, 0.8, 0.6, 0.7, 0.5, 0.4]
    episodes = [{"chunks": [chunk(d, g) for d, g in zip(distances, gates, strict=True)]}]
    v = gate_vs_distance(episodes, [3], bins=3)
    assert v["spearman_rho"] == pytest.approx(-(1 - 12 / 210)) and v["layers"][3]["spearman_rho"] == v["spearman_rho"]
    assert [b["chunks"] for b in v["bins"]] == [2, 2, 2]
    assert [b["gate_mean"] for b in v["bins"]] == pytest.approx([0.85, 0.65, 0.45])


def test_gate_trace_report_plots_and_json(tiny_vlm, tmp_path):
    import json

    from retovla.analysis.analysis_report import write_analysis_report
    from retovla.analysis.plots import plot_analysis
    from retovla.analysis.run import analyze

    policy = make_policy(tiny_vlm, register_gate="query")
    with torch.no_grad():
        next(iter(policy.model.register_injection.gate.proj.values())).weight.normal_(0.0, 0.3)
    result = analyze(policy, make_batch(with_action=False))
    result |= {"checkpoint": "reto", "registers": 2, "rollouts": _traced(policy)[1]}
    saved = json.loads(json.dumps(result))["rollouts"]["gate_trace"]  # what analysis.json holds
    assert {"mode", "layers", "constant", "distance_available", "episodes", "vs_distance"} <= set(saved)
    assert {"chunks", "spearman_rho", "spearman_p", "layers", "bins"} <= set(saved["vs_distance"])
    assert {"step", "distance", "gate", "layers"} <= set(saved["episodes"][0]["chunks"][0])
    paths = plot_analysis(result, tmp_path)
    assert {"gate_trace.png", "gate_vs_distance.png"} <= {p.name for p in paths}
    text = write_analysis_report(result, paths, tmp_path).read_text()
    assert "## Register gate along episodes" in text and "Spearman's rho of the gate against the distance" in text
    assert "![gate vs distance](gate_vs_distance.png)" in text
    page = (tmp_path / "report.html").read_text()  # the same markdown as a page, its figures beside it
    assert "<h2>Register gate along episodes (issue 20)</h2>" in page and '<img src="gate_vs_distance.png"' in page
    # the query gate closed is a bias of -inf: no register mass, the actions without registers
    assert result["closed_gate"]["M_reg"] == 0.0
    assert "A closed gate is the same as removing the registers." in text and "not the baseline" not in text


def _comparison(layer1: float, layer3: float, p3: float | None = 1e-4, p1: float = 1e-4) -> dict:
    """A comparison whose renormalised Delta M_img is `layer1` at layer 1 (no registers) and `layer3` at the
    injected layer 3, each with its own per-episode Wilcoxon p; the layer average significantly positive."""

    def test(delta: float, p: float | None) -> dict:
        signs = (32, 8) if delta > 0 else (8, 32)
        return {"delta_M_img": delta, "wilcoxon_p": p, "per_episode": [{}] * 40} | dict(
            zip(("episodes_positive", "episodes_negative"), signs, strict=True)
        )

    renorm = {"delta_M_img": (layer1 + layer3) / 2, "layers": {1: layer1, 3: layer3}}
    renorm |= {"wilcoxon_p": 1e-6, "episodes_positive": 32, "episodes_negative": 8}
    renorm["layer_tests"] = {1: test(layer1, p1), 3: test(layer3, p3)}
    return {"delta_M_img": 0.02, "wilcoxon_p": 1e-9, "renorm": renorm}


SUPPORTS = "which is what the paper's reading needs"
NOT_THEIRS = "is not attributable to the registers"


def test_reading_supports_only_on_the_injected_layers_own_test():
    """The reading needs the injected layer's renormalised Delta M_img itself significantly positive per episode."""
    from retovla.analysis.analysis_report import reading

    text = reading(_comparison(0.0005, 0.0030), [3])  # the injected layer carries it, layer 1 is smaller
    assert SUPPORTS in text and NOT_THEIRS not in text
    assert "layer 3: 0.0030, positive in 32, negative in 8 of 40 episodes, Wilcoxon p = 0.0001: significantly " in text
    # the same layer average, but layer 3's own test not significant / negative / missing
    text = reading(_comparison(0.0005, 0.0030, p3=0.3), [3])
    assert SUPPORTS not in text and "does not support the paper's reading" in text
    text = reading(_comparison(0.0040, -0.0010), [3])
    assert SUPPORTS not in text and "contradict the paper's reading" in text
    text = reading(_comparison(0.0005, 0.0030, p3=None), [3])
    assert SUPPORTS not in text and "cannot say more" in text
    old = _comparison(0.0005, 0.0030)
    del old["renorm"]["layer_tests"]  # an analysis.json from before the per-layer test
    assert SUPPORTS not in reading(old, [3]) and "no per-layer episode test" in reading(old, [3])
    assert "no ΔM_img here is the registers' doing" in reading(_comparison(0.0005, 0.0030), [])


def test_reading_says_when_a_layer_without_registers_matches_the_injected_one():
    """The query-gate job: +0.0011 at the injected layer 3 against +0.0015 at layer 1 (no registers), both
    significant; and the default job's sign flip, +0.0026 at layer 1 against -0.0005 at layer 3."""
    from retovla.analysis.analysis_report import reading

    for layer1, layer3 in ((0.0015, 0.0011), (0.0011, 0.0011), (0.0026, -0.0005)):
        text = reading(_comparison(layer1, layer3), [3])
        assert NOT_THEIRS in text and SUPPORTS not in text, (layer1, layer3)
        assert f"(layer 1: {layer1:.4f}, against {layer3:.4f} at layer 3)" in text
    assert "do not show the registers taking over" in reading(_comparison(0.0015, 0.0011), [3])
    for layer1 in (0.0010, 0.0, -0.0020):  # smaller, or no positive effect, at the layer without registers
        assert NOT_THEIRS not in reading(_comparison(layer1, 0.0011), [3]), layer1
    # every layer injected: none to compare with; keys as analysis.json has them (strings)
    both = json.loads(json.dumps(_comparison(0.0015, 0.0011)))
    assert NOT_THEIRS not in reading(both, ["1", "3"]) and SUPPORTS in reading(both, [1, 3])


def _gate_result(closed_m_reg: float, closed_delta: float, removed: float, mode: str) -> dict:
    return {
        "gate_mode": mode,
        "masses": {"M_reg": 0.0186},
        "closed_gate": {"M_reg": closed_m_reg, "M_img": 0.5, "action_delta": closed_delta},
        "action_delta": {"no_registers": removed},
    }


def test_closed_gate_sentence_follows_its_numbers():
    """'differs from removing the registers' only when the closed gate keeps M_reg and its Delta A differs; the
    query gate's closed M_reg = 0 and Delta A = the one without registers (0.2008) say they coincide."""
    from retovla.analysis.analysis_report import closed_gate_sentence

    differs, same = "therefore differs from removing the registers", "a closed gate is equivalent to no registers"
    text = closed_gate_sentence(_gate_result(0.031, 0.1500, 0.1620, "scalar"))
    assert "A closed gate is not the baseline." in text and differs in text and same not in text
    assert "the register logits are 0, not -inf" in text and "M_reg = 0.0310" in text
    for delta in (0.2008, 0.2008 * (1 + 1e-8)):  # float round-off is no difference
        text = closed_gate_sentence(_gate_result(0.0, delta, 0.2008, "query"))
        assert "A closed gate is the same as removing the registers." in text and same in text
        assert "not the baseline" not in text and "differs" not in text and "not -inf" not in text
        assert "equals that of removing the registers (0.2008)" in text
    # one of the two differs: neither verdict
    text = closed_gate_sentence(_gate_result(0.0, 0.1500, 0.2008, "logit"))
    assert "takes no register mass, yet is not removing" in text and same not in text and differs not in text
    text = closed_gate_sentence(_gate_result(0.031, 0.2008, 0.2008, "scalar"))
    assert "keeps register mass, yet its ΔA is that without" in text and same not in text and differs not in text


def test_baseline_sentence_says_agree_only_when_the_masses_do():
    from retovla.analysis.analysis_report import baseline_sentence

    masses = {"M_img": 0.5881, "M_img_renorm": 0.5881 + 1e-7}
    agree = "K = 0, so its two image masses agree"
    assert agree in baseline_sentence({"checkpoint": "b", "registers": 0, "masses": masses})
    registers = {"checkpoint": "b", "registers": 2, "masses": {"M_img": 0.5773, "M_img_renorm": 0.6001}}
    assert agree not in baseline_sentence(registers)
    assert "K = 2: M_img 0.5773, M_img / (1 - M_reg) 0.6001" in baseline_sentence(registers)


def test_image_mass_delta_per_layer_episode_test():
    """Layer 1 carries the whole Delta in every episode, layer 3 none: the layer average is significant, the
    layer-3 test is not (all 0: untested), layer 1's is."""
    from retovla.analysis.run import compare_with_baseline

    def result(layer1: list[float], layer3: list[float]) -> dict:
        masses = {}
        for layer, values in ((1, layer1), (3, layer3)):
            m = sum(values) / len(values)
            masses[layer] = {"M_img": m, "M_img_renorm": m, "M_reg": 0.0}
        mean = [(a + b) / 2 for a, b in zip(layer1, layer3, strict=True)]
        overall = {k: (masses[1][k] + masses[3][k]) / 2 for k in ("M_img", "M_img_renorm", "M_reg")}
        maps = {"cam": {"grid": 1, "mean": [0.5]}}
        per_layer = {layer: {"M_img": v, "M_img_renorm": v} for layer, v in ((1, layer1), (3, layer3))}
        return {
            "masses": {**overall, "layers": masses},
            "per_frame": {"M_img": mean, "M_img_renorm": mean},
            "per_frame_layers": per_layer,
            "maps": maps,
            "maps_renorm": maps,
        }

    layer3 = [0.6, 0.5, 0.55, 0.62, 0.58, 0.51, 0.57, 0.53]
    base = result([0.6] * 8, layer3)
    reto = result([0.6 - 0.01 * (1 + i % 3) for i in range(8)], layer3)
    c = compare_with_baseline(reto, base, episode_index=list(range(8)))
    assert c["wilcoxon_p"] < 0.05 and c["episodes_positive"] == 8
    one, three = c["layer_tests"][1], c["layer_tests"][3]
    assert one["wilcoxon_p"] < 0.05 and one["episodes_positive"] == 8
    assert [e["delta_M_img"] for e in one["per_episode"]] == pytest.approx([0.01 * (1 + i % 3) for i in range(8)])
    assert three["wilcoxon_p"] is None and three["episodes_positive"] == three["episodes_negative"] == 0
    assert json.loads(json.dumps(c))["layer_tests"]["3"]["wilcoxon_p"] is None  # what analysis.json holds


def test_gate_reading_follows_spearman():
    """'larger far from the object' only for a significant positive rho, 'opens as the gripper approaches' only
    for a significant negative one, neither at p >= 0.05 or for a constant gate."""
    from retovla.analysis.analysis_report import _gate_reading

    far, near, none = "the gate is larger far from the object", "the gate opens as the gripper approaches", "no monot"
    chunks = [{"gate": {"min": 0.35, "max": 0.63}}]

    def said(rho: float | None, p: float | None, constant: bool = False) -> str:
        v = {"spearman_rho": rho, "spearman_p": p, "chunks": 822}
        trace = {"mode": "query", "constant": constant, "distance_available": True, "vs_distance": v}
        return _gate_reading(trace, chunks)

    assert far in said(0.193, 2e-8) and near not in said(0.193, 2e-8)
    assert near in said(-0.193, 2e-8) and far not in said(-0.193, 2e-8)
    for text in (said(-0.193, 0.2), said(0.193, 0.05)):
        assert none in text and far not in text and near not in text
    for text in (said(None, None), said(None, None, constant=True)):
        assert far not in text and near not in text
