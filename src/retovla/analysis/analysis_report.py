"""report.md of `retovla analyze`: every number of analysis.json that the paper reports, and the plots (and
report.html, the same markdown as a page)."""

from __future__ import annotations

import math
from pathlib import Path

from lerobot_policy_retovla.registers import GATES, PAPER_GATE

from ..page import render_markdown, write_page
from .attention import SIGN_TOL


def _f(x: float) -> str:
    return f"{x:.4f}"


def _sampling(result: dict) -> str:
    """How the analysis samples: the policy's own Euler steps from the same seeded noise (its flow times)."""
    times = ", ".join(f"{t:.3g}" for t in result["flow_times"])
    return (
        f"along the policy's own sampling: from the same seeded noise x_1 (for every checkpoint and intervention), "
        f"LeRobot's {result['num_steps']} Euler steps x_(t+dt) = x_t + dt v_t at t = {times}, x_t as the policy "
        "computes it at each step"
    )


def _gate_section(result: dict) -> list[str]:
    """Gate sweep, noise replacement and closed gate (Fig. 4c-d): Delta A along the sampling, mean over the flow
    steps and per step, and the sampled chunks' difference."""
    mean, final, a, n = result["action_delta"], result["final_action_delta"], result["action_dims"], result["num_steps"]
    everything = mean["all_dims"]
    rows = [  # (name, deltas, the norm they compare with)
        (f"ΔA, mean over the {n} flow steps", mean, mean["velocity_norm"]),
        ("ΔA, the same, all max_action_dim outputs (before issue 16)", everything, everything["velocity_norm"]),
        ("||a_0 - â_0||, the sampled chunks (norm: ||a_0||)", final, final["action_norm"]),
    ]
    sweep = mean["gate_sweep"]
    lines = [
        "## Gate sweep and noise replacement (Fig. 4c-d)",
        "",
        f"Learned sigmoid(g) = {result['gate']:.5f}. Action delta ΔA = ||v_t - v̂_t||_2 per frame over the chunk and "
        f"the {a} action dimensions the loss trains (LeRobot's SmolVLA loss keeps the first {a} of max_action_dim "
        "outputs; the other rows of action_out_proj keep their random init), mean over frames, along the sampling "
        "above: the policy as it is and each intervention take their own Euler steps from the same x_1, and v_t and "
        "v̂_t are taken each at its own run's x_t. The paper states no t; gate_sweep.png draws the mean over the "
        "steps and each step.",
        "",
        "| | norm | " + " | ".join(f"σ(g) = {float(k):g}" for k in sweep) + " | R_scene -> noise | no registers |",
        "|---|---|" + "---|" * (len(sweep) + 2),
    ]
    for name, d, norm in rows:
        cells = " | ".join(_f(d["gate_sweep"][k]) for k in sweep)
        lines.append(f"| {name} | {norm:.3f} | {cells} | {_f(d['noise'])} | {_f(d['no_registers'])} |")
    lines += [
        "",
        "Per flow step (action dimensions):",
        "",
        "| step | t | ||v_t|| | σ(g) = 0 | σ(g) = 1 | R_scene -> noise | no registers |",
        "|---|---|---|---|---|---|---|",
    ]
    for d in result["action_delta_by_step"]:
        g = d["gate_sweep"]
        lines.append(
            f"| {d['step']} | {d['time']:.3g} | {d['velocity_norm']:.3f} | {_f(g[0.0])} | {_f(g[1.0])} | "
            f"{_f(d['noise'])} | {_f(d['no_registers'])} |"
        )
    return [*lines, "", closed_gate_sentence(result), "", "![gate sweep](gate_sweep.png)", ""]


def _same_delta(a: float, b: float) -> bool:
    """Two Delta A agree up to float round-off (relative 1e-6, absolute 1e-9)."""
    return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9)


_CLOSED_HEADS = {  # (the closed gate keeps M_reg > 0, its Delta A equals the one without registers)
    (True, False): "A closed gate is not the baseline.",
    (False, True): "A closed gate is the same as removing the registers.",
    (True, True): "A closed gate keeps register mass, yet its ΔA is that without registers.",
    (False, False): "A closed gate takes no register mass, yet is not removing the registers.",
}


