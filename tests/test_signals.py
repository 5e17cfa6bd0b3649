"""Known signals: a parameter trajectory p(t) that the model, the costs and the constraints see.

The strongest check is an identity: a shipped model whose parameter ``j`` is given as a
signal held at the parameter's value is the same problem, so every controller and the
plant must do exactly what they do on the original; a signal that changes in time must
reach the plant at the right period and the predictions ahead of it.
"""

from __future__ import annotations

import pickle

import casadi as ca
import numpy as np
import pytest

import snmpc
from snmpc.examples import bioreactor, tanks

MODELS = {"tanks": tanks.tanks_problem, "bioreactor": bioreactor.bioreactor_problem}


def _promote(pr: snmpc.Problem, j: int, source, weight: float = 0.0) -> snmpc.Problem:
    """``pr`` with its parameter ``j`` turned into a known signal fed by ``source``.

    With ``weight``, the stage and terminal costs also add ``weight * p * x[0]``, so that
    they depend on the signal whatever the model's own costs do.
    """
    keep = [i for i in range(pr.nw) if i != j]

    def full(w, p):
        return ca.vertcat(w[:j], p[0], w[j:])

    return snmpc.Problem(
        states=pr.states, inputs=pr.inputs,
        parameters={pr.parameters[i]: float(pr.w_nominal[i]) for i in keep},
        dynamics=lambda x, u, w, p: pr.f(x, u, full(w, p)),
        stage_cost=lambda x, u, w, u_prev, p: (
            pr.stage(x, u, full(w, p), u_prev) + weight * p[0] * x[0]
        ),
        terminal_cost=lambda x, w, p: pr.terminal(x, full(w, p)) + weight * p[0] * x[0],
        path_constraints=(lambda x, u, w, p: pr.constraints(x, u, full(w, p))) if pr.nc else None,
        constraint_names=pr.constraint_names if pr.nc else None,
        tau=pr.tau, horizon=pr.horizon, u_lb=pr.u_lb, u_ub=pr.u_ub, x_lb=pr.x_lb.tolist(),
        x_ub=pr.x_ub.tolist(), x_scale=pr.x_scale.tolist(), u_scale=pr.u_scale.tolist(),
        substeps=pr.substeps, positive_parameters=pr.positive_parameters,
        signals={pr.parameters[j]: source}, name=pr.name,
    )  # fmt: skip


@pytest.fixture(params=sorted(MODELS))
def model(request):
    pr = MODELS[request.param]()
    return pr, pr.nw - 1  # the last parameter becomes the signal


def _x0(pr):
    lb = np.where(np.isfinite(pr.x_lb), pr.x_lb, 0.0)
    return np.maximum(lb, 0.5 * pr.x_scale)


