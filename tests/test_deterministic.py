"""DeterministicNMPC: optimality figures recomputed independently, re-solves, slacks, plugins."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from snmpc import Plant, Problem
from snmpc.examples import cancer as cancer_mod
from snmpc.examples import tanks as tanks_mod
from snmpc.nmpc import DeterministicNMPC

SQP_OPTIONS = {
    "qpsol": "qrqp",
    "print_header": False,
    "print_iteration": False,
    "print_status": False,
    "print_time": False,
    "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False},
}


def rollout(problem: Problem, x0, U, w, u_prev=None):
    """Independent single-shooting prediction: states (N+1, nx), J and constraints (N, nc)."""
    X = [np.asarray(x0, float)]
    J = 0.0
    C = []
    up = problem.default_previous_input() if u_prev is None else np.asarray(u_prev, float)
    for u in U:
        X.append(np.asarray(problem.step(X[-1], u, w)).reshape(-1))
        J += float(problem.stage(X[-1], u, w, up))
        up = u
        C.append(np.asarray(problem.constraints(X[-1], u, w)).reshape(-1))
    J += float(problem.terminal(X[-1], w))
    return np.array(X), J, np.array(C)


@pytest.fixture(scope="module")
def tanks_sol(tanks_nmpc):
    return tanks_nmpc.solve(tanks_mod.X0)


def test_solve_converges(tanks_sol, tanks):
    sol = tanks_sol
    assert sol.success and sol.stats.success
    assert sol.stats.status == "Solve_Succeeded"
    assert sol.stats.iterations > 0 and sol.stats.solve_time > 0
    N = tanks.horizon
    assert sol.u.shape == (N, tanks.nu) and sol.x.shape == (N + 1, tanks.nx)
    np.testing.assert_array_equal(sol.x[0], tanks_mod.X0)


def test_cost_matches_independent_rollout(tanks_sol, tanks):
    sol = tanks_sol
    X, J, _ = rollout(tanks, tanks_mod.X0, sol.u, tanks.w_nominal)
    assert sol.cost == pytest.approx(J, rel=1e-10)
    # converged multiple shooting: the shooting states are the prediction
    np.testing.assert_allclose(sol.x, X, atol=1e-6)
    penalty = 10.0 * float(np.sum(sol.slack**2))  # default rho=10, quadratic
    assert sol.objective == pytest.approx(J + penalty, rel=1e-10)


def test_g_is_max_over_horizon_of_constraints(tanks_sol, tanks):
    sol = tanks_sol
    _, _, C = rollout(tanks, tanks_mod.X0, sol.u, tanks.w_nominal)
    assert sol.g.shape == (tanks.nc,)
    np.testing.assert_allclose(sol.g, C.max(axis=0), rtol=1e-10, atol=1e-12)
    # the overflow constraint is active from this initial state (example's design) ...
    assert abs(sol.g[0]) < 1e-3
    # ... and c <= mu holds at the optimum
    assert np.all(sol.g <= sol.slack + 1e-6)


def test_solution_respects_input_bounds(tanks_sol, tanks):
    u = tanks_sol.u
    assert np.all(u >= tanks.u_lb - 1e-8) and np.all(u <= tanks.u_ub + 1e-8)
    assert np.isclose(u.max(), tanks.u_ub[0], atol=1e-6)  # the pump saturates first


def test_solution_inputs_are_accepted_by_the_plant(tanks_sol, tanks):
    # The optimal inputs must be usable as they are: Problem.check_inputs (used by
    # Plant.run) accepts only 1e-9 beyond a bound, IPOPT's bound_relax_factor lets u
    # exceed it by ~1e-8 * u_scale, so DeterministicNMPC must return u inside the bounds.
    u = tanks_sol.u
    assert np.all(u >= tanks.u_lb) and np.all(u <= tanks.u_ub), u.max() - tanks.u_ub
    tanks.check_inputs(u)
    X = Plant(tanks).run(tanks_mod.X0, u)
    assert X.shape == (tanks.horizon + 1, tanks.nx)


def test_built_once_resolved_for_other_state_and_parameters(tanks):
    nmpc = DeterministicNMPC(tanks)
    solver = nmpc.transcription.solver
    x_a, w_a = tanks_mod.X0, tanks.w_nominal
    x_b, w_b = np.array([0.8, 0.4]), tanks.w_nominal * np.array([1.3, 0.8, 0.9])
    sa = nmpc.solve(x_a, w_a)
    sb = nmpc.solve(x_b, w_b)
    assert nmpc.transcription.solver is solver
    assert sa.success and sb.success
    assert abs(sa.cost - sb.cost) > 1e-3
    assert np.max(np.abs(sa.u - sb.u)) > 1e-3
    assert sa.cost == pytest.approx(rollout(tanks, x_a, sa.u, w_a)[1], rel=1e-10)
    assert sb.cost == pytest.approx(rollout(tanks, x_b, sb.u, w_b)[1], rel=1e-10)
    # the same solve, repeated, gives the same answer (no state leaks between solves)
    sa2 = nmpc.solve(x_a, w_a)
    np.testing.assert_allclose(sa2.u, sa.u, atol=1e-9)


def test_default_w_is_nominal(tanks_nmpc, tanks, tanks_sol):
    sol = tanks_nmpc.solve(tanks_mod.X0, tanks.w_nominal)
    np.testing.assert_allclose(sol.u, tanks_sol.u, atol=1e-9)


def test_warm_start_from_shifted_guess(cancer_nmpc):
    # On the cancer problem, a warm start from the shifted plan needs no more IPOPT
    # iterations than a cold start from the same (shifted) state, and finds the same cost.
    sol = cancer_nmpc.solve(cancer_mod.X0)
    assert sol.success
    k = 1
    x_k = sol.x[k]
    cold = cancer_nmpc.solve(x_k)
    warm = cancer_nmpc.solve(x_k, guess=sol.guess.shifted(k))
    assert cold.success and warm.success
    assert warm.stats.iterations <= cold.stats.iterations
    assert warm.cost == pytest.approx(cold.cost, rel=1e-6)
    # the guess is really the starting point: with no iteration allowed, the returned
    # inputs are the guess (up to IPOPT's push off the bounds, 1e-2 of the range)
    frozen = DeterministicNMPC(cancer_nmpc.problem, solver_options={"ipopt.max_iter": 0})
    guess = sol.guess.shifted(k)
    span = cancer_nmpc.problem.u_ub - cancer_nmpc.problem.u_lb
    assert np.all(np.abs(frozen.solve(x_k, guess=guess).u - guess.u) <= 0.011 * span)
    assert np.max(np.abs(frozen.solve(x_k).u - guess.u)) > 0.1


def test_guess_shifted_layout(tanks_sol):
    g = tanks_sol.guess
    s = g.shifted(3)
    np.testing.assert_array_equal(s.u[:-3], g.u[3:])
    np.testing.assert_array_equal(s.u[-3:], np.repeat(g.u[-1:], 3, axis=0))
    np.testing.assert_array_equal(s.x[:, :-3], g.x[:, 3:])
    assert g.shifted(0) is g


def test_soft_constraint_with_infeasible_initial_state(tanks_nmpc, tanks):
    # h1 = 2 m is above the 1.3 m overflow level: even with the pump off the level is
    # still above it after one period, so the constraint cannot hold.
    x0 = np.array([2.0, 0.5])
    X_off, _, C_off = rollout(tanks, x0, np.zeros((1, 1)), tanks.w_nominal)
    assert C_off[0, 0] > 0
    sol = tanks_nmpc.solve(x0)
    assert sol.success
    assert sol.slack.shape == (1,)
    # no input brings h1(1) lower than the pump switched off: that violation (in mm) is
    # the least possible one (up to IPOPT's relative bound relaxation)
    assert sol.slack[0] >= C_off[0, 0] * (1 - 1e-7)
    assert sol.g[0] > 0 and sol.g[0] <= sol.slack[0] * (1 + 1e-7)  # IPOPT tolerance


def _two_constraint_toy() -> Problem:
    """Two integrators that must stay below 1, started at (2, 3), inputs in [-0.5, 0.5]."""
    return Problem(
        name="toy2",
        states=["x1", "x2"],
        inputs=["u1", "u2"],
        parameters={"gain": 1.0},
        dynamics=lambda x, u, w: w[0] * u,
        stage_cost=lambda x, u, w: 0.01 * ca.sumsqr(x) + 0.01 * ca.sumsqr(u),
        path_constraints=lambda x, u, w: ca.vertcat(x[0] - 1.0, x[1] - 1.0),
        constraint_names=["x1_max", "x2_max"],
        tau=1.0,
        horizon=4,
        u_lb=[-0.5, -0.5],
        u_ub=[0.5, 0.5],
    )


@pytest.fixture(scope="module")
def toy2() -> Problem:
    return _two_constraint_toy()


@pytest.mark.parametrize("penalty", ["quadratic", "linear"])
@pytest.mark.parametrize("slack", ["vector", "scalar"])
def test_slack_shapes_and_penalty(toy2, penalty, slack):
    rho = 10.0
    nmpc = DeterministicNMPC(toy2, rho=rho, penalty=penalty, slack=slack)
    x0 = np.array([2.0, 3.0])
    sol = nmpc.solve(x0)
    assert sol.success
    expected = {"vector": (2,), "scalar": (1,)}[slack]
    assert sol.slack.shape == expected
    assert np.all(sol.slack >= -1e-8)
    # the least possible violations, reached after one full-down period: 0.5 and 1.5
    least = np.array([0.5, 1.5])
    if slack == "vector":
        np.testing.assert_allclose(sol.slack, least, atol=1e-5)
        np.testing.assert_allclose(sol.g, least, atol=1e-5)
    else:
        np.testing.assert_allclose(sol.slack, [least.max()], atol=1e-5)
        assert np.all(sol.g <= sol.slack[0] + 1e-6)
    pen = np.sum(sol.slack**2) if penalty == "quadratic" else np.sum(sol.slack)
    assert sol.objective == pytest.approx(sol.cost + rho * pen, rel=1e-10)
    assert nmpc.transcription.n_slack == expected[0]


def test_unconstrained_problem_has_no_slack():
    p = Problem(
        states=["x"],
        inputs=["u"],
        parameters={"a": 1.0},
        dynamics=lambda x, u, w: -w[0] * x + u,
        stage_cost=lambda x, u, w: x[0] ** 2 + u[0] ** 2,
        tau=0.1,
        horizon=5,
        u_lb=[-1.0],
        u_ub=[1.0],
    )
    sol = DeterministicNMPC(p).solve([1.0])
    assert sol.success and sol.slack.shape == (0,) and sol.g.shape == (0,)
    assert sol.objective == sol.cost
    assert sol.cost == pytest.approx(rollout(p, [1.0], sol.u, p.w_nominal)[1], rel=1e-10)


def test_sqpmethod_plugin_matches_ipopt(tanks, tanks_sol):
    sqp = DeterministicNMPC(tanks, solver="sqpmethod", solver_options=SQP_OPTIONS)
    sol = sqp.solve(tanks_mod.X0)
    assert sol.success, sol.stats.status
    assert sol.cost == pytest.approx(tanks_sol.cost, rel=1e-5)
    assert sol.objective == pytest.approx(tanks_sol.objective, rel=1e-5)


def test_forced_failure_reports_without_raising(tanks):
    nmpc = DeterministicNMPC(tanks, solver_options={"ipopt.max_iter": 1})
    sol = nmpc.solve(tanks_mod.X0)
    assert sol.success is False
    assert isinstance(sol.stats.status, str)
    assert sol.stats.status == "Maximum_Iterations_Exceeded"
    assert sol.stats.iterations == 1
    assert sol.u.shape == (tanks.horizon, tanks.nu) and np.all(np.isfinite(sol.u))
    # the figures are still those of the returned inputs
    assert sol.cost == pytest.approx(rollout(tanks, tanks_mod.X0, sol.u, tanks.w_nominal)[1])


def test_bad_arguments(tanks, tanks_nmpc):
    with pytest.raises(ValueError, match="penalty"):
        DeterministicNMPC(tanks, penalty="cubic")
    with pytest.raises(ValueError, match="slack"):
        DeterministicNMPC(tanks, slack="matrix")
    with pytest.raises(ValueError, match=r"rho.*-1"):
        DeterministicNMPC(tanks, rho=-1.0)
    with pytest.raises(TypeError, match="solver_options"):
        DeterministicNMPC(tanks, solver_options=[("ipopt.max_iter", 3)])
    with pytest.raises(ValueError, match=r"x.*nan"):
        tanks_nmpc.solve([np.nan, 0.0])
    with pytest.raises(ValueError, match=r"w.*length 3"):
        tanks_nmpc.solve(tanks_mod.X0, [0.02, 0.02])


def _heater(**kw):
    """A room heated by a radiator (the README's model), with a move penalty."""
    return Problem(
        states=["T"],
        inputs=["u"],
        parameters={"a": 0.3, "b": 4.0},
        dynamics=lambda x, u, w: -w[0] * (x - 10.0) + w[1] * u,
        stage_cost=lambda x, u, w: (x[0] - 21.0) ** 2 + 0.1 * u[0],
        tau=0.25,
        horizon=8,
        u_lb=[0.0],
        u_ub=[1.0],
        **kw,
    )


def test_move_penalty_starts_from_the_previous_input_and_is_in_the_cost():
    plain, moved = _heater(), _heater(move_penalty=200.0)
    assert not plain.uses_previous_input and moved.uses_previous_input
    x = [20.5]
    free = DeterministicNMPC(plain).solve(x)
    low = DeterministicNMPC(moved).solve(x, u_prev=[0.0])
    high = DeterministicNMPC(moved).solve(x, u_prev=[1.0])
    assert low.success and high.success and free.success
    # without it the heater goes full on whatever ran before; with it the first input
    # stays near the last applied one, and the plan ramps up from there
    assert free.u[0, 0] == pytest.approx(1.0, abs=1e-6)
    assert low.u[0, 0] < 0.3 and high.u[0, 0] > 0.95
    assert np.all(np.diff(low.u[:4, 0]) > 0)
    # ... and J* is the cost of the plan with the move terms, from u_prev
    for sol, up in ((low, [0.0]), (high, [1.0])):
        assert sol.cost == pytest.approx(rollout(moved, x, sol.u, moved.w_nominal, up)[1], rel=1e-9)
    _, j_free, _ = rollout(plain, x, high.u, plain.w_nominal)
    moves = np.diff(np.concatenate([[1.0], high.u[:, 0]]))
    assert high.cost == pytest.approx(j_free + 200.0 * np.sum(moves**2), rel=1e-9)


def test_stage_cost_of_four_arguments_sees_the_previous_input():
    def stage(x, u, w, u_prev):
        return (x[0] - 21.0) ** 2 + 5.0 * ca.fabs(u[0] - u_prev[0])

    p = Problem(
        states=["T"], inputs=["u"], parameters={"a": 0.3, "b": 4.0},
        dynamics=lambda x, u, w: -w[0] * (x - 10.0) + w[1] * u,
        stage_cost=stage, tau=0.25, horizon=4, u_lb=[0.0], u_ub=[1.0],
    )  # fmt: skip
    assert p.uses_previous_input
    assert float(p.stage([21.0], [0.7], p.w_nominal, [0.2])) == pytest.approx(2.5)


def test_a_per_solve_tightening_is_the_constant_one_of_that_solve(tanks):
    x0 = tanks_mod.X0
    delta = np.array([50.0])
    constant = DeterministicNMPC(tanks, tightening=delta).solve(x0)
    nmpc = DeterministicNMPC(tanks)
    plain = nmpc.solve(x0)
    once = nmpc.solve(x0, tightening=delta)
    np.testing.assert_array_equal(once.u, constant.u)
    assert once.g[0] <= -50.0 + 1e-3 and not np.allclose(once.u, plain.u)
    np.testing.assert_array_equal(nmpc.solve(x0).u, plain.u)  # that solve only
    with pytest.raises(ValueError, match=r"tightening must be >= 0, got \[-1.0\]"):
        nmpc.solve(x0, tightening=[-1.0])
