"""The state estimators: an extended Kalman filter on the problem's model, state feedback.

The filter runs on noisy simulations of the true plant (CVODES, with a process noise
per period and noisy sensors on a subset of the states) of two models of different
fields: the tanks (only the lower level measured) and the CSTR (the product
concentration and the reactor temperature measured; the feed concentration and the
jacket temperature reconstructed). Each is started from a wrong prior.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import casadi as ca
import numpy as np
import pytest
from scipy import stats

from snmpc import Plant, Problem
from snmpc._estimation import (
    Estimator,
    ExtendedKalmanFilter,
    StateFeedback,
    check_estimator,
)
from snmpc.examples.bioreactor import X0 as BIO_X0
from snmpc.examples.bioreactor import bioreactor_problem
from snmpc.examples.cstr import X0 as CSTR_X0
from snmpc.examples.cstr import cstr_problem
from snmpc.examples.tanks import AREA, tanks_problem

# One process runs the module: each case's filtered run (a module fixture) is computed
# once, not once per process.
pytestmark = pytest.mark.xdist_group("estimation")

N_STEPS = 400


def _measured(  # noqa: ANN202
    problem: Problem,
    outputs=None,
    output_map=None,
    *,
    signals=None,
    load=None,  # noqa: ANN001
):
    """A copy of a problem without signals, with sensors: ``outputs`` and ``output_map``.

    With ``signals``, ``load(x, u, w, p)`` is added to its dynamics (a known load).
    """
    if signals is None:
        dynamics = lambda x, u, w: problem.f(x, u, w)  # noqa: E731
    else:
        dynamics = lambda x, u, w, p: problem.f(x, u, w) + load(x, u, w, p)  # noqa: E731
    return Problem(
        name=problem.name,
        states=problem.states,
        inputs=problem.inputs,
        parameters=dict(zip(problem.parameters, problem.w_nominal, strict=True)),
        dynamics=dynamics,
        signals=signals,
        stage_cost=lambda x, u, w, u_prev: problem.stage(x, u, w, u_prev),
        terminal_cost=lambda x, w: problem.terminal(x, w),
        path_constraints=lambda x, u, w: problem.constraints(x, u, w),
        constraint_names=problem.constraint_names,
        tau=problem.tau,
        horizon=problem.horizon,
        u_lb=problem.u_lb,
        u_ub=problem.u_ub,
        x_lb=problem.x_lb,
        x_ub=problem.x_ub,
        x_scale=problem.x_scale,
        u_scale=problem.u_scale,
        substeps=problem.substeps,
        positive_parameters=problem.positive_parameters,
        outputs=outputs,
        output_map=output_map,
    )


def _step(problem: Problem, x: np.ndarray, u: np.ndarray, t: float) -> np.ndarray:
    """The model's step over the period from ``t``, at the nominal parameters."""
    wp = problem.stage_parameters(problem.w_nominal, problem.signal_values(t, 1)[0])
    return np.asarray(problem.step(x, u, wp)).reshape(-1)


def _output(problem: Problem, x: np.ndarray, u: np.ndarray, t: float) -> np.ndarray:
    """The model's output at ``t``, at the nominal parameters."""
    wp = problem.stage_parameters(problem.w_nominal, problem.signal_values(t, 1)[0])
    return np.asarray(problem.output(x, u, wp)).reshape(-1)


@dataclass(frozen=True)
class Case:
    """A model with sensors, an input schedule, a true start, a wrong prior, the noises."""

    problem: Problem
    sensors: Callable[..., Problem]  # (outputs, output_map): the same model, other sensors
    x0: np.ndarray  # true state at the first measurement
    prior: np.ndarray  # the filter's prior mean
    U: np.ndarray  # (N_STEPS, nu)
    measured: tuple[int, ...]
    measurement_std: np.ndarray
    process_std: np.ndarray
    initial_std: np.ndarray

    @property
    def unmeasured(self) -> tuple[int, ...]:
        return tuple(j for j in range(self.problem.nx) if j not in self.measured)

    def filter(self) -> ExtendedKalmanFilter:
        return ExtendedKalmanFilter(
            self.problem,
            measurement_std=self.measurement_std,
            process_std=self.process_std,
            initial_std=self.initial_std,
        )


