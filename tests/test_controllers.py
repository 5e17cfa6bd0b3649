"""The Figure-1 pipeline: batch solves, buffer, selection, stochastic solve, in closed loop.

The selection is a strategy object: the built-in selectors and one written here pass
``check_selector``, and a scenario controller runs with the one written here.
"""

from __future__ import annotations

import numpy as np
import pytest

from snmpc import (
    ClusteredMPC,
    FullScenarioMPC,
    GaussianSampler,
    NominalMPC,
    Plant,
    RandomScenarioMPC,
    ScenarioMPC,
    UniformSampler,
    UnsupervisedMPC,
    simulate,
)
from snmpc.clustering import (
    AllSamplesSelector,
    RandomSelector,
    ScenarioSet,
    SupervisedSelector,
    UnsupervisedSelector,
    check_selector,
)
from snmpc.examples import tanks as tanks_mod
from snmpc.examples.cancer import X0, cancer_problem
from snmpc.nmpc import BatchSolver


@pytest.fixture(scope="module")
def problem():
    return cancer_problem()


@pytest.fixture(scope="module")
def gauss(problem):
    """The controllers' belief on the cancer example: the paper's 20 % Gaussian."""
    return GaussianSampler(problem.w_nominal, sigma=0.2)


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
    assert batch.n_failed == len(samples) == stats.n_failed
    assert batch.w.shape == (0, problem.nw)


def test_batch_labels_are_each_samples_own_optimum(problem, samples):
    from snmpc.nmpc import DeterministicNMPC

    batch, _ = BatchSolver(problem).solve(X0, samples[:2])
    det = DeterministicNMPC(problem)
    for j in range(2):
        sol = det.solve(X0, samples[j])
        assert batch.cost[j] == pytest.approx(sol.cost, rel=1e-6)
        np.testing.assert_allclose(batch.u[j], sol.u, atol=1e-4)


def test_clustered_update_runs_every_box_and_times_each(problem, gauss):
    ctrl = ClusteredMPC(problem, sampler=gauss, n_samples=6, buffer_batches=2, n_clusters=2)
    ctrl.reset(7)
    plan = ctrl.plan(X0, 0.0)
    assert plan.success
    assert plan.u.shape == (problem.horizon, problem.nu)
    assert np.all(plan.u >= problem.u_lb - 1e-9) and np.all(plan.u <= problem.u_ub + 1e-9)
    for part in ("batch", "clustering", "solve", "update"):
        assert plan.timings[part] > 0.0
    assert plan.timings["update"] >= plan.timings["batch"] + plan.timings["clustering"]
    assert plan.report.buffer_size == 6 and plan.report.n_scenarios <= 2
    ctrl.plan(X0, 1.0)
    ctrl.plan(X0, 2.0)
    assert ctrl.buffer.n_batches == 2  # q = 2: the first batch was evicted
    assert [b.t for b in ctrl.buffer.batches] == [1.0, 2.0]


def test_same_seed_same_closed_loop_whatever_the_workers(problem, gauss):
    kw = dict(n_samples=4, buffer_batches=2, n_clusters=2)
    plant = Plant(problem, problem.w_nominal * 1.05)
    a = simulate(
        ClusteredMPC(problem, sampler=gauss, **kw), plant, X0, n_steps=10, apply_steps=5, seed=11
    )
    b = simulate(
        ClusteredMPC(problem, sampler=gauss, **kw), plant, X0, n_steps=10, apply_steps=5, seed=11
    )
    with ClusteredMPC(problem, sampler=gauss, n_jobs=2, **kw) as ctrl:
        c = simulate(ctrl, plant, X0, n_steps=10, apply_steps=5, seed=11)
    d = simulate(
        ClusteredMPC(problem, sampler=gauss, **kw), plant, X0, n_steps=10, apply_steps=5, seed=12
    )
    np.testing.assert_array_equal(a["u"].values, b["u"].values)
    np.testing.assert_array_equal(a["u"].values, c["u"].values)
    np.testing.assert_array_equal(a["x"].values, c["x"].values)
    assert not np.array_equal(a["info_objective"].values, d["info_objective"].values)


