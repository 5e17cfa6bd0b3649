"""The solver layer: NLP forms apart from the solvers, and solvers that wrap solvers.

* a :class:`Fallback` whose primary always refuses gives the secondary's result, bit
  for bit, with the primary's reason recorded, and its gate stops trying it;
* a primary that never refuses (IPOPT) gives its own result, whatever the secondary;
* ``solver="fast"`` is ``Fallback(CondensedSQP(), IpoptSolver())``: composed by hand on a
  form, it gives what :class:`DeterministicNMPC` gives;
* the forms' accessors are read-only copies, and the condensed form is the
  multiple-shooting one with the states substituted;
* ``solver="fatrop"`` solves the stage-wise form to IPOPT's optimum.
"""

from __future__ import annotations

import numpy as np
import pytest

from snmpc import GaussianSampler
from snmpc.examples import tanks as tanks_mod
from snmpc.examples.cancer import X0 as CANCER_X0
from snmpc.nmpc import (
    CondensedSQP,
    DeterministicNMPC,
    Fallback,
    FastGate,
    IpoptSolver,
    MultipleShootingForm,
    Outcome,
    Refusal,
    Solver,
    SolverStats,
    StochasticNMPC,
    StructuredSolver,
)


class AlwaysRefuses(Solver):
    """A solver that refuses every result, counting its calls."""

    name = "refuser"

    def __init__(self, reason: Refusal = Refusal.QP_FAILURE) -> None:
        self.reason = reason
        self.calls = 0

    def setup(self, form):
        pass

    def solve(self, form, instance, guess):
        self.calls += 1
        stats = SolverStats(
            success=False, status="refused", iterations=0, solve_time=0.0, refusal=self.reason
        )
        return Outcome(None, None, None, {}, stats)


def _form(p, n_scenarios=1):
    return MultipleShootingForm(p, n_scenarios=n_scenarios, rho=10.0, penalty="quadratic")


def _problems(p, x0, n=6):
    W = GaussianSampler(p.w_nominal, sigma=0.05).sample(np.random.default_rng(5), n)
    return [(x0, w) for w in W]


def _run(solver, form, problems):
    solver.setup(form)
    out = []
    for x, w in problems:
        inst = form.instance(
            x, w[None, :], weights=np.ones(1), margins=np.zeros((1, form.problem.nc))
        )
        out.append(solver.solve(form, inst, form.initial_guess(x, w)))
    return out


def _assert_same(a: Outcome, b: Outcome) -> None:
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.slack, b.slack)
    assert a.raw.keys() == b.raw.keys()
    for k in a.raw:
        np.testing.assert_array_equal(a.raw[k], b.raw[k])
    assert (a.stats.success, a.stats.status, a.stats.iterations) == (
        b.stats.success,
        b.stats.status,
        b.stats.iterations,
    )


@pytest.mark.parametrize("model", ["tanks", "cancer"])
def test_a_primary_that_always_refuses_gives_the_secondary_alone(model, request):
    p = request.getfixturevalue(model)
    x0 = tanks_mod.X0 if model == "tanks" else CANCER_X0
    form = _form(p)
    problems = _problems(p, x0)
    opts = {"ipopt.tol": 1e-10}
    alone = _run(IpoptSolver("ipopt", opts), form, problems)
    refuser = AlwaysRefuses(Refusal.INFEASIBLE)
    always = FastGate(min_acceptance=0.0)  # never closes: every solve tries the primary
    composed = _run(Fallback(refuser, IpoptSolver("ipopt", opts), gate=always), form, problems)
    for a, b in zip(alone, composed, strict=True):
        _assert_same(a, b)
        assert b.stats.method == "ipopt-fallback" and b.stats.refusal is Refusal.INFEASIBLE
        assert a.stats.method == "ipopt" and a.stats.refusal is Refusal.NONE
    assert refuser.calls == len(problems)


def test_the_gate_of_a_fallback_stops_trying_a_refusing_primary(tanks):
    form = _form(tanks)
    refuser = AlwaysRefuses()
    gate = FastGate(window=3, min_acceptance=0.5, probe_every=2)
    out = _run(Fallback(refuser, IpoptSolver(), gate=gate), form, _problems(tanks, tanks_mod.X0))
    assert [o.stats.refusal for o in out] == [Refusal.QP_FAILURE] * 3 + [
        Refusal.SKIPPED,
        Refusal.QP_FAILURE,
        Refusal.SKIPPED,
    ]
    assert refuser.calls == 4


def test_a_primary_that_never_refuses_gives_its_own_result(tanks):
    # IPOPT keeps every result, converged or not: the secondary is never called.
    form = _form(tanks)
    problems = _problems(tanks, tanks_mod.X0, n=3)
    loose = {"ipopt.max_iter": 3}
    alone = _run(IpoptSolver("ipopt", loose), form, problems)
    secondary = AlwaysRefuses()
    composed = _run(Fallback(IpoptSolver("ipopt", loose), secondary), form, problems)
    for a, b in zip(alone, composed, strict=True):
        _assert_same(a, b)
        assert b.stats.method == "ipopt" and not b.stats.success
    assert secondary.calls == 0
    # Two IPOPTs with different options: the tight secondary is never reached either.
    tight = _run(Fallback(IpoptSolver("ipopt", loose), IpoptSolver()), form, problems)
    for a, b in zip(alone, tight, strict=True):
        _assert_same(a, b)


def test_fallbacks_nest(tanks):
    form = _form(tanks)
    problems = _problems(tanks, tanks_mod.X0, n=3)
    alone = _run(IpoptSolver(), form, problems)
    nested = Fallback(AlwaysRefuses(), Fallback(AlwaysRefuses(Refusal.NON_FINITE), IpoptSolver()))
    for a, b in zip(alone, _run(nested, form, problems), strict=True):
        _assert_same(a, b)
        assert b.stats.method == "ipopt-fallback-fallback"
        assert b.stats.refusal is Refusal.QP_FAILURE  # the outer primary's reason


def test_fast_is_the_fallback_of_the_condensed_sqp_to_ipopt(tanks):
    problems = _problems(tanks, tanks_mod.X0)
    nmpc = DeterministicNMPC(tanks, solver="fast")
    assert isinstance(nmpc.transcription.backend, Fallback)
    form = _form(tanks)
    composed = _run(Fallback(CondensedSQP(), IpoptSolver()), form, problems)
    for (x, w), b in zip(problems, composed, strict=True):
        a = nmpc.solve(x, w)
        np.testing.assert_array_equal(a.u, b.u)
        np.testing.assert_array_equal(a.slack, b.slack)
        assert a.stats.method == b.stats.method and a.stats.refusal is b.stats.refusal
        if b.x is None:  # the SQP solved: its states are the rollout
            X, _, _ = form.predict(x, b.u, w[None, :])
            np.testing.assert_array_equal(a.x, X[0])


def test_a_solver_serves_another_form_after_setting_it_up_again(tanks):
    a, b = _form(tanks), MultipleShootingForm(tanks, n_scenarios=1, rho=3.0, penalty="quadratic")
    problems = _problems(tanks, tanks_mod.X0, n=2)
    shared = IpoptSolver()
    first = _run(shared, a, problems)
    second = _run(shared, b, problems)
    for got, ref in zip(
        first + second,
        _run(IpoptSolver(), a, problems) + _run(IpoptSolver(), b, problems),
        strict=True,
    ):
        _assert_same(got, ref)


def test_the_forms_accessors_are_read_only_and_the_condensed_form_drops_the_states(tanks):
    form = _form(tanks, n_scenarios=2)
    p = tanks
    nU = p.nu * p.horizon
    assert form.n_z == nU + 2 * p.nx * p.horizon + form.n_slack
    lbz = form.lbz
    lbz[:] = 123.0
    assert not np.any(form.lbz == 123.0)
    cf = form.condensed
    assert cf is form.condensed  # built once
    assert cf.n_z == nU + form.n_slack
    np.testing.assert_array_equal(
        cf.lbz, np.concatenate([form.lbz[:nU], form.lbz[-form.n_slack :]])
    )
    assert set(form.nlp) == {"x", "p", "f", "g"} and form.nlp["x"].numel() == form.n_z
    assert cf.nlp["x"].numel() == cf.n_z
    assert set(form.bounds) == {"lbx", "ubx", "lbg", "ubg"}


