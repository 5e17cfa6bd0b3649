"""A guess of one's own: where the deterministic and the scenario problems begin a cold solve.

With IPOPT's ``max_iter`` at 0 a solve returns its first iterate (clipped to the
bounds): what the solver started from, read back through the ordinary ``Solution``.
The guesses are drawn inside the input bounds, so that the clipping leaves them alone.
Two models of different fields: the CSTR (a chemical reactor, where cold starts from
mid-range inputs are the ones to replace) and the two tanks (level control).
"""

from __future__ import annotations

import numpy as np
import pytest

import snmpc
from snmpc.clustering import ScenarioSet
from snmpc.examples import cstr, tanks
from snmpc.nmpc import DeterministicNMPC, StochasticNMPC

FIRST_ITERATE = {"ipopt.max_iter": 0}


def _cstr():
    return cstr.cstr_problem(horizon=6), cstr.X0


def _tanks():
    return tanks.tanks_problem(horizon=6), tanks.X0


MODELS = [pytest.param(_cstr, id="cstr"), pytest.param(_tanks, id="tanks")]


def _inputs(p: snmpc.Problem, seed: int) -> np.ndarray:
    """An input sequence inside the bounds, away from them and from mid-range."""
    rng = np.random.default_rng(seed)
    return p.u_lb + (p.u_ub - p.u_lb) * rng.uniform(0.1, 0.4, size=(p.horizon, p.nu))


def _scenarios(p: snmpc.Problem, n: int) -> ScenarioSet:
    w = p.w_nominal * np.linspace(0.95, 1.05, n)[:, None]
    return ScenarioSet(
        w=w, weights=np.full(n, 1 / n), var_cost=np.zeros(n), var_g=np.zeros((n, p.nc))
    )


@pytest.fixture(params=MODELS)
def model(request):
    return request.param()


def test_a_cold_start_begins_at_the_given_inputs_and_their_rollout(model):
    p, x0 = model
    U = _inputs(p, 0)
    nmpc = DeterministicNMPC(p, solver_options=FIRST_ITERATE, initial_guess=U)
    sol = nmpc.solve(x0)
    assert sol.stats.iterations == 0
    np.testing.assert_allclose(sol.u, U, rtol=1e-12)
    X, _, _ = nmpc.transcription.form.predict(x0, U, p.w_nominal[None, :])
    np.testing.assert_allclose(sol.x, X[0], rtol=1e-9, atol=1e-12)
    # without it: mid-range inputs, as before
    mid = DeterministicNMPC(p, solver_options=FIRST_ITERATE).solve(x0)
    np.testing.assert_allclose(mid.u, np.tile((p.u_lb + p.u_ub) / 2, (p.horizon, 1)))
    assert not np.allclose(mid.u, U)


def test_one_input_is_held_over_the_horizon(model):
    p, x0 = model
    u = _inputs(p, 1)[0]
    sol = DeterministicNMPC(p, solver_options=FIRST_ITERATE, initial_guess=u).solve(x0)
    np.testing.assert_allclose(sol.u, np.tile(u, (p.horizon, 1)), rtol=1e-12)


def test_a_trajectory_gives_the_states_as_well(model):
    p, x0 = model
    U = _inputs(p, 2)
    nmpc = DeterministicNMPC(p, solver_options=FIRST_ITERATE)
    X = nmpc.transcription.form.predict(x0, U, p.w_nominal[None, :])[0][0]
    X = X * np.linspace(1.0, 1.02, p.horizon + 1)[:, None]  # not the rollout of U
    X[0] = x0 + 1.0  # replaced by the measured state
    nmpc.set_initial_guess({"u": U, "x": X})
    sol = nmpc.solve(x0)
    np.testing.assert_allclose(sol.u, U, rtol=1e-12)
    np.testing.assert_allclose(sol.x[1:], X[1:], rtol=1e-12)
    np.testing.assert_array_equal(sol.x[0], x0)
    # an earlier solution's guess is a trajectory too
    again = DeterministicNMPC(p, solver_options=FIRST_ITERATE, initial_guess=sol.guess)
    np.testing.assert_allclose(again.solve(x0).x[1:], X[1:], rtol=1e-12)


def test_a_function_of_the_state_is_asked_at_every_cold_start(model):
    p, x0 = model
    U = _inputs(p, 3)
    seen = []

    def guess(x):
        seen.append(x.copy())
        return U * (1.0 + 0.1 * np.tanh(x[0]))  # depends on the state

    nmpc = DeterministicNMPC(p, solver_options=FIRST_ITERATE, initial_guess=guess)
    for x in (x0, x0 * 1.05):
        sol = nmpc.solve(x)
        np.testing.assert_allclose(sol.u, U * (1.0 + 0.1 * np.tanh(x[0])), rtol=1e-12)
    np.testing.assert_array_equal(seen, [x0, x0 * 1.05])
    # a constant input from the state, in do-mpc's manner
    nmpc.set_initial_guess(lambda x: U[0])
    np.testing.assert_allclose(nmpc.solve(x0).u, np.tile(U[0], (p.horizon, 1)), rtol=1e-12)