def closed_gate_sentence(result: dict) -> str:
    """The closed gate (sigmoid(g) = 0) against removing the registers, from its M_reg and its Delta A (mean over
    the flow steps): 'differs' only when both differ from no registers, 'equivalent' only when both coincide."""
    closed, mode = result["closed_gate"], result.get("gate_mode", PAPER_GATE)
    removed = result["action_delta"]["no_registers"]
    keeps, same = closed["M_reg"] > SIGN_TOL, _same_delta(closed["action_delta"], removed)
    mass = f"M_reg = {_f(closed['M_reg'])} of the attention (learned gate: {_f(result['masses']['M_reg'])})"
    if GATES[mode].in_values and keeps:  # eq. 2-3: K_reg = V_reg = 0, so register logits 0, not -inf
        how = (
            "With sigmoid(g) = 0, eq. 2-3 give K_reg = V_reg = 0: the register logits are 0, not -inf, so the "
            f"registers still take {mass} and the other weights are renormalised by that much, while adding "
            "nothing to the attended values."
        )
    else:
        how = f"Closed, the {mode} gate leaves the registers {mass}."
    relation = "equals that of" if same else ("therefore differs from" if keeps else "differs from")
    end = ": on this checkpoint a closed gate is equivalent to no registers." if same and not keeps else "."
    return (
        f"**{_CLOSED_HEADS[keeps, same]}** {how} Its ΔA over the sampling ({_f(closed['action_delta'])}, mean over "
        f"the flow steps) {relation} "
        f"removing the registers ({_f(removed)}){end}"
    )


def _p(d: dict) -> str:
    return "n/a" if d["wilcoxon_p"] is None else f"{d['wilcoxon_p']:.3g}"


def _by_layer(d: dict) -> dict[str, dict]:
    """The per-layer episode tests of a Delta (`image_mass_delta`'s layer_tests), keyed "l" as in analysis.json."""
    return {str(layer): t for layer, t in d.get("layer_tests", {}).items()}


def _delta_line(name: str, d: dict) -> str:
    tests = _by_layer(d)
    layers = ", ".join(
        f"{layer}: {_f(v)}" + (f" (Wilcoxon p = {_p(tests[str(layer)])})" if str(layer) in tests else "")
        for layer, v in d["layers"].items()
    )
    return (
        f"{name} = {_f(d['delta_M_img'])} overall; per layer {layers}. Per episode (mean over its frames): positive "
        f"in {d['episodes_positive']}, negative in {d['episodes_negative']} of {len(d['per_episode'])} episodes, "
        f"Wilcoxon signed-rank p = {_p(d)}."
    )


def _direction(d: dict, alpha: float = 0.05) -> int | None:
    """+1 / -1 when the per-episode Delta is significantly positive / negative (Wilcoxon, alpha), 0 when
    not, None when untested (under 2 episodes, or all Deltas 0)."""
    if d["wilcoxon_p"] is None:
        return None
    if d["wilcoxon_p"] >= alpha or d["delta_M_img"] == 0:
        return 0
    return 1 if d["delta_M_img"] > 0 else -1


SAID = {
    1: "significantly positive",
    -1: "significantly negative",
    0: "not significantly different from 0",
    None: "untested (under 2 episodes, or all 0)",
}


def reading(c: dict, injected: list) -> str:
    """Which Delta M_img supports the paper's reading (a positive Delta M_img as RetoVLA 'offloading
    broad background understanding to Register Tokens', appendix), said plainly from the numbers: the layer
    average, then the renormalised Delta at the `injected` layers (where the registers enter) on their own
    episode tests, against the layers without registers; the verdict follows the injected layers alone."""
    renorm, injected = c["renorm"], [str(layer) for layer in injected if str(layer) in _layers(c["renorm"])]
    return " ".join(
        part
        for part in (
            _overall_sentence(c),
            injected_sentence(renorm, injected),
            unregistered_sentence(renorm, injected),
            verdict_sentence(renorm, injected),
        )
        if part
    )


def _layers(renorm: dict) -> dict[str, float]:
    return {str(layer): v for layer, v in renorm["layers"].items()}


def _overall_sentence(c: dict) -> str:
    """The layer average's raw and renormalised Delta M_img on the episode test, and why the raw one is not enough."""
    return (
        f"**Does ΔM_img support the paper's reading?** Over the layer average the raw ΔM_img is {SAID[_direction(c)]} "
        f"and the renormalised one is {SAID[_direction(c['renorm'])]} (per-episode Wilcoxon, α = 0.05). The raw "
        "ΔM_img cannot tell the reading from the softmax: K register keys joining the softmax scale every other "
        "weight by (1 - M_reg), so a raw ΔM_img of M_img(baseline) x M_reg comes with no change in how the expert "
        "weighs image against language and state keys."
    )


