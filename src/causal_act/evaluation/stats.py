"""Success rates with honest intervals."""

from __future__ import annotations

import math

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion (well behaved at 0 and 1, unlike the normal one)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def rate_with_interval(successes: int, n: int) -> dict:
    lo, hi = wilson_interval(successes, n)
    return {"rate": successes / n if n else float("nan"), "successes": successes, "n": n,
            "wilson95": [round(lo, 4), round(hi, 4)]}


# Two-sided 95% Student-t quantiles t_{0.975, df} for df = 1..30 (beyond: the normal quantile).
T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
        2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
        2.045, 2.042)


def t_interval(values: list[float], bounds: tuple[float, float] = (0.0, 1.0)) -> list[float] | None:
    """95% t-interval of the mean of ``values`` clipped to ``bounds`` (rates: [0, 1]; differences: [-1, 1]);
    None for fewer than two values."""
    n = len(values)
    if n < 2:
        return None
    mean = sum(values) / n
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    q = T975[n - 2] if n - 1 <= len(T975) else Z95
    half = q * sd / math.sqrt(n)
    return [round(max(bounds[0], mean - half), 4), round(min(bounds[1], mean + half), 4)]


def newcombe_difference(k1: int, n1: int, k2: int, n2: int) -> tuple[float, float]:
    """95% interval of p1 - p2 for two independent proportions: Newcombe's hybrid score method (his no. 10),
    built from the two Wilson intervals, so it too behaves at rates near 0 and 1."""
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1)
    l2, u2 = wilson_interval(k2, n2)
    d = p1 - p2
    return (d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2), d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2))
