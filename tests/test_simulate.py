"""Closed loop: Dataset layout, applied inputs, timings, summary, solver failures, arguments."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from snmpc import Controller, NominalMPC, Plan, Plant, Problem, run_summary, simulate
from snmpc._controller import TIMING_PARTS
from snmpc._simulate import VIOLATION_TOL, closed_loop_cost
from snmpc.examples.tanks import X0

N_STEPS, M = 23, 5  # 23 is not a multiple of 5: the last block is cut short


class ScriptedController:
    """Returns a known plan that depends on the time only, and records every call."""

    name = "scripted"

    def __init__(self, problem: Problem) -> None:
        self.problem = problem
        self.calls: list[tuple[np.ndarray, float]] = []
        self.u_prevs: list[np.ndarray] = []
        self.resets: list[object] = []

    @staticmethod
    def known_u(problem: Problem, t: float) -> np.ndarray:
        k0 = int(round(t / problem.tau))
        j = np.arange(problem.horizon)
        return (((k0 + 3 * j) % 7) / 6.0 * problem.u_ub[0])[:, None]

    def reset(self, seed=None) -> None:
        self.resets.append(seed)

    def plan(self, x: np.ndarray, t: float, *, u_prev=None) -> Plan:
        self.calls.append((np.array(x, copy=True), t))
        self.u_prevs.append(np.array(u_prev, copy=True))
        return Plan(
            u=self.known_u(self.problem, t),
            success=True,
            status="scripted",
            iterations=0,
            slack=np.zeros(1),
            timings={"batch": 0.0, "clustering": 0.0, "solve": 1e-3, "update": 2e-3},
        )


class Recording:
    """Wraps a controller and keeps its plans (what simulate received)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.name = inner.name
        self.problem = inner.problem
        self.plans: list[tuple[np.ndarray, float, Plan]] = []

    def reset(self, seed=None) -> None:
        self.plans.clear()
        self.inner.reset(seed)

    def plan(self, x, t, *, u_prev=None) -> Plan:
        pl = self.inner.plan(x, t, u_prev=u_prev)
        self.plans.append((np.array(x, copy=True), t, pl))
        return pl


class FailingOn:
    """Wraps a DeterministicNMPC so that the solves numbered in ``fail`` (1-based) fail.

    A failed solve returns a recognizable iterate (every input at 30 % of its range), so
    that applying it instead of the fallback would show.
    """

    def __init__(self, nmpc, fail: set[int]) -> None:
        self.inner = nmpc
        self.fail = fail
        self.calls = 0
        self.solutions = []

    def solve(self, x, w=None, *, guess=None, u_prev=None):
        sol = self.inner.solve(x, w, guess=guess, u_prev=u_prev)
        self.calls += 1
        if self.calls in self.fail:
            p = self.inner.problem
            stats = dataclasses.replace(sol.stats, success=False, status="forced failure")
            junk = np.broadcast_to(p.u_lb + 0.3 * (p.u_ub - p.u_lb), sol.u.shape).copy()
            sol = dataclasses.replace(sol, u=junk, stats=stats)
        self.solutions.append(sol)
        return sol

    def forget(self):
        self.inner.forget()


@pytest.fixture(scope="module")
def nominal_run(tanks):
    ctrl = Recording(NominalMPC(tanks))
    ds = simulate(ctrl, Plant(tanks), X0, n_steps=N_STEPS, apply_steps=M)
    return ctrl, ds


def test_protocol():
    assert isinstance(ScriptedController(None), Controller)