def injected_sentence(renorm: dict, injected: list[str]) -> str:
    """The renormalised Delta M_img at each injected layer with its own per-episode test ("" without one)."""
    if not injected:
        return ""
    layers, tests = _layers(renorm), _by_layer(renorm)
    parts = []
    for layer in injected:
        t = tests.get(layer)
        if t is None:
            parts.append(f"layer {layer}: {_f(layers[layer])}, with no per-layer episode test in this analysis")
            continue
        parts.append(
            f"layer {layer}: {_f(t['delta_M_img'])}, positive in {t['episodes_positive']}, negative in "
            f"{t['episodes_negative']} of {len(t['per_episode'])} episodes, Wilcoxon p = {_p(t)}: "
            f"{SAID[_direction(t)]}"
        )
    return f"Where the registers enter, the renormalised ΔM_img per layer is {'; '.join(parts)}."


def unregistered_larger(renorm: dict, injected: list[str]) -> dict[str, float]:
    """The layers without registers whose renormalised Delta M_img is positive and at least that of an injected
    layer (within SIGN_TOL): an effect there cannot be the registers'."""
    layers = _layers(renorm)
    if not injected:
        return {}
    floor = min(layers[layer] for layer in injected)
    return {layer: v for layer, v in layers.items() if layer not in injected and v > SIGN_TOL and v >= floor - SIGN_TOL}


def unregistered_sentence(renorm: dict, injected: list[str]) -> str:
    """Said when a layer without registers shows an equal or larger renormalised Delta M_img than an injected one."""
    larger, layers = unregistered_larger(renorm, injected), _layers(renorm)
    if not larger:
        return ""
    theirs = ", ".join(f"layer {layer}: {_f(v)}" for layer, v in larger.items())
    ours = ", ".join(f"{_f(layers[layer])} at layer {layer}" for layer in injected)
    return (
        f"A layer without registers shows an equal or larger renormalised ΔM_img ({theirs}, against {ours}); "
        "there the two checkpoints differ only as two separately trained models do, so an effect of this size "
        "is not attributable to the registers."
    )


def verdict_sentence(renorm: dict, injected: list[str]) -> str:
    """The reading from the injected layers' own tests: it is supported only where every injected layer's
    renormalised Delta M_img is significantly positive and no layer without registers matches it."""
    if not injected:
        return "No layer gives the registers attention mass, so no ΔM_img here is the registers' doing."
    tests = _by_layer(renorm)
    directions = {_direction(tests[layer]) if layer in tests else None for layer in injected}
    if None in directions:
        return "Without a per-episode test at every injected layer these frames cannot say more."
    if directions == {1} and unregistered_larger(renorm, injected):
        return "So these checkpoints do not show the registers taking over the image tokens' job."
    if directions == {1}:
        return (
            "Where the registers enter, RetoVLA gives the image patches less weight among the non-register keys "
            "than the baseline does, which is what the paper's reading needs."
        )
    if directions == {-1}:
        return (
            "Where the registers enter, RetoVLA gives the image patches more weight among the non-register keys "
            "than the baseline: these checkpoints contradict the paper's reading."
        )
    if directions == {0}:
        return (
            "Where the registers enter, the renormalised ΔM_img shows no significant change beyond the softmax's "
            "share, so on these checkpoints the raw ΔM_img does not support the paper's reading."
        )
    return (
        "The injected layers disagree (not every one is significantly positive), so these checkpoints do not "
        "support the paper's reading."
    )


def baseline_sentence(base: dict) -> str:
    """The baseline's checkpoint; that its two image masses agree only when they do (K = 0)."""
    m = base["masses"]
    if base["registers"] == 0 and abs(m["M_img"] - m["M_img_renorm"]) <= SIGN_TOL:
        masses = "K = 0, so its two image masses agree"
    else:
        masses = f"K = {base['registers']}: M_img {_f(m['M_img'])}, M_img / (1 - M_reg) {_f(m['M_img_renorm'])}"
    return f"Baseline `{base['checkpoint']}` on the same frames ({masses})."