def test_all_samples_failing_falls_back_on_the_nominal_scenario(problem, gauss):
    ctrl = ClusteredMPC(problem, sampler=gauss, n_samples=3, buffer_batches=1, n_clusters=1)
    ctrl.batch = BatchSolver(problem, solver_options={"ipopt.max_iter": 1})
    ctrl.reset(0)
    plan = ctrl.plan(X0, 0.0)
    assert plan.report.failed_samples == 3
    assert plan.report.n_scenarios == 1
    assert plan.success  # the stochastic problem itself still converges


def test_failed_stochastic_solve_applies_the_shifted_previous_plan(problem, gauss):
    ctrl = ClusteredMPC(problem, sampler=gauss, n_samples=3, buffer_batches=1, n_clusters=1)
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
def test_baselines_select_as_documented(problem, gauss, cls, n_scen):
    kw = {} if cls is FullScenarioMPC else {"n_clusters": 2}
    ctrl = cls(problem, sampler=gauss, n_samples=4, buffer_batches=2, **kw)
    ctrl.reset(5)
    ctrl.plan(X0, 0.0)
    plan = ctrl.plan(X0, 1.0)
    assert plan.success
    assert plan.report.n_scenarios == n_scen
    assert ctrl.stochastic.n_scenarios == n_scen


def test_bad_settings_are_refused_before_any_solve(problem, gauss):
    with pytest.raises(ValueError, match="n_clusters=9 exceeds the buffer size"):
        ClusteredMPC(problem, sampler=gauss, n_clusters=9, n_samples=4, buffer_batches=2)
    with pytest.raises(ValueError, match="n_samples"):
        ClusteredMPC(problem, sampler=gauss, n_samples=0)
    with pytest.raises(ValueError, match="buffer_batches"):
        ClusteredMPC(problem, sampler=gauss, buffer_batches=0)
    with pytest.raises(ValueError, match="eps_g"):
        ClusteredMPC(problem, sampler=gauss, eps_g=1.0)
    with pytest.raises(ValueError, match="sigma"):
        GaussianSampler(problem.w_nominal, sigma=-0.1)
    with pytest.raises(TypeError, match="fit_predict"):
        ClusteredMPC(problem, sampler=gauss, clusterer=object())
    with pytest.raises(ValueError, match="sampler draws 2 parameters"):
        ClusteredMPC(problem, sampler=GaussianSampler(np.ones(2)))
    with pytest.raises(TypeError, match="sampler"):
        ClusteredMPC(problem)  # the controllers' belief is never implied
    with pytest.raises(
        ValueError,
        match=r"sampler: <lambda>\(rng, 2\) returned shape \(2, 12\), expected \(2, 13\)",
    ):
        ClusteredMPC(problem, sampler=lambda rng, n: np.ones((n, 12)))
    with pytest.raises(TypeError, match="selector must have"):
        ScenarioMPC(problem, object(), sampler=gauss)


# --------------------------------------------------------------------------- selectors


class HeaviestCluster:
    """A selection rule of a user's own: the heaviest supervised cluster, as one scenario
    with its variances (a cautious, cheap rule: one prediction per update)."""

    def __init__(self, n_clusters: int = 3) -> None:
        self.inner = SupervisedSelector(n_clusters)

    def max_scenarios(self, buffer_size: int) -> int:
        return 1

    def select(self, data, rng) -> ScenarioSet:
        sc = self.inner.select(data, rng)
        k = int(np.argmax(sc.weights))
        return ScenarioSet(
            w=sc.w[k : k + 1],
            weights=np.ones(1),
            var_cost=sc.var_cost[k : k + 1],
            var_g=sc.var_g[k : k + 1],
        )