#: A known draw from the lower tank, m^3/s, from each time on (s): a consumer's schedule.
DEMAND = [(0.0, 0.0), (100.0, 0.02), (300.0, 0.0), (501.0, 0.03), (650.0, 0.01)]


def _tanks() -> Case:
    k = np.arange(N_STEPS)
    sensors = partial(
        _measured,
        tanks_problem(),
        signals={"demand": DEMAND},
        load=lambda x, u, w, p: ca.vertcat(0, -p[0] / AREA),
    )
    return Case(
        problem=sensors(["h2"], lambda x, u, w: [x[1]]),
        sensors=sensors,
        x0=np.array([0.5, 0.4]),
        prior=np.array([0.9, 0.2]),
        U=(0.08 + 0.05 * np.sin(2 * np.pi * k / 40))[:, None],
        measured=(1,),
        measurement_std=np.array([0.002]),  # m
        process_std=np.array([0.01, 0.001]),  # m per period
        initial_std=np.array([0.5, 0.5]),
    )


def _cstr() -> Case:
    k = np.arange(N_STEPS)
    U = np.column_stack(
        [50 + 30 * np.sin(2 * np.pi * k / 50), -3000 + 1500 * np.sin(2 * np.pi * k / 70)]
    )
    sensors = partial(_measured, cstr_problem())
    return Case(
        problem=sensors(["cB", "TR"], lambda x, u, w: [x[1], x[2]]),
        sensors=sensors,
        x0=CSTR_X0.copy(),
        prior=CSTR_X0 + np.array([0.3, 0.0, 0.0, -8.0]),
        U=U,
        measured=(1, 2),
        measurement_std=np.array([0.005, 0.2]),  # mol/L, K
        process_std=np.array([0.01, 0.005, 0.3, 0.3]),
        initial_std=np.array([0.5, 0.05, 0.5, 10.0]),
    )


CASES = {"tanks": _tanks, "cstr": _cstr}


@dataclass(frozen=True)
class Run:
    """The truth, the measurements, and what the filter made of them."""

    X: np.ndarray  # (n+1, nx) true states
    Y: np.ndarray  # (n+1, ny) measurements
    E: np.ndarray  # (n+1, nx) estimates
    P: np.ndarray  # (n+1, nx, nx) their covariances
    nis: np.ndarray  # (n+1,) normalized innovations squared
    open_loop: np.ndarray  # (n+1, nx) the model from the prior, without measurements


