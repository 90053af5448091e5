"""report.md of `retovla analyze`: every number of analysis.json that the paper reports, and the plots."""

from __future__ import annotations

from pathlib import Path


def _f(x: float) -> str:
    return f"{x:.4f}"


def write_analysis_report(result: dict, plots: list[Path], folder: Path) -> Path:
    """Write folder/report.md from an `analyze_checkpoint` result and its plot paths."""
    names = {p.name for p in plots}
    m = result["masses"]
    lines = [
        f"# Register analysis of `{result['checkpoint']}` (K={result['registers']})",
        "",
        f"{result['frames']} dataset frames spread over the dataset; one forward per frame at flow time "
        f"t = {result['time']} and fixed seeded noise. Attention masses follow the paper's appendix: the action "
        "expert's cross-attention weights summed over the key group, averaged over queries, heads and layers.",
        "",
        "## Attention mass (Fig. 4a-b)",
        "",
        "| layer | M_reg | M_img | M_rest (language, state) |" + (" M_img baseline |" if "baseline" in result else ""),
        "|---|---|---|---|" + ("---|" if "baseline" in result else ""),
    ]
    base_layers = result.get("baseline", {}).get("masses", {}).get("layers", {})
    for layer, v in [*m["layers"].items(), ("all", m)]:
        base = base_layers.get(layer) if layer != "all" else result.get("baseline", {}).get("masses")
        extra = f" {_f(base['M_img'])} |" if base else ""
        lines.append(f"| {layer} | {_f(v['M_reg'])} | {_f(v['M_img'])} | {_f(v['M_rest'])} |{extra}")
    if m["M_reg_injected"] and m["M_reg_injected"] != m["M_reg"]:
        lines += ["", f"M_reg over the injected layers only: {_f(m['M_reg_injected'])}."]
    lines += ["", "![attention mass](masses.png)", ""]
    if "outcome.png" in names:
        lines += ["By outcome of held-out episodes:", "", "| outcome | episodes | M_reg | M_img |", "|---|---|---|---|"]
        for name, o in result["rollouts"]["by_outcome"].items():
            lines.append(
                f"| {name} | {o['episodes']} | {_f(o['M_reg_mean'])} ± {_f(o['M_reg_std'])} | "
                f"{_f(o['M_img_mean'])} ± {_f(o['M_img_std'])} |"
            )
        lines += ["", "![mass by outcome](outcome.png)", ""]
    if "gate_sweep_action_delta" in result:
        sweep = result["gate_sweep_action_delta"]
        closed = result["closed_gate"]
        lines += [
            "## Gate sweep and noise replacement (Fig. 4c-d)",
            "",
            f"Learned sigmoid(g) = {result['gate']:.5f}. Action delta ΔA = ||v_t - v̂_t||_2 per frame (mean over "
            f"frames; ||v_t|| = {result['velocity_norm']:.3f} for scale):",
            "",
            "| sigmoid(g) forced to | " + " | ".join(f"{float(k):g}" for k in sweep) + " |",
            "|---|" + "---|" * len(sweep),
            "| ΔA | " + " | ".join(_f(v) for v in sweep.values()) + " |",
            "",
            f"R_scene replaced by Gaussian noise of matched mean and std: ΔA = {_f(result['noise_action_delta'])}. "
            f"Registers removed from the attention: ΔA = {_f(result['no_registers_action_delta'])}.",
            "",
            f"**A closed gate is not the baseline.** With sigmoid(g) = 0, eq. 2-3 give K_reg = V_reg = 0: the "
            f"register logits are 0, not -inf, so the registers still take M_reg = {_f(closed['M_reg'])} of the "
            f"attention (learned gate: {_f(m['M_reg'])}) and the other weights are renormalised by that much, while "
            "adding nothing to the attended values. Its ΔA "
            f"({_f(closed['action_delta'])}) therefore differs from removing the registers "
            f"({_f(result['no_registers_action_delta'])}).",
            "",
            "![gate sweep](gate_sweep.png)",
            "",
        ]
    if "noise_rollouts" in result:
        n = result["noise_rollouts"]
        mc = n["mcnemar"]
        lo, hi = n["difference_ci95"]
        lines += [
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
    if "comparison" in result:
        c = result["comparison"]
        p = "n/a" if c["wilcoxon_p"] is None else f"{c['wilcoxon_p']:.3g}"
        lines += [
            "## Against the baseline (Fig. 7)",
            "",
            f"Baseline `{result['baseline']['checkpoint']}` on the same frames. ΔM_img = M_img(baseline) - "
            f"M_img(RetoVLA) = {_f(c['delta_M_img'])} overall; per layer "
            + ", ".join(f"{layer}: {_f(v)}" for layer, v in c["layers"].items())
            + f". Per episode (mean over its frames): positive in {c['episodes_positive']} of "
            f"{len(c['per_episode'])} episodes, Wilcoxon signed-rank p = {p}.",
            "",
        ]
        paired = result.get("rollouts", {}).get("paired_delta_M_img")
        if paired:
            mean = sum(e["delta_M_img"] for e in paired) / len(paired)
            positive = sum(e["delta_M_img"] > 0 for e in paired)
            lines += [
                f"Held-out rollouts paired by seed (same start, different trajectories): mean ΔM_img {_f(mean)}, "
                f"positive in {positive} of {len(paired)}.",
                "",
            ]
        lines += ["![delta image mass](delta_m_img.png)", ""]
    if "maps.png" in names:
        lines += ["## Spatial attention maps (Fig. 7a-e)", ""]
        for key, d in result.get("comparison", {}).get("maps", {}).items():
            top = ", ".join(f"({t['row']},{t['col']}) {t['increase']:+.4f}" for t in d["top_patches"]) or "none"
            lower = sum(v < 0 for v in d["difference"])
            lines.append(
                f"- {key}: {lower} of {len(d['difference'])} patches get less attention in RetoVLA; patches that "
                f"gained most (row, col): {top}"
            )
        lines += ["", "![attention maps](maps.png)", ""]
    path = folder / "report.md"
    path.write_text("\n".join(lines))
    return path