@pytest.mark.parametrize(
    "selector",
    [SupervisedSelector(3), UnsupervisedSelector(2), RandomSelector(4), AllSamplesSelector(),
     HeaviestCluster()],
    ids=lambda s: type(s).__name__,
)  # fmt: skip
def test_selectors_pass_the_checks(selector):
    check_selector(selector)


class TooMany(HeaviestCluster):
    def max_scenarios(self, buffer_size: int) -> int:
        return 1 if buffer_size > 1 else 0


class Draws(HeaviestCluster):
    def select(self, data, rng):
        rng.random()  # a draw the controller's later samples would feel ... reproducibly
        return super().select(data, rng)


class Changes(HeaviestCluster):
    def select(self, data, rng):
        return super().select(data, np.random.default_rng())  # not from the given rng


def test_check_selector_catches_broken_rules():
    with pytest.raises(TypeError, match="select method"):
        check_selector(type("NoSelect", (), {"max_scenarios": lambda self, n: 1})())
    with pytest.raises(ValueError, match=r"max_scenarios\(1\) must be an integer >= 1"):
        check_selector(TooMany())
    check_selector(Draws())  # drawing from the given generator is allowed

    class Wrong(HeaviestCluster):
        def select(self, data, rng):
            return "scenarios"

    with pytest.raises(TypeError, match="must return a ScenarioSet"):
        check_selector(Wrong())

    class More(HeaviestCluster):
        def select(self, data, rng):
            return SupervisedSelector(2).select(data, rng)

    with pytest.raises(ValueError, match="more than max_scenarios"):
        check_selector(More())


@pytest.mark.parametrize("model", ["cancer", "tanks"])
def test_a_selector_of_ones_own_runs_in_the_scenario_controller(model, problem, gauss):
    if model == "cancer":
        p, x0, sampler, n_steps, m = problem, X0, gauss, 10, 5
    else:
        p = tanks_mod.tanks_problem(horizon=8)
        x0, sampler, n_steps, m = tanks_mod.X0, UniformSampler.relative(p.w_nominal, 0.2), 6, 1
    ctrl = ScenarioMPC(p, HeaviestCluster(2), sampler=sampler, n_samples=4, buffer_batches=2,
                       name="heaviest")  # fmt: skip
    assert ctrl.stochastic.n_scenarios == 1 and ctrl.name == "heaviest"
    run = simulate(ctrl, Plant(p, p.w_nominal * 1.1), x0, n_steps=n_steps, apply_steps=m, seed=3)
    assert run.attrs["controller"] == "heaviest"
    assert bool(run["success"].all())
    np.testing.assert_array_equal(run["info_n_scenarios"].values, 1.0)
    # the same rule through ClusteredMPC's own selection differs: it keeps 2 clusters
    clustered = ClusteredMPC(p, sampler=sampler, n_clusters=2, n_samples=4, buffer_batches=2)
    other = simulate(clustered, Plant(p, p.w_nominal * 1.1), x0, n_steps=n_steps, apply_steps=m,
                     seed=3)  # fmt: skip
    assert other["info_n_scenarios"].values.max() == 2.0


# --------------------------------------------------------------------------- back-off


def test_the_backoff_calibration_is_the_quantile_of_the_excess(problem, gauss):
    from snmpc import BackoffMPC
    from snmpc.nmpc import DeterministicNMPC

    delta = BackoffMPC.calibrate(problem, X0, gauss, eps_g=0.2, n_draws=50, seed=4, rho=1e7)
    nmpc = DeterministicNMPC(problem, rho=1e7)
    plan = nmpc.solve(X0)
    W = gauss.sample(np.random.default_rng(4), 50)
    g0 = nmpc.transcription.evaluate(X0, plan.u, problem.w_nominal)[1]
    excess = [nmpc.transcription.evaluate(X0, plan.u, w)[1] - g0 for w in W]
    np.testing.assert_allclose(delta, np.maximum(0, np.quantile(excess, 0.8, axis=0)))
    assert delta[0] > 0  # on the cancer example the lymphocytes vary across patients
    with pytest.raises(ValueError, match=r"delta must be >= 0, got \[-0.1\]"):
        BackoffMPC(problem, delta=[-0.1])