def test_dataset_layout(nominal_run, tanks):
    _, ds = nominal_run
    n_up = math.ceil(N_STEPS / M)
    assert ds.sizes["time"] == N_STEPS + 1
    assert ds.sizes["step"] == N_STEPS
    assert ds.sizes["update"] == n_up
    assert ds["x"].dims == ("time", "state") and ds["u"].dims == ("step", "input")
    assert ds["c"].dims == ("step", "constraint")
    np.testing.assert_allclose(ds["time"].values, np.arange(N_STEPS + 1) * tanks.tau)
    np.testing.assert_allclose(ds["step"].values, np.arange(N_STEPS) * tanks.tau)
    np.testing.assert_allclose(ds["t_update"].values, np.arange(n_up) * M * tanks.tau)
    assert list(ds["state"].values) == ["h1", "h2"]
    assert list(ds["input"].values) == ["q"]
    assert list(ds["constraint"].values) == ["overflow"]
    assert list(ds["parameter"].values) == ["a1", "a2", "k"]
    np.testing.assert_array_equal(ds["x"].values[0], X0)
    np.testing.assert_array_equal(ds["w_true"].values, tanks.w_nominal)
    assert ds.attrs["apply_steps"] == M and ds.attrs["controller"] == "nominal"
    assert ds.attrs["problem"] == "tanks"
    for part in TIMING_PARTS:
        assert ds[f"{part}_time"].dims == ("update",)


def test_recorded_inputs_obey_bounds(nominal_run, tanks):
    _, ds = nominal_run
    u = ds["u"].values
    assert np.all(u >= tanks.u_lb) and np.all(u <= tanks.u_ub)


def test_states_are_the_plant_trajectory(nominal_run, tanks):
    _, ds = nominal_run
    X = Plant(tanks).run(X0, ds["u"].values)
    np.testing.assert_allclose(ds["x"].values, X, rtol=1e-12, atol=1e-14)
    w = tanks.w_nominal
    pairs = zip(X[1:], ds["u"].values, strict=True)
    C = np.array([np.asarray(tanks.constraints(x, u, w)).reshape(-1) for x, u in pairs])
    np.testing.assert_allclose(ds["c"].values, C, rtol=1e-12, atol=1e-12)


def test_applied_blocks_are_first_rows_of_plans(nominal_run, tanks):
    ctrl, ds = nominal_run
    assert len(ctrl.plans) == ds.sizes["update"]
    u = ds["u"].values
    x = ds["x"].values
    for i, (x_seen, t, plan) in enumerate(ctrl.plans):
        k = i * M
        assert t == pytest.approx(k * tanks.tau)
        np.testing.assert_array_equal(x_seen, x[k])  # the controller saw the measured state
        rows = min(M, N_STEPS - k)
        np.testing.assert_allclose(u[k : k + rows], plan.u[:rows], atol=1e-8)
        assert bool(ds["success"].values[i]) == plan.success
        assert ds["iterations"].values[i] == plan.iterations


def test_rerun_controller_at_recorded_state(nominal_run, tanks):
    # an independent check: a fresh NominalMPC, cold, at the state of the 2nd update,
    # finds the same first inputs as the ones applied from there
    _, ds = nominal_run
    k = M
    plan = NominalMPC(tanks).plan(ds["x"].values[k], 0.0)
    assert plan.success
    np.testing.assert_allclose(ds["u"].values[k : k + M], plan.u[:M], atol=1e-5)


def test_scripted_controller_inputs_and_calls(tanks):
    ctrl = ScriptedController(tanks)
    ds = simulate(ctrl, Plant(tanks), X0, n_steps=N_STEPS, apply_steps=M, seed=42)
    assert ctrl.resets == [42]
    assert len(ctrl.calls) == math.ceil(N_STEPS / M)
    for i, (x_seen, t) in enumerate(ctrl.calls):
        k = i * M
        assert t == pytest.approx(k * tanks.tau)
        np.testing.assert_array_equal(x_seen, ds["x"].values[k])
        rows = min(M, N_STEPS - k)
        np.testing.assert_array_equal(
            ds["u"].values[k : k + rows], ScriptedController.known_u(tanks, t)[:rows]
        )
    assert list(ds["status"].values) == ["scripted"] * len(ctrl.calls)
    np.testing.assert_array_equal(ds["solve_time"].values, 1e-3)
    np.testing.assert_array_equal(ds["update_time"].values, 2e-3)


