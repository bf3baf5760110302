"""Small statistics used by the reproduction and the sweeps: t-intervals over seeds and Clopper-Pearson.

Seeds are independent replications (each seed draws its own plant and sensor noise), so a metric's
mean over seeds gets a Student-t interval. Controllers share the seeds (the same noise for all of
them), so comparisons use paired differences per seed, which removes the noise common to both.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Interval:
    """A point estimate with a two-sided confidence interval [lo, hi] at level `level` over `n` values."""

    mean: float | None
    lo: float | None
    hi: float | None
    n: int
    level: float = 0.95

    def to_dict(self) -> dict:
        return {"mean": self.mean, "lo": self.lo, "hi": self.hi, "n": self.n}


def mean_ci(values: Sequence[float], level: float = 0.95) -> Interval:
    """Mean and Student-t interval: mean +- t_{(1+level)/2, n-1} s / sqrt(n). None values are dropped.

    One value gives a degenerate interval [mean, mean]; no value gives all None.
    """
    from scipy import stats

    v = np.asarray([x for x in values if x is not None], dtype=float)
    n = len(v)
    if n == 0:
        return Interval(None, None, None, 0, level)
    m = float(np.mean(v))
    if n == 1:
        return Interval(m, m, m, 1, level)
    s = float(np.std(v, ddof=1))
    half = float(stats.t.ppf(0.5 + level / 2, n - 1)) * s / math.sqrt(n)
    return Interval(m, m - half, m + half, n, level)


def paired_diff_ci(a: Sequence[float | None], b: Sequence[float | None], level: float = 0.95) -> Interval:
    """Interval of mean(a_i - b_i) over the pairs where both are present (same seed i)."""
    if len(a) != len(b):
        raise ValueError(f"paired samples must have the same length, got {len(a)} and {len(b)}")
    d = [x - y for x, y in zip(a, b, strict=True) if x is not None and y is not None]
    return mean_ci(d, level)


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact binomial interval for k successes out of n trials:

        lo = Beta^{-1}(a/2; k, n-k+1),  hi = Beta^{-1}(1-a/2; k+1, n-k),  a = 1 - level,

    with lo = 0 when k = 0 and hi = 1 when k = n.
    """
    from scipy import stats

    if n <= 0:
        raise ValueError(f"n must be > 0, got {n}")
    if not 0 <= k <= n:
        raise ValueError(f"k must be in [0, n={n}], got {k}")
    a = 1.0 - level
    lo = 0.0 if k == 0 else float(stats.beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(stats.beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi
