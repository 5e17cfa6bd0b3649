"""The calibrated tightening, on the tanks (process control) and CSTR (chemistry) models.

At a state where the constraint binds, with representatives selected from a real
buffer, the chosen plan's violation probability is measured on a large independent
sample (another generator than the calibration's): it is at most ``eps_g``, a visibly
smaller tightening violates more than a certificate can accept, and the fixed factors
of the margin rules are compared with it. The search's accounting is checked on a
synthetic problem whose certified set is known.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import numpy as np
import pytest

from snmpc import Certificate
from snmpc._calibration import (
    Calibration,
    CalibrationRecord,
    TighteningSearch,
    calibration_rng,
    plan_spread,
)
from snmpc._certificate import certificate_rng, clopper_pearson_upper
from snmpc.clustering import FIFOBuffer, RandomSelector, SupervisedSelector
from snmpc.examples import cstr, tanks
from snmpc.nmpc import BatchSolver, DeterministicNMPC, StochasticNMPC

EPS = 0.1
LARGE = 2000  # the independent sample that measures a plan's violation probability
MODELS = {"tanks": tanks.experiment, "cstr": cstr.experiment}


@functools.cache
def _model(name: str):
    """Problem, belief, initial state (where the constraint binds) and a buffer of 40."""
    study = MODELS[name]()
    p, x0 = study.problem, np.asarray(study.x0, dtype=float)
    batch, _ = BatchSolver(p).solve(x0, study.sampler.sample(np.random.default_rng(1), 40))
    buffer = FIFOBuffer(4)
    buffer.push(batch)
    return p, study.sampler, x0, buffer.data()


@functools.cache
def _large(name: str) -> Certificate:
    p, sampler, _, _ = _model(name)
    return Certificate(p, sampler, n_samples=LARGE)


def _violation(name: str, u: np.ndarray) -> float:
    """The plan's violation probability, on the large sample (its own seed)."""
    _, _, x0, _ = _model(name)
    return _large(name).check(x0, u, np.random.default_rng(2024))["eps_hat"]


SELECTORS = {"supervised3": SupervisedSelector(3), "n_cl=1": SupervisedSelector(1)}
SELECTORS["random1"] = RandomSelector(1)  # no variances at all


@functools.cache
def _calibrated(name: str, selector: str):
    p, sampler, x0, data = _model(name)
    scenarios = SELECTORS[selector].select(data, np.random.default_rng(0))
    nmpc = StochasticNMPC(p, n_scenarios=scenarios.n, eps_g=EPS)
    cal = Calibration(p, sampler, eps=EPS)
    sol, record = cal.solve_scenarios(nmpc, x0, scenarios, calibration_rng(3))
    return nmpc, scenarios, cal, sol, record


def _certifiable_rate(cal: Calibration) -> float:
    """The largest share of violating rollouts a trial accepts."""
    n, conf = cal.n_rollouts, cal.search.confidence
    return max(k for k in range(n) if clopper_pearson_upper(k, n, conf) <= EPS) / n


CASES = [("tanks", "supervised3"), ("tanks", "n_cl=1"), ("tanks", "random1"), ("cstr", "n_cl=1")]


@pytest.mark.parametrize(("name", "selector"), CASES)
def test_the_calibrated_plan_violates_at_most_eps_on_a_large_independent_sample(name, selector):
    _, _, cal, sol, record = _calibrated(name, selector)
    assert record.certified and not record.fallback
    assert record.eps_upper <= EPS
    assert _violation(name, sol.u) <= EPS


@pytest.mark.parametrize(("name", "selector"), CASES)
def test_the_chosen_tightening_is_the_least_certified_one(name, selector):
    nmpc, scenarios, cal, sol, record = _calibrated(name, selector)
    p, _, x0, _ = _model(name)
    untightened = nmpc.solve(x0, scenarios, margins=np.zeros_like(sol.margins))
    # the state binds: without a tightening the plan violates more than eps
    assert _violation(name, untightened.u) > EPS
    assert record.kappa > 0
    # a visibly smaller tightening (two resolutions less) would not be certified: on the
    # large sample it violates more than any certified plan may
    S = cal.scale(cal.spread_, scenarios)
    np.testing.assert_allclose(sol.margins, record.kappa * S)
    lower = max(record.kappa - 2 * cal.search.tol, 0.0)
    smaller = nmpc.solve(x0, scenarios, margins=lower * S, guess=sol.guess)
    assert _violation(name, smaller.u) > _certifiable_rate(cal)


