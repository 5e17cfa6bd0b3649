"""The Figure-1 pipeline: batch solves, buffer, selection, stochastic solve, in closed loop."""

from __future__ import annotations

import numpy as np
import pytest

from snmpc import GaussianSampler, Plant, simulate
from snmpc._batch import BatchSolver
from snmpc._controllers import (
    ClusteredMPC,
    FullScenarioMPC,
    RandomScenarioMPC,
    UnsupervisedMPC,
)
from snmpc._experiment import Settings, make_controller
from snmpc.examples.cancer import X0, cancer_problem


@pytest.fixture(scope="module")
def problem():
    return cancer_problem()


@pytest.fixture(scope="module")
def samples(problem):
    return GaussianSampler(problem.w_nominal).sample(np.random.default_rng(3), 6)


def test_batch_results_do_not_depend_on_the_number_of_workers(problem, samples):
    serial, _ = BatchSolver(problem, n_jobs=1).solve(X0, samples, t=1.0)
    with BatchSolver(problem, n_jobs=2) as par:
        parallel, _ = par.solve(X0, samples, t=1.0)
        again, _ = par.solve(X0, samples, t=2.0)  # the workers (and solvers) are reused
    for field in ("w", "u", "cost", "g"):
        np.testing.assert_array_equal(getattr(serial, field), getattr(parallel, field))
    np.testing.assert_array_equal(serial.u, again.u)
    assert parallel.t == 1.0 and again.t == 2.0
    assert serial.n_failed == 0 and len(serial.cost) == len(samples)


def test_batch_keeps_failed_samples_out_and_counts_them(problem, samples):
    solver = BatchSolver(problem, solver_options={"ipopt.max_iter": 1})
    batch, stats = solver.solve(X0, samples)
    assert batch.n_failed == len(samples) == stats["n_failed"]
    assert batch.w.shape == (0, problem.nw)


def test_batch_labels_are_each_samples_own_optimum(problem, samples):
    from snmpc import DeterministicNMPC

    batch, _ = BatchSolver(problem).solve(X0, samples[:2])
    det = DeterministicNMPC(problem)
    for j in range(2):
        sol = det.solve(X0, samples[j])
        assert batch.cost[j] == pytest.approx(sol.cost, rel=1e-6)
        np.testing.assert_allclose(batch.u[j], sol.u, atol=1e-4)


def test_clustered_update_runs_every_box_and_times_each(problem):
    ctrl = ClusteredMPC(problem, n_samples=6, buffer_batches=2, n_clusters=2)
    ctrl.reset(7)
    plan = ctrl.plan(X0, 0.0)
    assert plan.success
    assert plan.u.shape == (problem.horizon, problem.nu)
    assert np.all(plan.u >= problem.u_lb - 1e-9) and np.all(plan.u <= problem.u_ub + 1e-9)
    for part in ("batch", "clustering", "solve", "update"):
        assert plan.timings[part] > 0.0
    assert plan.timings["update"] >= plan.timings["batch"] + plan.timings["clustering"]
    assert plan.info["buffer_size"] == 6 and plan.info["n_scenarios"] <= 2
    ctrl.plan(X0, 1.0)
    ctrl.plan(X0, 2.0)
    assert ctrl.buffer.n_batches == 2  # q = 2: the first batch was evicted
    assert [b.t for b in ctrl.buffer.batches] == [1.0, 2.0]


def test_same_seed_same_closed_loop_whatever_the_workers(problem):
    kw = dict(n_samples=4, buffer_batches=2, n_clusters=2)
    plant = Plant(problem, problem.w_nominal * 1.05)
    a = simulate(ClusteredMPC(problem, **kw), plant, X0, n_steps=10, seed=11)
    b = simulate(ClusteredMPC(problem, **kw), plant, X0, n_steps=10, seed=11)
    with ClusteredMPC(problem, n_jobs=2, **kw) as ctrl:
        c = simulate(ctrl, plant, X0, n_steps=10, seed=11)
    d = simulate(ClusteredMPC(problem, **kw), plant, X0, n_steps=10, seed=12)
    np.testing.assert_array_equal(a["u"].values, b["u"].values)
    np.testing.assert_array_equal(a["u"].values, c["u"].values)
    np.testing.assert_array_equal(a["x"].values, c["x"].values)
    assert not np.array_equal(a["info_objective"].values, d["info_objective"].values)