def _comparison_section(result: dict) -> list[str]:
    """Against the baseline (Fig. 7f): raw and renormalised Delta M_img, the softmax-only expectation, rollouts."""
    c = result["comparison"]
    reto_layers, base_layers = result["masses"]["layers"], result["baseline"]["masses"]["layers"]
    expected = ", ".join(
        f"layer {layer}: M_img(baseline) x (1 - M_reg) = {_f(base_layers[layer]['M_img'])} x "
        f"{_f(1 - reto_layers[layer]['M_reg'])} = {_f(v)} vs measured {_f(reto_layers[layer]['M_img'])}"
        for layer, v in c["softmax_only_M_img"].items()
        if reto_layers[layer]["M_reg"] > 0
    )
    lines = [
        "## Against the baseline (Fig. 7)",
        "",
        baseline_sentence(result["baseline"]),
        "",
        "- " + _delta_line("The paper's ΔM_img = M_img(baseline) - M_img(RetoVLA)", c),
        "- "
        + _delta_line("Renormalised ΔM_img = M_img(baseline) - M_img(RetoVLA) / (1 - M_reg(RetoVLA))", c["renorm"]),
        "- RetoVLA's M_img if the registers only joined the softmax and the other logits were the baseline's: "
        + (expected or "no layer with registers")
        + ".",
        *_step_delta_line(c.get("by_step", [])),
        "",
        reading(c, [layer for layer in reto_layers if reto_layers[layer]["M_reg"] > 0]),
        "",
    ]
    paired = result.get("rollouts", {}).get("paired_delta_M_img")
    if paired:
        mean = sum(e["delta_M_img"] for e in paired) / len(paired)
        mean_renorm = sum(e["delta_M_img_renorm"] for e in paired) / len(paired)
        lines += [
            f"Held-out rollouts paired by seed (same start, different trajectories): mean ΔM_img {_f(mean)}, "
            f"positive in {sum(e['delta_M_img'] > 0 for e in paired)} of {len(paired)}; renormalised "
            f"{_f(mean_renorm)}, positive in {sum(e['delta_M_img_renorm'] > 0 for e in paired)} of {len(paired)}.",
            "",
        ]
    return [*lines, "![delta image mass](delta_m_img.png)", ""]


def _step_delta_line(by_step: list[dict]) -> list[str]:
    """The layer average's raw and renormalised Delta M_img at each flow step (none without `by_step`)."""
    if not by_step:
        return []
    cells = "; ".join(f"t = {d['time']:.3g}: {_f(d['delta_M_img'])} ({_f(d['delta_M_img_renorm'])})" for d in by_step)
    return [f"- Per flow step, ΔM_img (renormalised) over the layer average: {cells}."]


def _mass_section(result: dict, names: set[str]) -> list[str]:
    """The setup line, the attention masses per layer and per flow step (Fig. 4a-b) and, with rollouts, by outcome."""
    m = result["masses"]
    lines = [
        f"# Register analysis of `{result['checkpoint']}` (K={result['registers']})",
        "",
        f"{result['frames']} dataset frames spread over the dataset. Attention masses and maps {_sampling(result)}; "
        "mean over the flow steps (per step below). They follow the paper's appendix: the action "
        "expert's cross-attention weights summed over the key group, averaged over queries, heads and layers. "
        "M_img / (1 - M_reg) is ours (issue 16): the image mass renormalised over the non-register keys, per "
        "query and head before that averaging, so the share the K register keys take through the softmax alone "
        "is removed.",
        "",
        "## Attention mass (Fig. 4a-b)",
        "",
        "| layer | M_reg | M_img | M_img / (1 - M_reg) | M_rest (language, state) |"
        + (" M_img baseline |" if "baseline" in result else ""),
        "|---|---|---|---|---|" + ("---|" if "baseline" in result else ""),
    ]
    base_layers = result.get("baseline", {}).get("masses", {}).get("layers", {})
    for layer, v in [*m["layers"].items(), ("all", m)]:
        base = base_layers.get(layer) if layer != "all" else result.get("baseline", {}).get("masses")
        extra = f" {_f(base['M_img'])} |" if base else ""
        cells = " | ".join(_f(v[k]) for k in ("M_reg", "M_img", "M_img_renorm", "M_rest"))
        lines.append(f"| {layer} | {cells} |{extra}")
    if m["M_reg_injected"] and m["M_reg_injected"] != m["M_reg"]:
        lines += ["", f"M_reg over the injected layers only: {_f(m['M_reg_injected'])}."]
    lines += ["", *_step_mass_table(result), "", "![attention mass](masses.png)", ""]
    if "outcome.png" in names:
        lines += [
            "By outcome of held-out episodes (mean ± std over episodes):",
            "",
            "| outcome | episodes | M_reg | M_img | M_img / (1 - M_reg) |",
            "|---|---|---|---|---|",
        ]
        for name, o in result["rollouts"]["by_outcome"].items():
            cells = " | ".join(
                f"{_f(o[f'{k}_mean'])} ± {_f(o[f'{k}_std'])}" for k in ("M_reg", "M_img", "M_img_renorm")
            )
            lines.append(f"| {name} | {o['episodes']} | {cells} |")
        lines += ["", "![mass by outcome](outcome.png)", ""]
    return lines