def test_the_fixed_factors_abstain_or_dare_where_the_calibration_takes_eps():
    """On the tanks at their start: the paper's factor 9 hardly ever violates and pays
    for it, Cantelli's factor 3 violates on more than eps of the plants."""
    nmpc, scenarios, _, sol, _ = _calibrated("tanks", "supervised3")
    p, _, x0, _ = _model("tanks")
    calibrated = float(scenarios.weights @ sol.cost)
    paper = StochasticNMPC(p, n_scenarios=scenarios.n, margin="paper").solve(x0, scenarios)
    bold = StochasticNMPC(p, n_scenarios=scenarios.n, margin="cantelli").solve(x0, scenarios)
    assert _violation("tanks", paper.u) < 0.25 * _violation("tanks", sol.u)
    assert float(scenarios.weights @ paper.cost) > calibrated
    assert _violation("tanks", bold.u) > EPS


def test_zero_variance_selectors_and_the_nominal_problem_get_a_tightening():
    nmpc, scenarios, cal, sol, record = _calibrated("tanks", "random1")
    assert not np.any(scenarios.var_g)  # the selector gives no variance: no margin rule
    assert np.all(nmpc.margins(scenarios) == 0)
    assert np.all(cal.spread_ > 0) and np.all(sol.margins > 0)
    assert record.max_margin == pytest.approx(float(sol.margins.max()))
    p, sampler, x0, _ = _model("tanks")
    nominal = DeterministicNMPC(p)
    assert _violation("tanks", nominal.solve(x0).u) > EPS
    cal = Calibration(p, sampler, eps=EPS)
    plan, rec = cal.solve_nominal(nominal, x0, calibration_rng(4))
    assert rec.certified and rec.kappa > 0 and rec.max_margin > 0
    assert _violation("tanks", plan.u) <= EPS


def test_the_solves_are_counted_and_the_next_update_starts_from_the_choice():
    p, sampler, x0, data = _model("tanks")
    scenarios = SupervisedSelector(3).select(data, np.random.default_rng(0))
    nmpc = StochasticNMPC(p, n_scenarios=3, eps_g=EPS)
    solves = []
    solve = nmpc.solve

    def counted(*args, **kwargs):
        solves.append(kwargs["margins"])
        return solve(*args, **kwargs)

    nmpc.solve = counted  # type: ignore[method-assign]
    cal = Calibration(p, sampler, eps=EPS)
    rng = calibration_rng(0)
    sol, first = cal.solve_scenarios(nmpc, x0, scenarios, rng)
    # the run's first update: the untightened pilot, then the trials
    assert len(solves) == first.trials + 1 == first.extra_solves + 1
    assert not np.any(solves[0])
    assert cal.kappa == first.kappa
    del solves[:]
    _, second = cal.solve_scenarios(nmpc, x0, scenarios, rng, guess=sol.guess)
    assert len(solves) == second.trials == second.extra_solves + 1
    # it starts where the first update ended, and a step of one resolution tells
    np.testing.assert_allclose(solves[0], first.kappa * cal.scale(cal.spread_, scenarios))
    assert second.trials <= 4
    assert abs(second.kappa - first.kappa) <= 4 * cal.search.tol
    cal.reset()
    assert cal.kappa is None and cal.spread_ is None


# -- the search on a synthetic problem: certified exactly when kappa >= 1.3 -------------------
THRESHOLD = 1.3


