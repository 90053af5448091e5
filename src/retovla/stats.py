"""Statistics for success rates (scipy.stats)."""

from __future__ import annotations

from scipy import stats
from scipy.optimize import brentq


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


#: What every report calls the MSR ± (mean over tasks): `f"{mean} ± {se} ({SE_LABEL})"`.
SE_LABEL = "SE over tasks, as the paper's Tables III-IV"


def mean_and_standard_error(rates: list[float]) -> tuple[float, float]:
    """Mean of per-task success rates and its standard error over tasks: sample SD (ddof 1) / sqrt(n).

    This is the paper's MSR ±: Table III (simulation, 5 tasks) gives SmolVLA 62.8% ± 11.56 = 25.87 / sqrt(5),
    Table IV (real world, 7 tasks) 50.28% ± 11.06 = 29.27 / sqrt(7). The SE is nan with fewer than 2 tasks.
    """
    n = len(rates)
    if n == 0:
        return float("nan"), float("nan")
    mean = sum(rates) / n
    if n < 2:
        return mean, float("nan")
    variance = sum((x - mean) ** 2 for x in rates) / (n - 1)
    return mean, (variance / n) ** 0.5


def percent_points(x: float | None) -> str:
    """100 x with one decimal, 'n/a' for None or nan (a standard error over fewer than 2 tasks)."""
    return "n/a" if x is None or x != x else f"{100 * x:.1f}"


def percent(x: float) -> str:
    """A rate as the tables print it: 0.125 -> '12.5%'."""
    return f"{100 * x:.1f}%"


def change_points(x: float) -> str:
    """A change of rates in percentage points, signed: 0.125 -> '+12.5%p'."""
    return f"{100 * x:+.1f}%p"


def mcnemar_minimum_detectable_difference(n: int, discordant: float, alpha: float = 0.05, power: float = 0.8) -> float:
    """Smallest paired difference |p_second - p_first| that n paired episodes detect with the given power.

    Connor (1987)'s normal approximation for McNemar's test of paired proportions: with psi the share of
    discordant pairs and delta the difference, n = (z_{1-alpha/2} sqrt(psi) + z_power sqrt(psi - delta^2))^2
    / delta^2; solved here for delta at the given n. psi is the observed discordant share (`discordant`,
    in [0, 1]). A difference delta needs at least a delta share of discordant pairs, so psi is taken as
    max(psi, delta): with no or few discordant pairs observed this is the case where every disagreement
    favours one policy, the smallest delta any data of this n could reveal (a lower bound, not a guess).
    The exact test that the reports use is a little more conservative than this approximation. nan when no
    difference up to 1 is detectable (n < 4 at the defaults).
    """
    if n <= 0:
        return float("nan")
    z_alpha, z_power = stats.norm.ppf(1 - alpha / 2), stats.norm.ppf(power)

    def margin(delta: float) -> float:  # >= 0 where delta is detected with the power asked
        psi = max(discordant, delta)
        return n**0.5 * delta - z_alpha * psi**0.5 - z_power * max(0.0, psi - delta**2) ** 0.5

    if margin(1.0) < 0:
        return float("nan")
    return float(brentq(margin, 1e-12, 1.0, xtol=1e-10))


def mcnemar_sample_size(delta: float, discordant: float, alpha: float = 0.05, power: float = 0.8) -> int:
    """Paired episodes needed to detect a difference delta with the given power (Connor 1987), psi as above."""
    z_alpha, z_power = stats.norm.ppf(1 - alpha / 2), stats.norm.ppf(power)
    psi = max(discordant, abs(delta))
    n = (z_alpha * psi**0.5 + z_power * max(0.0, psi - delta**2) ** 0.5) ** 2 / delta**2
    return int(-(-n // 1))
