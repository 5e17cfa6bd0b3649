"""The scenario NMPC of Section 3.4: weights, variance terms and constraint margins."""

from __future__ import annotations

import numpy as np
import pytest

from snmpc._clustering import ScenarioSet
from snmpc._stochastic import StochasticNMPC
from snmpc.examples.cancer import X0, cancer_problem
from snmpc.nmpc import DeterministicNMPC

# A state where chemotherapy is limited by the lymphocyte bound: the constraint is active.
X_ACTIVE = np.array([0.8, 0.09, 0.3, 0.8])


@pytest.fixture(scope="module")
def problem():
    return cancer_problem()


def _one(w, var_cost=0.0, var_g=0.0):
    return ScenarioSet(
        w=np.atleast_2d(w),
        weights=np.ones(1),
        var_cost=np.array([var_cost]),
        var_g=np.array([[var_g]]),
    )


def test_single_cluster_without_variance_is_the_deterministic_problem(problem):
    w = problem.w_nominal * 1.1
    det = DeterministicNMPC(problem, rho=10.0, penalty="linear").solve(X_ACTIVE, w)
    sto = StochasticNMPC(problem, n_scenarios=1, rho=10.0, penalty="linear").solve(
        X_ACTIVE, _one(w)
    )
    assert det.success and sto.success
    np.testing.assert_allclose(sto.u, det.u, atol=1e-6)
    assert sto.cost[0] == pytest.approx(det.cost, rel=1e-8)
    assert sto.objective == pytest.approx(det.objective, rel=1e-8)


def test_single_cluster_matches_paper_deterministic_form_when_constraint_inactive(problem):
    # At x0 the nominal solution keeps x2 above its bound, so the slack (and its
    # penalty form, rho mu^2 vs rho mu) does not matter.
    det = DeterministicNMPC(problem).solve(X0)
    sto = StochasticNMPC(problem, n_scenarios=1).solve(X0, _one(problem.w_nominal))
    assert det.g[0] < -1e-3
    assert sto.cost[0] == pytest.approx(det.cost, rel=1e-5)
    np.testing.assert_allclose(sto.u, det.u, atol=1e-3)


def test_margin_tightens_the_constraint_by_the_stated_amount(problem):
    var_g = 0.004**2
    eps_g = 0.2
    margin = (1 - eps_g) / eps_g * np.sqrt(var_g)
    sto = StochasticNMPC(problem, n_scenarios=1, eps_g=eps_g, rho=1e5)
    free = sto.solve(X_ACTIVE, _one(problem.w_nominal))
    tight = sto.solve(X_ACTIVE, _one(problem.w_nominal, var_g=var_g))
    assert free.success and tight.success
    # both solutions sit on their (tightened) bound: g* = -margin, with no slack
    assert free.g[0, 0] == pytest.approx(0.0, abs=1e-6)
    assert tight.g[0, 0] == pytest.approx(-margin, abs=1e-6)
    assert tight.margins[0, 0] == pytest.approx(margin)
    assert np.max(tight.slack) < 1e-6
    assert tight.cost[0] > free.cost[0]  # caution costs tumor


def test_cost_variance_terms_shift_the_objective_not_the_inputs(problem):
    eps_j = 0.25
    sto = StochasticNMPC(problem, n_scenarios=1, eps_j=eps_j)
    a = sto.solve(X0, _one(problem.w_nominal))
    b = sto.solve(X0, _one(problem.w_nominal, var_cost=4.0))
    np.testing.assert_allclose(a.u, b.u, atol=1e-7)
    assert b.objective - a.objective == pytest.approx((1 - eps_j) / eps_j * 2.0, rel=1e-6)


def test_weights_weigh_the_scenario_costs(problem):
    w1, w2 = problem.w_nominal * 0.8, problem.w_nominal * 1.2
    scen = ScenarioSet(
        w=np.stack([w1, w2]),
        weights=np.array([0.9, 0.1]),
        var_cost=np.zeros(2),
        var_g=np.zeros((2, 1)),
    )
    sol = StochasticNMPC(problem, n_scenarios=2, rho=10.0).solve(X0, scen)
    assert sol.success
    pen = 10.0 * np.sum(sol.slack)
    assert sol.objective == pytest.approx(0.9 * sol.cost[0] + 0.1 * sol.cost[1] + pen, rel=1e-9)
    # the heavier scenario dominates: the plan is closer to its own deterministic optimum
    det = DeterministicNMPC(problem, penalty="linear")
    d1, d2 = det.solve(X0, w1), det.solve(X0, w2)
    assert abs(sol.cost[0] - d1.cost) < abs(sol.cost[1] - d2.cost) + 1e-9


def test_padding_a_smaller_set_changes_nothing(problem):
    scen = _one(problem.w_nominal * 0.9, var_g=1e-5)
    small = StochasticNMPC(problem, n_scenarios=1).solve(X_ACTIVE, scen)
    padded = StochasticNMPC(problem, n_scenarios=3).solve(X_ACTIVE, scen)
    np.testing.assert_allclose(padded.u, small.u, atol=1e-6)
    assert padded.objective == pytest.approx(small.objective, rel=1e-7)
    assert padded.cost.shape == (1,)


def test_a_larger_set_gets_its_own_nlp(problem):
    rng = np.random.default_rng(1)
    w = problem.w_nominal * (1 + 0.1 * rng.standard_normal((4, problem.nw)))
    scen = ScenarioSet(w=w, weights=np.full(4, 0.25), var_cost=np.zeros(4), var_g=np.zeros((4, 1)))
    sto = StochasticNMPC(problem, n_scenarios=2)
    sol = sto.solve(X0, scen)
    assert sol.success and sol.cost.shape == (4,)
    assert sto._transcription_for(4).n_scenarios == 4


def test_bad_settings_are_refused(problem):
    for eps in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="eps_g"):
            StochasticNMPC(problem, n_scenarios=1, eps_g=eps)
        with pytest.raises(ValueError, match="eps_j"):
            StochasticNMPC(problem, n_scenarios=1, eps_j=eps)
    with pytest.raises(ValueError, match="n_scenarios"):
        StochasticNMPC(problem, n_scenarios=0)
    with pytest.raises(ValueError, match="rho"):
        StochasticNMPC(problem, n_scenarios=1, rho=-1.0)
    sto = StochasticNMPC(problem, n_scenarios=1)
    with pytest.raises(TypeError, match="ScenarioSet"):
        sto.solve(X0, problem.w_nominal)
    bad = ScenarioSet(
        w=np.ones((1, 3)), weights=np.ones(1), var_cost=np.zeros(1), var_g=np.zeros((1, 1))
    )
    with pytest.raises(ValueError, match="nw=3"):
        sto.solve(X0, bad)


@pytest.mark.parametrize(
    ("rule", "factor"),
    [("paper", 9.0), ("cantelli", 3.0), ("gaussian", 1.2815515655446004)],
)
def test_margin_rules_tighten_by_their_factor_of_the_std(problem, rule, factor):
    from snmpc.nmpc import margin_factor

    assert margin_factor(rule, 0.1) == pytest.approx(factor, rel=1e-12)
    var_g, var_cost = 0.004**2, 4.0
    sto = StochasticNMPC(problem, n_scenarios=1, eps_g=0.1, eps_j=0.1, rho=1e5, margin=rule)
    scen = _one(problem.w_nominal, var_cost=var_cost, var_g=var_g)
    np.testing.assert_allclose(sto.margins(scen), factor * 0.004, rtol=1e-12)
    sol = sto.solve(X_ACTIVE, scen)
    assert sol.success
    # the plan keeps its prediction that far from the bound (or the slack makes up)
    assert sol.g[0] + factor * 0.004 <= sol.slack.max() + 1e-7
    # the cost's variance term is the same factor of std(J*)
    pen = 1e5 * float(np.sum(sol.slack))
    assert sol.objective == pytest.approx(sol.cost[0] + factor * 2.0 + pen, rel=1e-9)


def test_an_unknown_margin_rule_is_refused(problem):
    with pytest.raises(ValueError, match="unknown margin 'chebyshev'"):
        StochasticNMPC(problem, n_scenarios=1, margin="chebyshev")


def test_explicit_margins_override_the_rule_for_one_solve(problem):
    w = problem.w_nominal * np.array([[1.0], [1.15]])
    scen = ScenarioSet(
        w=w, weights=np.full(2, 0.5), var_cost=np.zeros(2), var_g=np.array([[1e-4], [4e-4]])
    )
    nmpc = StochasticNMPC(problem, n_scenarios=2)
    rule = nmpc.solve(X_ACTIVE, scen)
    # the rule's own margins, passed explicitly: the same solve to the bit
    same = nmpc.solve(X_ACTIVE, scen, margins=nmpc.margins(scen))
    np.testing.assert_array_equal(same.u, rule.u)
    np.testing.assert_array_equal(same.margins, rule.margins)
    assert same.objective == rule.objective
    # other margins are those the rule would give other variances, for that solve only
    M = np.array([[0.05], [0.2]])
    other = nmpc.solve(X_ACTIVE, scen, margins=M)
    np.testing.assert_array_equal(other.margins, M)
    as_rule = ScenarioSet(w=w, weights=scen.weights, var_cost=scen.var_cost, var_g=(M / 9) ** 2)
    np.testing.assert_allclose(other.u, nmpc.solve(X_ACTIVE, as_rule).u, atol=1e-8)
    np.testing.assert_array_equal(nmpc.solve(X_ACTIVE, scen).u, rule.u)


@pytest.mark.parametrize(
    ("margins", "match"),
    [(np.zeros((1, 1)), r"shape \(2, 1\)"), (np.array([[0.0], [-1.0]]), "-1.0"), ("x", "numeric")],
)
def test_bad_explicit_margins_are_refused(problem, margins, match):
    scen = ScenarioSet(
        w=np.repeat(problem.w_nominal[None, :], 2, axis=0),
        weights=np.full(2, 0.5),
        var_cost=np.zeros(2),
        var_g=np.zeros((2, 1)),
    )
    with pytest.raises((TypeError, ValueError), match=match):
        StochasticNMPC(problem, n_scenarios=2).solve(X_ACTIVE, scen, margins=margins)
