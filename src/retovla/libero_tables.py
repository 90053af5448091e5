"""The paper's LIBERO tables from two evaluation files: per-task success, MSR and the change in %p.

Input: the JSON written by `retovla libero evaluate` (records of suite, task_id, init_state, success)
for a baseline (SmolVLA) and a candidate (RetoVLA), evaluated on the same init states. Episodes are
paired by (suite, task, init state), so the tables give, besides each rate's 95% Wilson interval,
the paired change with Newcombe's interval and the exact McNemar p-value; MSR is the mean over tasks,
shown with the standard deviation over tasks as in the paper, and pooled over all paired episodes
for its interval and test.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .stats import mcnemar_exact, paired_difference_interval, wilson_interval

SUITE_TITLES = {
    "libero_spatial": "LIBERO-Spatial",
    "libero_object": "LIBERO-Object",
    "libero_goal": "LIBERO-Goal",
    "libero_10": "LIBERO-10 (Long)",
}


def load_results(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such evaluation file; write one with `retovla libero evaluate`.")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err}); rerun `retovla libero evaluate`.") from None
    if not isinstance(data, dict) or "episodes" not in data:
        raise ValueError(f"{path} has no 'episodes' records; it is not a `retovla libero evaluate` result.")
    return data


def _outcomes(results: list[dict]) -> dict[tuple[str, int, int, int], bool]:
    """(suite, task id, init state, training seed) -> success; files of several training seeds pair per seed."""
    out = {}
    for data in results:
        seed = int(data.get("training_seed", 0))
        for r in data["episodes"]:
            out[(r["suite"], int(r["task_id"]), int(r["init_state"]), seed)] = bool(r["success"])
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.1f}%"


def _ci(low: float, high: float) -> str:
    return f"[{100 * low:.0f}, {100 * high:.0f}]"


def _delta(x: float) -> str:
    return f"{100 * x:+.1f}%p"


def compare_suite(base: dict[tuple, bool], cand: dict[tuple, bool], suite: str) -> dict:
    """Per-task and MSR comparison of one suite on the episodes both policies ran."""
    keys = sorted(k for k in base if k[0] == suite and k in cand)
    if not keys:
        raise ValueError(f"the two evaluations share no {suite} episode (same suite, task and init state).")
    tasks = {}
    for task_id in sorted({k[1] for k in keys}):
        ks = [k for k in keys if k[1] == task_id]
        a, b = [base[k] for k in ks], [cand[k] for k in ks]
        tasks[task_id] = {
            "episodes": len(ks),
            "base": sum(a) / len(a),
            "base_ci": wilson_interval(sum(a), len(a)),
            "cand": sum(b) / len(b),
            "cand_ci": wilson_interval(sum(b), len(b)),
            "delta": (sum(b) - sum(a)) / len(a),
            "delta_ci": paired_difference_interval(a, b),
            "mcnemar": mcnemar_exact(a, b),
        }
    a, b = [base[k] for k in keys], [cand[k] for k in keys]
    base_rates = [t["base"] for t in tasks.values()]
    cand_rates = [t["cand"] for t in tasks.values()]
    msr = {
        "episodes": len(keys),
        "base": float(np.mean(base_rates)),
        "base_std": float(np.std(base_rates)),
        "base_ci": wilson_interval(sum(a), len(a)),
        "cand": float(np.mean(cand_rates)),
        "cand_std": float(np.std(cand_rates)),
        "cand_ci": wilson_interval(sum(b), len(b)),
        "delta": float(np.mean(cand_rates) - np.mean(base_rates)),
        "delta_ci": paired_difference_interval(a, b),
        "mcnemar": mcnemar_exact(a, b),
    }
    return {"suite": suite, "tasks": tasks, "msr": msr}


def suite_table(cmp: dict, base_name: str = "SmolVLA", cand_name: str = "RetoVLA") -> str:
    """Markdown in the layout of the paper's appendix tables (Index, SR, SR, Change), with intervals."""
    title = SUITE_TITLES.get(cmp["suite"], cmp["suite"])
    lines = [
        f"**{title}** (95% Wilson intervals; change: paired Newcombe interval and exact McNemar p)",
        "",
        f"| Index | {base_name} (SR) | {cand_name} (SR) | Change (Δ) | McNemar p | Episodes |",
        "|---|---|---|---|---|---|",
    ]
    for task_id, t in cmp["tasks"].items():
        lines.append(
            f"| {task_id} | {_pct(t['base'])} {_ci(*t['base_ci'])} | {_pct(t['cand'])} {_ci(*t['cand_ci'])} | "
            f"{_delta(t['delta'])} {_ci(*t['delta_ci'])} | {t['mcnemar']['pvalue']:.3f} | {t['episodes']} |"
        )
    m = cmp["msr"]
    lines.append(
        f"| **MSR** | {_pct(m['base'])} ± {100 * m['base_std']:.1f} {_ci(*m['base_ci'])} | "
        f"{_pct(m['cand'])} ± {100 * m['cand_std']:.1f} {_ci(*m['cand_ci'])} | "
        f"{_delta(m['delta'])} {_ci(*m['delta_ci'])} | {m['mcnemar']['pvalue']:.3f} | {m['episodes']} |"
    )
    return "\n".join(lines)


def summary_table(comparisons: list[dict], base_name: str = "SmolVLA", cand_name: str = "RetoVLA") -> str:
    """The paper's overall table: one row per suite (MSR of each policy and the change)."""
    lines = [f"| Category | {base_name} (SR) | {cand_name} (SR) | Change (Δ) | McNemar p |", "|---|---|---|---|---|"]
    for cmp in comparisons:
        m = cmp["msr"]
        lines.append(
            f"| {SUITE_TITLES.get(cmp['suite'], cmp['suite'])} | {_pct(m['base'])} | {_pct(m['cand'])} | "
            f"{_delta(m['delta'])} {_ci(*m['delta_ci'])} | {m['mcnemar']['pvalue']:.3f} |"
        )
    return "\n".join(lines)


def tables_markdown(
    baseline: list[dict], candidate: list[dict], base_name: str = "SmolVLA", cand_name: str = "RetoVLA"
) -> str:
    """All tables for the suites both sides evaluated: the summary first, then one table per suite."""
    base, cand = _outcomes(baseline), _outcomes(candidate)
    suites = [s for s in SUITE_TITLES if any(k[0] == s for k in base) and any(k[0] == s for k in cand)]
    suites += sorted({k[0] for k in base} & {k[0] for k in cand} - set(suites))
    if not suites:
        raise ValueError("the baseline and candidate evaluations share no suite.")
    comparisons = [compare_suite(base, cand, s) for s in suites]
    parts = [summary_table(comparisons, base_name, cand_name)]
    parts += [suite_table(c, base_name, cand_name) for c in comparisons]
    return "\n\n".join(parts) + "\n"
