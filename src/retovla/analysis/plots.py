"""Plots of `retovla analyze` results: masses per layer and by outcome (Fig. 4a-b), gate sweep (Fig. 4c),
noise replacement in closed loop (Fig. 4d), spatial and difference maps (Fig. 7a-e), Delta M_img (Fig. 7f),
the register gate along rollouts against the gripper-object distance (issue 20)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_analysis(result: dict, folder: str | Path, images: dict | None = None) -> list[Path]:
    """Write masses.png; for RetoVLA gate_sweep.png; maps.png when `images` (camera: 3 x H x W) are given;
    with a baseline delta_m_img.png; with rollouts outcome.png and noise_success.png, and with their gate trace
    gate_trace.png and (where the suite gives distances) gate_vs_distance.png. Returns the paths."""
    import matplotlib  # matplotlib: loaded when a plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []

    layers = result["masses"]["layers"]
    names = [str(layer) for layer in layers]
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    bottom = np.zeros(len(names))
    for key, label in (("M_img", "image keys"), ("M_reg", "register keys"), ("M_rest", "language, state")):
        values = np.array([layers[layer][key] for layer in layers])
        ax.bar(names, values, bottom=bottom, label=label)
        bottom += values
    renorm = [layers[layer]["M_img_renorm"] for layer in layers]
    ax.plot(names, renorm, "o", color="tab:cyan", mec="k", ms=6, zorder=3, label="M_img / (1 - M_reg)")
    if "baseline" in result:
        base = result["baseline"]["masses"]["layers"]
        ax.plot(
            names,
            [base[layer]["M_img"] for layer in layers],
            "k_",
            ms=28,
            mew=2,
            zorder=2,
            label="image keys, baseline",
        )
    ax.set_xlabel("expert cross-attention layer")
    ax.set_ylabel("attention mass")
    ax.set_ylim(0, 1.05)
    ax.set_title(f"Attention mass (M_reg {result['masses']['M_reg']:.3f}, M_img {result['masses']['M_img']:.3f})")
    ax.legend(fontsize=8, loc="lower right")
    written.append(_save(fig, folder / "masses.png", plt))

    if "action_delta" in result:
        written.append(_plot_gate(result, folder, plt))

    outcome = result.get("rollouts", {}).get("by_outcome", {})
    if outcome:
        fig, ax = plt.subplots(figsize=(5.5, 3.4))
        groups = list(outcome)
        x = np.arange(len(groups))
        for i, key in enumerate(("M_reg", "M_img")):
            means = [outcome[g][f"{key}_mean"] for g in groups]
            stds = [outcome[g][f"{key}_std"] for g in groups]
            ax.bar(x + (i - 0.5) * 0.38, means, 0.38, yerr=stds, capsize=3, label=key)
        ax.set_xticks(x, [f"{g} ({outcome[g]['episodes']} ep.)" for g in groups])
        ax.set_ylabel("attention mass (mean ± std over episodes)")
        ax.set_title("Attention mass by episode outcome")
        ax.legend(fontsize=8)
        written.append(_save(fig, folder / "outcome.png", plt))
    if images:
        written += _plot_maps(result, images, folder, plt, np)
    if "comparison" in result:
        written.append(_plot_delta(result, folder, plt, np))
    if "noise_rollouts" in result:
        written.append(_plot_noise(result["noise_rollouts"], folder, plt))
    trace = result.get("rollouts", {}).get("gate_trace")
    if trace and any(e["chunks"] for e in trace["episodes"]):
        written.append(_plot_gate_trace(trace, folder, plt, np))
        if trace["distance_available"]:
            written.append(_plot_gate_distance(trace, folder, plt, np))
    return written


def _plot_gate(result: dict, folder: Path, plt) -> Path:
    """gate_sweep.png: Delta A over the action dimensions against the forced sigmoid(g) (Fig. 4c) along the
    sampling, mean over the flow steps (bold, with R_scene -> noise) and at each step t (thin)."""
    mean = result["action_delta"]
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    n = result["num_steps"]
    rows = [
        (d, "-", 0.8, 0.4, f"gate sweep, each of {n} steps" if k == 0 else "_nolegend_")
        for k, d in enumerate(result["action_delta_by_step"])
    ]
    for d, style, width, alpha, name in [*rows, (mean, "o-", 2.0, 1.0, f"gate sweep, mean over {n} steps")]:
        sweep = {float(k): v for k, v in d["gate_sweep"].items()}
        xs = sorted(sweep)
        line = ax.plot(xs, [sweep[g] for g in xs], style, lw=width, alpha=alpha, label=name)[0]
    ax.axhline(mean["noise"], color=line.get_color(), ls=":", label="R_scene -> noise, mean over steps")
    ax.axvline(result["gate"], color="gray", ls="--", label=f"learned sigmoid(g) = {result['gate']:.3f}")
    ax.set_xlabel("sigmoid(g) forced to")
    ax.set_ylabel(f"ΔA = ||v - v_hat|| ({result['action_dims']} action dims)")
    ax.set_title(f"Gate sweep along the sampling (mean ||v_t||: {mean['velocity_norm']:.2f})", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    return _save(fig, folder / "gate_sweep.png", plt)


def _save(fig, path: Path, plt, tight: bool = True) -> Path:
    """Write `fig` to `path` at 120 dpi (laid out tight first, unless `tight` is False), close it, return `path`."""
    if tight:
        fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _overlay(ax, image, values, side, cmap, vmin=None, vmax=None):
    """A patch map (side x side) drawn over the image the model sees."""
    h, w = image.shape[1:]
    ax.imshow(image.permute(1, 2, 0).clamp(0, 1).numpy())
    grid = [values[r * side : (r + 1) * side] for r in range(side)]
    shown = ax.imshow(grid, cmap=cmap, alpha=0.55, extent=(0, w, h, 0), vmin=vmin, vmax=vmax, interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])
    return shown


def _plot_maps(result: dict, images: dict, folder: Path, plt, np) -> list[Path]:
    """maps.png: per camera, the mean attention map of each policy over frame 0 (Fig. 7a-b); with a
    baseline also RetoVLA minus baseline (blue: less attention; Fig. 7c-d), the most increased patches
    boxed in green and as bars (Fig. 7e)."""
    from matplotlib.patches import Rectangle  # matplotlib: loaded when a plot is drawn

    cameras = [k for k, m in result["maps"].items() if m["grid"] is not None and k in images]
    if not cameras:
        return []
    comparison = result.get("comparison")
    columns = 4 if comparison else 1
    fig, axes = plt.subplots(
        len(cameras), columns, figsize=(3.4 * columns, 3.2 * len(cameras)), squeeze=False, layout="constrained"
    )
    reto_name = f"RetoVLA (K={result['registers']})"
    for row, key in zip(axes, cameras, strict=True):
        side, image = result["maps"][key]["grid"], images[key]
        camera = key.removeprefix("observation.images.").removeprefix("observation.")
        if not comparison:
            shown = _overlay(row[0], image, result["maps"][key]["mean"], side, "magma")
            row[0].set_title(f"{camera}: {reto_name}", fontsize=9)
            fig.colorbar(shown, ax=row[0], fraction=0.046, label="attention mass")
            continue
        base_map, reto_map = result["baseline"]["maps"][key]["mean"], result["maps"][key]["mean"]
        top = max(max(base_map), max(reto_map))
        for ax, values, name in ((row[0], base_map, "baseline (K=0)"), (row[1], reto_map, reto_name)):
            shown = _overlay(ax, image, values, side, "magma", 0, top)
            ax.set_title(f"{camera}: {name}", fontsize=9)
        fig.colorbar(shown, ax=row[1], fraction=0.046, label="attention mass")
        diff = comparison["maps"][key]
        bound = max(abs(v) for v in diff["difference"]) or 1.0
        shown = _overlay(row[2], image, diff["difference"], side, "RdBu_r", -bound, bound)
        h, w = image.shape[1:]
        for p in diff["top_patches"]:
            row[2].add_patch(
                Rectangle((p["col"] * w / side, p["row"] * h / side), w / side, h / side, fill=False, ec="lime", lw=2)
            )
        row[2].set_title(f"{camera}: RetoVLA - baseline", fontsize=9)
        fig.colorbar(shown, ax=row[2], fraction=0.046, label="Δ attention mass")
        labels = [f"({p['row']},{p['col']})" for p in diff["top_patches"]]
        row[3].barh(labels[::-1], [p["increase"] for p in diff["top_patches"]][::-1], color="tab:green")
        row[3].set_xlabel("increase in attention mass")
        row[3].set_title("most increased patches (row, col)", fontsize=9)
        if not labels:
            row[3].text(0.5, 0.5, "no patch gained attention", ha="center", transform=row[3].transAxes)
    frames = result["frames"]
    fig.suptitle(f"Mean spatial attention over {frames} frames, drawn over frame 0", fontsize=10)
    return [_save(fig, folder / "maps.png", plt, tight=False)]


def _plot_delta(result: dict, folder: Path, plt, np) -> Path:
    """delta_m_img.png: per episode, Delta M_img = M_img(baseline) - M_img(RetoVLA) (Fig. 7f, the paper's
    definition) and the renormalised Delta M_img (M_img / (1 - M_reg)) overlaid."""
    comparison = result["comparison"]
    series = [
        (
            "dataset frames, same observations",
            [e["delta_M_img"] for e in comparison["per_episode"]],
            [e["delta_M_img"] for e in comparison["renorm"]["per_episode"]],
        )
    ]
    paired = result.get("rollouts", {}).get("paired_delta_M_img")
    if paired:
        series.append(
            (
                "held-out rollouts, paired by seed",
                [e["delta_M_img"] for e in paired],
                [e["delta_M_img_renorm"] for e in paired],
            )
        )
    fig, axes = plt.subplots(1, len(series), figsize=(5.0 * len(series), 3.4), squeeze=False)
    for ax, (name, raw, renorm) in zip(axes[0], series, strict=True):
        low, high = min(raw + renorm), max(raw + renorm)
        bins = np.linspace(low, high if high > low else low + 1e-3, min(20, max(5, len(raw) // 2)) + 1)
        for values, color, label in ((raw, "tab:purple", "raw (paper)"), (renorm, "tab:cyan", "renormalised")):
            mean = sum(values) / len(values)
            ax.hist(values, bins=bins, color=color, alpha=0.55, label=f"{label}, mean {mean:+.4f}")
            ax.axvline(mean, color=color, ls="--")
        ax.axvline(0, color="k", lw=1)
        ax.set_xlabel("ΔM_img = M_img(baseline) - M_img(RetoVLA)")
        ax.set_ylabel("episodes")
        ax.set_title(f"{name} ({len(raw)} episodes)", fontsize=9)
        ax.legend(fontsize=7)
    return _save(fig, folder / "delta_m_img.png", plt)


def _plot_noise(noise: dict, folder: Path, plt) -> Path:
    """noise_success.png: closed-loop success with and without R_scene replaced by noise (Fig. 4d)."""
    fig, ax = plt.subplots(figsize=(4.5, 3.4))
    for i, (key, name) in enumerate((("clean", "R_scene"), ("noise", "R_scene -> noise"))):
        rate, (low, high) = noise[key]["rate"], noise[key]["ci95"]
        ax.bar(i, 100 * rate, yerr=[[100 * (rate - low)], [100 * (high - rate)]], capsize=4, label=name)
    ax.set_xticks([0, 1], ["registers", "registers -> noise"])
    ax.set_ylabel("success rate (%), 95% Wilson CI")
    ax.set_ylim(0, 105)
    ax.set_title(
        f"Closed loop, {noise['episodes']} paired episodes (McNemar p {noise['mcnemar']['pvalue']:.3f})", fontsize=9
    )
    return _save(fig, folder / "noise_success.png", plt)


def _plot_gate_trace(trace: dict, folder: Path, plt, np, episodes: int = 4) -> Path:
    """gate_trace.png: for up to `episodes` rollouts spread over the list, the gate per executed chunk against
    the step t (mean over action tokens, layers averaged; band: min to max over tokens and layers), with the
    gripper-object distance on a second axis."""
    shown = [trace["episodes"][i] for i in np.unique(np.linspace(0, len(trace["episodes"]) - 1, episodes).astype(int))]
    shown = [e for e in shown if e["chunks"]]
    fig, axes = plt.subplots(len(shown), 1, figsize=(6.0, 2.2 * len(shown)), squeeze=False, sharex=True)
    for ax, e in zip(axes[:, 0], shown, strict=True):
        steps = [c["step"] for c in e["chunks"]]
        gate = {k: [c["gate"][k] for c in e["chunks"]] for k in ("mean", "min", "max")}
        ax.fill_between(steps, gate["min"], gate["max"], step="post", color="tab:blue", alpha=0.25, label="min-max")
        ax.step(steps, gate["mean"], where="post", color="tab:blue", label="gate (mean over tokens)")
        ax.set_ylabel("gate", color="tab:blue")
        ax.set_title(f"{e['task']}, start {e['start']} ({'success' if e['success'] else 'failure'})", fontsize=8)
        if trace["distance_available"]:
            twin = ax.twinx()
            twin.plot(steps, [c["distance"] for c in e["chunks"]], "o-", color="tab:red", ms=3)
            twin.set_ylabel("gripper-object (m)", color="tab:red", fontsize=8)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("step t at which the chunk was predicted")
    note = ", constant per checkpoint" if trace["constant"] else ""
    fig.suptitle(f"Register gate along episodes ({trace['mode']} gate{note})", fontsize=10)
    return _save(fig, folder / "gate_trace.png", plt)


def _plot_gate_distance(trace: dict, folder: Path, plt, np) -> Path:
    """gate_vs_distance.png: every chunk's gate (mean over tokens, layers averaged) against the
    gripper-object distance, with the mean gate per equal-count distance bin (at the bin's mean distance,
    its range as the x bar) and Spearman's rho."""
    chunks = [c for e in trace["episodes"] for c in e["chunks"]]
    summary = trace["vs_distance"]
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    ax.scatter([c["distance"] for c in chunks], [c["gate"]["mean"] for c in chunks], s=8, alpha=0.4, label="chunk")
    bins = summary["bins"]
    centres = [b["distance_mean"] for b in bins]
    ax.errorbar(
        centres,
        [b["gate_mean"] for b in bins],
        xerr=[
            [c - b["distance_min"] for c, b in zip(centres, bins, strict=True)],
            [b["distance_max"] - c for c, b in zip(centres, bins, strict=True)],
        ],
        yerr=[b["gate_std"] for b in bins],
        fmt="s-",
        color="k",
        ms=4,
        capsize=3,
        label="bin: mean gate ± std at mean distance (range)",
    )
    rho = summary["spearman_rho"]
    said = "undefined" if rho is None else f"{rho:+.3f} (p {summary['spearman_p']:.2g})"
    ax.set_xlabel("gripper-object distance (m)")
    ax.set_ylabel("gate (mean over tokens)")
    ax.set_title(f"Gate vs distance, {summary['chunks']} chunks ({trace['mode']}): Spearman {said}", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, folder / "gate_vs_distance.png", plt)