def test_timings_recorded(nominal_run):
    _, ds = nominal_run
    solve = ds["solve_time"].values
    update = ds["update_time"].values
    assert np.all(solve > 0) and np.all(update > 0)
    assert np.all(update >= solve)
    np.testing.assert_array_equal(ds["batch_time"].values, 0.0)
    np.testing.assert_array_equal(ds["clustering_time"].values, 0.0)


def test_run_summary_matches_dataset(nominal_run):
    _, ds = nominal_run
    s = run_summary(ds)
    c = ds["c"].values
    solve_ms = ds["solve_time"].values * 1e3
    expected = {
        "violated": float(c.max() > VIOLATION_TOL),
        "max_violation": max(0.0, float(c.max())),
        "solve_ms_mean": float(solve_ms.mean()),
        "solve_ms_std": float(solve_ms.std()),
        "update_ms_mean": float(ds["update_time"].values.mean() * 1e3),
        "batch_ms_mean": 0.0,
        "clustering_ms_mean": 0.0,
        "failed_solves": 0,
        "n_updates": math.ceil(N_STEPS / M),
    }
    for key, value in expected.items():
        assert s[key] == pytest.approx(value, rel=1e-12, abs=1e-15), key


def test_run_summary_counts_a_violation(tanks):
    # full pump all along: the upper tank overflows
    ctrl = ScriptedController(tanks)
    ctrl.known_u = lambda problem, t: np.full((problem.horizon, 1), problem.u_ub[0])
    ds = simulate(ctrl, Plant(tanks), X0, n_steps=20, apply_steps=M)
    s = run_summary(ds)
    c = ds["c"].values
    assert c.max() > VIOLATION_TOL
    assert s["violated"] == 1.0
    assert s["max_violation"] == pytest.approx(c.max())
    assert s["n_updates"] == 4 and s["failed_solves"] == 0


def test_forced_solver_failure_everywhere(tanks):
    ctrl = NominalMPC(tanks, solver_options={"ipopt.max_iter": 1})
    ds = simulate(ctrl, Plant(tanks), X0, n_steps=15, apply_steps=M)
    n_up = ds.sizes["update"]
    assert n_up == 3
    assert not ds["success"].values.any()
    assert all(s == "Maximum_Iterations_Exceeded" for s in ds["status"].values)
    assert run_summary(ds)["failed_solves"] == n_up
    u = ds["u"].values
    assert np.all(np.isfinite(u)) and np.all(u >= tanks.u_lb) and np.all(u <= tanks.u_ub)
    assert np.all(np.isfinite(ds["x"].values))


def test_fallback_applies_previous_plan_shifted(tanks):
    # updates 2, 3 and 4 fail: they apply the plan of update 1 shifted by 5, 10 and 15
    # periods (15 = N: only its last input, repeated); update 5 is its own again.
    nominal = NominalMPC(tanks)
    wrapped = FailingOn(nominal.nmpc, fail={2, 3, 4})
    nominal.nmpc = wrapped
    ctrl = Recording(nominal)
    ds = simulate(ctrl, Plant(tanks), X0, n_steps=25, apply_steps=M)
    assert wrapped.calls == 5
    np.testing.assert_array_equal(ds["success"].values, [True, False, False, False, True])
    assert list(ds["status"].values[1:4]) == ["forced failure"] * 3
    assert run_summary(ds)["failed_solves"] == 3
    u = ds["u"].values
    first = wrapped.solutions[0].u
    N = tanks.horizon
    np.testing.assert_allclose(u[5:10], first[5:10], atol=1e-12)
    np.testing.assert_allclose(u[10:15], first[10:15], atol=1e-12)
    np.testing.assert_allclose(u[15:20], np.repeat(first[N - 1 :], 5, axis=0), atol=1e-12)
    np.testing.assert_allclose(u[20:25], wrapped.solutions[4].u[:5], atol=1e-8)
    # the returned plan itself is the shifted one, not the failed iterate
    np.testing.assert_allclose(ctrl.plans[1][2].u[:-5], first[5:], atol=1e-12)
    assert np.all(np.abs(u[5:20] - 0.3 * tanks.u_ub[0]) > 1e-3)  # no failed iterate applied