def _simulate(case: Case, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The true plant with process noise, and its outputs with measurement noise."""
    p = case.problem
    rng = np.random.default_rng(seed)
    plant = Plant(p)
    X = np.empty((N_STEPS + 1, p.nx))
    Y = np.empty((N_STEPS + 1, p.ny))
    X[0] = case.x0
    for k in range(N_STEPS + 1):
        u = p.default_previous_input() if k == 0 else case.U[k - 1]
        Y[k] = _output(p, X[k], u, k * p.tau) + case.measurement_std * rng.standard_normal(p.ny)
        if k < N_STEPS:
            noise = case.process_std * rng.standard_normal(p.nx)
            X[k + 1] = plant.step(X[k], case.U[k], k * p.tau) + noise
    return X, Y


def _filter(case: Case, ekf: Estimator, Y: np.ndarray, start: int = 0) -> tuple:
    p = case.problem
    n = Y.shape[0]
    E, P, nis = np.empty((n, p.nx)), np.empty((n, p.nx, p.nx)), np.empty(n)
    for k in range(start, n):
        u = None if k == 0 else case.U[k - 1]
        E[k] = ekf.estimate(Y[k], u, k * p.tau)
        P[k] = ekf.covariance
        v, S = ekf.innovation, ekf.innovation_covariance
        nis[k] = v @ np.linalg.solve(S, v)
    return E[start:], P[start:], nis[start:]


def _run(case: Case, seed: int) -> Run:
    p = case.problem
    X, Y = _simulate(case, seed)
    ekf = case.filter()
    ekf.reset(case.prior, seed)
    E, P, nis = _filter(case, ekf, Y)
    open_loop = np.empty_like(X)
    open_loop[0] = case.prior
    for k in range(N_STEPS):
        open_loop[k + 1] = _step(p, open_loop[k], case.U[k], k * p.tau)
    return Run(X, Y, E, P, nis, open_loop)


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request: pytest.FixtureRequest) -> Case:
    return CASES[request.param]()


@pytest.fixture(scope="module")
def run(case: Case) -> Run:
    return _run(case, seed=1)


def _rmse(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per state, over the second half of the run (the prior forgotten)."""
    half = a.shape[0] // 2
    return np.sqrt(np.mean((a[half:] - b[half:]) ** 2, axis=0))


# --------------------------------------------------------------------------- accuracy


def test_the_estimate_converges_from_a_wrong_prior(case: Case, run: Run):
    rmse = _rmse(run.E, run.X)
    prior_error = np.abs(case.prior - case.x0)
    wrong = prior_error > 0
    assert np.all(rmse[wrong] < 0.1 * prior_error[wrong]), (rmse, prior_error)
    # the measured states: better than the sensor itself, and than the model alone
    m = list(case.measured)
    assert np.all(rmse[m] < case.measurement_std), (rmse[m], case.measurement_std)
    assert np.all(rmse[m] < 0.5 * _rmse(run.open_loop, run.X)[m])


def test_the_unmeasured_states_are_reconstructed(case: Case, run: Run):
    # observable through the measured ones: the upper tank through the lower one's
    # inflow, the reactor's cA through the production of cB and its jacket through
    # the heat exchanged with the reactor
    j = list(case.unmeasured)
    rmse, open_loop = _rmse(run.E, run.X)[j], _rmse(run.open_loop, run.X)[j]
    assert np.all(rmse < 0.85 * open_loop), (rmse, open_loop)
    assert np.all(rmse < 3 * np.sqrt(run.P[N_STEPS // 2 :, j, j].mean(axis=0)))


def test_the_covariance_stays_symmetric_positive_definite(case: Case, run: Run):
    assert np.array_equal(run.P, np.swapaxes(run.P, 1, 2))
    assert np.linalg.eigvalsh(run.P).min() > 0
    m = list(case.measured)
    assert np.all(run.P[-1, m, m] < case.measurement_std**2)  # learned past the sensor


def test_the_innovations_are_consistent(case: Case, run: Run):
    # the normalized innovation squared of a consistent filter is chi2(ny), white:
    # its mean over n periods lies in chi2(n ny) / n (both tails at 1e-3)
    ny, nis = case.problem.ny, run.nis[20:]
    n = nis.size
    lo, hi = stats.chi2.ppf([5e-4, 1 - 5e-4], n * ny) / n
    assert lo < nis.mean() < hi, (nis.mean(), lo, hi)
    # and the estimation error matches the covariance (NEES near nx; correlated in
    # time, so a wider band)
    err = (run.E - run.X)[20:]
    nees = np.einsum("ki,kij,kj->k", err, np.linalg.inv(run.P[20:]), err)
    nx = case.problem.nx
    assert 0.7 * nx < nees.mean() < 1.4 * nx, nees.mean()


def test_the_innovation_is_the_measurement_minus_the_predicted_output(case: Case, run: Run):
    p = case.problem
    ekf = case.filter()
    ekf.reset(case.prior)
    ekf.estimate(run.Y[0], None, 0.0)
    x_hat = ekf.estimate(run.Y[1], case.U[0], p.tau)
    before = ekf.covariance
    ekf.estimate(run.Y[2], case.U[1], 2 * p.tau)
    x_pred = _step(p, x_hat, case.U[1], p.tau)
    y_pred = _output(p, x_pred, case.U[1], 2 * p.tau)
    np.testing.assert_allclose(ekf.innovation, run.Y[2] - y_pred, rtol=1e-12, atol=1e-12)
    # its covariance as modelled: C (A P A' + Q) C' + R, the Jacobians by differences
    A = _jacobian(lambda x: _step(p, x, case.U[1], p.tau), x_hat)
    C = _jacobian(lambda x: _output(p, x, case.U[1], 2 * p.tau), x_pred)
    S = C @ (A @ before @ A.T + np.diag(case.process_std**2)) @ C.T
    S += np.diag(case.measurement_std**2)
    np.testing.assert_allclose(ekf.innovation_covariance, S, rtol=1e-5)


def _jacobian(fn, x: np.ndarray) -> np.ndarray:  # noqa: ANN001
    cols = []
    for j in range(x.size):
        h = 1e-6 * max(1.0, abs(x[j]))
        e = np.zeros(x.size)
        e[j] = h
        hi, lo = (np.asarray(fn(x + s * e)).reshape(-1) for s in (1, -1))
        cols.append((hi - lo) / (2 * h))
    return np.column_stack(cols)


# ------------------------------------------------------------- a linear reference


LOAD = [(0.0, 0.0), (0.5, 0.8), (1.2, -0.4)]  # (t, value): a force held from each t


def _load(t: float) -> float:
    return [v for t0, v in LOAD if t0 <= t + 1e-12][-1]


def _offset(t: float) -> float:
    return 0.1 * t  # a sensor's known drift


def test_on_a_linear_model_the_filter_is_the_kalman_filter():
    """On linear dynamics and output, the EKF is the Kalman filter of textbooks.

    With known signals: a load on the mass (a table), held over each period from its
    start, and a drift of the sensor (a function of time), read at the measurement.
    """
    problem = Problem(
        states=["position", "velocity"],
        inputs=["force"],
        parameters={"stiffness": 2.0, "damping": 0.3},
        signals={"load": LOAD, "offset": _offset},
        dynamics=lambda x, u, w, p: ca.vertcat(x[1], -w[0] * x[0] - w[1] * x[1] + u[0] + p[0]),
        stage_cost=lambda x, u, w: x[0] ** 2,
        tau=0.1,
        horizon=5,
        u_lb=[-1.0],
        u_ub=[1.0],
        outputs=["position_sensor"],
        output_map=lambda x, u, w, p: x[0] + p[1],
    )
    w, tau = problem.w_nominal, problem.tau

    def step(x, u, load):  # noqa: ANN001, ANN202
        wp = problem.stage_parameters(w, [load, 0.0])
        return np.asarray(problem.step(x, [u], wp)).reshape(-1)

    zero = step(np.zeros(2), 0.0, 0.0)
    A = np.column_stack([step(e, 0.0, 0.0) - zero for e in np.eye(2)])
    B, G = step(np.zeros(2), 1.0, 0.0) - zero, step(np.zeros(2), 0.0, 1.0) - zero
    C = np.array([[1.0, 0.0]])
    Q, R, P = np.diag([1e-4, 4e-4]), np.array([[0.01]]), np.diag([1.0, 0.25])
    rng = np.random.default_rng(3)
    Y = rng.normal(size=(30, 1))
    U = rng.uniform(-1, 1, size=(30, 1))
    ekf = ExtendedKalmanFilter(
        problem, measurement_std=0.1, process_std=[1e-2, 2e-2], initial_std=[1.0, 0.5]
    )
    x = np.array([0.3, -0.2])
    ekf.reset(x)
    for k in range(30):
        t = k * tau
        if k:
            x = A @ x + B * U[k - 1, 0] + G * _load(t - tau)
            P = A @ P @ A.T + Q
        K = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
        x, P = x + K @ (Y[k] - C @ x - _offset(t)), (np.eye(2) - K @ C) @ P
        got = ekf.estimate(Y[k], None if k == 0 else U[k - 1], t)
        np.testing.assert_allclose(got, x, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ekf.covariance, P, rtol=1e-9, atol=1e-14)
    assert np.all(np.abs(G) > 0)  # the load acts, so its timing was tested


# ------------------------------------------------------------- reproducible, portable


def test_same_seed_same_result_and_reset_starts_over(case: Case):
    X1, Y1 = _simulate(case, seed=7)
    X2, Y2 = _simulate(case, seed=7)
    assert np.array_equal(Y1, Y2)
    assert not np.array_equal(Y1, _simulate(case, seed=8)[1])
    ekf = case.filter()
    ekf.reset(case.prior, 7)
    first = _filter(case, ekf, Y1)
    ekf.reset(case.prior, 7)  # the same filter, started over
    again = _filter(case, ekf, Y2)
    fresh = case.filter()
    fresh.reset(case.prior, 7)
    other = _filter(case, fresh, Y1)
    for a, b, c in zip(first, again, other, strict=True):
        assert np.array_equal(a, b)
        assert np.array_equal(a, c)


def test_a_pickled_filter_goes_on_as_the_original(case: Case, run: Run):
    ekf = case.filter()
    ekf.reset(case.prior)
    half = N_STEPS // 2
    _filter(case, ekf, run.Y[:half])
    copy = pickle.loads(pickle.dumps(ekf))
    rest = _filter(case, ekf, run.Y, start=half)
    rest_copy = _filter(case, copy, run.Y, start=half)
    for a, b in zip(rest, rest_copy, strict=True):
        assert np.array_equal(a, b)
    assert np.array_equal(rest[0], run.E[half:])


# --------------------------------------------------------------------------- the protocol


def test_the_estimators_follow_the_protocol(case: Case):
    assert isinstance(case.filter(), Estimator)
    assert isinstance(StateFeedback(case.sensors()), Estimator)
    assert check_estimator(case.filter()) is not None

    class NoEstimate:
        def reset(self, x0, seed):  # noqa: ANN001, ANN202
            pass

    with pytest.raises(TypeError, match="NoEstimate .* lacks estimate$"):
        check_estimator(NoEstimate())


def test_state_feedback_returns_the_measured_state(case: Case):
    p = case.problem
    for problem in (
        case.sensors(),  # no outputs: the loop passes the state
        case.sensors(p.states),  # the states by name
        case.sensors(p.states, lambda x, u, w: [x[j] for j in range(p.nx)]),
    ):
        sf = StateFeedback(problem)
        sf.reset(case.prior, 0)
        y = case.x0 + 0.01
        out = sf.estimate(y, None, 0.0)
        assert np.array_equal(out, y) and out is not y
        assert np.array_equal(sf.estimate(y, case.U[0], p.tau), y)


def test_state_feedback_refuses_outputs_that_are_not_the_states(case: Case):
    p = case.problem
    scaled = case.sensors(p.states, lambda x, u, w: [2 * x[j] for j in range(p.nx)])
    swapped = case.sensors(p.states, lambda x, u, w: [x[j] for j in reversed(range(p.nx))])
    for problem in (p, scaled, swapped):
        with pytest.raises(ValueError, match="are not its states") as err:
            StateFeedback(problem)
        assert "\n" not in str(err.value)


# --------------------------------------------------------------------------- refusals


def _refusals(case: Case) -> list[tuple]:
    p = case.problem
    ny, nx, x0 = p.ny, p.nx, p.states[0]
    ok = {"measurement_std": 0.1, "process_std": 0.01, "initial_std": 1.0}

    def make(**kw):  # noqa: ANN003, ANN202
        return lambda: ExtendedKalmanFilter(p, **{**ok, **kw})

    bad_std = [0.1] * ny
    bad_std[-1] = -0.1
    return [
        (lambda: ExtendedKalmanFilter("tanks", **ok), TypeError, "problem must be a snmpc"),
        (lambda: ExtendedKalmanFilter(case.sensors(), **ok), ValueError, "has no outputs"),
        (make(measurement_std=bad_std), ValueError, rf"measurement_std\[{ny - 1}\]=-0.1 \(of"),
        (make(measurement_std=0.0), ValueError, r"measurement_std\[0\]=0.0 .* must be > 0"),
        (make(measurement_std=[0.1] * (ny + 1)), ValueError, f"must have length {ny}"),
        (make(process_std=-1e-3), ValueError, rf"process_std\[0\]=-0.001 \(of state '{x0}'"),
        (make(process_std=[np.nan] * nx), ValueError, "process_std must be finite"),
        (make(initial_std=0.0), ValueError, r"initial_std\[0\]=0.0 .* must be > 0"),
        (make(initial_std="big"), TypeError, "initial_std must be numeric"),
        (make(w=[1.0] * (p.nw + 1)), ValueError, f"w must have length {p.nw}"),
    ]  # fmt: skip


def test_bad_arguments_are_refused_in_one_line(case: Case):
    for build, kind, pattern in _refusals(case):
        with pytest.raises(kind, match=pattern) as err:
            build()
        assert "\n" not in str(err.value), str(err.value)


def test_bad_calls_are_refused_in_one_line_and_change_nothing(case: Case, run: Run):
    p = case.problem
    ekf = case.filter()
    with pytest.raises(RuntimeError, match=r"call reset\(x0, seed\) before estimate"):
        ekf.estimate(run.Y[0], None, 0.0)
    with pytest.raises(ValueError, match=f"x0 must have length {p.nx}"):
        ekf.reset(case.prior[:-1])
    with pytest.raises(TypeError, match="seed must be None"):
        ekf.reset(case.prior, "seven")
    ekf.reset(case.prior)
    with pytest.raises(ValueError, match="u must be None at the first estimate"):
        ekf.estimate(run.Y[0], case.U[0], 0.0)
    ekf.estimate(run.Y[0], None, 0.0)
    x, P = ekf.estimate(run.Y[1], case.U[0], p.tau), ekf.covariance.copy()
    low = p.u_lb - 1.0
    t2 = 2 * p.tau
    for args, kind, pattern in [
        ((run.Y[2], None, t2), ValueError, "u is None at t="),
        ((run.Y[2], low, t2), ValueError, rf"u\[0\] {p.inputs[0]}=.* is outside its bounds"),
        ((run.Y[2], case.U[1][:-1] if p.nu > 1 else [], t2), ValueError, "u must have length"),
        ((run.Y[2][:-1] if p.ny > 1 else [], case.U[1], t2), ValueError, "y must have length"),
        ((np.full(p.ny, np.nan), case.U[1], t2), ValueError, "y must be finite"),
        ((run.Y[2], case.U[1], 3 * p.tau), ValueError, "not one sampling period"),
        ((run.Y[2], case.U[1], p.tau), ValueError, "not one sampling period"),
        ((run.Y[2], case.U[1], float("inf")), ValueError, "t must be finite"),
    ]:
        with pytest.raises(kind, match=pattern) as err:
            ekf.estimate(*args)
        assert "\n" not in str(err.value), str(err.value)
    assert np.array_equal(ekf.covariance, P)
    # the refused calls left the filter where it was: the next period goes on as if
    # they had not been made
    clean = case.filter()
    clean.reset(case.prior)
    clean.estimate(run.Y[0], None, 0.0)
    assert np.array_equal(clean.estimate(run.Y[1], case.U[0], p.tau), x)
    after = ekf.estimate(run.Y[2], case.U[1], t2)
    assert np.array_equal(after, clean.estimate(run.Y[2], case.U[1], t2))


@pytest.mark.parametrize("model", ["cstr", "bioreactor"])
def test_a_model_that_cannot_be_evaluated_at_the_estimate_is_refused(model: str):
    # an estimate outside the model's domain: the reactor at absolute zero, the
    # fermenter empty (its dilution F / V infinite)
    if model == "cstr":
        problem = _measured(cstr_problem(), ["TR"], lambda x, u, w: [x[2]])
        x0, u = CSTR_X0 * [1, 1, 0, 1] + [0, 0, -273.15, 0], [50.0, -3000.0]
    else:
        problem = _measured(bioreactor_problem(), ["V"], lambda x, u, w: [x[3]])
        x0, u = BIO_X0 * [1, 1, 1, 0], [0.1]
    ekf = ExtendedKalmanFilter(problem, measurement_std=1.0, process_std=0.0, initial_std=1e-9)
    ekf.reset(x0)
    y0 = _output(problem, x0, problem.default_previous_input(), 0.0)
    ekf.estimate(y0, None, 0.0)
    P = ekf.covariance.copy()
    with pytest.raises(FloatingPointError, match="the model's step from the estimate") as err:
        ekf.estimate(y0, u, problem.tau)
    assert "\n" not in str(err.value)
    assert np.array_equal(ekf.covariance, P)
