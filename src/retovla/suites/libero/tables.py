"""The paper's LIBERO tables from two evaluation files: Table II, the appendix tables, Fig. 6's skill breakdown.

Input: LIBERO evaluation results (the suite's records: task `<suite>/<index>`, start = init state,
success) of a baseline (SmolVLA) and a candidate (RetoVLA) on the same init states. The numbers are
the toolkit's one paired comparison (`retovla.compare`): each rate's 95% Wilson interval, the paired
change with Newcombe's interval and the exact McNemar p-value; MSR is the mean over tasks, shown with
its standard error over tasks (sample SD / sqrt(n), as the paper's Tables III-IV), and pooled over all
paired episodes for its interval and test.
These tables add the paper's layouts: its overall table (Table II, with its "Task Characteristics"
column), its appendix tables (index, SR, SR, change) and the skill breakdown of its Fig. 6 (categories
by this project's rule, `skills.py`). Every suite's row records the execution horizon (`n_action_steps`)
each side ran at, from the result files' protocol.
"""

from __future__ import annotations

from pathlib import Path

from ...compare import msr_over_tasks, outcomes, paired_row
from ...stats import SE_LABEL, change_points, percent, percent_points
from .skills import CATEGORIES, benchmark_skills

SUITE_TITLES = {
    "libero_spatial": "LIBERO-Spatial",
    "libero_object": "LIBERO-Object",
    "libero_goal": "LIBERO-Goal",
    "libero_10": "LIBERO-10 (Long)",
}
#: Table II's "Task Characteristics" column, as the paper prints it
TASK_CHARACTERISTICS = {
    "libero_spatial": "Single spatial relations",
    "libero_object": "Object-centric, local manipulation",
    "libero_goal": "Goal-directed, global placement",
    "libero_10": "Long-horizon, complex scenes",
}
NOT_RECORDED = "not recorded"


def _ci(low: float, high: float) -> str:
    return f"[{100 * low:.0f}, {100 * high:.0f}]"


def _suite_of(task: str) -> str:
    return task.split("/")[0]


def _index(task: str) -> int:
    return int(task.split("/")[1])


def _paired(base: dict, cand: dict, tasks: set[str]) -> dict:
    keys = sorted(k for k in base if k in cand and k[1] in tasks)
    return paired_row([base[k] for k in keys], [cand[k] for k in keys])


def compare_tasks(base: dict, cand: dict, tasks: list[str]) -> dict:
    """Per-task rows and the MSR row (mean over tasks ± SE; pooled paired interval and McNemar) of `tasks`."""
    rows = {t: _paired(base, cand, {t}) for t in tasks}
    return {"tasks": rows, "msr": _paired(base, cand, set(tasks)) | msr_over_tasks(list(rows.values()))}


def compare_suite(base: dict, cand: dict, suite: str) -> dict:
    """Per-task and MSR comparison of one suite on the episodes both policies ran (`compare.outcomes` keys)."""
    tasks = sorted({k[1] for k in base if k in cand and _suite_of(k[1]) == suite}, key=_index)
    if not tasks:
        raise ValueError(f"the two evaluations share no {suite} episode (same suite, task and init state).")
    cmp = compare_tasks(base, cand, tasks)
    return {"suite": suite, "tasks": {_index(t): row for t, row in cmp["tasks"].items()}, "msr": cmp["msr"]}


def horizon(results: list[dict], suite: str) -> str:
    """The execution horizon (`n_action_steps` in the protocol) of the result files that ran `suite`."""
    found = [
        str(r.get("protocol", {}).get("n_action_steps", NOT_RECORDED))
        for r in results
        if any(_suite_of(e["task"]) == suite for e in r["episodes"])
    ]
    return ", ".join(dict.fromkeys(found)) or NOT_RECORDED


def _horizons(cmp: dict) -> str:
    return " / ".join(cmp.get("horizons", (NOT_RECORDED, NOT_RECORDED)))


def suite_table(cmp: dict, base_name: str = "SmolVLA", cand_name: str = "RetoVLA") -> str:
    """Markdown in the layout of the paper's appendix tables (Index, SR, SR, Change), with intervals."""
    title = SUITE_TITLES.get(cmp["suite"], cmp["suite"])
    lines = [
        f"**{title}** (n_action_steps {base_name} / {cand_name}: {_horizons(cmp)}; 95% Wilson intervals; change: "
        f"paired Newcombe interval and exact McNemar p; MSR ± {SE_LABEL})",
        "",
        f"| Index | {base_name} (SR) | {cand_name} (SR) | Change (Δ) | McNemar p | Episodes |",
        "|---|---|---|---|---|---|",
    ]
    for task_id, t in cmp["tasks"].items():
        lines.append(
            f"| {task_id} | {percent(t['base_rate'])} {_ci(*t['base_ci'])} | {percent(t['new_rate'])} "
            f"{_ci(*t['new_ci'])} | {change_points(t['delta'])} {_ci(*t['delta_ci'])} | "
            f"{t['mcnemar']['pvalue']:.3f} | {t['n']} |"
        )
    m = cmp["msr"]
    lines.append(
        f"| **MSR** | {percent(m['base'])} ± {percent_points(m['base_se'])} {_ci(*m['base_ci'])} | "
        f"{percent(m['new'])} ± {percent_points(m['new_se'])} {_ci(*m['new_ci'])} | "
        f"{change_points(m['delta'])} {_ci(*m['delta_ci'])} | {m['mcnemar']['pvalue']:.3f} | {m['n']} |"
    )
    return "\n".join(lines)