def _counting(tanks):
    ctrl = ScriptedController(tanks)
    return ctrl, Plant(tanks)


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"duration": 10.0, "n_steps": 5}, TypeError, "exactly one"),
        ({}, TypeError, "exactly one"),
        ({"n_steps": 5, "apply_steps": 16}, ValueError, r"apply_steps=16.*N=15"),
        ({"n_steps": 5, "apply_steps": 0}, ValueError, "apply_steps"),
        ({"n_steps": 0}, ValueError, "n_steps"),
        ({"n_steps": 2.5}, TypeError, "n_steps"),
        ({"duration": -1.0}, ValueError, "duration"),
        ({"duration": math.nan}, ValueError, "duration"),
    ],
)
def test_bad_arguments_raise_before_any_solve(tanks, kwargs, exc, match):
    ctrl, plant = _counting(tanks)
    with pytest.raises(exc, match=match):
        simulate(ctrl, plant, X0, **kwargs)
    assert ctrl.calls == [] and ctrl.resets == []


@pytest.mark.parametrize("x0", [[math.nan, 0.1], [0.1, math.inf], [0.1, 0.1, 0.1]])
def test_bad_initial_state_raises_before_any_solve(tanks, x0):
    ctrl, plant = _counting(tanks)
    with pytest.raises(ValueError, match="x0"):
        simulate(ctrl, plant, x0, n_steps=5)
    assert ctrl.calls == [] and ctrl.resets == []


def test_duration_rounds_up_to_whole_periods(tanks):
    ctrl, plant = _counting(tanks)
    ds = simulate(ctrl, plant, X0, duration=5 * tanks.tau + 0.1, apply_steps=M)
    assert ds.sizes["step"] == 6 and ds.sizes["update"] == 2
    ds = simulate(ctrl, plant, X0, duration=5 * tanks.tau, apply_steps=M)
    assert ds.sizes["step"] == 5 and ds.sizes["update"] == 1


def test_controller_sees_the_last_applied_input(tanks):
    ctrl = ScriptedController(tanks)
    ds = simulate(ctrl, Plant(tanks), X0, n_steps=N_STEPS, apply_steps=M, u_prev=[0.05])
    u = ds["u"].values
    np.testing.assert_array_equal(ctrl.u_prevs[0], [0.05])
    for i in range(1, len(ctrl.calls)):
        np.testing.assert_array_equal(ctrl.u_prevs[i], u[i * M - 1])
    np.testing.assert_array_equal(ds["u_init"].values, [0.05])
    with pytest.raises(ValueError, match="u_prev"):
        simulate(ctrl, Plant(tanks), X0, n_steps=2, u_prev=[9.0])  # outside [0, q_max]


def test_default_is_one_input_per_update(tanks):
    ctrl = ScriptedController(tanks)
    ds = simulate(ctrl, Plant(tanks), X0, n_steps=4)
    assert ds.sizes["update"] == 4 and ds.attrs["apply_steps"] == 1


def test_closed_loop_cost_is_the_cost_along_the_plant_trajectory(nominal_run, tanks):
    _, ds = nominal_run
    w = ds["w_true"].values
    X, U = ds["x"].values, ds["u"].values
    up = np.vstack([ds["u_init"].values[None, :], U[:-1]])
    stage = [float(tanks.stage(X[i + 1], U[i], w, up[i])) for i in range(U.shape[0])]
    np.testing.assert_allclose(ds["stage_cost"].values, stage, rtol=1e-12)
    expected = sum(stage) + float(tanks.terminal(X[-1], w))
    assert closed_loop_cost(ds) == pytest.approx(expected, rel=1e-12)
    assert run_summary(ds)["closed_loop_cost"] == pytest.approx(expected, rel=1e-12)
    assert math.isnan(closed_loop_cost(ds.drop_vars(["stage_cost", "terminal_cost"])))