def test_a_signal_held_at_a_parameters_value_is_the_same_problem(model):
    pr, j = model
    sig = _promote(pr, j, float(pr.w_nominal[j]))
    assert sig.n_signals == 1 and sig.nw == pr.nw - 1
    x0, n = _x0(pr), 4
    runs = []
    for problem in (pr, sig):
        plant = snmpc.Plant(problem)
        ctrl = snmpc.NominalMPC(problem)
        runs.append(snmpc.simulate(ctrl, plant, x0=x0, duration=n * pr.tau, seed=0))
    np.testing.assert_allclose(runs[1]["u"].values, runs[0]["u"].values, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(runs[1]["x"].values, runs[0]["x"].values, rtol=1e-7, atol=1e-9)
    c0, c1 = (snmpc.run_summary(r)["closed_loop_cost"] for r in runs)
    assert c1 == pytest.approx(c0, rel=1e-7)


def test_the_plant_holds_each_period_at_the_signals_value_at_its_start(model):
    pr, j = model
    a, b = float(pr.w_nominal[j]), 1.5 * float(pr.w_nominal[j])
    t_step = 3 * pr.tau
    sig = _promote(pr, j, [[0.0, a], [t_step, b]])
    x, u = _x0(pr), 0.5 * (pr.u_lb + pr.u_ub)
    w_b = pr.w_nominal.copy()
    w_b[j] = b
    before, after = snmpc.Plant(pr), snmpc.Plant(pr, w=w_b)
    plant = snmpc.Plant(sig)
    np.testing.assert_allclose(plant.step(x, u, t=t_step - pr.tau), before.step(x, u), rtol=1e-12)
    np.testing.assert_allclose(plant.step(x, u, t=t_step), after.step(x, u), rtol=1e-12)
    np.testing.assert_allclose(sig.signal_values(t_step - pr.tau, 3)[:, 0], [a, b, b])


@pytest.mark.parametrize("controller", ["nominal", "clustered"])
def test_the_controllers_plan_ahead_of_a_change_they_know_of(model, controller):
    pr, j = model
    a, b = float(pr.w_nominal[j]), 1.5 * float(pr.w_nominal[j])
    x0 = _x0(pr)
    plans = []
    for source in (a, [[0.0, a], [2 * pr.tau, b]]):
        sig = _promote(pr, j, source)
        if controller == "nominal":
            ctrl = snmpc.NominalMPC(sig)
        else:
            belief = snmpc.UniformSampler.relative(sig.w_nominal, 0.1)
            ctrl = snmpc.ClusteredMPC(
                sig, sampler=belief, n_clusters=2, n_samples=6, buffer_batches=1
            )
        with ctrl:
            ctrl.reset(0)
            plans.append(ctrl.plan(x0, 0.0).u)
            # at a later update the controller reads the signal from its own time on
            later = ctrl.plan(x0, 5 * pr.tau).u
    # the change two periods ahead moves the plan at t = 0 ...
    assert np.max(np.abs(plans[1] - plans[0])) > 1e-6
    # ... and after the change the problem is the original at parameter b, held
    w_b = pr.w_nominal.copy()
    w_b[j] = b
    sig_b = _promote(pr, j, b)
    if controller == "nominal":
        ref = snmpc.NominalMPC(sig_b).plan(x0, 0.0).u
        np.testing.assert_allclose(later, ref, rtol=1e-6, atol=1e-8)


def test_bad_signals_are_refused_in_one_line(model):
    pr, j = model
    v = float(pr.w_nominal[j])
    with pytest.raises(ValueError, match="rows \\(t, value\\)"):
        _promote(pr, j, [[0.0, v, 1.0]])
    with pytest.raises(ValueError, match="times must increase"):
        _promote(pr, j, [[1.0, v], [0.0, v]])
    with pytest.raises(TypeError, match="must be a number, a function of time or a table"):
        _promote(pr, j, "high")
    bad = _promote(pr, j, lambda t: float("nan") if t > 1 else v)
    with pytest.raises(ValueError, match=r"signal '.*' at t=.* is nan"):
        bad.signal_values(0.0, int(2 / pr.tau) + 2)
    with pytest.raises(TypeError, match="takes the signals p, but the problem has no signals"):
        snmpc.Problem(
            states=["x"], inputs=["u"], parameters={"a": 1.0},
            dynamics=lambda x, u, w, p: -w[0] * x + u, stage_cost=lambda x, u, w: x[0] ** 2,
            tau=0.1, horizon=3, u_lb=[-1.0], u_ub=[1.0],
        )  # fmt: skip
    with pytest.raises(ValueError, match="is not a signal of the problem"):
        _promote(pr, j, v).with_signals({"nope": 1.0})
    sig = _promote(pr, j, v)
    with pytest.raises(ValueError, match="give their values over the horizon"):
        snmpc.nmpc.DeterministicNMPC(sig).solve(_x0(pr))
    belief = snmpc.UniformSampler.relative(sig.w_nominal, 0.1)
    with pytest.raises(ValueError, match="has signals .*: give the update's time"):
        snmpc.Certificate(sig, belief).check(_x0(pr), np.zeros((pr.horizon, pr.nu)), None)


def test_a_lambda_signal_stays_with_its_process_and_says_so(model):
    pr, j = model
    v = float(pr.w_nominal[j])
    sig = _promote(pr, j, lambda t: v)
    copy = pickle.loads(pickle.dumps(sig))
    with pytest.raises(RuntimeError, match="could not be sent to this process"):
        copy.signal_values(0.0, 2)
    table = pickle.loads(pickle.dumps(_promote(pr, j, [[0.0, v]])))
    np.testing.assert_array_equal(table.signal_values(0.0, 2), [[v], [v]])
    # a signal changes the fingerprint, another source of the same signal too
    assert sig.fingerprint() != pr.fingerprint()
    assert sig.with_signals({pr.parameters[j]: 2 * v}).fingerprint() != sig.fingerprint()


def test_the_prediction_reads_each_signal_at_the_documented_time(model):
    # the dynamics of period k at t_k, the stage terms of x(i) at t_i, the terminal at t_N
    pr, j = model
    N = pr.horizon
    values = float(pr.w_nominal[j]) * (1.0 + 0.1 * np.arange(N + 1))
    table = np.column_stack([pr.tau * np.arange(N + 1), values])
    sig = _promote(pr, j, table, weight=1.0)
    P = sig.signal_values(0.0, N + 1)
    np.testing.assert_allclose(P[:, 0], values)
    form = snmpc.nmpc.MultipleShootingForm(sig, n_scenarios=1, rho=1.0, penalty="quadratic")
    x0 = _x0(pr)
    rng = np.random.default_rng(0)
    U = pr.u_lb + (pr.u_ub - pr.u_lb) * rng.uniform(size=(N, pr.nu))
    X, J, g = form.predict(x0, U, sig.w_nominal[None, :], signals=P)

    def full(v):
        w = pr.w_nominal.copy()
        w[j] = v
        return w

    u_prev = pr.check_previous_input(None)
    Xm, Jm, C = [x0], 0.0, []
    for i in range(1, N + 1):
        Xm.append(np.asarray(pr.step(Xm[-1], U[i - 1], full(values[i - 1]))).ravel())
        before = u_prev if i == 1 else U[i - 2]
        Jm += float(pr.stage(Xm[-1], U[i - 1], full(values[i]), before))
        Jm += values[i] * Xm[-1][0]
        C.append(np.asarray(pr.constraints(Xm[-1], U[i - 1], full(values[i]))).ravel())
    Jm += float(pr.terminal(Xm[-1], full(values[N]))) + values[N] * Xm[-1][0]
    np.testing.assert_allclose(X[0], np.array(Xm), rtol=1e-12, atol=1e-12)
    assert J[0] == pytest.approx(Jm, rel=1e-12)
    if pr.nc:
        np.testing.assert_allclose(g[0], np.max(np.array(C), axis=0), rtol=1e-12, atol=1e-12)
    # the NLP's own cost and constraints (which every solver minimizes) read them alike:
    # its objective at U, the slack at its best, is J plus the penalty of the excess of g
    phi = form.objective(
        x0, sig.w_nominal[None, :], weights=np.ones(1), margins=np.zeros((1, pr.nc)), u=U,
        signals=P,
    )  # fmt: skip
    if np.isfinite(phi):  # inf only where U leaves a state bound on the rollout
        excess = np.maximum(0.0, g[0]) if pr.nc else np.zeros(0)
        assert phi == pytest.approx(Jm + float(np.sum(excess**2)), rel=1e-10)