def test_all_samples_failing_falls_back_on_the_nominal_scenario(problem):
    ctrl = ClusteredMPC(problem, n_samples=3, buffer_batches=1, n_clusters=1)
    ctrl.batch = BatchSolver(problem, solver_options={"ipopt.max_iter": 1})
    ctrl.reset(0)
    plan = ctrl.plan(X0, 0.0)
    assert plan.info["failed_samples"] == 3
    assert plan.info["n_scenarios"] == 1
    assert plan.success  # the stochastic problem itself still converges


def test_failed_stochastic_solve_applies_the_shifted_previous_plan(problem):
    ctrl = ClusteredMPC(problem, n_samples=3, buffer_batches=1, n_clusters=1)
    ctrl.reset(0)
    first = ctrl.plan(X0, 0.0)
    assert first.success
    ctrl.stochastic = type(ctrl.stochastic)(
        problem, n_scenarios=1, solver_options={"ipopt.max_iter": 1}
    )
    second = ctrl.plan(X0, 0.4)  # two periods later
    assert not second.success
    np.testing.assert_array_equal(second.u[:-2], first.u[2:])
    np.testing.assert_array_equal(second.u[-2:], np.repeat(first.u[-1:], 2, axis=0))


@pytest.mark.parametrize(
    ("cls", "n_scen"),
    [(UnsupervisedMPC, 2), (RandomScenarioMPC, 2), (FullScenarioMPC, 8)],
)
def test_baselines_select_as_documented(problem, cls, n_scen):
    ctrl = cls(problem, n_samples=4, buffer_batches=2, n_clusters=2)
    ctrl.reset(5)
    ctrl.plan(X0, 0.0)
    plan = ctrl.plan(X0, 1.0)
    assert plan.success
    assert plan.info["n_scenarios"] == n_scen
    assert ctrl.stochastic.n_scenarios == n_scen


def test_bad_settings_are_refused_before_any_solve(problem):
    with pytest.raises(ValueError, match="n_clusters=9 exceeds the buffer size"):
        ClusteredMPC(problem, n_clusters=9, n_samples=4, buffer_batches=2)
    with pytest.raises(ValueError, match="n_samples"):
        ClusteredMPC(problem, n_samples=0)
    with pytest.raises(ValueError, match="buffer_batches"):
        ClusteredMPC(problem, buffer_batches=0)
    with pytest.raises(ValueError, match="eps_g"):
        ClusteredMPC(problem, eps_g=1.0)
    with pytest.raises(ValueError, match="sigma"):
        GaussianSampler(problem.w_nominal, sigma=-0.1)
    with pytest.raises(TypeError, match="fit_predict"):
        ClusteredMPC(problem, clusterer=object())
    with pytest.raises(ValueError, match="sampler draws 2 parameters"):
        ClusteredMPC(problem, sampler=GaussianSampler(np.ones(2)))
    for bad, match in [
        ({"eps_j": 0.0}, "eps_j"),
        ({"eps_g": 1.2}, "eps_g"),
        ({"n_clusters": 101}, "n_clusters=101"),
        ({"n_samples": 0}, "n_samples"),
        ({"buffer_batches": 0}, "buffer_batches"),
        ({"sigma": -0.2}, "sigma"),
        ({"apply_steps": 11}, "apply_steps"),
    ]:
        with pytest.raises(ValueError, match=match):
            Settings(**bad)
    with pytest.raises(ValueError, match="unknown controller 'mpc'"):
        make_controller("mpc", problem, Settings())
