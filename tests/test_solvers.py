"""The solver layer: NLP forms apart from the solvers, and solvers that wrap solvers.

* a :class:`Fallback` whose primary always refuses gives the secondary's result, bit
  for bit, with the primary's reason recorded, and its gate stops trying it;
* a primary that never refuses (IPOPT) gives its own result, whatever the secondary;
* ``solver="fast"`` is ``Fallback(CondensedSQP(), IpoptSolver())``: composed by hand on a
  form, it gives what :class:`DeterministicNMPC` gives;
* the forms' accessors are read-only copies, and the condensed form is the
  multiple-shooting one with the states substituted;
* ``solver="fatrop"`` solves the stage-wise form to IPOPT's optimum, a move penalty
  (the previous input a state of each stage) and a slack per step (a control of each
  stage) included, and the form's points map to and from guesses.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from snmpc import GaussianSampler
from snmpc._nlp import Guess
from snmpc.examples import bioreactor as bioreactor_mod
from snmpc.examples import cartpole as cartpole_mod
from snmpc.examples import cstr as cstr_mod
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


def _objective(tr, x, W, weights, margins, u, u_prev=None):
    return tr.objective(x, W, weights=weights, margins=margins, u=u, u_prev=u_prev)


#: The cstr's objective is close to zero, so agreeing to a relative 1e-6 takes both
#: solvers past their default tolerances.
TIGHT = {
    "ipopt": {"ipopt.tol": 1e-11},
    "fatrop": {"fatrop": {"print_level": 0, "tol": 1e-11, "max_iter": 500}},
}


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


def _three_scenarios(p):
    from snmpc.clustering import ScenarioSet

    W = GaussianSampler(p.w_nominal, sigma=0.1).sample(np.random.default_rng(2), 3)
    return ScenarioSet(
        w=W,
        weights=np.array([0.5, 0.3, 0.2]),
        var_cost=np.zeros(3),
        var_g=np.full((3, p.nc), 1e-4),
    )


def test_fatrop_solves_the_scenario_problem(tanks):
    sc = _three_scenarios(tanks)
    W = sc.w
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


#: The models whose stage cost has a move penalty: states and previous inputs to solve
#: from (where no state bound is active at the optimum, so the objective is finite).
MOVE_PENALTY_CASES = {
    "cstr": (
        cstr_mod.cstr_problem,
        [
            (cstr_mod.X0, [90.0, -4000.0]),
            ([0.7, 0.6, 134.5, 131.0], [60.0, -5300.0]),
            ([0.6, 0.7, 134.0, 132.0], [20.0, -1000.0]),
        ],
    ),
    "bioreactor": (
        bioreactor_mod.bioreactor_problem,
        [
            (bioreactor_mod.X0, [0.15]),
            ([1.5, 0.3, 0.5, 125.0], [0.05]),
            ([2.5, 0.2, 1.2, 130.0], [0.2]),
        ],
    ),
}


@pytest.mark.parametrize("model", sorted(MOVE_PENALTY_CASES))
def test_fatrop_finds_ipopts_optimum_with_a_move_penalty(model):
    # The previous input is a state of the stage-wise form: u_prev away from the
    # default checks that v_0 is the applied input and v_k the input before u_k.
    make, cases = MOVE_PENALTY_CASES[model]
    p = make()
    assert p.uses_previous_input
    ipopt = DeterministicNMPC(p, solver_options=TIGHT["ipopt"])
    fatrop = DeterministicNMPC(p, solver="fatrop", solver_options=TIGHT["fatrop"])
    tr = ipopt.transcription
    w, one, zero = p.w_nominal[None, :], np.ones(1), np.zeros((1, p.nc))
    for x, u_prev in cases:
        x, u_prev = np.asarray(x, float), np.asarray(u_prev, float)
        a = ipopt.solve(x, u_prev=u_prev)
        b = fatrop.solve(x, u_prev=u_prev)
        assert b.success and b.stats.method == "fatrop"
        fa = _objective(tr, x, w, one, zero, a.u, u_prev)
        fb = _objective(tr, x, w, one, zero, b.u, u_prev)
        assert abs(fb - fa) <= 1e-6 * abs(fa)
        # The previous input weighs here: the same inputs after the default one cost
        # another amount.
        assert abs(_objective(tr, x, w, one, zero, b.u) - fb) > 1e-4 * abs(fb)


def test_fatrop_solves_the_scenario_problem_with_a_move_penalty():
    p = bioreactor_mod.bioreactor_problem()
    sc = _three_scenarios(p)
    W = sc.w
    u_prev = np.array([0.15])
    ipopt = StochasticNMPC(p, n_scenarios=3)
    fatrop = StochasticNMPC(p, n_scenarios=3, solver="fatrop")
    x = bioreactor_mod.X0
    a, b = ipopt.solve(x, sc, u_prev=u_prev), fatrop.solve(x, sc, u_prev=u_prev)
    assert b.success
    tr = ipopt.transcription
    M = ipopt.margins(sc)
    fa = _objective(tr, x, W, sc.weights, M, a.u, u_prev)
    fb = _objective(tr, x, W, sc.weights, M, b.u, u_prev)
    assert abs(fb - fa) <= 1e-6 * abs(fa)


# Problems whose per-step slacks are active at several steps, with different values,
# so that a slack put at the wrong step or shared would move the optimum.
STEPWISE_CASES = {
    "tanks": (lambda: tanks_mod.tanks_problem(h1_max=0.5), 1e-3, tanks_mod.X0),
    "cartpole": (cartpole_mod.cartpole_problem, 10.0, cartpole_mod.X0),
    "bioreactor": (
        lambda: bioreactor_mod.bioreactor_problem(x_max=2.0),
        1e-4,
        np.array([1.9, 0.5, 0.5, 125.0]),
    ),
}


@pytest.mark.parametrize("model", sorted(STEPWISE_CASES))
def test_fatrop_finds_ipopts_optimum_with_a_slack_per_step(model):
    make, rho, x = STEPWISE_CASES[model]
    p = make()
    ipopt = DeterministicNMPC(p, rho=rho, slack="stepwise")
    fatrop = DeterministicNMPC(p, rho=rho, slack="stepwise", solver="fatrop")
    a, b = ipopt.solve(x), fatrop.solve(x)
    assert b.success
    tr = ipopt.transcription
    one, zero = np.ones(1), np.zeros((1, p.nc))
    fa = _objective(tr, x, p.w_nominal[None, :], one, zero, a.u)
    fb = _objective(tr, x, p.w_nominal[None, :], one, zero, b.u)
    assert abs(fb - fa) <= 1e-6 * abs(fa)
    # The slack comes back step by step, as the multiple-shooting form orders it: each
    # the smallest that its step's constraints take at fatrop's inputs.
    form = tr.form
    par = form.parameters(x, p.w_nominal[None, :], one, zero)
    _, _, best = form.condensed.vertex_objective((b.u / p.u_scale).reshape(-1), par)
    best = np.asarray(best).reshape(-1)
    assert b.slack.shape == best.shape == (p.horizon,)
    assert np.sum(best > 1e-2 * best.max()) >= 3 and np.ptp(best) > 0.1 * best.max()
    # (An interior point leaves its bounded variables a little inside their bounds.)
    np.testing.assert_allclose(b.slack, best, atol=1e-2 * best.max())


def test_the_stagewise_form_carries_the_previous_input_and_the_slack_per_step():
    p = cstr_mod.cstr_problem()
    N, nx, nu = p.horizon, p.nx, p.nu
    form = MultipleShootingForm(p, n_scenarios=2, rho=10.0, penalty="quadratic", slack="stepwise")
    sf = form.stagewise
    # Stage k: both scenarios' states and v_k; controls u_k and the step's slack.
    assert sf.nx == [2 * nx + nu] * (N + 1)
    assert sf.nu == [nu + 1] * N + [0]
    assert sf.ng == [2 * nx + nu + 2 * p.nc] + [2 * p.nc] * (N - 1) + [0]
    assert sf.nlp["x"].numel() == sum(sf.nx) + sum(sf.nu)
    assert sf.nlp["g"].numel() == len(sf.equality) == sum(sf.ng) + sum(sf.nx[1:])
    assert sum(sf.equality) == sum(sf.nx[1:]) + 2 * nx + nu
    # A guess that follows the dynamics, with inputs and slacks that differ at every
    # step: its point satisfies every equality (dynamics, x_0 and v_0 = u_prev, v_k =
    # u_{k-1}) and splits back into the same inputs, states and slack.
    W = np.array([p.w_nominal, 1.02 * p.w_nominal])
    u_prev = np.array([30.0, -1000.0])
    inst = form.instance(
        cstr_mod.X0, W, weights=np.full(2, 0.5), margins=np.zeros((2, p.nc)), u_prev=u_prev
    )
    U = np.column_stack([np.linspace(15.0, 30.0, N), np.linspace(-2000.0, -4000.0, N)])
    rolled = form.guess_from_inputs(cstr_mod.X0, W, U)
    guess = Guess(u=U, x=rolled.x, slack=np.linspace(0.1, 2.0, N))
    z0 = sf.start(inst, guess)
    bounds = sf.bounds
    assert np.all((z0 >= bounds["lbx"]) & (z0 <= bounds["ubx"]))
    g = ca.Function("g", [sf.nlp["x"], sf.nlp["p"]], [sf.nlp["g"]])
    residual = np.asarray(g(z0, inst.par)).reshape(-1)[np.array(sf.equality)]
    np.testing.assert_allclose(residual, 0.0, atol=1e-12)
    u, X, slack = sf.split(z0)
    np.testing.assert_allclose(u, guess.u)
    np.testing.assert_allclose(X, guess.x)
    np.testing.assert_array_equal(slack, guess.slack)
    # Another previous input breaks only v_0 = u_prev, by its scaled difference.
    moved = form.instance(
        cstr_mod.X0, W, weights=np.full(2, 0.5), margins=np.zeros((2, p.nc)), u_prev=u_prev + 1.0
    )
    residual = np.asarray(g(z0, moved.par)).reshape(-1)[np.array(sf.equality)]
    np.testing.assert_allclose(np.sort(np.abs(residual))[-nu:], np.sort(1.0 / p.u_scale))
    assert np.sum(np.abs(residual) > 1e-12) == nu