def _synthetic(delay: float = 0.0):
    calls: list[float] = []

    def solve_at(kappa, warm):
        calls.append(kappa)
        if warm is not None:  # the warm start is the trial of nearest kappa
            assert warm == min(calls[:-1], key=lambda k: abs(k - kappa))
        time.sleep(delay)
        return kappa

    def certify(kappa):
        return (0 if kappa >= THRESHOLD else 500), 500

    return calls, solve_at, certify


@pytest.mark.parametrize("start", [0.0, 1.0, 1.3, 5.0, 30.0])
def test_the_search_brackets_then_bisects_to_the_threshold(start):
    calls, solve_at, certify = _synthetic()
    search = TighteningSearch(eps=EPS, max_trials=20, tol=0.05)
    best, record = search.search(solve_at, certify, start)
    assert isinstance(record, CalibrationRecord)
    assert THRESHOLD <= best == record.kappa <= THRESHOLD + search.tol
    assert record.trials == len(calls) and record.extra_solves == len(calls) - 1
    assert record.certified and not record.budget_exhausted and not record.fallback
    assert record.eps_hat == 0.0
    assert record.eps_upper == pytest.approx(clopper_pearson_upper(0, 500, 1 - 0.05 / 20))


def test_a_search_that_runs_out_returns_the_least_certified_plan_and_says_so():
    calls, solve_at, certify = _synthetic()
    best, record = TighteningSearch(eps=EPS, max_trials=3, tol=0.01).search(solve_at, certify, 0.0)
    assert len(calls) == record.trials == 3  # 0, 0.5, 1.5
    assert best == 1.5 and record.certified and record.budget_exhausted
    assert not record.fallback


def test_a_search_with_no_certified_plan_returns_the_most_conservative_and_counts_it():
    calls, solve_at, certify = _synthetic()
    best, record = TighteningSearch(eps=EPS, max_trials=2).search(solve_at, certify, 0.0)
    assert best == max(calls) == record.kappa < THRESHOLD
    assert record.fallback and record.budget_exhausted and not record.certified
    assert record.eps_hat == 1.0 and record.eps_upper == 1.0
    # the largest kappa allowed is not certified: no budget ran out, but no plan either
    calls, solve_at, certify = _synthetic()
    best, record = TighteningSearch(eps=EPS, max_trials=20, kappa_max=1.0).search(
        solve_at, certify, 0.0
    )
    assert best == 1.0 and record.fallback and not record.budget_exhausted


def test_the_time_budget_stops_the_search():
    calls, solve_at, certify = _synthetic(delay=0.05)
    search = TighteningSearch(eps=EPS, max_trials=20, tol=1e-3, time_budget=0.12)
    _, record = search.search(solve_at, certify, 0.0)
    assert record.budget_exhausted and 1 <= record.trials == len(calls) <= 3


def test_the_trials_share_beta():
    # more trials, a stricter bound per trial: 4 violations in 100 certify 0.1 alone
    # (bound 0.089) but not shared by 8 trials
    search = TighteningSearch(eps=EPS, beta=0.05, max_trials=8)
    assert search.confidence == pytest.approx(1 - 0.05 / 8)
    _, one = TighteningSearch(eps=EPS, max_trials=1).search(lambda k, w: k, lambda c: (4, 100), 0.0)
    _, shared = search.search(lambda k, w: k, lambda c: (4, 100), 0.0)
    assert one.certified and not shared.certified


# -- settings, draws, scale ----------------------------------------------------------------
@pytest.mark.parametrize(
    ("setting", "match"),
    [
        ({"eps": 0.0}, "eps"),
        ({"eps": 1.5}, "eps"),
        ({"beta": 1.0}, "beta"),
        ({"max_trials": 0}, "max_trials"),
        ({"tol": -0.1}, "tol"),
        ({"step": 0.0}, "step"),
        ({"kappa_max": -1.0}, "kappa_max"),
        ({"time_budget": 0.0}, "time_budget"),
        ({"n_rollouts": 20}, "n_rollouts=20"),
        ({"kappa_init": -1.0}, "kappa_init"),
        ({"kappa_init": 100.0}, "kappa_init=100"),
        ({"shape": "wide"}, "shape"),
        ({"violation_tol": 0.0}, "tol"),
        ({"steps": 0}, "steps"),
        ({"steps": 1000}, "steps=1000 exceeds the horizon"),
    ],
)
def test_bad_settings_are_refused_in_one_line_naming_the_value(setting, match):
    p, sampler, _, _ = _model("tanks")
    settings = {"eps": EPS, **setting}
    with pytest.raises((TypeError, ValueError), match=match) as info:
        Calibration(p, sampler, **settings)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("name", ["tanks", "cstr"])
