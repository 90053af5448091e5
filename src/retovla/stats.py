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


def paired_difference_interval(first: list[bool], second: list[bool], confidence: float = 0.95) -> tuple[float, float]:
    """Interval for p_second - p_first on paired outcomes (Newcombe 1998, method 10).

    Square-and-add of the two Wilson intervals with the correlation phi of the 2x2 table of pairs, so
    pairing by episode (same init state) narrows the interval when the policies agree. (-1, 1) when empty.
    """
    if len(first) != len(second):
        raise ValueError(f"paired outcomes need equal lengths; got {len(first)} and {len(second)}.")
    n = len(first)
    if n == 0:
        return -1.0, 1.0
    a = sum(x and y for x, y in zip(first, second, strict=True))
    only_first = sum(x and not y for x, y in zip(first, second, strict=True))
    only_second = sum(y and not x for x, y in zip(first, second, strict=True))
    d = n - a - only_first - only_second
    s1, s2 = a + only_first, a + only_second
    p1, p2 = s1 / n, s2 / n
    l1, u1 = wilson_interval(s1, n, confidence)
    l2, u2 = wilson_interval(s2, n, confidence)
    denominator = (s1 * (n - s1) * s2 * (n - s2)) ** 0.5
    phi = 0.0 if denominator == 0 else (a * d - only_first * only_second) / denominator
    delta = p2 - p1
    low = delta - ((p2 - l2) ** 2 - 2 * phi * (p2 - l2) * (u1 - p1) + (u1 - p1) ** 2) ** 0.5
    high = delta + ((u2 - p2) ** 2 - 2 * phi * (u2 - p2) * (p1 - l1) + (p1 - l1) ** 2) ** 0.5
    return max(-1.0, low), min(1.0, high)