def summary_table(comparisons: list[dict], base_name: str = "SmolVLA", cand_name: str = "RetoVLA") -> str:
    """The paper's Table II: one row per suite (its task characteristics, each policy's MSR, the change),
    and the execution horizon of each side; a note when the two sides ran at different horizons."""
    lines = [
        f"| Category | Task Characteristics | {base_name} (SR) | {cand_name} (SR) | Change (Δ) | McNemar p | "
        f"n_action_steps ({base_name} / {cand_name}) |",
        "|---|---|---|---|---|---|---|",
    ]
    for cmp in comparisons:
        m, suite = cmp["msr"], cmp["suite"]
        lines.append(
            f"| {SUITE_TITLES.get(suite, suite)} | {TASK_CHARACTERISTICS.get(suite, '')} | {percent(m['base'])} | "
            f"{percent(m['new'])} | {change_points(m['delta'])} {_ci(*m['delta_ci'])} | {m['mcnemar']['pvalue']:.3f} | "
            f"{_horizons(cmp)} |"
        )
    differ = [SUITE_TITLES.get(c["suite"], c["suite"]) for c in comparisons if len(set(c.get("horizons", ()))) > 1]
    if differ:
        note = f"The two sides ran at different execution horizons on {', '.join(differ)}: there the change mixes"
        lines += ["", note + " the horizon's effect with the registers'."]
    return "\n".join(lines)


def skill_breakdown(base: dict, cand: dict, skills: dict[str, tuple[str, ...]]) -> dict[str, dict]:
    """Category -> `compare_tasks` over its evaluated tasks (`skills`: task -> categories); empty ones left out."""
    evaluated = {k[1] for k in base if k in cand}
    breakdown = {}
    for category in CATEGORIES:
        tasks = [t for t, found in skills.items() if category in found and t in evaluated]
        if tasks:
            breakdown[category] = compare_tasks(base, cand, tasks)
    return breakdown


def skill_table(breakdown: dict[str, dict], base_name: str = "SmolVLA", cand_name: str = "RetoVLA") -> str:
    """The paper's Fig. 6 as a table: per category its tasks, each policy's mean success and the change."""
    lines = [
        "**Skill breakdown** (the paper's Fig. 6; categories by this project's rule, docs/libero.md, a task may "
        "be in several; SR and change: mean over the category's tasks; [95% paired Newcombe interval] and exact "
        "McNemar p over its episodes)",
        "",
        f"| Skill | Tasks | {base_name} (SR) | {cand_name} (SR) | Change (Δ) | McNemar p | Episodes |",
        "|---|---|---|---|---|---|---|",
    ]
    for category, cmp in breakdown.items():
        m = cmp["msr"]
        lines.append(
            f"| {category} | {m['tasks']} | {percent(m['base'])} | {percent(m['new'])} | {change_points(m['delta'])} "
            f"{_ci(*m['delta_ci'])} | {m['mcnemar']['pvalue']:.3f} | {m['n']} |"
        )
    return "\n".join(lines)


def plot_skills(breakdown: dict[str, dict], path: Path, cand_name: str = "RetoVLA") -> None:
    """Fig. 6's plot: the change in success per category with its paired 95% interval."""
    import matplotlib  # matplotlib: loaded when a plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(breakdown)
    deltas = [100 * breakdown[c]["msr"]["delta"] for c in names]
    low = [d - 100 * breakdown[c]["msr"]["delta_ci"][0] for d, c in zip(deltas, names, strict=True)]
    high = [100 * breakdown[c]["msr"]["delta_ci"][1] - d for d, c in zip(deltas, names, strict=True)]
    fig, ax = plt.subplots(figsize=(7, 0.6 * len(names) + 1.6))
    y = range(len(names))
    ax.barh(y, deltas, color=["tab:green" if d >= 0 else "tab:red" for d in deltas], xerr=[low, high], capsize=4)
    ax.set_yticks(y, [f"{c} ({breakdown[c]['msr']['tasks']} tasks)" for c in names], fontsize=8)
    ax.invert_yaxis()
    ax.axvline(0, color="black", lw=0.8)
    ax.set_xlabel(f"change in success, {cand_name} - SmolVLA (%p)")
    ax.set_title("Change in success per skill category (95% paired intervals)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def tables_markdown(
    baseline: list[dict],
    candidate: list[dict],
    base_name: str = "SmolVLA",
    cand_name: str = "RetoVLA",
    skills: dict[str, tuple[str, ...]] | None = None,
    plot: Path | None = None,
) -> str:
    """All tables for the suites both sides evaluated: Table II, one appendix table per suite, then the skill
    breakdown (`skills`: task -> categories, default `skills.benchmark_skills()`; its plot drawn at `plot`)."""
    base, cand = outcomes(baseline), outcomes(candidate)
    present = {_suite_of(k[1]) for k in base} & {_suite_of(k[1]) for k in cand}
    suites = [s for s in SUITE_TITLES if s in present] + sorted(present - set(SUITE_TITLES))
    if not suites:
        raise ValueError("the baseline and candidate evaluations share no suite.")
    comparisons = [
        compare_suite(base, cand, s) | {"horizons": (horizon(baseline, s), horizon(candidate, s))} for s in suites
    ]
    parts = [summary_table(comparisons, base_name, cand_name)]
    parts += [suite_table(c, base_name, cand_name) for c in comparisons]
    parts += _skill_parts(base, cand, skills, plot, base_name, cand_name)
    return "\n\n".join(parts) + "\n"


def _skill_parts(base, cand, skills, plot: Path | None, base_name: str, cand_name: str) -> list[str]:
    breakdown = skill_breakdown(base, cand, benchmark_skills() if skills is None else skills)
    if not breakdown:
        return []
    parts = [skill_table(breakdown, base_name, cand_name)]
    if plot is not None:
        plot_skills(breakdown, Path(plot), cand_name)
        parts.append(f"![change in success per skill category]({Path(plot).name})")
    return parts
