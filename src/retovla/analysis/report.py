"""report.md of `retovla analyze`: every number of analysis.json that the paper reports, and the plots."""

from __future__ import annotations

from pathlib import Path


def _f(x: float) -> str:
    return f"{x:.4f}"


def _gate_section(result: dict) -> list[str]:
    """Gate sweep, noise replacement and closed gate (Fig. 4c-d): Delta A at t = 0.5 and over t."""
    at_t, over = result["action_delta_by_time"][result["time"]], result["action_delta_mean_over_times"]
    everything, closed, a = at_t["all_dims"], result["closed_gate"], result["action_dims"]
    times = ", ".join(f"{t:g}" for t in over["times"])
    rows = [
        (f"ΔA, t = {result['time']:g}", at_t),
        (f"ΔA, mean over t ∈ {{{times}}}", over),
        (f"ΔA, t = {result['time']:g}, all max_action_dim outputs (the measure before issue 16)", everything),
    ]
    sweep = at_t["gate_sweep"]
    lines = [
        "## Gate sweep and noise replacement (Fig. 4c-d)",
        "",
        f"Learned sigmoid(g) = {result['gate']:.5f}. Action delta ΔA = ||v_t - v̂_t||_2 per frame over the chunk and "
        f"the {a} action dimensions the loss trains (LeRobot's SmolVLA loss keeps the first {a} of max_action_dim "
        "outputs; the other rows of action_out_proj keep their random init), mean over frames, at fixed noise and "
        "flow time t. The t grid is ours (the paper states no t); gate_sweep.png draws t = "
        f"{result['time']:g} and the mean over t.",
        "",
        "| | ||v_t|| | " + " | ".join(f"σ(g) = {float(k):g}" for k in sweep) + " | R_scene -> noise | no registers |",
        "|---|---|" + "---|" * (len(sweep) + 2),
    ]
    for name, d in rows:
        cells = " | ".join(_f(d["gate_sweep"][k]) for k in sweep)
        lines.append(f"| {name} | {d['velocity_norm']:.3f} | {cells} | {_f(d['noise'])} | {_f(d['no_registers'])} |")
    lines += [
        "",
        "Per flow time (action dimensions):",
        "",
        "| t | ||v_t|| | σ(g) = 0 | σ(g) = 1 | R_scene -> noise | no registers |",
    ]
    lines.append("|---|---|---|---|---|---|")
    for t, d in result["action_delta_by_time"].items():
        g = d["gate_sweep"]
        lines.append(
            f"| {float(t):g} | {d['velocity_norm']:.3f} | {_f(g[0.0])} | {_f(g[1.0])} | {_f(d['noise'])} | "
            f"{_f(d['no_registers'])} |"
        )
    lines += [
        "",
        f"**A closed gate is not the baseline.** With sigmoid(g) = 0, eq. 2-3 give K_reg = V_reg = 0: the "
        f"register logits are 0, not -inf, so the registers still take M_reg = {_f(closed['M_reg'])} of the "
        f"attention (learned gate: {_f(result['masses']['M_reg'])}) and the other weights are renormalised by that "
        f"much, while adding nothing to the attended values. Its ΔA at t = {result['time']:g} "
        f"({_f(closed['action_delta'])}) therefore differs from removing the registers ({_f(at_t['no_registers'])}).",
        "",
        "![gate sweep](gate_sweep.png)",
        "",
    ]
    return lines


def _p(d: dict) -> str:
    return "n/a" if d["wilcoxon_p"] is None else f"{d['wilcoxon_p']:.3g}"


def _delta_line(name: str, d: dict) -> str:
    layers = ", ".join(f"{layer}: {_f(v)}" for layer, v in d["layers"].items())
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


def reading(c: dict, injected: list | None = None) -> str:
    """Which Delta M_img supports the paper's reading (a positive Delta M_img as RetoVLA 'offloading
    broad background understanding to Register Tokens', appendix), said plainly from the numbers;
    `injected`: the layers the registers enter, checked against the overall sign."""
    return _reading(c) + _layer_caveat(c["renorm"], injected or [])


