"""Which checkpoint is compared: the last one, and each policy's best on the validation split.

The paper compares LIBERO results "at their best checkpoints (40k--50k for SmolVLA and 60k--70k for
RetoVLA)" and reads "SmolVLA often overfits after 50k steps, whereas RetoVLA remains stable" (appendix,
LIBERO tables). It does not say how the best was chosen. Here every checkpoint a training saved is
evaluated on the suite's validation starts (never a test or training start), each policy's best there is
picked (ties: the later step), and the report gives the test-split comparison for both `last` and
`best on validation`, with success against training step for both policies (the stability claim, tested).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from safetensors import safe_open

from lerobot_policy_retovla.registers import GATES

from .arms import DEFAULT_GATE, run_arm


def saved_checkpoints(lerobot_dir: str | Path) -> dict[int, Path]:
    """{training step: pretrained_model folder} of every checkpoint lerobot-train saved under `lerobot_dir`."""
    found = {}
    for folder in sorted(Path(lerobot_dir, "checkpoints").iterdir()):
        model = folder / "pretrained_model"
        if folder.name.isdigit() and (model / "config.json").is_file():
            found[int(folder.name)] = model
    return found


def gate_offset_names() -> re.Pattern:
    """The gate's offset in a checkpoint's state dict, any mode (`GATES`): g ("scalar", "logit"), every layer's
    b_l ("query")."""
    modes = "|".join(sorted({gate.OFFSET_NAMES for gate in GATES.values()}))
    return re.compile(rf"model\.register_injection\.gate\.(?:{modes})")


def checkpoint_gates(record: dict) -> dict[int, float]:
    """Exact sigmoid(g) at every saved checkpoint (the training log rounds it to 3 decimals); for the query
    gate the mean over layers of sigmoid(b_l), the value the log shows (a token with w_l . x_i = 0)."""
    folder = Path(record["checkpoint"]).parents[1]  # .../checkpoints
    gates, offsets = {}, gate_offset_names()
    for weights in sorted(folder.glob("[0-9]*/pretrained_model/model.safetensors")):
        with safe_open(str(weights), "pt") as f:
            names = [n for n in f.keys() if offsets.fullmatch(n)]  # noqa: SIM118 (safe_open: keys() only)
            logits = [f.get_tensor(n).float().reshape(-1)[0].item() for n in names]
        if logits:
            gates[int(weights.parents[1].name)] = float(np.mean([1 / (1 + np.exp(-g)) for g in logits]))
    return gates


def record_checkpoints(record: dict) -> dict:
    """`record` (a training's done.json) with what the report and the evaluations need of its checkpoints:
    "saved" {step: pretrained_model folder} and "gates" {step: sigmoid(g)}. Recorded when the training ends,
    so its finished evaluations and its report outlive the checkpoints (deleted to save disk, or a run's
    records carried to another machine); a record without them gets them while the checkpoints exist."""
    if "saved" not in record:
        lerobot_dir = Path(record["checkpoint"]).parents[2]
        if not (lerobot_dir / "checkpoints").is_dir():
            raise FileNotFoundError(
                f"The training record of {lerobot_dir} predates recorded checkpoints and its checkpoints are gone; "
                "pass --fresh to train it again."
            )
        saved = saved_checkpoints(lerobot_dir)
        gates = checkpoint_gates(record)
        record = record | {"saved": {str(s): str(m) for s, m in saved.items()}}
        record |= {"gates": {str(s): g for s, g in gates.items()}}
    return record


def recorded_gates(record: dict) -> dict[int, float]:
    """{step: sigmoid(g)} of a training record (`record_checkpoints`), read from its checkpoints if it has none."""
    if "gates" in record:
        return {int(step): gate for step, gate in record["gates"].items()}
    return checkpoint_gates(record)


def success_rate(results: dict) -> float:
    episodes = results["episodes"]
    return sum(e["success"] for e in episodes) / len(episodes)


def best_step(validation: dict[int, dict]) -> int:
    """The step whose checkpoint did best on validation ({step: evaluation result}); ties go to the later step."""
    if not validation:
        raise ValueError("no checkpoint was evaluated on the validation split.")
    return max(validation, key=lambda step: (success_rate(validation[step]), step))


def checkpoint_step(results: dict) -> int:
    """The training step of the checkpoint an evaluation file ran (`.../checkpoints/<step>/pretrained_model`)."""
    step = Path(results.get("checkpoint", "")).parent.name
    if not step.isdigit():
        raise ValueError(
            f"{results.get('checkpoint')!r} is not a checkpoint lerobot-train saved by step "
            "(.../checkpoints/<step>/pretrained_model): evaluate those, not checkpoints/last."
        )
    return int(step)


def best_checkpoint(validation: list[dict]) -> str:
    """The checkpoint folder that did best on validation over all the given evaluation files (several per
    checkpoint: one per suite, their episodes pooled), by `best_step`; one training's checkpoints only."""
    folders = {str(Path(r["checkpoint"]).parents[1]) for r in validation if "checkpoint" in r}
    if len(folders) > 1:
        raise ValueError(f"the files evaluate checkpoints of {len(folders)} trainings ({sorted(folders)}); give one's.")
    by_step: dict[int, dict] = {}
    for results in validation:
        if results.get("split") != "validation":
            raise ValueError(
                f"an evaluation of {results.get('checkpoint')} on the {results.get('split', 'unrecorded')} split: a "
                "checkpoint is chosen on `retovla evaluate --split validation` files only, never on test starts."
            )
        pooled = by_step.setdefault(checkpoint_step(results), {"checkpoint": results["checkpoint"], "episodes": []})
        pooled["episodes"] += results["episodes"]
    return by_step[best_step(by_step)]["checkpoint"]


def plot_validation(runs: list[dict], path: Path) -> bool:
    """Validation success against training step, one line per (arm, training seed); False if nothing to plot."""
    curves = [(run_arm(r), r["seed"], r["validation"]) for r in runs if r.get("validation")]
    if not curves:
        return False
    import matplotlib  # matplotlib: loaded when a plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for arm, seed, validation in curves:
        steps = sorted(validation)
        gate = "" if arm.gate == DEFAULT_GATE else f" {arm.gate}"
        label = f"{'SmolVLA' if arm.k == 0 else f'RetoVLA K={arm.k}{gate}'} seed {seed}"
        ax.plot(steps, [100 * success_rate(validation[s]) for s in steps], marker="o", label=label)
    ax.set(xlabel="training step", ylabel="validation success (%)", title="Success on the validation split")
    ax.set_ylim(-5, 105)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def validation_table(runs: list[dict]) -> list[str]:
    """Markdown: validation success of every checkpoint per (arm, seed), and the step picked."""
    with_curves = [r for r in runs if r.get("validation")]
    if not with_curves:
        return []
    steps = sorted({step for r in with_curves for step in r["validation"]})
    lines = ["| Policy | seed | " + " | ".join(f"step {s}" for s in steps) + " | best |"]
    lines.append("|---|---|" + "---|" * len(steps) + "---|")
    for r in with_curves:
        name = "SmolVLA (K=0)" if r["k"] == 0 else run_arm(r).label
        cells = [f"{100 * success_rate(r['validation'][s]):.0f}%" if s in r["validation"] else "" for s in steps]
        lines.append(f"| {name} | {r['seed']} | " + " | ".join(cells) + f" | step {r['best']['step']} |")
    return lines