@pytest.mark.parametrize("model", ["cancer", "bioreactor"])
def test_a_backoff_keeps_the_nominal_prediction_that_far_from_the_bound(model, problem, gauss):
    from pathlib import Path

    from snmpc import BackoffMPC
    from snmpc.experiment import load_experiment

    if model == "cancer":  # a state where the lymphocyte bound limits the chemotherapy
        p, x0, rho = problem, np.array([0.8, 0.09, 0.3, 0.8]), 1e7
    else:
        root = Path(__file__).resolve().parent
        e = load_experiment(f"{root / 'studies' / 'bioreactor.py'}:experiment")
        p, x0, rho = e.problem, e.initial_state(0), 1e4
    delta = np.full(p.nc, 0.02)
    plain = NominalMPC(p, rho=rho).plan(x0, 0.0)
    backed = BackoffMPC(p, delta=delta, rho=rho).plan(x0, 0.0)
    tr = BackoffMPC(p, delta=delta, rho=rho).nmpc.transcription
    g_plain = tr.evaluate(x0, plain.u, p.w_nominal)[1]
    g_backed = tr.evaluate(x0, backed.u, p.w_nominal)[1]
    assert np.all(g_backed + delta <= backed.slack.max() + 1e-6)
    assert np.all(g_backed <= g_plain + 1e-9) and np.any(g_backed < g_plain - 1e-3)


# --------------------------------------------------------------------------- readings


def _model(name, problem, gauss):
    if name == "cancer":
        return problem, X0, gauss, 5
    p = tanks_mod.tanks_problem(horizon=8)
    return p, tanks_mod.X0, UniformSampler.relative(p.w_nominal, 0.2), 1


class _Recorder:
    """The supervised selection, recording the samples ``w`` it is given."""

    def __init__(self) -> None:
        self.inner, self.seen = SupervisedSelector(2), []

    def max_scenarios(self, n_b):
        return self.inner.max_scenarios(n_b)

    def select(self, data, rng):
        self.seen.append(np.array(data.w))
        return self.inner.select(data, rng)


@pytest.mark.parametrize("model", ["cancer", "tanks"])
def test_the_previous_buffer_reading_selects_from_the_batches_before(model, problem, gauss):
    p, x0, sampler, m = _model(model, problem, gauss)
    seen = {}
    for reading in ("current", "previous"):
        rec = _Recorder()
        ctrl = ScenarioMPC(p, rec, sampler=sampler, n_samples=4, buffer_batches=2,
                           buffer_reading=reading)  # fmt: skip
        simulate(ctrl, Plant(p, p.w_nominal), x0, n_steps=3 * m, apply_steps=m, seed=2)
        seen[reading] = rec.seen
    cur, prev = seen["current"], seen["previous"]
    # the same draws either way: batch k is rows 4k..4k+3 of the current reading's data
    batches = [cur[0], cur[1][4:], cur[2][4:]]
    np.testing.assert_array_equal(prev[0], batches[0])  # the first update: its own batch
    np.testing.assert_array_equal(prev[1], batches[0])  # then only what came before
    np.testing.assert_array_equal(prev[2], np.concatenate(batches[:2]))
    assert len(cur[2]) == 8  # q = 2 batches of 4, the current one in them
    with pytest.raises(ValueError, match="buffer_reading"):
        ClusteredMPC(p, sampler=sampler, buffer_reading="last")


@pytest.mark.parametrize("model", ["cancer", "tanks"])
def test_standardization_can_be_switched_off(model, problem, gauss):
    p, x0, sampler, m = _model(model, problem, gauss)
    on = ClusteredMPC(p, sampler=sampler, n_clusters=2, n_samples=6, buffer_batches=1)
    off = ClusteredMPC(p, sampler=sampler, n_clusters=2, n_samples=6, buffer_batches=1,
                       standardize=False)  # fmt: skip
    assert on.selector.standardize is True and off.selector.standardize is False
    runs = [simulate(c, Plant(p, p.w_nominal), x0, n_steps=2 * m, apply_steps=m, seed=1)
            for c in (on, off)]  # fmt: skip
    assert all(bool(r["success"].all()) for r in runs)
    with pytest.raises(TypeError, match="standardize must be a bool"):
        ClusteredMPC(p, sampler=sampler, standardize="no")


