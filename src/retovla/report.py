"""The main job's report: the paper's table (with intervals and paired tests), plots, config, commands."""

from __future__ import annotations

import json
import platform
import re
from collections import defaultdict
from dataclasses import asdict
from pathlib import Path

import numpy as np

from lerobot_policy_retovla.registers import GATES

from . import machine
from .arms import DEFAULT_GATE, Arm, run_arm
from .checkpoint_evaluation import summarize_tasks
from .checkpoints import plot_validation, recorded_gates, validation_table
from .compare import compare as paired_comparison
from .compare import outcomes
from .page import pairs_html, pairs_intro, pairs_markdown, render_markdown, write_page
from .stats import SE_LABEL, percent, percent_points
from .suites import get_suite, paper_benchmark
from .training import LOG_LINE

ALPHA = 0.05
PAPER_SIM_GAIN = 0.12  # Table III: MSR 62.8% -> 74.8%
PAPER_LIBERO_MAX = 0.01  # Table II: the largest LIBERO change, Object 70.8% -> 71.8%


def policy_name(k: int) -> str:
    """The name of K's arm under the paper's scalar gate (`Arm.label` names every arm)."""
    return Arm(k).label


# ----------------------------------------------------------------------------------------- curves
def training_curves(record: dict) -> dict[str, dict[int, float]]:
    """{"loss": {step: value}, "register_gate": {...}} from lerobot-train logs (resumed logs override)."""
    curves: dict[str, dict[int, float]] = defaultdict(dict)
    freq = record["log_freq"]
    for log in record["logs"]:
        match = re.search(r"resume(\d+)", Path(log).name)
        start = int(match.group(1)) if match else 0
        lines = re.findall(LOG_LINE + ".*", Path(log).read_text(errors="ignore"))
        for i, line in enumerate(lines):
            step = start + (i + 1) * freq
            for name in ("loss", "register_gate"):
                found = re.search(rf" {name}:([-0-9.e]+)", line)
                if found:
                    curves[name][step] = float(found.group(1))
    return dict(curves)


# ------------------------------------------------------------------------------------------ table
def compare_arms(runs: list[dict], tasks: list[str], base_k: int, k: int, gate: str = DEFAULT_GATE) -> dict:
    """Per-task and overall success of K=base_k vs the arm (K=k, `gate`), pooled over seeds, paired by
    (seed, task, start); with each training seed's mean success over tasks ({seed: {base_k: .., k: ..}})."""
    base, new = Arm(base_k), Arm(k, gate)

    def results(arm: Arm) -> list[dict]:
        return [{**run["eval"], "training_seed": run["seed"]} for run in runs if run_arm(run) == arm]

    cmp = paired_comparison(outcomes(results(base)), outcomes(results(new)), tasks)
    per_seed = {}
    for seed in sorted({r["seed"] for r in runs}):
        rates = {}
        for arm in (base, new):
            run = next(r for r in runs if r["seed"] == seed and run_arm(r) == arm)
            per_task = summarize_tasks(run["eval"]["episodes"], tasks)
            rates[arm.k] = float(np.mean([t["rate"] for t in per_task.values()]))
        per_seed[seed] = rates
    return {**cmp, "per_seed": per_seed}