def test_run_summary_per_constraint_figures(tanks):
    ctrl = ScriptedController(tanks)
    ctrl.known_u = lambda problem, t: np.full((problem.horizon, 1), problem.u_ub[0])
    ds = simulate(ctrl, Plant(tanks), X0, n_steps=20, apply_steps=M)
    s = run_summary(ds)
    c = ds["c"].values[:, 0]
    steps = int(np.sum(c > VIOLATION_TOL))
    assert steps > 0
    assert s["violation_steps_overflow"] == steps
    assert s["violation_time_overflow"] == pytest.approx(steps * tanks.tau)
    assert s["violation_max_overflow"] == pytest.approx(c.max())
    assert s["min_margin_overflow"] == pytest.approx(-c.max())
    assert s["failed_samples"] == 0 and s["fallbacks"] == 0


@pytest.mark.parametrize("model", ["cancer", "tanks"])
def test_worker_start_up_is_counted_apart_from_the_updates(model):
    # The first update used to pay for starting the batch workers and building their
    # solvers; simulate starts them before the loop and records that time apart.
    from snmpc.examples import cancer as cancer_example
    from snmpc.examples import tanks as tanks_example

    study = {"cancer": cancer_example, "tanks": tanks_example}[model].experiment()
    study = study.replace(n_samples=4, buffer_batches=1, certify_samples=0)
    p = study.problem
    ctrl = study.controller("clustered", n_jobs=2)
    try:
        plant = Plant(p, p.w_nominal)
        run = simulate(ctrl, plant, study.initial_state(0, 0), n_steps=3 * study.apply_steps,
                       apply_steps=study.apply_steps, seed=1)  # fmt: skip
        first = float(run["update_time"].values[0])
        assert run.attrs["startup_time"] > first  # spawning and imports take longer
        again = simulate(ctrl, plant, study.initial_state(0, 0), n_steps=study.apply_steps,
                         apply_steps=study.apply_steps, seed=1)  # fmt: skip
        assert again.attrs["startup_time"] == 0.0  # the workers are running already
    finally:
        ctrl.close()
    s = run_summary(run)
    assert s["startup_s"] == run.attrs["startup_time"]
    times = run["update_time"].values * 1e3
    assert s["update_ms_median"] == pytest.approx(np.median(times))
    assert s["update_ms_p95"] == pytest.approx(np.quantile(times, 0.95))
    nominal = simulate(study.controller("nominal"), plant, study.initial_state(0, 0),
                       n_steps=study.apply_steps, apply_steps=study.apply_steps)  # fmt: skip
    assert nominal.attrs["startup_time"] == 0.0


@pytest.mark.parametrize("model", ["cancer", "tanks"])
def test_the_plant_integrates_the_problems_dynamics_with_its_true_parameters(model, request):
    import casadi as ca

    p = request.getfixturevalue(model)
    w = p.w_nominal * np.linspace(0.9, 1.1, p.nw)  # not the nominal ones
    plant = Plant(p, w)
    # the reference: CVODES on the MX expression graph, the parameters as a parameter
    x, u, ws = ca.MX.sym("x", p.nx), ca.MX.sym("u", p.nu), ca.MX.sym("w", p.nw)
    ref = ca.integrator("ref", "cvodes", {"x": x, "u": u, "p": ws, "ode": p.f(x, u, ws)},
                        0.0, p.tau, {"abstol": 1e-12, "reltol": 1e-10})  # fmt: skip
    rng = np.random.default_rng(3)
    xk = np.asarray(X0 if model == "tanks" else [0.6, 0.8, 0.0, 0.0], dtype=float)
    for _ in range(5):
        uk = rng.uniform(p.u_lb, p.u_ub)
        want = np.asarray(ref(x0=xk, u=uk, p=w)["xf"]).ravel()
        got = plant.step(xk, uk)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(plant.advance(xk, uk, p.tau), got, rtol=1e-9, atol=1e-11)
        xk = got
    assert not np.allclose(plant.step(xk, uk), Plant(p).step(xk, uk))  # the true w matters
