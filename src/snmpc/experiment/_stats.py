"""Intervals and paired tests of campaign summaries.

* a rate ``k / n`` gets its exact (Clopper-Pearson) 95 % interval;
* a median gets a bootstrap percentile interval: 1000 resamples from a generator of fixed
  seed, so that the same runs give the same interval;
* two controllers are compared on the same (paired) runs: McNemar's exact test on a
  yes/no figure (the binomial test on the runs where they disagree) and Wilcoxon's
  signed-rank test on a continuous one.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["rate_interval", "median_interval", "ratio_interval", "mcnemar", "wilcoxon", "LEVEL"]

#: Confidence level of every interval.
LEVEL = 0.95
BOOTSTRAP_RESAMPLES = 1000
_BOOTSTRAP_SEED = 20240601


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(float(v)) else None


def rate_interval(k: int, n: int, level: float = LEVEL) -> list[float] | None:
    """The exact (Clopper-Pearson) interval of a rate ``k / n``; ``None`` for ``n = 0``."""
    if n <= 0:
        return None
    from scipy.stats import binomtest

    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=level, method="exact")
    return [float(ci.low), float(ci.high)]


def median_interval(values: np.ndarray, level: float = LEVEL) -> list[float] | None:
    """A bootstrap percentile interval of the median of ``values`` (finite ones only)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size < 2:
        return None
    rng = np.random.default_rng(_BOOTSTRAP_SEED)
    batch = max(1, min(BOOTSTRAP_RESAMPLES, 10_000_000 // v.size))  # memory, not speed
    medians = np.empty(BOOTSTRAP_RESAMPLES)
    for start in range(0, BOOTSTRAP_RESAMPLES, batch):
        m = min(batch, BOOTSTRAP_RESAMPLES - start)
        idx = rng.integers(0, v.size, size=(m, v.size))
        medians[start : start + m] = np.median(v[idx], axis=1)
    alpha = (1.0 - level) / 2
    lo, hi = np.quantile(medians, [alpha, 1.0 - alpha])
    return [float(lo), float(hi)]


def ratio_interval(num: np.ndarray, den: np.ndarray, level: float = LEVEL) -> list[float] | None:
    """A bootstrap interval of ``sum(num) / sum(den)``, resampling whole runs.

    For a rate pooled over the steps (or updates) of many runs: the steps of one run
    share its plant and are not independent trials, so the runs are what is resampled.
    ``None`` with fewer than two runs or no denominator.
    """
    num, den = np.asarray(num, dtype=float), np.asarray(den, dtype=float)
    keep = np.isfinite(num) & np.isfinite(den)
    num, den = num[keep], den[keep]
    if num.size < 2 or den.sum() <= 0:
        return None
    rng = np.random.default_rng(_BOOTSTRAP_SEED)
    batch = max(1, min(BOOTSTRAP_RESAMPLES, 10_000_000 // num.size))
    ratios = np.empty(BOOTSTRAP_RESAMPLES)
    for start in range(0, BOOTSTRAP_RESAMPLES, batch):
        m = min(batch, BOOTSTRAP_RESAMPLES - start)
        idx = rng.integers(0, num.size, size=(m, num.size))
        d = den[idx].sum(axis=1)
        ratios[start : start + m] = np.where(d > 0, num[idx].sum(axis=1) / np.maximum(d, 1), 0)
    alpha = (1.0 - level) / 2
    lo, hi = np.quantile(ratios, [alpha, 1.0 - alpha])
    return [float(lo), float(hi)]


def mcnemar(a: np.ndarray, b: np.ndarray) -> dict[str, Any]:
    """McNemar's exact test of two yes/no figures on the same runs.

    Returns
    -------
    dict
        ``a_only`` and ``b_only`` (runs where only one says yes) and ``p`` (two-sided).
    """
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    n_a, n_b = int(np.sum(a & ~b)), int(np.sum(~a & b))
    if n_a + n_b == 0:
        return {"a_only": 0, "b_only": 0, "p": 1.0}
    from scipy.stats import binomtest

    return {"a_only": n_a, "b_only": n_b, "p": float(binomtest(n_a, n_a + n_b).pvalue)}


def wilcoxon(a: np.ndarray, b: np.ndarray) -> dict[str, Any]:
    """Wilcoxon's signed-rank test of two continuous figures on the same runs.

    Returns
    -------
    dict
        ``n`` (runs where both are finite), ``median_difference`` (of ``a - b``) and
        ``p`` (two-sided; 1 when every difference is zero).
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    ok = np.isfinite(a) & np.isfinite(b)
    d = a[ok] - b[ok]
    out: dict[str, Any] = {"n": int(ok.sum()), "median_difference": None, "p": None}
    if d.size == 0:
        return out
    out["median_difference"] = _finite(np.median(d))
    if not np.any(d != 0):
        out["p"] = 1.0
        return out
    from scipy.stats import wilcoxon as _wilcoxon

    out["p"] = _finite(_wilcoxon(d[d != 0]).pvalue) if np.sum(d != 0) >= 1 else 1.0
    return out
