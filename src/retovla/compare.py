"""The one paired comparison of two policies, used by every report and every suite's tables.

Episodes pair by (training seed, task, start): both policies ran the same task from the same env seed
or init state, with policies trained from the same training seed. Per task and over all paired
episodes: each policy's success rate with its 95% Wilson interval, the paired change with Newcombe's
interval (method 10) and the exact McNemar p-value; MSR = the mean over tasks of the per-task rates.
"""

from __future__ import annotations

import numpy as np

from .stats import mcnemar_exact, paired_difference_interval, wilson_interval

Key = tuple[int, str, int]


def outcomes(results: list[dict]) -> dict[Key, bool]:
    """(training seed, task, start) -> success, from evaluation results (suite records, optional `training_seed`)."""
    out = {}
    for data in results:
        seed = int(data.get("training_seed", 0))
        for ep in data["episodes"]:
            out[(seed, ep["task"], int(ep["start"]))] = bool(ep["success"])
    return out


def paired_row(base: list[bool], new: list[bool]) -> dict:
    """Rates, Wilson intervals, the paired change (Newcombe) and McNemar of paired outcomes."""
    n = len(base)
    row = {"n": n, "base": sum(base), "new": sum(new)}
    row["base_rate"], row["new_rate"] = row["base"] / max(1, n), row["new"] / max(1, n)
    row["base_ci"], row["new_ci"] = wilson_interval(row["base"], n), wilson_interval(row["new"], n)
    row["delta"] = row["new_rate"] - row["base_rate"]
    row["delta_ci"] = paired_difference_interval(base, new)
    row["mcnemar"] = mcnemar_exact(base, new)
    return row


def compare(base: dict[Key, bool], new: dict[Key, bool], tasks: list[str]) -> dict:
    """{"rows": {task: row, ..., "overall": row}, "msr": {...}} on the episodes both sides ran."""
    rows = {}
    for task in [*tasks, None]:
        keys = sorted(k for k in base if k in new and (task is None or k[1] == task))
        rows[task or "overall"] = paired_row([base[k] for k in keys], [new[k] for k in keys])
    base_rates = [rows[t]["base_rate"] for t in tasks]
    new_rates = [rows[t]["new_rate"] for t in tasks]
    msr = {
        "base": float(np.mean(base_rates)),
        "new": float(np.mean(new_rates)),
        "base_std": float(np.std(base_rates)),
        "new_std": float(np.std(new_rates)),
        "delta": float(np.mean(new_rates) - np.mean(base_rates)),
    }
    return {"rows": rows, "msr": msr}