def comparison_tables(
    baseline: list[dict], candidate: list[dict], name: str = "RetoVLA", plots: Path | None = None
) -> str:
    """The paired comparison of two sides' evaluation results (files of `retovla evaluate`): per suite spec the
    report's table, then per benchmark (all its specs together, e.g. the four LIBERO suites) its own tables,
    with their figures drawn into `plots` (`<benchmark>_skills.png`) when given."""
    specs = list(dict.fromkeys(r.get("suite", "") for r in baseline))
    if not specs or "" in specs:
        raise ValueError("the baseline's evaluation files name no suite; rerun them with `retovla evaluate`.")
    parts = []
    for spec in specs:
        base = [r for r in baseline if r.get("suite") == spec]
        cand = [r for r in candidate if r.get("suite") == spec]
        if not cand:
            raise ValueError(f"the candidate has no evaluation of {spec}; the two sides share no suite.")
        tasks = list(dict.fromkeys(e["task"] for r in base for e in r["episodes"]))
        cmp = paired_comparison(outcomes(base), outcomes(cand), tasks)
        parts += [f"## {spec}", "", *table_markdown(cmp, tasks, name), ""]
    for family in dict.fromkeys(spec.partition(":")[0] for spec in specs):
        ours = [spec for spec in specs if spec.partition(":")[0] == family]
        base, cand = ([r for r in side if r.get("suite") in ours] for side in (baseline, candidate))
        plot = None if plots is None else Path(plots) / f"{family}_skills.png"
        parts += get_suite(ours[0]).extra_tables(base, cand, plot)
    return "\n".join(parts) + "\n"


def table_markdown(cmp: dict, tasks: list[str], k: int | str) -> list[str]:
    """The paired table (per task, then MSR ± SE over tasks) and what its ± and its power mean."""
    name = policy_name(k) if isinstance(k, int) else k
    lines = [
        f"| Task | SmolVLA (SR) [95% CI] | {name} (SR) [95% CI] | Change (Δ) | McNemar p |",
        "|---|---|---|---|---|",
    ]
    for task in tasks:
        r = cmp["rows"][task]
        lines.append(
            f"| {task} | {percent(r['base_rate'])} {_ci(r['base_ci'])} | {percent(r['new_rate'])} {_ci(r['new_ci'])} "
            f"| {100 * (r['new_rate'] - r['base_rate']):+.1f}%p | {r['mcnemar']['pvalue']:.3f} |"
        )
    m, overall = cmp["msr"], cmp["rows"]["overall"]
    low, high = overall["delta_ci"]
    lines += [
        f"| **MSR** (mean ± {SE_LABEL}; [95% CI] of all episodes) | {percent(m['base'])} ± "
        f"{percent_points(m['base_se'])} {_ci(overall['base_ci'])} | {percent(m['new'])} ± "
        f"{percent_points(m['new_se'])} {_ci(overall['new_ci'])} "
        f"| {100 * m['delta']:+.1f}%p [{100 * low:+.1f}, {100 * high:+.1f}] | {overall['mcnemar']['pvalue']:.3f} "
        "(all episodes) |",
        "",
        f"MSR ± is the standard error of the mean over the {m['tasks']} tasks (sample SD / √{m['tasks']}), as the "
        "paper's Tables III-IV give it (Table IV: SmolVLA 50.28% ± 11.06 = 29.27 / √7); it measures how the tasks "
        "differ, not the episodes' sampling noise. Beside it: the 95% Wilson interval of each rate and, for the "
        "change, Newcombe's paired interval and the exact McNemar p over all paired episodes.",
        "",
        detectable_sentence(overall),
    ]
    return lines


def _ci(ci: tuple[float, float]) -> str:
    return f"[{percent(ci[0])}, {percent(ci[1])}]"


def detectable_sentence(row: dict) -> str:
    """The smallest paired difference a comparison could detect (80% power, alpha 0.05), against the paper's."""
    d, n, k = row["detectable"], row["n"], row["discordant"]
    if d is None:
        return f"Power: {n} paired episodes are too few to detect any difference with 80% power at α = 0.05."
    floor = (
        " (a lower bound: fewer pairs disagree than such a difference needs, so it assumes every disagreement "
        "favours one policy)"
        if k < d * n
        else ""
    )
    seen = (
        "would be detected with at least 80% power at the discordance this run observed (a post-hoc figure from "
        "its own outcomes, not a power it was designed to)"
        if d <= PAPER_SIM_GAIN
        else "would often go unseen"
    )
    # Table II's changes run from 0 to PAPER_LIBERO_MAX: all below d, or the largest at least d
    libero = "are all below that" if d > PAPER_LIBERO_MAX else "reach it at their largest"
    return (
        f"Power: the smallest paired difference these {n} episodes detect with 80% power (McNemar, α = 0.05 "
        f"two-sided; Connor 1987's normal approximation with the observed {k} of {n} discordant pairs) is "
        f"±{100 * d:.1f}%p{floor}. An effect of the paper's simulation size ({100 * PAPER_SIM_GAIN:+.1f}%p, Table "
        f"III) {seen}; its LIBERO changes (0.0 to {100 * PAPER_LIBERO_MAX:+.1f}%p, Table II) {libero}."
    )