def test_steps_certify_the_leading_prediction_steps_only(name):
    """``steps=1`` counts the first predicted state only: the same draws as the whole
    horizon's (one generator, one stream), a count of those draws' first step, never more
    than the whole horizon's, and a tightening no larger than the whole horizon's."""
    p, sampler, x0, data = _model(name)
    scenarios = SELECTORS["n_cl=1"].select(data, np.random.default_rng(0))
    nmpc = StochasticNMPC(p, n_scenarios=scenarios.n, eps_g=EPS)
    whole, first = Calibration(p, sampler, eps=EPS), Calibration(p, sampler, eps=EPS, steps=1)
    u = nmpc.solve(x0, scenarios, margins=np.zeros((scenarios.n, p.nc))).u
    k_whole, n = whole.violations(x0, u, calibration_rng(5))
    k_first, n_first = first.violations(x0, u, calibration_rng(5))
    W = sampler.sample(calibration_rng(5), n)  # the draws both counted on
    G = Certificate(p.with_horizon(1), sampler, n_samples=n).peaks(x0, u[:1], W)
    assert n_first == n and k_first == int(np.sum(~np.all(G <= 1e-4, axis=1)))
    assert k_first < k_whole  # the state binds later in the horizon
    _, rec_whole = whole.solve_scenarios(nmpc, x0, scenarios, calibration_rng(3))
    _, rec_first = first.solve_scenarios(nmpc, x0, scenarios, calibration_rng(3))
    assert rec_first.certified and rec_first.kappa <= rec_whole.kappa
    assert "steps=1" in repr(first)


def test_the_calibrations_draws_are_its_own():
    a, b = calibration_rng(7), calibration_rng(7)
    assert a.random() == b.random()  # reproducible
    own = calibration_rng(7).random(5)
    for other in (np.random.default_rng(7), certificate_rng(7)):
        assert not np.any(own == other.random(5))
    seq = np.random.SeedSequence(7, spawn_key=(2,))
    assert calibration_rng(seq).random() != calibration_rng(7).random()


def test_the_spread_is_the_std_of_the_peaks_and_never_zero_for_lack_of_data():
    peaks = np.array([[0.0, 1.0, np.nan], [2.0, 1.0, np.nan], [4.0, 1.0, 1.0]])
    np.testing.assert_allclose(plan_spread(peaks), [np.std([0, 2, 4]), 0.0, 1.0])


def test_the_variance_shape_keeps_the_selectors_ratios_at_the_plans_spread():
    p, sampler, x0, data = _model("tanks")
    scenarios = SupervisedSelector(3).select(data, np.random.default_rng(0))
    cal = Calibration(p, sampler, eps=EPS, shape="variance")
    S = cal.scale(np.array([2.0]), scenarios)
    sd = np.sqrt(scenarios.var_g[:, 0])
    assert np.all(sd > 0)
    np.testing.assert_allclose(S[:, 0], 2.0 * sd / float(scenarios.weights @ sd))
    # a scenario without variance (a singleton) gets the smallest margin of the others
    var_g = scenarios.var_g.copy()
    var_g[np.argmin(sd)] = 0.0
    single = dataclasses.replace(scenarios, var_g=var_g)
    S = cal.scale(np.array([2.0]), single)
    assert S[np.argmin(sd), 0] == np.sort(S[:, 0])[1] > 0
    flat = Calibration(p, sampler, eps=EPS).scale(np.array([2.0]), scenarios)
    np.testing.assert_array_equal(flat, np.full((scenarios.n, 1), 2.0))