def test_a_warm_start_from_an_earlier_solution_still_wins(model):
    p, x0 = model
    first = DeterministicNMPC(p, solver_options=FIRST_ITERATE, initial_guess=_inputs(p, 4))
    warm = first.solve(x0).guess.shifted(1)
    other = _inputs(p, 5)
    nmpc = DeterministicNMPC(p, solver_options=FIRST_ITERATE, initial_guess=other)
    np.testing.assert_allclose(nmpc.solve(x0, guess=warm).u, warm.u, rtol=1e-12)
    # a guess in the public forms per solve, in place of the constructor's
    once = _inputs(p, 6)
    np.testing.assert_allclose(nmpc.solve(x0, guess=once).u, once, rtol=1e-12)
    np.testing.assert_allclose(nmpc.solve(x0).u, other, rtol=1e-12)
    nmpc.set_initial_guess(None)
    np.testing.assert_allclose(nmpc.solve(x0).u[0], (p.u_lb + p.u_ub) / 2)


def test_the_scenario_problem_starts_every_scenario_from_the_guess(model):
    p, x0 = model
    U = _inputs(p, 7)
    sc = _scenarios(p, 3)
    nmpc = StochasticNMPC(p, n_scenarios=3, solver_options=FIRST_ITERATE, initial_guess=U)
    sol = nmpc.solve(x0, sc)
    np.testing.assert_allclose(sol.u, U, rtol=1e-12)
    X = nmpc.transcription.form.predict(x0, U, sc.w)[0]  # each scenario's own rollout
    np.testing.assert_allclose(sol.x, X, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(nmpc.initial_inputs(x0), U)
    # a trajectory's states for every scenario; fewer scenarios than the NLP's are padded
    traj = X[0] * np.linspace(1.0, 1.02, p.horizon + 1)[:, None]
    nmpc.set_initial_guess(lambda x: {"u": U, "x": traj})
    two = nmpc.solve(x0, _scenarios(p, 2))
    assert two.x.shape == (2, p.horizon + 1, p.nx)
    for k in range(2):
        np.testing.assert_allclose(two.x[k, 1:], traj[1:], rtol=1e-12)
    nmpc.set_initial_guess(None)
    assert nmpc.initial_inputs(x0) is None


def test_the_controllers_begin_each_run_from_it_and_then_shift_their_plan(model):
    p, x0 = model
    U = _inputs(p, 8)
    nominal = snmpc.NominalMPC(p, solver_options=FIRST_ITERATE)
    nominal.set_initial_guess(lambda x: U)
    np.testing.assert_allclose(nominal.plan(x0, 0.0).u, U, rtol=1e-12)
    # the batch of the scenario controller starts from the guess's inputs on a cold start
    box = snmpc.UniformSampler(0.95 * p.w_nominal, 1.05 * p.w_nominal)
    ctrl = snmpc.ClusteredMPC(p, sampler=box, n_samples=4, n_clusters=2, buffer_batches=1)
    ctrl.set_initial_guess(U)
    given = []
    submit = ctrl.batch.submit

    def spy(*args, **kwargs):
        given.append(kwargs["u_guess"])
        return submit(*args, **kwargs)

    ctrl.batch.submit = spy
    try:
        ctrl.reset(seed=0)
        first = ctrl.plan(x0, 0.0)
        ctrl.plan(x0, p.tau)
        ctrl.reset(seed=0)
        ctrl.plan(x0, 0.0)
    finally:
        ctrl.close()
    assert first.success
    np.testing.assert_array_equal(given[0], U)
    np.testing.assert_allclose(given[1], np.concatenate([first.u[1:], first.u[-1:]]))
    np.testing.assert_array_equal(given[2], U)  # reset: a new run starts from the guess again


def test_a_bad_guess_is_refused_with_its_value_before_any_solve():
    p, x0 = _cstr()
    N, nu, nx = p.horizon, p.nu, p.nx
    bad_u = np.full((N, nu), 10.0)
    bad_u[2, 1] = np.nan
    cases = [
        (
            np.zeros((N + 1, nu)),
            ValueError,
            r"inputs must have shape \(N, nu\) = \(6, 2\).*\(7, 2\)",
        ),
        (np.zeros(3), ValueError, r"got shape \(3,\)"),
        (bad_u, ValueError, r"u\[2, 1\] \(Q\) is nan, not finite"),
        ("warm", TypeError, r"inputs must be numeric, got 'warm'"),
        ([[1.0, "a"]], TypeError, r"must be a numeric array"),
        (
            {"u": np.zeros((N, nu)), "x": np.zeros((N, nx))},
            ValueError,
            r"states must have shape \(N\+1, nx\) = \(7, 4\)",
        ),
        (
            {"inputs": bad_u},
            ValueError,
            r'a mapping with "u" and optionally "x", got keys \[\'inputs\'\]',
        ),
    ]
    for value, error, message in cases:
        with pytest.raises(error, match=message):
            DeterministicNMPC(p, initial_guess=value)
        with pytest.raises(error, match=message):
            StochasticNMPC(p, n_scenarios=2, initial_guess=value)
    X = np.zeros((N + 1, nx))
    X[3, 2] = np.inf
    with pytest.raises(ValueError, match=r"x\[3, 2\] \(TR\) is inf, not finite"):
        DeterministicNMPC(p).solve(x0, guess={"u": np.full(nu, 10.0), "x": X})
    # a function's result is checked when it returns, naming the state it was given
    nmpc = DeterministicNMPC(p, initial_guess=lambda x: np.zeros(nu + 1))
    with pytest.raises(
        ValueError, match=r"initial_guess\(x\) at x=\[0\.8, 0\.5, 134\.14, 130\.0\]"
    ):
        nmpc.solve(x0)