@pytest.mark.parametrize("model", ["cancer", "tanks"])
def test_n_init_sets_the_kmeans_initializations_of_every_update(model, problem, gauss, monkeypatch):
    import snmpc._kmeans as kmeans

    p, x0, sampler, m = _model(model, problem, gauss)
    seeded = []
    plusplus = kmeans._plusplus

    def counted_plusplus(X, k, n_init, rng):
        seeded.append(n_init)
        return plusplus(X, k, n_init, rng)

    monkeypatch.setattr(kmeans, "_plusplus", counted_plusplus)
    for n_init in (1, 3):
        seeded.clear()
        ctrl = ClusteredMPC(p, sampler=sampler, n_clusters=2, n_samples=6, buffer_batches=1,
                            n_init=n_init)  # fmt: skip
        run = simulate(ctrl, Plant(p, p.w_nominal), x0, n_steps=2 * m, apply_steps=m, seed=1)
        assert bool(run["success"].all()) and seeded
        assert set(seeded) == {n_init}
    with pytest.raises(ValueError, match="n_init must be >= 1, got 0"):
        ClusteredMPC(p, sampler=sampler, n_init=0)


@pytest.mark.parametrize("model", ["cancer", "tanks"])
def test_a_stepwise_slack_relaxes_each_step_on_its_own(model, problem, gauss):
    from snmpc.nmpc import DeterministicNMPC

    p, x0, _, _ = _model(model, problem, gauss)
    # a start that violates the constraint whatever the inputs: lymphocytes below their
    # bound (they fall further), an upper tank above its rim (it drains)
    x0 = np.array(x0, dtype=float)
    x0[1 if model == "cancer" else 0] = 0.03 if model == "cancer" else 2.0
    vec = DeterministicNMPC(p, slack="vector", rho=1.0)
    step = DeterministicNMPC(p, slack="stepwise", rho=1.0)
    assert vec.transcription.n_slack == p.nc and step.transcription.n_slack == p.horizon
    sol = step.solve(x0, p.w_nominal)
    assert sol.success and sol.slack.shape == (p.horizon,)
    tr = step.transcription
    C = np.asarray(tr.rollout(x0, sol.u.T, p.w_nominal, p.check_previous_input(None))[2])
    worst = np.maximum(0.0, C.max(axis=0))  # per step, over the constraint components
    assert worst[0] > 1e-3 and np.ptp(worst) > 1e-3  # violated, by different amounts
    # each step's slack covers that step's violation, and no more (it costs)
    np.testing.assert_allclose(sol.slack, worst, atol=1e-3 * worst.max())


def test_the_clustering_thread_limit_leaves_the_other_threads_and_blas_alone():
    """The background thread of mode="async" clusters on one OpenMP thread; the main
    thread's solves keep every thread, of OpenMP and of BLAS."""
    import threading

    threadpoolctl = pytest.importorskip("threadpoolctl")
    from snmpc._controllers import _one_thread

    def counts():
        return sorted((i["user_api"], i["num_threads"]) for i in threadpoolctl.threadpool_info())

    before = counts()
    with _one_thread():
        inside = counts()
    assert all(n == 1 for api, n in inside if api == "openmp")
    assert [c for c in inside if c[0] == "blas"] == [c for c in before if c[0] == "blas"]
    held, release = threading.Event(), threading.Event()

    def background():
        with _one_thread():
            held.set()
            release.wait(10)

    thread = threading.Thread(target=background)
    thread.start()
    held.wait(10)
    try:
        assert counts() == before  # seen from the main thread while the other holds it
    finally:
        release.set()
        thread.join()
