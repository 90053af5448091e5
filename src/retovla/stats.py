"""Statistics for success rates (scipy.stats)."""

from __future__ import annotations

from scipy import stats


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial success rate; (0, 1) when there are no trials."""
    if trials == 0:
        return 0.0, 1.0
    ci = stats.binomtest(successes, trials).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def mcnemar_exact(first: list[bool], second: list[bool]) -> dict:
    """Exact McNemar test of two policies on the same episodes (paired by seed).

    Returns the discordant counts (`only_first`, `only_second`) and the two-sided p-value of the
    binomial test of `only_second` among the discordant pairs at 0.5 (1.0 when there are none).
    """
    if len(first) != len(second):
        raise ValueError(f"paired outcomes need equal lengths; got {len(first)} and {len(second)}.")
    only_first = sum(a and not b for a, b in zip(first, second, strict=True))
    only_second = sum(b and not a for a, b in zip(first, second, strict=True))
    n = only_first + only_second
    p = 1.0 if n == 0 else float(stats.binomtest(only_second, n, 0.5).pvalue)
    return {"only_first": only_first, "only_second": only_second, "pvalue": p}