def _step_mass_table(result: dict) -> list[str]:
    """The masses (layer average) at each flow step; with a baseline sampled on the same steps, its M_img too."""
    base = result.get("baseline", {})
    same = base.get("flow_times") == result["flow_times"] and "masses_by_step" in base
    lines = [
        "Per flow step (layer average):",
        "",
        "| step | t | M_reg | M_img | M_img / (1 - M_reg) | M_rest |" + (" M_img baseline |" if same else ""),
        "|---|---|---|---|---|---|" + ("---|" if same else ""),
    ]
    for k, (t, m) in enumerate(zip(result["flow_times"], result["masses_by_step"], strict=True)):
        extra = f" {_f(base['masses_by_step'][k]['M_img'])} |" if same else ""
        cells = " | ".join(_f(m[name]) for name in ("M_reg", "M_img", "M_img_renorm", "M_rest"))
        lines.append(f"| {k} | {t:.3g} | {cells} |{extra}")
    return lines


def _noise_rollouts_section(n: dict) -> list[str]:
    """Closed-loop success with R_scene replaced by noise (Fig. 4d): Wilson intervals, paired change, McNemar."""
    mc = n["mcnemar"]
    lo, hi = n["difference_ci95"]
    return [
        "Closed loop on the same held-out seeds, R_scene replaced by noise at every new chunk:",
        "",
        "| | success | 95% Wilson CI |",
        "|---|---|---|",
        f"| registers | {n['clean']['successes']}/{n['episodes']} ({100 * n['clean']['rate']:.1f}%) | "
        f"[{100 * n['clean']['ci95'][0]:.1f}%, {100 * n['clean']['ci95'][1]:.1f}%] |",
        f"| registers -> noise | {n['noise']['successes']}/{n['episodes']} ({100 * n['noise']['rate']:.1f}%) | "
        f"[{100 * n['noise']['ci95'][0]:.1f}%, {100 * n['noise']['ci95'][1]:.1f}%] |",
        "",
        f"Change {100 * (n['noise']['rate'] - n['clean']['rate']):+.1f}%p, paired 95% CI [{100 * lo:+.1f}, "
        f"{100 * hi:+.1f}]%p; exact McNemar {mc['only_first']} vs {mc['only_second']} discordant, "
        f"p = {mc['pvalue']:.3f}.",
        "",
        "![noise in closed loop](noise_success.png)",
        "",
    ]


def _gate_reading(trace: dict, chunks: list[dict]) -> str:
    """What the gate trace shows, said plainly from its numbers (mode, range, Spearman)."""
    v = trace["vs_distance"]
    low, high = min(c["gate"]["min"] for c in chunks), max(c["gate"]["max"] for c in chunks)
    if trace["constant"]:
        return (
            f"**The {trace['mode']} gate is constant per checkpoint**: sigmoid(g) = {high:.5f} for every token, "
            "chunk and step, so it cannot open or close along an episode and has no correlation with the distance "
            "(Spearman undefined); gate_trace.png shows the distance against a flat line."
        )
    spread = f"Over all tokens, layers and chunks the gate lies in [{low:.4f}, {high:.4f}]."
    if not trace["distance_available"]:
        return f"{spread} This suite gives no gripper-object distance, so the trace is along time only."
    if v["spearman_rho"] is None:
        return f"{spread} The chunks' mean gate took a single value, so Spearman's rho is undefined."
    rho, p = v["spearman_rho"], v["spearman_p"]
    said = f"{spread} Spearman's rho of the gate against the distance is {rho:+.3f} (p = {p:.3g}, {v['chunks']} chunks)"
    if p >= 0.05:
        said += ": no monotonic relation between the gate and the gripper's distance to the object at α = 0.05."
    elif rho > 0:
        said += (
            ": the gate is larger far from the object and closes as the gripper approaches it, so the registers "
            "weigh less where local precision is needed (what the paper's limitation asks of a selective gate)."
        )
    else:
        said += (
            ": the gate opens as the gripper approaches the object, so the registers weigh more near the object, "
            "the opposite of shutting global context out for local precision."
        )
    return said + (
        " The chunks of one episode are not independent (gate and distance both drift along it), so the p-value "
        "is optimistic; the range above says how far the gate moves at all."
    )