# ------------------------------------------------------------------------------------------ plots
def plot_curves(runs: list[dict], path: Path, name: str, ylabel: str, title: str) -> list[str]:
    """One line per run whose log has the curve `name`; the lines' labels (empty: nothing drawn, no file)."""
    import matplotlib  # matplotlib: loaded when a plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    drawn = []
    for run in runs:
        curve = training_curves(run["train"]).get(name, {})
        if curve:
            steps = sorted(curve)
            drawn.append(f"{run_arm(run).label}, seed {run['seed']}")
            ax.plot(steps, [curve[s] for s in steps], label=drawn[-1])
    if not drawn:
        plt.close(fig)
        return drawn
    ax.set_xlabel("training step")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return drawn


def plot_success(cmp: dict, tasks: list[str], arm: Arm, path: Path) -> None:
    import matplotlib  # matplotlib: loaded when a plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [*tasks, "overall"]
    x = np.arange(len(labels))
    fig, ax = plt.subplots(figsize=(max(6.5, 1.6 * len(labels) + 2), 3.8))  # wide enough for the title
    for offset, (rate, ci, name) in enumerate([("base_rate", "base_ci", "SmolVLA"), ("new_rate", "new_ci", arm.label)]):
        rates = np.array([cmp["rows"][t][rate] for t in labels])
        low = np.array([cmp["rows"][t][ci][0] for t in labels])
        high = np.array([cmp["rows"][t][ci][1] for t in labels])
        ax.bar(x + (offset - 0.5) * 0.38, 100 * rates, 0.38, label=name)
        ax.errorbar(
            x + (offset - 0.5) * 0.38,
            100 * rates,
            yerr=100 * np.array([rates - low, high - rates]),
            fmt="none",
            ecolor="black",
            capsize=3,
            lw=1,
        )
    ax.set_xticks(x, [t.replace("-v3", "") for t in labels], rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title("Closed-loop success on held-out seeds (95% Wilson intervals)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def ablation_section(comparisons: dict[Arm, dict], tasks: list[str], folder: Path) -> list[str]:
    """The appendix's register-count ablation: MSR per arm against the K=0 baseline, and a plot. With one
    gate mode, one row per K; with several, one row per (K, gate mode), a Gate column and a line per mode."""
    first = next(iter(comparisons.values()))
    base_msr = float(np.mean([first["rows"][t]["base_rate"] for t in tasks]))
    rows = [(Arm(0), base_msr, first["rows"]["overall"]["base_ci"], None)]
    for arm, cmp in sorted(comparisons.items()):
        msr = float(np.mean([cmp["rows"][t]["new_rate"] for t in tasks]))
        rows.append((arm, msr, cmp["rows"]["overall"]["new_ci"], cmp["rows"]["overall"]["mcnemar"]["pvalue"]))
    modes = list(dict.fromkeys(arm.gate for arm in comparisons))
    lines = _ablation_table(rows, base_msr, several=len(modes) > 1)
    _plot_ablation(rows, modes, folder / "ablation.png")
    return [*lines, "", "![register-count ablation](ablation.png)", ""]


def _ablation_table(rows: list[tuple], base_msr: float, several: bool) -> list[str]:
    gate_head, gate_rule = (" Gate |", "---|") if several else ("", "")
    lines = [
        "## Register-count and gate-mode ablation" if several else "## Register-count ablation",
        "",
        f"| Model | # Register Tokens |{gate_head} MSR | 95% CI (all episodes) | Δ vs K=0 | McNemar p |",
        f"|---|---|{gate_rule}---|---|---|---|",
    ]
    for arm, msr, ci, p in rows:
        name = "SmolVLA (baseline)" if arm.k == 0 else "RetoVLA"
        if not several and arm.gate != DEFAULT_GATE:
            name = f"RetoVLA ({arm.gate} gate)"
        gate = (" none |" if arm.k == 0 else f" {arm.gate} |") if several else ""
        delta, pval = ("", "") if p is None else (f"{100 * (msr - base_msr):+.1f}%p", f"{p:.3f}")
        lines.append(
            f"| {name} | {arm.k} |{gate} {percent(msr)} | [{percent(ci[0])}, {percent(ci[1])}] | {delta} | {pval} |"
        )
    return lines


def _plot_ablation(rows: list[tuple], modes: list[str], path: Path) -> None:
    """MSR against K with 95% CIs, one line per gate mode from the shared K=0 point (offset sideways)."""
    import matplotlib  # matplotlib: loaded when a plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.4))
    base = rows[0]
    for i, mode in enumerate(modes):
        line = [base, *(r for r in rows if r[0].k and r[0].gate == mode)]
        shift = 0.0 if len(modes) == 1 else 0.15 * (i - (len(modes) - 1) / 2)
        ks = [r[0].k + (shift if r[0].k else 0.0) for r in line]
        msr = np.array([r[1] for r in line])
        err = np.array([[r[1] - r[2][0] for r in line], [r[2][1] - r[1] for r in line]])
        label = None if len(modes) == 1 else f"{mode} gate"
        ax.errorbar(ks, 100 * msr, yerr=100 * err, fmt="o-", capsize=3, label=label)
    ax.set_xlabel("number of register tokens K")
    ax.set_ylabel("mean success rate (%)")
    title = "Register-count ablation" if len(modes) == 1 else "Register counts and gate modes"
    ax.set_title(f"{title} (95% Wilson CI)")
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3)
    if len(modes) > 1:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ----------------------------------------------------------------------------------------- report
PAPER_SCALE_ROWS = (
    ("VLM", "tiny random SmolVLM (offline), trained whole",
     '"the first 16 layers of SmolVLM2-500M"; whether training starts from the released SmolVLA '
     "(`lerobot/smolvla_base`) is not stated"),
    ("policy size", "~0.5M parameters",
     'not stated; the design needs "no additional parameters" (Fig. 1 caption). Our count at SmolVLA\'s full '
     "shape: 450.0M (SmolVLA) + 4.3M register parameters (K=2, last layer; docs/performance.md)"),
    ("registers", "K as in the tables above",
     '"two Register Tokens" in the action expert; injected "at the final layer" (the authors\' repository '
     "README, not the paper)"),
    ("data", "{episodes} scripted {benchmark} episodes, {size} px", "{paper_data}"),
    ("training", "{steps} steps, batch {batch}",
     '"100k steps with a batch size of 64"; the learning-rate schedule is not stated (SmolVLA\'s preset in '
     "LeRobot decays over 30k steps)"),
    ("execution horizon", "n_action_steps {horizon}",
     "not stated; LeRobot's LIBERO docs recommend 10 for SmolVLA (docs/libero.md, GPU recipe)"),
    ("evaluation", "{eval} held-out episodes per task, {seeds} seed(s)",
     "{paper_evaluation}"),
)  # fmt: skip

PAPER_SCALE = (
    """\
## Distance to the paper's scale

The paper's column quotes the paper (section IV-A, "Model and Training Setup", unless it names another
place); where the paper is silent the cell says so and names the source of what it gives instead.

| | this run | the paper |
|---|---|---|
"""
    + "".join(f"| {name} | {ours} | {paper} |\n" for name, ours, paper in PAPER_SCALE_ROWS)
    + """
{recipe}

This project's own job on a GPU: `retovla run --preset stats --device cuda` (add `--gpus N` for
data-parallel training through torchrun, LeRobot 0.7's launch).
"""
)


def _recipe_paragraph(suite) -> str:
    """Where the report points for the paper's budget: the recipe of its suite, else the paper's benchmark's."""
    target = suite.gpu_target() or paper_benchmark().gpu_target()
    prepared = "its demonstrations made first, " if target.prepare else ""
    return (
        "The same comparison at the paper's stated budget, on a GPU machine with hub access: "
        f"`retovla recipe --suite {target.suite}` prints its commands ({prepared}both arms trained with the "
        f"learning rate decaying over the whole run, evaluated on {', '.join(f'`{s}`' for s in target.specs)} at a "
        "stated execution horizon, then `retovla tables`; `--start smolvla_base` fine-tunes the released SmolVLA "
        f'instead; the choices and their sources: {target.docs}, "GPU recipe").'
    )


def _setup_lines(s, suite) -> list[str]:
    title, data, evaluation = suite.describe(s.data(), s.eval_run())
    return [
        f"# {title}",
        "",
        f"{data}; {s.steps} training steps, batch {s.batch_size}; {evaluation}; training seed(s) "
        f"{', '.join(map(str, s.seeds))}; chunk {s.chunk_size}, replanning every {s.n_action_steps} actions"
        + (
            f"; episodes run {s.eval_batch_size} envs at a time (one policy call for the batch, its sampling noise "
            "seeded with the batch's first start)."
            if s.eval_batch_size != 1
            else "."
        ),
    ]


def _suite_tables(suite, runs: list[dict], base_k: int, arm: Arm, folder: Path) -> list[str]:
    """The tables the suite adds (LIBERO: the paper's format, its skill plot `<suite>_skills_<arm>.png`);
    episodes pair within a training seed."""
    base = [{**r["eval"], "training_seed": r["seed"]} for r in runs if run_arm(r) == Arm(base_k)]
    cand = [{**r["eval"], "training_seed": r["seed"]} for r in runs if run_arm(r) == arm]
    lines = suite.extra_tables(base, cand, folder / f"{suite.name}_skills_{arm.name}.png")
    return ["", *lines] if lines else []


def _phase_seconds(runs: list[dict], data: Path) -> dict[str, float]:
    """Seconds each phase took when it ran (data generation, all trainings, all evaluations)."""
    generation = data / "retovla_generation.json"
    return {
        "data": json.loads(generation.read_text())["seconds"] if generation.is_file() else 0.0,
        "train": sum(r["train"]["seconds"] for r in runs),
        "eval": sum(r["eval"]["seconds"] for r in runs),
        "validation": sum(_validation_seconds(r) for r in runs),
    }


def _validation_seconds(run: dict) -> float:
    """Seconds of the checkpoint choice: every checkpoint on validation, and the best one on the test starts."""
    if "best" not in run:
        return 0.0
    best = 0.0 if run["best"]["step"] == run["best"]["last_step"] else run["best"]["eval"]["seconds"]
    return best + sum(v["seconds"] for v in run["validation"].values())


def _side_by_side(runs: list[dict]) -> str:
    """' (the sum over N runs, M trained at a time)' where training runs overlapped (`train_threads`)."""
    at_once = max((r["train"].get("concurrent", 1) for r in runs), default=1)
    return f" (the sum over {len(runs)} runs, {at_once} trained at a time)" if at_once > 1 and len(runs) > 1 else ""


def _header_lines(s, suite, phase_s: dict[str, float], wall_s: float, runs: list[dict]) -> list[str]:
    """The title, the setup, the machine and phase times, and what trains."""
    return [
        *_setup_lines(s, suite),
        f"Machine: {machine.describe()}; {platform.system()}, device {s.device}. Time of the phases when they "
        f"ran: data {phase_s['data'] / 60:.1f} min, training {phase_s['train'] / 60:.1f} min{_side_by_side(runs)}, "
        "evaluation "
        f"{phase_s['eval'] / 60:.1f} min, checkpoint choice on validation {phase_s['validation'] / 60:.1f} min"
        + (f", the paired episodes on video {phase_s['videos'] / 60:.1f} min" if phase_s.get("videos") else "")
        + f" (total {sum(phase_s.values()) / 60:.1f} min); this invocation took "
        f"{wall_s / 60:.1f} min (finished phases are reused).",
        "",
        "What trains: the whole model, VLM included, identically for both policies. SmolVLA freezes the VLM "
        "by default (`train_expert_only`, `freeze_vision_encoder`), which suits a pretrained backbone; here "
        "the VLM is a tiny random one, and a frozen random VLM would give the expert random features: the "
        "comparison would then measure nothing about spatial context.",
        "",
    ]


def _gate_lines(s) -> list[str]:
    """With `gates`: which modes are compared, and that K=0 is trained once (it has no gate)."""
    if s.gates is None:
        return []
    modes = ", ".join(f"{m} (the paper's)" if m == DEFAULT_GATE else m for m in s.gates)
    return [
        f"Gate modes compared (`--gates`, docs/gates.md): {modes}. Each K > 0 is trained once per mode on the same "
        "data, seeds and budget; K = 0 has no registers and so no gate, and is trained once per seed: every arm is "
        "compared with that one baseline, paired by (seed, task, start). Arms are named k<K> for the scalar gate "
        "and k<K>_<mode> otherwise (folders, plots, summary.json's keys without the k).",
        "",
    ]


def _verdict_lines(cmp: dict, base_k: int, arm: Arm) -> list[str]:
    """What the pooled McNemar test says, and the spread of mean success over training seeds."""
    overall = cmp["rows"]["overall"]
    p = overall["mcnemar"]["pvalue"]
    verdict = "is" if p < ALPHA else "is not"
    delta = overall["new_rate"] - overall["base_rate"]
    lines = [
        f"Over all {overall['n']} paired episodes the difference is {100 * delta:+.1f}%p "
        f"(exact McNemar test on the episodes one policy solved and the other did not: "
        f"{overall['mcnemar']['only_first']} vs {overall['mcnemar']['only_second']}, p = {p:.3f}); it {verdict} "
        f"significant at {ALPHA}."
    ]
    if len(cmp["per_seed"]) > 1:
        base = [v[base_k] for v in cmp["per_seed"].values()]
        new = [v[arm.k] for v in cmp["per_seed"].values()]
        spread = [f"{percent(np.mean(x))} ± {100 * np.std(x, ddof=1):.1f}" for x in (base, new)]
        lines.append(
            f"Over {len(base)} training seeds, mean success over tasks: SmolVLA {spread[0]}, "
            f"{arm.label} {spread[1]} (± sample SD over seeds)."
        )
    return lines


def _comparison_section(suite, runs: list[dict], base_k: int, arm: Arm, folder: Path) -> tuple[dict, list[str]]:
    """One comparison, K=base_k vs the arm: its statistics, its table, verdict, suite tables and plot."""
    tasks = suite.tasks()
    cmp = compare_arms(runs, tasks, base_k, arm.k, arm.gate)
    lines = [f"## Success rates: SmolVLA vs {arm.label}", "", *table_markdown(cmp, tasks, arm.label), ""]
    lines += _verdict_lines(cmp, base_k, arm)
    lines += _suite_tables(suite, runs, base_k, arm, folder)
    plot_success(cmp, tasks, arm, folder / f"success_{arm.name}.png")
    lines += ["", f"![success per task](success_{arm.name}.png)", ""]
    return cmp, lines


def _checkpoint_section(
    suite, runs: list[dict], base_k: int, arms: list[Arm], folder: Path, summary: dict
) -> list[str]:
    """Last vs best on validation: validation success of every checkpoint, the steps chosen, and the test-split
    comparison of each policy's best checkpoint (`checkpoints.py`)."""
    if not all("best" in r for r in runs):
        return [
            "## Checkpoints: the last only",
            "",
            "This run evaluated no checkpoint on validation starts (`val_episodes` 0), so every figure above is "
            "the last checkpoint's and no best checkpoint was chosen; `--val-episodes N` evaluates every saved "
            "checkpoint on N validation starts per task and adds each policy's best (the paper compares best "
            "checkpoints).",
            "",
        ]
    tasks, best_runs = suite.tasks(), [{**r, "eval": r["best"]["eval"]} for r in runs]
    episodes = len(next(iter(runs[0]["validation"].values()))["episodes"]) // len(tasks)
    lines = [
        "## Checkpoints: last and best on validation",
        "",
        f"Every saved checkpoint on the validation starts ({episodes} per task; never a test or training start), "
        "each policy's best there (ties: the later step), then that checkpoint on the test starts. The paper "
        "compares LIBERO results at each policy's best checkpoint without saying how it was chosen.",
        "",
        *validation_table(runs),
        "",
    ]
    if plot_validation(runs, folder / "validation.png"):
        lines += ["![validation success against training step](validation.png)", ""]
    summary["comparisons_best_on_validation"] = {}
    for arm in arms:
        cmp = compare_arms(best_runs, tasks, base_k, arm.k, arm.gate)
        summary["comparisons_best_on_validation"][arm.key] = cmp
        lines += [f"### Best on validation: SmolVLA vs {arm.label}, test starts", ""]
        if all(r["best"]["step"] == r["best"]["last_step"] for r in runs if run_arm(r) in (Arm(base_k), arm)):
            lines += ["Both policies' best checkpoint is their last: the comparison is the one above.", ""]
            continue
        lines += [*table_markdown(cmp, tasks, arm.label), "", *_verdict_lines(cmp, base_k, arm), ""]
    return lines


def _shift_sections(s, suite, runs: list[dict], base_k: int, arms: list[Arm], summary: dict) -> list[str]:
    """Per shift of `s.shifts` (`Suite.shifts`): the comparisons of the last checkpoints, and of the best on
    validation where a policy's best is not its last, on the same test starts under that shift."""
    lines, tasks = [], suite.tasks()
    summary["comparisons_shifted"] = {}
    for shift in s.shifts:
        lines += [
            f"## Away from the training distribution: the `{shift}` shift",
            "",
            f"{suite.shifts[shift]}; the same test starts, checkpoints and policies as above.",
            "",
        ]
        summary["comparisons_shifted"][shift] = {}
        for which in ("last", "best"):
            shifted = [{**r, "eval": r["shifts"][shift][which]} for r in runs]
            if which == "best" and all("best" not in r or r["best"]["step"] == r["best"]["last_step"] for r in runs):
                continue
            for arm in arms:
                cmp = compare_arms(shifted, tasks, base_k, arm.k, arm.gate)
                summary["comparisons_shifted"][shift].setdefault(which, {})[arm.key] = cmp
                title = "last checkpoints" if which == "last" else "best on validation"
                lines += [f"### `{shift}`: SmolVLA vs {arm.label}, {title}", "", *table_markdown(cmp, tasks, arm.label)]
                lines += ["", *_verdict_lines(cmp, base_k, arm), ""]
    return lines


def _training_section(s, runs: list[dict], folder: Path) -> list[str]:
    """The loss and gate plots, and sigmoid(g) at every saved checkpoint."""
    lines = []
    if plot_curves(runs, folder / "loss.png", "loss", "flow-matching loss", "Training loss (lerobot-train log)"):
        lines += ["## Training", "", "![training loss](loss.png)", ""]
    if plot_curves(runs, folder / "gate.png", "register_gate", "sigmoid(g)", "Register gate over training"):
        initial = 1 / (1 + np.exp(-s.policy_extra.get("gate_init", 0.0)))
        lines += [
            "![register gate](gate.png)",
            "",
            f"sigmoid(g) at the saved checkpoints (exact; the log rounds to 3 decimals), initial {initial:.4f}:",
            "",
        ]
        for run in runs:
            if run["k"]:
                shown = ", ".join(f"step {step}: {g:.5f}" for step, g in recorded_gates(run["train"]).items())
                lines.append(f"- {run_arm(run).label}, seed {run['seed']}: {shown}")
        modes = dict.fromkeys(run_arm(run).gate for run in runs if run["k"])  # in the runs' order, once each
        lines += [f"- the {m} gate's value is {GATES[m].value_note}" for m in modes if GATES[m].value_note]
        lines.append("")
    return lines


def _paper_scale_lines(s, suite) -> list[str]:
    paper = suite if suite.paper_data is not None else paper_benchmark()  # the paper's text of this benchmark
    return [
        PAPER_SCALE.format(
            episodes=s.episodes_per_task * len(suite.tasks()),
            benchmark=suite.title,
            size=s.image_size,
            steps=s.steps,
            batch=s.batch_size,
            eval=s.eval_episodes,
            seeds=len(s.seeds),
            horizon=s.n_action_steps,
            paper_data=paper.paper_data,
            paper_evaluation=paper.paper_evaluation,
            recipe=_recipe_paragraph(suite),
        )
    ]


def _write_files(s, runs: list[dict], folder: Path, command: str, data: Path, summary: dict) -> list[str]:
    """commands.txt, config.json and summary.json; the report's lines that point to them."""
    commands = [f"# {command}" if command else "# (called from Python)", f"# data: {data}"]
    for run in runs:
        env = "".join(f"{k}={v} " for k, v in run["train"].get("env", {}).items())
        commands.append(f"{env}python " + " ".join(run["train"]["command"]))
    (folder / "commands.txt").write_text("\n".join(commands) + "\n")
    (folder / "config.json").write_text(json.dumps(asdict(s), indent=2, default=str))
    (folder / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    return [
        "## Exact configuration",
        "",
        f"Command: `{command or 'run_experiment(...)'}`; settings in "
        "[config.json](config.json), every lerobot-train command line in [commands.txt](commands.txt), "
        "per-episode results in the run folder's `eval/` (`../eval/` from this report; `retovla records` copies it).",
        "",
        "This report as a page, with the paired episodes' videos side by side: [report.html](report.html) (open it "
        "from this folder; it links only to files beside it).",
        "",
    ]


def write_report(
    s, suite, runs: list[dict], folder: Path, wall_s: float, command: str, data: Path, videos: dict | None = None
) -> Path:
    """report.md (tables, verdicts, plots, the paper's scale), commands.txt, config.json and summary.json, and
    report.html (`retovla.page`: report.md with the paired episodes' videos, `pairs.record_pair_videos`'s
    `videos`, side by side)."""
    folder.mkdir(parents=True, exist_ok=True)
    videos = videos or {"pairs": [], "seconds": 0.0, "errors": []}
    base_k, others = 0, [arm for arm in s.arms() if arm.k]
    phase_s = _phase_seconds(runs, data) | {"videos": videos["seconds"]}
    lines = _header_lines(s, suite, phase_s, wall_s, runs) + _gate_lines(s)
    summary: dict = {"settings": asdict(s), "wall_s": wall_s, "comparisons": {}}
    comparisons = {}
    for arm in others:
        comparisons[arm], section = _comparison_section(suite, runs, base_k, arm, folder)
        summary["comparisons"][arm.key] = comparisons[arm]
        lines += section
    if len(others) > 1:
        lines += ablation_section(comparisons, suite.tasks(), folder)
    head, lines = lines, []
    lines += _checkpoint_section(suite, runs, base_k, others, folder, summary)
    lines += _shift_sections(s, suite, runs, base_k, others, summary)
    lines += _training_section(s, runs, folder)
    lines += _paper_scale_lines(s, suite)
    summary["video_pairs"] = videos
    lines += _write_files(s, runs, folder, command, data, summary)
    intro, table = (pairs_intro(videos, s.video_pairs), pairs_markdown(videos)) if videos["pairs"] else ([], [])
    report = folder / "report.md"
    report.write_text("\n".join(head + intro + table + lines) + "\n")
    parts = [render_markdown("\n".join(head)), render_markdown("\n".join(intro)), pairs_html(videos)]
    write_page(folder / "report.html", head[0].removeprefix("# "), [*parts, render_markdown("\n".join(lines))])
    return report
