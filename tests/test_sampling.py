"""The samplers: seeded draws, their distributions, per-parameter spreads, refusals."""

from __future__ import annotations

import numpy as np
import pytest

from snmpc import DataSampler, GaussianSampler, UniformSampler
from snmpc._sampling import FunctionSampler, as_sampler

NOMINAL = np.array([0.5, 2.0, 40.0])


def _rng(seed=0):
    return np.random.default_rng(seed)


def test_gaussian_is_seeded_multiplicative_and_positive():
    g = GaussianSampler(NOMINAL, sigma=0.2)
    a, b = g.sample(_rng(3), 4000), g.sample(_rng(3), 4000)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, g.sample(_rng(4), 4000))
    factor = a / NOMINAL
    np.testing.assert_allclose(factor.mean(axis=0), 1.0, atol=0.02)
    np.testing.assert_allclose(factor.std(axis=0), 0.2, rtol=0.05)
    wide = GaussianSampler(NOMINAL, sigma=1.0)  # a third of the factors fall below 0.01
    assert np.all(wide.sample(_rng(1), 3000) / NOMINAL > 0.01)
    signed = GaussianSampler(NOMINAL, sigma=1.0, positive=False)
    assert np.any(signed.sample(_rng(1), 3000) < 0)


def test_gaussian_and_uniform_take_a_spread_per_parameter():
    g = GaussianSampler(NOMINAL, sigma=[0.0, 0.1, 0.5])
    factor = g.sample(_rng(0), 5000) / NOMINAL
    np.testing.assert_array_equal(factor[:, 0], 1.0)
    np.testing.assert_allclose(factor[:, 1:].std(axis=0), [0.1, 0.5], rtol=0.1)
    u = UniformSampler.relative(NOMINAL, [0.1, 0.0, 0.5])
    np.testing.assert_allclose(u.lower, NOMINAL * [0.9, 1.0, 0.5])
    np.testing.assert_allclose(u.upper, NOMINAL * [1.1, 1.0, 1.5])
    W = u.sample(_rng(2), 1000)
    assert np.all(W >= u.lower) and np.all(W <= u.upper)
    # the same draws as a scalar spread when every entry is equal
    np.testing.assert_array_equal(
        UniformSampler.relative(NOMINAL, [0.2] * 3).sample(_rng(5), 7),
        UniformSampler.relative(NOMINAL, 0.2).sample(_rng(5), 7),
    )


@pytest.mark.parametrize(
    ("build", "exc", "match"),
    [
        (lambda: GaussianSampler(NOMINAL, sigma=-0.1), ValueError, "sigma must be >= 0"),
        (
            lambda: GaussianSampler(NOMINAL, sigma=[0.1, 0.2]),
            ValueError,
            "sigma must have length 3",
        ),
        (lambda: GaussianSampler(NOMINAL, sigma=[0.1, -1, 0.2]), ValueError, "sigma must be >= 0"),
        (lambda: UniformSampler.relative(NOMINAL, 1.0), ValueError, "half_width must be < 1"),
        (lambda: UniformSampler.relative(NOMINAL, [0.1, 1.2, 0]), ValueError, "half_width"),
        (lambda: UniformSampler([1.0, 0.0], [0.5, 1.0]), ValueError, r"lower\[0\]=1.0 is above"),
        (lambda: DataSampler(np.ones(3)), ValueError, "non-empty"),
        (lambda: DataSampler([[1.0, np.nan]]), ValueError, "row 0 is not finite"),
        (lambda: FunctionSampler(3, 2), TypeError, "fn must be callable"),
    ],
)
def test_bad_samplers_are_refused(build, exc, match):
    with pytest.raises(exc, match=match):
        build()


def test_data_sampler_draws_rows_of_the_data():
    data = np.arange(12.0).reshape(4, 3)
    W = DataSampler(data).sample(_rng(0), 50)
    assert W.shape == (50, 3)
    assert all(any(np.array_equal(w, row) for row in data) for w in W)


def test_as_sampler_wraps_functions_and_checks_a_trial_draw():
    def box(rng, n):
        return NOMINAL * rng.uniform(0.9, 1.1, size=(n, 3))

    s = as_sampler(box, 3, "plants")
    np.testing.assert_array_equal(s.sample(_rng(1), 2), box(_rng(1), 2))
    with pytest.raises(
        ValueError, match=r"plants: box\(rng, 2\) returned shape \(2, 3\), expected"
    ):
        as_sampler(box, 4, "plants")
    with pytest.raises(ValueError, match="plants draws 3 parameters, the problem has 2"):
        as_sampler(GaussianSampler(NOMINAL), 2, "plants")
    with pytest.raises(ValueError, match="not finite"):
        as_sampler(lambda rng, n: np.full((n, 3), np.inf), 3, "sampler")
    with pytest.raises(TypeError, match="sampler must be a sampler"):
        as_sampler([1.0, 2.0], 2, "sampler")
    with pytest.raises(TypeError, match="rng must be a numpy.random.Generator"):
        GaussianSampler(NOMINAL).sample(0, 2)


def test_a_checked_sampler_keeps_the_samplers_repr_attributes_and_draws():
    import pickle

    inner = GaussianSampler(NOMINAL, sigma=0.1)
    s = as_sampler(inner, 3, "sampler", positive=True)
    assert repr(s) == repr(inner) and s.sigma == 0.1  # a study's description is unchanged
    np.testing.assert_array_equal(s.sample(_rng(4), 5), inner.sample(_rng(4), 5))
    again = pickle.loads(pickle.dumps(s))  # to worker processes
    np.testing.assert_array_equal(again.sample(_rng(4), 5), inner.sample(_rng(4), 5))
    assert as_sampler(s, 3, "sampler").inner is inner  # not wrapped twice, still positive
    with pytest.raises(ValueError, match=r"sampler: GaussianSampler.sample\(rng, 2\) drew"):
        as_sampler(GaussianSampler(-NOMINAL, sigma=0.1), 3, "sampler", positive=True)
