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
