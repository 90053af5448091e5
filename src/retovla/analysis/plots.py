"""Plots of `retovla analyze` results: masses per layer and by outcome (Fig. 4a-b), gate sweep (Fig. 4c)."""

from __future__ import annotations

from pathlib import Path


def plot_analysis(result: dict, folder: str | Path) -> list[Path]:
    """Write masses.png and, for RetoVLA, gate_sweep.png (and outcome.png with rollouts); return the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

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
    ax.set_xlabel("expert cross-attention layer")
    ax.set_ylabel("attention mass")
    ax.set_ylim(0, 1.05)
    ax.set_title(f"Attention mass (M_reg {result['masses']['M_reg']:.3f}, M_img {result['masses']['M_img']:.3f})")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    written.append(folder / "masses.png")
    fig.savefig(written[-1], dpi=120)
    plt.close(fig)

    if "gate_sweep_action_delta" in result:
        sweep = {float(k): v for k, v in result["gate_sweep_action_delta"].items()}
        fig, ax = plt.subplots(figsize=(5.5, 3.4))
        ax.plot(sorted(sweep), [sweep[g] for g in sorted(sweep)], "o-", label="gate sweep")
        ax.axvline(result["gate"], color="gray", ls="--", label=f"learned sigmoid(g) = {result['gate']:.3f}")
        ax.axhline(result["noise_action_delta"], color="tab:red", ls=":", label="R_scene -> noise")
        ax.set_xlabel("sigmoid(g) forced to")
        ax.set_ylabel("action delta ||v - v_hat||")
        ax.set_title(f"Gate sweep (||v|| = {result['velocity_norm']:.1f})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        written.append(folder / "gate_sweep.png")
        fig.savefig(written[-1], dpi=120)
        plt.close(fig)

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
        fig.tight_layout()
        written.append(folder / "outcome.png")
        fig.savefig(written[-1], dpi=120)
        plt.close(fig)
    return written
