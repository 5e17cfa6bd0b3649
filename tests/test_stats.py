"""Intervals and paired tests of the summaries, against closed forms and simulations."""

from __future__ import annotations

import numpy as np
import pytest

from snmpc.experiment._stats import (
    mcnemar,
    median_interval,
    rate_interval,
    wilcoxon,
)


@pytest.mark.parametrize("n", [1, 10, 29, 100])
def test_clopper_pearson_at_the_ends_has_its_closed_form(n):
    lo, hi = rate_interval(0, n)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / n), rel=1e-9)
    lo, hi = rate_interval(n, n)
    assert hi == 1.0 and lo == pytest.approx(0.025 ** (1 / n), rel=1e-9)
    assert rate_interval(0, 0) is None


def test_rate_intervals_cover_the_rate():
    rng = np.random.default_rng(0)
    p, n, hits = 0.3, 60, 0
    for _ in range(400):
        lo, hi = rate_interval(int(rng.binomial(n, p)), n)
        hits += lo <= p <= hi
    assert 0.93 <= hits / 400 <= 1.0  # exact intervals are conservative


def test_median_intervals_are_reproducible_and_cover_the_median():
    rng = np.random.default_rng(1)
    x = rng.normal(size=51)
    a, b = median_interval(x), median_interval(x)
    assert a == b and a[0] <= np.median(x) <= a[1]
    hits = sum((ci := median_interval(rng.normal(size=50)))[0] <= 0.0 <= ci[1] for _ in range(200))
    assert 0.88 <= hits / 200 <= 1.0
    assert median_interval(np.array([np.nan, 1.0])) is None


def test_mcnemar_counts_the_disagreements():
    a = np.array([1, 1, 1, 1, 1, 0, 0, 1, 0, 0], dtype=bool)
    b = np.array([0, 0, 0, 0, 0, 0, 0, 1, 1, 0], dtype=bool)
    out = mcnemar(a, b)
    assert (out["a_only"], out["b_only"]) == (5, 1)
    assert out["p"] == pytest.approx(2 * (1 + 6) / 2**6, rel=1e-12)  # two-sided, 1 of 6
    assert mcnemar(a, a) == {"a_only": 0, "b_only": 0, "p": 1.0}


def test_wilcoxon_sees_a_shift_and_not_noise():
    rng = np.random.default_rng(2)
    x = rng.normal(size=80)
    assert wilcoxon(x + 0.5, x)["p"] < 1e-6 and wilcoxon(x + 0.5, x)["median_difference"] == (
        pytest.approx(0.5)
    )
    assert wilcoxon(x, x)["p"] == 1.0
    y = x + rng.normal(scale=1.0, size=80)
    assert wilcoxon(y, x)["p"] > 0.001
    assert wilcoxon(np.array([np.nan]), np.array([1.0]))["n"] == 0


def test_a_pooled_rate_resamples_runs_not_steps():
    from snmpc.experiment._stats import ratio_interval

    # one run of ten violates on all its 100 steps: the rate is 0.1, but from one plant
    lo, hi = ratio_interval([100] + [0] * 9, [100] * 10)
    assert lo == 0.0 and hi >= 0.3  # a steps-as-trials interval would be [0.08, 0.12]
    assert ratio_interval([5, 5, 5], [10, 10, 10]) == [0.5, 0.5]
    assert ratio_interval([1], [10]) is None and ratio_interval([0, 0], [0, 0]) is None