def _gate_trace_section(trace: dict) -> list[str]:
    """The gate per executed chunk along the rollouts against the gripper-object distance (issue 20)."""
    chunks = [c for e in trace["episodes"] for c in e["chunks"]]
    lines = [
        "## Register gate along episodes (issue 20)",
        "",
        f"Gate mode `{trace['mode']}`, injected layers {trace['layers']}; {len(chunks)} executed chunks over "
        f"{len(trace['episodes'])} held-out episodes. Per chunk: the step t at which it was predicted, the gate "
        "its action tokens applied (query: sigmoid(w_l . x_i + b_l), mean, min and max over the tokens i and flow "
        "steps, per injected layer l; scalar and logit: sigmoid(g)) and, where the suite gives it, the gripper's "
        "distance to the task's object when the chunk was predicted (Meta-World: ||tcp_center - p_obj||, the "
        "simulator's privileged state).",
        "",
    ]
    if not chunks:
        return [*lines, "No chunk was executed.", ""]
    lines += [_gate_reading(trace, chunks), ""]
    v = trace["vs_distance"]
    if trace["distance_available"]:
        if len(trace["layers"]) > 1 and not trace["constant"]:
            per_layer = ", ".join(
                f"{layer}: {'n/a' if r['spearman_rho'] is None else f'{r["spearman_rho"]:+.3f}'}"
                for layer, r in v["layers"].items()
            )
            lines += [f"Spearman's rho per injected layer: {per_layer}.", ""]
        lines += ["| distance (m) | chunks | gate, mean ± std |", "|---|---|---|"]
        for b in v["bins"]:
            lines.append(
                f"| {b['distance_min']:.3f}-{b['distance_max']:.3f} | {b['chunks']} | "
                f"{b['gate_mean']:.4f} ± {b['gate_std']:.4f} |"
            )
        lines += ["", "![gate vs distance](gate_vs_distance.png)", ""]
    return [*lines, "![gate along episodes](gate_trace.png)", ""]


def _top(patches: list[dict]) -> str:
    return ", ".join(f"({t['row']},{t['col']}) {t['increase']:+.4f}" for t in patches) or "none"


def _maps_section(comparison: dict) -> list[str]:
    """Spatial attention maps (Fig. 7a-e): per camera, patches with less attention and those that gained most."""
    lines = ["## Spatial attention maps (Fig. 7a-e)", ""]
    for key, d in comparison.get("maps", {}).items():
        lower = sum(v < 0 for v in d["difference"])
        line = (
            f"- {key}: {lower} of {len(d['difference'])} patches get less attention in RetoVLA; patches that "
            f"gained most (row, col): {_top(d['top_patches'])}"
        )
        renorm = comparison.get("maps_renorm", {}).get(key)
        if renorm:
            lower = sum(v < 0 for v in renorm["difference"])
            line += (
                f". Renormalised over the non-register keys: {lower} less; gained most: {_top(renorm['top_patches'])}"
            )
        lines.append(line)
    caption = "(raw attention, the paper's definition; mean over the flow steps)"
    return [*lines, "", f"![attention maps](maps.png) {caption}", ""]


def write_analysis_report(result: dict, plots: list[Path], folder: Path) -> Path:
    """Write folder/report.md from an `analyze_checkpoint` result and its plot paths, and the same markdown as
    a page beside it (report.html, `retovla.page`)."""
    names = {p.name for p in plots}
    lines = _mass_section(result, names)
    if "action_delta" in result:
        lines += _gate_section(result)
    if "noise_rollouts" in result:
        lines += _noise_rollouts_section(result["noise_rollouts"])
    if "gate_trace" in result.get("rollouts", {}):
        lines += _gate_trace_section(result["rollouts"]["gate_trace"])
    if "comparison" in result:
        lines += _comparison_section(result)
    if "maps.png" in names:
        lines += _maps_section(result.get("comparison", {}))
    path = folder / "report.md"
    path.write_text("\n".join(lines))
    write_page(folder / "report.html", "retovla analyze", [render_markdown(path.read_text())])
    return path