def test_fallback_refuses_what_is_not_a_solver():
    with pytest.raises(TypeError, match="primary must be a snmpc solver"):
        Fallback("ipopt", IpoptSolver())
    with pytest.raises(TypeError, match="nlpsol plugin name"):
        IpoptSolver(3)


# --- the stage-wise form and fatrop ------------------------------------------------------


def _objective(tr, x, W, weights, margins, u):
    return tr.objective(x, W, weights=weights, margins=margins, u=u)


def test_fatrop_on_the_stagewise_form_finds_ipopts_optimum(tanks):
    problems = _problems(tanks, tanks_mod.X0, n=4)
    ipopt, fatrop = DeterministicNMPC(tanks), DeterministicNMPC(tanks, solver="fatrop")
    assert isinstance(fatrop.transcription.backend, StructuredSolver)
    tr = ipopt.transcription
    one, zero = np.ones(1), np.zeros((1, tanks.nc))
    for x, w in problems:
        a, b = ipopt.solve(x, w), fatrop.solve(x, w)
        assert b.success and b.stats.method == "fatrop"
        fa = _objective(tr, x, w[None, :], one, zero, a.u)
        fb = _objective(tr, x, w[None, :], one, zero, b.u)
        assert abs(fb - fa) <= 1e-6 * abs(fa)
        assert np.all(b.u >= tanks.u_lb) and np.all(b.u <= tanks.u_ub)


def test_fatrop_solves_the_scenario_problem(tanks):
    from snmpc.clustering import ScenarioSet

    W = GaussianSampler(tanks.w_nominal, sigma=0.1).sample(np.random.default_rng(2), 3)
    sc = ScenarioSet(
        w=W,
        weights=np.array([0.5, 0.3, 0.2]),
        var_cost=np.zeros(3),
        var_g=np.full((3, tanks.nc), 1e-4),
    )
    ipopt = StochasticNMPC(tanks, n_scenarios=3)
    fatrop = StochasticNMPC(tanks, n_scenarios=3, solver="fatrop")
    a, b = ipopt.solve(tanks_mod.X0, sc), fatrop.solve(tanks_mod.X0, sc)
    assert b.success
    tr = ipopt.transcription
    M = ipopt.margins(sc)
    fa = _objective(tr, tanks_mod.X0, W, sc.weights, M, a.u)
    fb = _objective(tr, tanks_mod.X0, W, sc.weights, M, b.u)
    assert abs(fb - fa) <= 1e-6 * abs(fa)


def test_the_stagewise_form_reorders_the_same_problem(tanks):
    form = _form(tanks, n_scenarios=2)
    sf = form.stagewise
    assert sf is form.stagewise
    p = tanks
    assert len(sf.nx) == p.horizon + 1 and sum(sf.nu) == p.nu * p.horizon
    assert sf.nlp["x"].numel() == sum(sf.nx) + sum(sf.nu)
    assert sf.nlp["g"].numel() == len(sf.equality) == sum(sf.ng) + sum(sf.nx[1:])
    # A point of the form and back: the guess's inputs and states.
    W = np.repeat(p.w_nominal[None, :], 2, axis=0)
    inst = form.instance(tanks_mod.X0, W, weights=np.full(2, 0.5), margins=np.zeros((2, p.nc)))
    guess = form.initial_guess(tanks_mod.X0, W)
    U, X, slack = sf.split(sf.start(inst, guess))
    np.testing.assert_allclose(U, guess.u)
    np.testing.assert_allclose(X, guess.x)
    assert slack.shape == (form.n_slack,)
    with pytest.raises(NotImplementedError, match="stepwise"):
        _ = MultipleShootingForm(
            p, n_scenarios=1, rho=1.0, penalty="quadratic", slack="stepwise"
        ).stagewise
