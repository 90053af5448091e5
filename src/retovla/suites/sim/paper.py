"""The paper's simulation results (Table III, `tab:sim_success_rates`), beside a run's own.

Source: ../shared/paper/RetoVLA.tex, Table III ("Success rates on Simulation Environment manipulation
tasks"): per-task success of SmolVLA and RetoVLA (K = 2) after 100k steps at batch 64 on the authors'
unreleased Unity/MuJoCo replica of their real setup; MSR 62.8% ± 11.56 -> 74.8% ± 8.8 (+12.0%p), the ±
being the standard error over the 5 tasks. The paper gives neither episode counts nor intervals.
"""

from __future__ import annotations

from ...compare import compare, outcomes
from ...stats import SE_LABEL, change_points, mean_and_standard_error, percent, percent_points
from .tasks import get_task

#: task -> (SmolVLA, RetoVLA) success rate, Table III
PAPER_TABLE_III: dict[str, tuple[float, float]] = {
    "pick_place": (0.88, 0.96),
    "stack_by_size": (0.86, 0.88),
    "jenga": (0.66, 0.82),
    "domino_line": (0.28, 0.52),
    "mirror": (0.46, 0.56),
}


#: where the table's paper Δ (computed from the rates) differs from what Table III prints
MISPRINT = (
    " The paper Δ column is computed from the rates: Table III prints +6.0%p for Pick and Place, whose rates "
    "(88% -> 96%) give +8.0%p (a misprint in the paper)."
)


def paper_msr(tasks: list[str]) -> tuple[float, float, float, float]:
    """(SmolVLA mean, its SE, RetoVLA mean, its SE) of Table III over `tasks` (all five: 62.8, 11.56, 74.8, 8.8)."""
    base = mean_and_standard_error([PAPER_TABLE_III[t][0] for t in tasks])
    new = mean_and_standard_error([PAPER_TABLE_III[t][1] for t in tasks])
    return base[0], base[1], new[0], new[1]


def paper_beside_ours(baseline: list[dict], candidate: list[dict]) -> list[str]:
    """Markdown lines: per task, Table III's two rates and change, then this run's with the paired interval."""
    base, cand = outcomes(baseline), outcomes(candidate)
    tasks = [t for t in PAPER_TABLE_III if any(k[1] == t for k in base if k in cand)]
    if not tasks:
        return []
    cmp = compare(base, cand, tasks)
    lines = [
        "### Beside the paper's Table III",
        "",
        "The paper's rates are for its own (unreleased) simulation after 100k steps at batch 64; ours are this "
        "run's, on this suite's reconstruction of the tasks (docs/sim.md), at this run's budget."
        + (MISPRINT if "pick_place" in tasks else ""),
        "",
        "| Task | paper SmolVLA | paper RetoVLA | paper Δ | this run SmolVLA | this run RetoVLA "
        "| this run Δ [95% paired CI] |",
        "|---|---|---|---|---|---|---|",
    ]
    for t in tasks:
        (pb, pn), r = PAPER_TABLE_III[t], cmp["rows"][t]
        low, high = r["delta_ci"]
        lines.append(
            f"| {get_task(t).title} | {percent(pb)} | {percent(pn)} | {change_points(pn - pb)} | "
            f"{percent(r['base_rate'])} | {percent(r['new_rate'])} | "
            f"{change_points(r['delta'])} [{100 * low:+.0f}, {100 * high:+.0f}] |"
        )
    pb, pb_se, pn, pn_se = paper_msr(tasks)
    m = cmp["msr"]
    lines.append(
        f"| **MSR** ± {SE_LABEL} | {percent(pb)} ± {percent_points(pb_se)} | {percent(pn)} ± {percent_points(pn_se)} | "
        f"{change_points(pn - pb)} | {percent(m['base'])} ± {percent_points(m['base_se'])} | "
        f"{percent(m['new'])} ± {percent_points(m['new_se'])} | {change_points(m['delta'])} |"
    )
    return [*lines, ""]