def test_the_search_stops_when_the_plan_takes_the_risk_up_to_its_noise():
    search = TighteningSearch(eps=EPS, max_trials=20, tol=1e-3)
    rate, noise = search.certifiable_rate(1000)
    conf = search.confidence
    assert rate == max(k for k in range(1000) if clopper_pearson_upper(k, 1000, conf) <= EPS) / 1000
    assert noise == pytest.approx(np.sqrt(rate * (1 - rate) / 1000))
    calls = []

    def solve_at(kappa, warm):
        calls.append(kappa)
        return kappa

    # a violation probability that falls smoothly with the tightening
    def certify(kappa):
        return round(1000 * max(0.0, 0.3 - 0.1 * kappa)), 1000

    best, record = search.search(solve_at, certify, 0.0)
    assert record.certified and rate - noise <= record.eps_hat <= rate
    assert record.kappa == best == min(k for k in calls if certify(k)[0] <= rate * 1000)
    # the line through the trials finds it long before the bracket is 1e-3 wide
    assert record.trials <= 6 and not record.budget_exhausted


def test_with_no_certified_plan_more_tightening_is_not_taken_for_safer():
    """Where a margin the first steps cannot meet is absorbed by the slack, more
    tightening can violate more: the fallback is the plan that violated least."""
    calls = []

    def solve_at(kappa, warm):
        calls.append(kappa)
        return kappa

    def certify(kappa):  # least violating at 1.5, and never certified
        return round(500 * (0.3 + 0.2 * abs(kappa - 1.5))), 500

    best, record = TighteningSearch(eps=EPS, max_trials=4).search(solve_at, certify, 0.0)
    assert record.fallback and not record.certified and len(calls) == 4
    assert best == min(calls, key=lambda k: certify(k)[0]) < max(calls)
    assert record.eps_hat == certify(best)[0] / 500


@pytest.mark.parametrize("seed", range(12))
def test_the_search_stays_in_range_on_noisy_verdicts(seed):
    """Binomial verdicts of a smoothly falling probability, from many starts: every
    kappa tried lies in [0, kappa_max], none twice, and the choice is the least
    certified of the trials."""
    rng = np.random.default_rng(seed)
    slope, offset = rng.uniform(0.05, 2.0), rng.uniform(0.0, 0.6)
    search = TighteningSearch(eps=EPS, max_trials=8, kappa_max=10.0)
    calls = []

    def solve_at(kappa, warm):
        calls.append(kappa)
        return kappa

    def certify(kappa):
        p = float(np.clip(offset - slope * kappa + 0.07, 0.0, 1.0))
        return int(rng.binomial(1000, p)), 1000

    verdicts = {}

    def recorded(kappa):
        verdicts[kappa] = certify(kappa)
        return verdicts[kappa]

    start = rng.uniform(0.0, 3.0)
    best, record = search.search(solve_at, recorded, start, first_step=rng.uniform(0.01, 1.0))
    assert all(0.0 <= k <= search.kappa_max for k in calls)
    assert len(set(calls)) == len(calls) == record.trials
    conf = search.confidence
    ok = [k for k, (v, n) in verdicts.items() if clopper_pearson_upper(v, n, conf) <= EPS]
    if ok:
        assert record.certified and best == min(ok)
    else:
        assert record.fallback and not record.certified


def test_a_step_down_guided_by_the_line_stops_at_zero():
    calls = []

    def solve_at(kappa, warm):
        calls.append(kappa)
        return kappa

    def certify(kappa):  # the line through 0.15 and 0.05 meets the target at 0.025
        return round(1000 * max(0.0, 0.084 - 0.48 * kappa)), 1000

    search = TighteningSearch(eps=EPS, tol=0.1)
    best, record = search.search(solve_at, certify, 0.15, first_step=0.1)
    assert calls[:2] == [0.15, pytest.approx(0.05)]
    assert min(calls) >= 0.0 and calls[2] == 0.0
    assert best == pytest.approx(0.05) and record.certified
