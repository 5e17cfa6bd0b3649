"""Disturbances the controller does not know, drifting true parameters, and signals drawn
per run: on two models of different fields (tanks: process control; bioreactor:
biochemical engineering)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import snmpc
from snmpc.examples.bioreactor import bioreactor_problem
from snmpc.examples.tanks import tanks_problem
from snmpc.experiment import run_campaign
from snmpc.experiment._storage import read_run, run_path
from snmpc.nmpc import DeterministicNMPC

MODELS = {"tanks": tanks_problem, "bioreactor": bioreactor_problem}
#: The state an additive disturbance enters (the upper tank's level; the substrate).
STATE = {"tanks": 0, "bioreactor": 1}


def _box(problem: snmpc.Problem) -> snmpc.UniformSampler:
    """A disturbance of each period moves the state by up to 5 % of its scale."""
    return snmpc.UniformSampler([-0.05 / problem.tau], [0.05 / problem.tau])


def _disturbed(pr: snmpc.Problem, j: int, every: str = "period", horizon: int | None = None):
    """``pr`` with an additive disturbance ``x_scale[j] * d`` on the rate of state ``j``."""
    B = ca.DM.zeros(pr.nx, 1)
    B[j] = pr.x_scale[j]
    return snmpc.Problem(
        states=pr.states, inputs=pr.inputs,
        parameters=dict(zip(pr.parameters, pr.w_nominal.tolist(), strict=True)),
        dynamics=lambda x, u, w, d: pr.f(x, u, w) + B * d[0],
        stage_cost=lambda x, u, w, u_prev: pr.stage(x, u, w, u_prev),
        terminal_cost=lambda x, w: pr.terminal(x, w),
        path_constraints=lambda x, u, w: pr.constraints(x, u, w),
        constraint_names=pr.constraint_names,
        tau=pr.tau, horizon=pr.horizon if horizon is None else horizon, u_lb=pr.u_lb,
        u_ub=pr.u_ub, x_lb=pr.x_lb.tolist(), x_ub=pr.x_ub.tolist(),
        x_scale=pr.x_scale.tolist(), u_scale=pr.u_scale.tolist(), substeps=pr.substeps,
        name=pr.name, disturbances={"load": 0.0}, disturbance_sampler=_box(pr),
        disturbance_every=every,
    )  # fmt: skip


def _x0(pr: snmpc.Problem) -> np.ndarray:
    lb = np.where(np.isfinite(pr.x_lb), pr.x_lb, 0.0)
    return np.maximum(lb, 0.5 * pr.x_scale)


@pytest.fixture(params=sorted(MODELS))
def model(request):
    pr = MODELS[request.param]()
    return pr, _disturbed(pr, STATE[request.param])


def _cvodes_step(problem: snmpc.Problem, x, u, column) -> np.ndarray:
    """One period of the model's own dynamics at the model's vector ``column``, by hand."""
    xs = ca.SX.sym("x", problem.nx)
    F = ca.integrator(
        "hand", "cvodes", {"x": xs, "ode": problem.f(xs, u, column)}, 0.0, problem.tau,
        {"abstol": 1e-12, "reltol": 1e-10},
    )  # fmt: skip
    return np.asarray(F(x0=x)["xf"]).reshape(-1)


# -- problems without disturbances ---------------------------------------------------------
def test_a_problem_without_disturbances_keeps_its_functions_and_fingerprint(model):
    pr, dist = model
    assert pr.n_disturbances == 0 and pr.f.size1_in(2) == pr.nw
    assert dist.n_disturbances == 1 and dist.f.size1_in(2) == pr.nw + 1
    assert pr.stage_parameters(pr.w_nominal, np.zeros(0)) is pr.w_nominal
    assert tanks_problem().fingerprint().startswith("ca13532731f8")
    assert dist.fingerprint() != pr.fingerprint()
    plant = snmpc.Plant(pr)
    assert not plant.draws and not plant.drifts
    run = snmpc.simulate(snmpc.NominalMPC(pr), plant, _x0(pr), n_steps=1, seed=0)
    assert "d" not in run and "w_period" not in run and "disturbance" not in run.coords


# -- the plant sees them -------------------------------------------------------------------
def test_the_plant_moves_with_the_disturbances_it_records(model):
    pr, dist = model
    run = snmpc.simulate(snmpc.NominalMPC(dist), snmpc.Plant(dist), _x0(pr), n_steps=4, seed=5)
    D, X, U = run["d"].values, run["x"].values, run["u"].values
    assert D.shape == (4, 1) and list(run["disturbance"].values) == ["load"]
    assert len(np.unique(D)) == 4 and np.all(np.abs(D) <= 0.05 / pr.tau)
    for k in range(4):  # the recorded disturbance, held over the period, gives the state
        column = np.concatenate([pr.w_nominal, D[k]])
        np.testing.assert_allclose(X[k + 1], _cvodes_step(dist, X[k], U[k], column), rtol=1e-7)
    # and without it the same inputs give another trajectory
    undisturbed = snmpc.Plant(pr).run(X[0], U)
    assert np.max(np.abs(undisturbed[1:, STATE_OF[pr.name]] - X[1:, STATE_OF[pr.name]])) > 1e-6


STATE_OF = {MODELS[k]().name: v for k, v in STATE.items()}


def test_a_disturbance_drawn_per_run_is_held_over_the_run(model):
    pr, _ = model
    dist = _disturbed(pr, STATE_OF[pr.name], every="run")
    plant = snmpc.Plant(dist, seed=3)
    _, D = plant.history(5)
    assert np.all(D == D[0]) and D[0, 0] != 0.0
    _, D2 = snmpc.Plant(dist, seed=4).history(5)
    assert D2[0, 0] != D[0, 0]


def test_the_plants_draws_come_from_the_runs_seed_whatever_the_controller(model):
    pr, dist = model
    x0 = _x0(pr)

    def run(ctrl, seed):
        return snmpc.simulate(ctrl, snmpc.Plant(dist), x0, n_steps=3, seed=seed)

    const = snmpc.ConstantInputs(dist, u=0.5 * (pr.u_lb + pr.u_ub))
    nominal = {seed: run(snmpc.NominalMPC(dist), seed) for seed in (1, 2)}
    for seed in (1, 2):  # paired: the same disturbances under every controller
        np.testing.assert_array_equal(nominal[seed]["d"].values, run(const, seed)["d"].values)
    assert not np.array_equal(nominal[1]["d"].values, nominal[2]["d"].values)
    again = run(snmpc.NominalMPC(dist), 1)
    np.testing.assert_array_equal(again["d"].values, nominal[1]["d"].values)
    np.testing.assert_array_equal(again["x"].values, nominal[1]["x"].values)


def test_the_plants_draw_of_a_period_does_not_depend_on_the_order_asked(model):
    _, dist = model
    a, b = snmpc.Plant(dist, seed=7), snmpc.Plant(dist, seed=7)
    late = b.disturbance_at(3 * dist.tau)
    _, D = a.history(4)
    assert D[3, 0] == late[0]
    x, u = _x0(dist), dist.u_lb
    held = snmpc.Plant(dist, seed=1).step(x, u, 0.0, d=[0.0])  # d given: no draw
    np.testing.assert_array_equal(a.step(x, u, 0.0, d=[0.0]), held)
    assert not np.array_equal(a.step(x, u, 0.0), held)


# -- the controller told their distribution ------------------------------------------------
def test_a_scenario_controller_told_the_distribution_plans_over_scenarios_carrying_it(model):
    pr, dist = model
    dist = _disturbed(pr, STATE_OF[pr.name], horizon=6)
    N = dist.horizon
    box = snmpc.UniformSampler.relative(dist.w_nominal, 0.1)
    seen = {}
    for told in (False, True):
        ctrl = snmpc.ClusteredMPC(
            dist, sampler=box, n_samples=8, n_clusters=3,
            disturbance_sampler=dist.disturbance_sampler if told else None,
        )  # fmt: skip
        solve = ctrl.stochastic.solve
        scenarios = []

        def spy(x, sc, _solve=solve, _seen=scenarios, **kw):
            _seen.append(sc.w.copy())
            return _solve(x, sc, **kw)

        ctrl.stochastic.solve = spy
        ctrl.reset(0)
        ctrl.plan(_x0(pr), 0.0)
        seen[told] = (scenarios[0], ctrl.buffer.data())
    W, _ = seen[False]
    assert W.shape[1] == dist.nw
    W, _ = seen[True]
    assert W.shape == (3, dist.nw + N)
    D = W[:, dist.nw :]
    # each scenario its own sequence, inside the distribution's box, not the nominal one
    assert np.all(np.abs(D) <= 0.05 / pr.tau) and len(np.unique(D.round(12))) == D.size
    # the draws: the parameters, then the disturbances, from the controller's generator
    rng = np.random.default_rng(0)
    W_batch = box.sample(rng, 8)
    D_batch = dist.disturbance_sequences(rng, 8)
    # the centers of the clustering are means of batch samples: inside their hull
    assert np.all(D.min(axis=0) >= D_batch.min(axis=0) - 1e-12)
    assert np.all(D.max(axis=0) <= D_batch.max(axis=0) + 1e-12)
    assert W_batch.shape == (8, dist.nw)


def test_the_prediction_holds_each_periods_disturbance_over_it(model):
    pr, dist = model
    dist = _disturbed(pr, STATE_OF[pr.name], horizon=5)
    nmpc = DeterministicNMPC(dist)
    x0 = _x0(pr)
    D = dist.disturbance_sequences(np.random.default_rng(2), 1)[0]
    sol = nmpc.solve(x0, np.concatenate([dist.w_nominal, D]))
    x = x0
    for k in range(dist.horizon):  # the controller's RK4, by hand, with d(t_k) over period k
        x = np.asarray(dist.step(x, sol.u[k], np.concatenate([dist.w_nominal, [D[k]]])))
        x = x.reshape(-1)
        np.testing.assert_allclose(sol.x[k + 1], x, rtol=1e-6, atol=1e-8)
    nominal = nmpc.solve(x0)
    assert np.max(np.abs(nominal.x - sol.x)) > 1e-6


def test_a_disturbance_drawn_per_run_is_one_value_over_each_scenarios_horizon(model):
    pr, _ = model
    dist = _disturbed(pr, STATE_OF[pr.name], every="run", horizon=4)
    D = dist.disturbance_sequences(np.random.default_rng(0), 3)
    assert D.shape == (3, 4) and np.all(D == D[:, :1]) and len(np.unique(D[:, 0])) == 3


# -- drift ---------------------------------------------------------------------------------
def test_a_drifting_plant_moves_with_its_parameters_of_each_period(model):
    pr, _ = model
    grow = np.linspace(1.0, 1.3, pr.nw)

    def drift(t):
        return pr.w_nominal * grow ** (t / pr.tau)

    plant = snmpc.Plant(pr, drift=drift)
    run = snmpc.simulate(snmpc.NominalMPC(pr), plant, _x0(pr), n_steps=3, seed=0)
    W = run["w_period"].values
    np.testing.assert_allclose(W, [drift(k * pr.tau) for k in range(3)], rtol=1e-14)
    X, U = run["x"].values, run["u"].values
    for k in range(3):
        np.testing.assert_allclose(
            X[k + 1], snmpc.Plant(pr, W[k]).step(X[k], U[k]), rtol=1e-9, atol=1e-12
        )
    stage, _ = snmpc.Plant(pr, W[0]).costs(X[:2], U[:1])
    assert run["stage_cost"].values[0] == pytest.approx(stage[0], rel=1e-12)


def test_a_random_walk_of_the_parameters_is_reproducible_and_keeps_their_signs(model):
    pr, _ = model
    a = snmpc.Plant(pr, drift=0.2, seed=11).history(6)[0]
    b = snmpc.Plant(pr, drift=0.2, seed=11).history(6)[0]
    c = snmpc.Plant(pr, drift=0.2, seed=12).history(6)[0]
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    np.testing.assert_array_equal(a[0], pr.w_nominal)
    assert np.all(np.sign(a) == np.sign(pr.w_nominal)) and len(np.unique(a[:, 0])) == 6
    steps = np.diff(np.log(a / pr.w_nominal), axis=0)
    assert 0.02 < np.std(steps) < 1.0  # sigma = 0.2 per period, 15 log-steps


# -- validation ----------------------------------------------------------------------------
def _bad(**change):
    base = dict(
        states=["x"], inputs=["u"], parameters={"a": 1.0},
        dynamics=lambda x, u, w, d: -w[0] * x + u + d[0],
        stage_cost=lambda x, u, w: x[0] ** 2, tau=0.1, horizon=3, u_lb=[-1.0], u_ub=[1.0],
        disturbances={"load": 0.0}, disturbance_sampler=snmpc.UniformSampler([-1.0], [1.0]),
    )  # fmt: skip
    base.update(change)
    return snmpc.Problem(**base)


@pytest.mark.parametrize(
    ("change", "error", "text"),
    [
        ({"disturbance_sampler": None}, ValueError, "need disturbance_sampler"),
        ({"disturbances": None}, ValueError, "disturbance_sampler given without"),
        ({"disturbances": {"load": float("nan")}}, ValueError, "disturbances must be finite"),
        ({"disturbances": [0.0]}, TypeError, "disturbances must map names"),
        ({"disturbances": {"a": 0.0}}, ValueError, "'a' is also a parameter"),
        ({"disturbance_every": "step"}, ValueError, "disturbance_every"),
        (
            {"disturbance_sampler": snmpc.UniformSampler([0, 0], [1, 1])},
            ValueError,
            "draws 2 disturbances",
        ),
        ({"dynamics": lambda x, u, w: -w[0] * x + u}, TypeError, "takes no keyword d"),
    ],
)
def test_bad_disturbances_fail_in_one_line_naming_them(change, error, text):
    with pytest.raises(error, match=text) as info:
        _bad(**change)
    assert "\n" not in str(info.value)


def test_dynamics_taking_d_without_disturbances_is_refused():
    with pytest.raises(TypeError, match="has no disturbances"):
        _bad(disturbances=None, disturbance_sampler=None)


def test_what_does_not_take_disturbances_refuses_them_in_one_line(model):
    pr, dist = model
    box = snmpc.UniformSampler.relative(dist.w_nominal, 0.1)
    with pytest.raises(ValueError, match="disturbance_sampler given, but problem"):
        snmpc.ClusteredMPC(pr, sampler=box, disturbance_sampler=_box(pr))
    with pytest.raises(ValueError, match="draws 2 disturbances"):
        snmpc.ClusteredMPC(
            dist, sampler=box, disturbance_sampler=snmpc.UniformSampler([0, 0], [1, 1])
        )
    with pytest.raises(ValueError, match="disturbance_sampler given, but problem"):
        snmpc.Certificate(pr, box, disturbance_sampler=_box(pr))
    with pytest.raises(ValueError, match="draws 2 disturbances"):
        snmpc.Certificate(dist, box, disturbance_sampler=snmpc.UniformSampler([0, 0], [1, 1]))
    from snmpc.realtime import WallClockPlant

    for plant in (snmpc.Plant(dist), snmpc.Plant(pr, drift=0.1)):
        with pytest.raises(ValueError, match="wall-clock plant does not take"):
            WallClockPlant(plant, _x0(pr), period_s=1.0)

    class OwnIntegration(snmpc.Plant):
        def step(self, x, u, t=0.0):
            return np.asarray(x, dtype=float)

    with pytest.raises(ValueError, match="integrates on its own and does not apply"):
        snmpc.simulate(snmpc.NominalMPC(dist), OwnIntegration(dist), _x0(pr), n_steps=1)


def test_a_study_with_disturbances_certifies_its_plans_against_the_plants_law(model):
    pr, dist = model
    box = snmpc.UniformSampler.relative(dist.w_nominal, 0.1)
    e = snmpc.Experiment(
        problem=dist, x0=_x0(pr), duration=2 * pr.tau, plants=box, sampler=box,
        certify_samples=30,
    )  # fmt: skip
    assert e.certificate().disturbance_sampler is dist.disturbance_sampler
    run = e.run("nominal", 0)
    assert run["cert_eps_hat"].shape == (2,) and run.attrs["cert_samples"] == 30


@pytest.mark.parametrize(
    ("drift", "error", "text"),
    [
        (-0.1, ValueError, "drift must be >= 0"),
        ([0.1], ValueError, "drift must have length"),
        ("walk", TypeError, "drift must be a function of time"),
        (lambda t: [1.0], ValueError, r"drift\(0\) must have length"),
    ],
)
def test_a_bad_drift_fails_in_one_line_naming_it(drift, error, text):
    pr = tanks_problem()
    with pytest.raises(error, match=text) as info:
        snmpc.Plant(pr, drift=drift)
    assert "\n" not in str(info.value)


# -- signals drawn per run in a study --------------------------------------------------------
def _with_signal(pr: snmpc.Problem, j: int) -> snmpc.Problem:
    """``pr`` with its parameter ``j`` a known signal (its nominal value by default)."""
    keep = [i for i in range(pr.nw) if i != j]

    def full(w, p):
        return ca.vertcat(w[:j], p[0], w[j:])

    return snmpc.Problem(
        states=pr.states, inputs=pr.inputs,
        parameters={pr.parameters[i]: float(pr.w_nominal[i]) for i in keep},
        dynamics=lambda x, u, w, p: pr.f(x, u, full(w, p)),
        stage_cost=lambda x, u, w, u_prev, p: pr.stage(x, u, full(w, p), u_prev),
        terminal_cost=lambda x, w, p: pr.terminal(x, full(w, p)),
        path_constraints=lambda x, u, w, p: pr.constraints(x, u, full(w, p)),
        constraint_names=pr.constraint_names, tau=pr.tau, horizon=6, u_lb=pr.u_lb,
        u_ub=pr.u_ub, x_lb=pr.x_lb.tolist(), x_ub=pr.x_ub.tolist(),
        x_scale=pr.x_scale.tolist(), u_scale=pr.u_scale.tolist(), substeps=pr.substeps,
        signals={pr.parameters[j]: float(pr.w_nominal[j])}, name=pr.name,
    )  # fmt: skip


def step_change(rng):
    """A step of the signal by +30 % at a time drawn per run (module level: it travels)."""
    return [[0.0, 1.0], [float(rng.uniform(1.0, 4.0)), 1.3]]


def _study(pr: snmpc.Problem) -> snmpc.Experiment:
    sig = _with_signal(pr, pr.nw - 1)
    name = sig.signal_names[0]
    nominal = float(pr.w_nominal[-1])

    def draw(rng):
        return np.asarray(step_change(rng)) * [1.0, nominal] * [pr.tau, 1.0]

    box = snmpc.UniformSampler.relative(sig.w_nominal, 0.1)
    return snmpc.Experiment(
        problem=sig, x0=_x0(pr), duration=5 * pr.tau, apply_steps=1, plants=box,
        sampler=box, certify_samples=0, signals={name: draw},
    )  # fmt: skip


def test_a_study_draws_each_runs_signals_from_its_own_stream(model):
    pr, _ = model
    study = _study(pr)
    name = study.problem.signal_names[0]
    runs = [study.run("nominal", i, seed=3) for i in (0, 1)]
    P = [r["p"].values[:, 0] for r in runs]
    assert list(runs[0]["signal"].values) == [name]
    assert not np.array_equal(P[0], P[1])  # each run its own schedule
    for i in (0, 1):
        np.testing.assert_array_equal(
            P[i], study.run_problem(i, seed=3).signal_values(0.0, 5)[:, 0]
        )
        assert P[i][0] == pytest.approx(float(pr.w_nominal[-1]))
    # the same run under another controller meets the same signals and the same plant
    other = study.run("clustered", 1, seed=3)
    np.testing.assert_array_equal(other["p"].values, runs[1]["p"].values)
    np.testing.assert_array_equal(other["w_true"].values, runs[1]["w_true"].values)
    # the controller predicted with the run's signals: its plan differs from the study's
    assert study.run_problem(1, seed=3) is not study.problem
    assert study.run_problem(1, seed=4).signal_values(0.0, 5).tolist() != P[1].tolist()


def test_a_studys_bad_signals_fail_at_construction_in_one_line():
    study = _study(tanks_problem())
    for change, error, text in (
        ({"nope": step_change}, ValueError, "'nope', which is no signal"),
        ({study.problem.signal_names[0]: 3.0}, TypeError, "must be callable"),
        ({study.problem.signal_names[0]: lambda rng: "x"}, TypeError, "must be a number"),
    ):
        with pytest.raises(error, match=text) as info:
            study.replace(signals=change)
        assert "\n" not in str(info.value)


def test_a_campaigns_draws_are_the_same_with_one_and_two_workers(tmp_path):
    pr = tanks_problem()
    dist = _disturbed(pr, 0, horizon=5)
    box = snmpc.UniformSampler.relative(dist.w_nominal, 0.1)
    study = snmpc.Experiment(
        problem=dist, x0=_x0(pr), duration=3 * pr.tau, apply_steps=1, plants=box,
        sampler=box, certify_samples=0,
    )  # fmt: skip
    signal_study = _study(bioreactor_problem())
    for k, s in enumerate((study, signal_study)):
        got = []
        for jobs in (1, 2):
            out = tmp_path / f"{k}_{jobs}"
            run_campaign(s, ["nominal"], 2, out, seed=5, jobs=jobs, progress=False)
            got.append([read_run(run_path(out, "nominal", i)) for i in range(2)])
        for one, two in zip(*got, strict=True):
            var = "d" if k == 0 else "p"
            np.testing.assert_array_equal(one[var].values, two[var].values)
            np.testing.assert_array_equal(one["x"].values, two["x"].values)
        assert not np.array_equal(got[0][0][var].values, got[0][1][var].values)


def test_a_told_controllers_plans_are_the_same_with_one_and_two_batch_workers():
    pr = tanks_problem()
    dist = _disturbed(pr, 0, horizon=5)
    box = snmpc.UniformSampler.relative(dist.w_nominal, 0.1)
    runs = []
    for n_jobs in (1, 2):
        with snmpc.ClusteredMPC(
            dist, sampler=box, n_samples=6, n_clusters=2, n_jobs=n_jobs,
            disturbance_sampler=dist.disturbance_sampler,
        ) as ctrl:  # fmt: skip
            runs.append(snmpc.simulate(ctrl, snmpc.Plant(dist), _x0(pr), n_steps=2, seed=4))
    np.testing.assert_array_equal(runs[0]["u"].values, runs[1]["u"].values)
    np.testing.assert_array_equal(runs[0]["d"].values, runs[1]["d"].values)