def _layer_caveat(renorm: dict, injected: list) -> str:
    """A warning when the renormalised Delta over all layers has another sign than at the injected layers."""
    injected = [str(layer) for layer in injected]
    layers = {str(layer): v for layer, v in renorm["layers"].items()}
    at = [layers[layer] for layer in injected if layer in layers]
    if not at or not renorm["delta_M_img"] or (sum(at) > 0) == (renorm["delta_M_img"] > 0):
        return ""
    others = ", ".join(f"{layer}: {_f(v)}" for layer, v in layers.items() if layer not in injected)
    return (
        f" **But not where the registers enter:** at layer(s) {', '.join(injected)} the renormalised ΔM_img is "
        f"{_f(sum(at) / len(at))}, of the other sign; the overall value comes from the layers without registers "
        f"({others}), where the two checkpoints differ only as two separately trained models do. So these "
        "checkpoints do not show the registers taking over the image tokens' job (no per-layer episode test)."
    )


def _reading(c: dict) -> str:
    raw, renorm = _direction(c), _direction(c["renorm"])
    said = {
        1: "significantly positive",
        -1: "significantly negative",
        0: "not significantly different from 0",
        None: "untested (under 2 episodes, or all 0)",
    }
    text = (
        f"**Which supports the paper's reading.** The raw ΔM_img is {said[raw]} and the renormalised one is "
        f"{said[renorm]} (per-episode Wilcoxon, α = 0.05). The raw ΔM_img cannot tell the reading from the "
        "softmax: K register keys joining the softmax scale every other weight by (1 - M_reg), so a raw ΔM_img "
        "of M_img(baseline) x M_reg comes with no change in how the expert weighs image against language and state "
        "keys. "
    )
    if renorm == 1:
        return text + (
            "The renormalised ΔM_img is positive beyond that: among the non-register keys RetoVLA gives the image "
            "patches less weight than the baseline does, which is what the paper's reading needs."
        )
    if renorm == -1:
        return text + (
            "The renormalised ΔM_img is negative: among the non-register keys RetoVLA gives the image patches more "
            "weight than the baseline, so the raw ΔM_img is the softmax's share and no evidence that the registers "
            "take over the image tokens' job; these checkpoints contradict the paper's reading."
        )
    if renorm is None:
        return text + "Without a per-episode test of the renormalised ΔM_img these frames cannot say more."
    return text + (
        "The renormalised ΔM_img shows no change beyond it, so on these checkpoints the raw ΔM_img is the softmax's "
        "share and does not support the paper's reading."
    )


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
        f"Baseline `{result['baseline']['checkpoint']}` on the same frames (K = 0, so its two image masses agree).",
        "",
        "- " + _delta_line("The paper's ΔM_img = M_img(baseline) - M_img(RetoVLA)", c),
        "- " + _delta_line("Renormalised ΔM_img = M_img(baseline) - [M_img / (1 - M_reg)](RetoVLA)", c["renorm"]),
        "- RetoVLA's M_img if the registers only joined the softmax and the other logits were the baseline's: "
        + (expected or "no layer with registers")
        + ".",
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


def _mass_section(result: dict, names: set[str]) -> list[str]:
    """The setup line, the attention masses per layer (Fig. 4a-b) and, with rollouts, by episode outcome."""
    m = result["masses"]
    lines = [
        f"# Register analysis of `{result['checkpoint']}` (K={result['registers']})",
        "",
        f"{result['frames']} dataset frames spread over the dataset, fixed seeded noise. Attention masses and maps "
        f"at flow time t = {result['time']}, one forward per frame; they follow the paper's appendix: the action "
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
    lines += ["", "![attention mass](masses.png)", ""]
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
    return [*lines, "", "![attention maps](maps.png) (raw attention, the paper's definition)", ""]


def write_analysis_report(result: dict, plots: list[Path], folder: Path) -> Path:
    """Write folder/report.md from an `analyze_checkpoint` result and its plot paths."""
    names = {p.name for p in plots}
    lines = _mass_section(result, names)
    if "gate_sweep_action_delta" in result:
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
    return path
