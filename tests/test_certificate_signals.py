"""The certificate and the calibrated margins on problems with known signals and
disturbances: on two models of different fields (building: thermal comfort of offices, its
weather, occupancy and price signals and its occupancy disturbances; tanks: process
control, its pump gain a known signal that steps up, an additive inflow disturbance)."""

from __future__ import annotations

import numpy as np
import pytest
from signal_models import last_parameter_as_signal

import snmpc
from snmpc._calibration import calibration_rng
from snmpc._certificate import certificate_rng
from snmpc.examples import building
from snmpc.examples.tanks import tanks_problem

#: Few rollouts: the counts are compared draw by draw, not estimated.
N_V = 120
#: An update at this time sees other signals over its horizon than one at t = 0.
LATER = {"building": 6.0, "tanks": 4.0}
#: Small calibrations (the back-off's; the scenario controllers' with margin="calibrated").
CALIBRATION = dict(calibration_rollouts=100, calibration_trials=3, eps_g=0.2, solver="fast")


def tanks_with_signal(every: str = "period", horizon: int = 6) -> snmpc.Problem:
    """The tanks with the pump gain ``k`` a known signal that steps up by half at 10 s, and
    an additive disturbance ``x_scale[0] * d`` on the upper tank's rate."""
    pr = tanks_problem(horizon=horizon)
    k = float(pr.w_nominal[2])
    return last_parameter_as_signal(
        pr, [[0.0, k], [5 * pr.tau, 1.5 * k]], horizon=horizon, disturbed=0, every=every
    )


def _building(horizon: int = 6) -> snmpc.Problem:
    return building.building_problem(horizon=horizon, measured=None)


PROBLEMS = {"building": _building, "tanks": tanks_with_signal}
#: The state each model starts from: near the comfort band's edge, the upper tank high.
X0 = {"building": building.X0, "tanks": np.array([1.0, 0.5])}


def _plan(name: str, problem: snmpc.Problem, t: float) -> np.ndarray:
    """A plan near the constraints at ``t``: the nominal MPC's (building), a constant pump
    command (tanks)."""
    if name == "tanks":
        return np.full((problem.horizon, 1), 0.09)
    return snmpc.NominalMPC(problem).plan(X0[name], t).u


@pytest.fixture(params=sorted(PROBLEMS))
def model(request):
    problem = PROBLEMS[request.param]()
    box = snmpc.UniformSampler.relative(problem.w_nominal, 0.2)
    return request.param, problem, box


def _draws(problem, box, rng, n, law="plant"):
    """The certificate's draws by hand: ``n`` parameter vectors, then (for a law) ``n``
    disturbance sequences of ``N`` periods, ``(n, N, nd)``."""
    N, nd = problem.horizon, problem.n_disturbances
    W = box.sample(rng, n)
    if law == "nominal":
        return W, np.broadcast_to(problem.d_nominal, (n, N, nd))
    sampler = problem.disturbance_sampler if law == "plant" else law
    if problem.disturbance_every == "run":
        return W, np.repeat(sampler.sample(rng, n)[:, None, :], N, axis=1)
    return W, sampler.sample(rng, n * N).reshape(n, N, nd)


def _hand_peaks(problem, x0, U, W, D, P, *, lag=0):
    """Each draw's largest value of each constraint along the horizon, rolled out period by
    period with ``problem.step``: period ``k`` reads the signals at its start, the
    constraints of the state it reaches at its end (``lag=1`` reads them at the start
    too: the off-by-one a certificate must not make)."""
    peaks = np.full((W.shape[0], problem.nc), -np.inf)
    for i in range(W.shape[0]):
        x = np.asarray(x0, float)
        for k in range(problem.horizon):
            x = np.asarray(problem.step(x, U[k], problem.stage_parameters(W[i], P[k], D[i, k])))
            x = x.reshape(-1)
            column = problem.stage_parameters(W[i], P[k + 1 - lag], D[i, k])
            c = np.asarray(problem.constraints(x, U[k], column)).reshape(-1)
            peaks[i] = np.where(np.isfinite(c), np.maximum(peaks[i], c), np.nan)
    return peaks


def _hand_count(problem, x0, U, W, D, P, tol, **kw):
    """The draws on which some constraint exceeds ``tol`` (or the model blew up)."""
    return int(np.sum(~np.all(_hand_peaks(problem, x0, U, W, D, P, **kw) <= tol, axis=1)))


# -- (a) the signals of the update's time ---------------------------------------------------
def test_eps_hat_counts_the_rollouts_with_the_signals_of_the_updates_time(model):
    name, problem, box = model
    t, N = LATER[name], problem.horizon
    x0, U = X0[name], _plan(name, problem, LATER[name])
    cert = snmpc.Certificate(problem, box, n_samples=N_V)
    eps_hat = cert.check(x0, U, np.random.default_rng(11), t=t)["eps_hat"]
    W, D = _draws(problem, box, np.random.default_rng(11), N_V)
    P = problem.signal_values(t, N + 1)
    hand = _hand_count(problem, x0, U, W, D, P, cert.tol)
    assert eps_hat == hand / N_V
    assert 0 < hand < N_V  # a plan some draws violate: the count is not trivial
    # the signals of t = 0, or the constraints reading a period's start, count otherwise
    assert _hand_count(problem, x0, U, W, D, problem.signal_values(0.0, N + 1), cert.tol) != hand
    # and each draw's peaks are the hand's, which reading the signals a period early
    # changes where the constraints read them (the building's comfort band)
    peaks = cert.draw_peaks(x0, U, np.random.default_rng(11), signals=P)
    np.testing.assert_allclose(peaks, _hand_peaks(problem, x0, U, W, D, P), rtol=1e-9, atol=1e-9)
    if name == "building":
        early = _hand_peaks(problem, x0, U, W, D, P, lag=1)
        assert np.max(np.abs(early - peaks)) > 1.0
    # the values themselves give the same verdict as the time
    again = cert.check(x0, U, np.random.default_rng(11), signals=P)
    assert again["eps_hat"] == eps_hat


def test_simulate_certifies_each_update_with_the_controllers_signals_at_its_time(model):
    """A controller following other signals (a study's run) is certified on its own."""
    name, problem, box = model
    source, v = problem.signal_names[0], float(problem.signal_values(0.0, 1)[0, 0])
    shifted = problem.with_signals({source: lambda t: v * (1.0 + 0.05 * t)})
    U = _plan(name, problem, 0.0)
    ctrl = snmpc.ConstantInputs(problem, u=U[0], apply_steps=2)
    ctrl.follow_signals(shifted)
    cert = snmpc.Certificate(problem, box, n_samples=N_V)
    run = snmpc.simulate(ctrl, snmpc.Plant(shifted), X0[name], n_steps=6, seed=3, certificate=cert)
    X, N = run["x"].values, problem.horizon
    plan = np.repeat(U[:1], N, axis=0)
    times = [2 * j * problem.tau for j in range(3)]

    def replay(signals_of):
        rng = certificate_rng(3)
        return [
            cert.check(X[2 * j], plan, rng, signals=signals_of(t))["eps_hat"]
            for j, t in enumerate(times)
        ]

    seen = replay(lambda t: shifted.signal_values(t, N + 1))
    np.testing.assert_array_equal(run["cert_eps_hat"].values, seen)
    assert replay(lambda t: problem.signal_values(t, N + 1)) != seen


# -- (b) the disturbances ---------------------------------------------------------------------
@pytest.mark.parametrize("every", ["period", "run"])
def test_eps_hat_counts_the_rollouts_with_the_drawn_disturbance_sequences(every):
    problem = tanks_with_signal(every)
    box = snmpc.UniformSampler.relative(problem.w_nominal, 0.2)
    t, x0, U = LATER["tanks"], X0["tanks"], _plan("tanks", problem, LATER["tanks"])
    P = problem.signal_values(t, problem.horizon + 1)
    narrow = snmpc.UniformSampler([0.0], [0.05 / problem.tau])  # a belief of one's own
    counts = {}
    for law in ("plant", "nominal", narrow):
        cert = snmpc.Certificate(
            problem, box, n_samples=N_V, disturbance_sampler=None if law == "plant" else law
        )
        eps_hat = cert.check(x0, U, np.random.default_rng(4), t=t)["eps_hat"]
        W, D = _draws(problem, box, np.random.default_rng(4), N_V, law)
        counts[str(law)] = _hand_count(problem, x0, U, W, D, P, cert.tol)
        assert eps_hat == counts[str(law)] / N_V, law
    # the disturbances matter here: each law certifies the plan otherwise
    assert len(set(counts.values())) == 3, counts


def test_building_plans_certified_against_nominal_and_drawn_occupancy_differ():
    problem = _building()
    box = snmpc.UniformSampler.relative(problem.w_nominal, 0.2)
    t, N = LATER["building"], problem.horizon
    U = _plan("building", problem, t)
    verdicts = {}
    for law in ("plant", "nominal"):
        cert = snmpc.Certificate(
            problem, box, n_samples=N_V, disturbance_sampler=None if law == "plant" else law
        )
        verdicts[law] = cert.check(X0["building"], U, np.random.default_rng(2), t=t)["eps_hat"]
        W, D = _draws(problem, box, np.random.default_rng(2), N_V, law)
        P = problem.signal_values(t, N + 1)
        assert verdicts[law] * N_V == _hand_count(problem, X0["building"], U, W, D, P, 1e-4)
    assert verdicts["plant"] != verdicts["nominal"]


def test_draws_without_disturbances_hold_the_nominal_ones(model):
    name, problem, box = model
    cert = snmpc.Certificate(problem, box, n_samples=N_V)
    W = box.sample(np.random.default_rng(0), N_V)
    wide = np.hstack([W, np.tile(problem.d_nominal, (N_V, problem.horizon))])
    U, P = _plan(name, problem, 0.0), problem.signal_values(0.0, problem.horizon + 1)
    np.testing.assert_array_equal(
        cert.peaks(X0[name], U, W, signals=P), cert.peaks(X0[name], U, wide, signals=P)
    )


# -- (c) the calibrated margins ---------------------------------------------------------------
def _controllers(name: str, problem: snmpc.Problem, box, **more) -> dict[str, snmpc.Controller]:
    own = {**CALIBRATION, **more}
    small = dict(n_samples=4, buffer_batches=1, n_clusters=2, margin="calibrated", **own)
    return {
        "told": snmpc.ClusteredMPC(problem, sampler=box, disturbances_known=True, **small),
        "blind": snmpc.ClusteredMPC(problem, sampler=box, **small),
        "backoff": snmpc.CalibratedBackoffMPC(problem, sampler=box, **own),
    }


def test_calibrated_controllers_run_on_signals_and_disturbances(model):
    name, problem, box = model
    problem = PROBLEMS[name](horizon=4)
    box = snmpc.UniformSampler.relative(problem.w_nominal, 0.2)
    controllers = _controllers(name, problem, box)
    told, blind = controllers["told"], controllers["blind"]
    # told the disturbances, the calibration draws them from the controller's belief;
    # else it holds their nominal values, as its predictions do
    assert told.calibration.rollouts.disturbance_sampler is told.disturbance_sampler
    assert told.disturbance_sampler is problem.disturbance_sampler
    assert blind.calibration.rollouts.disturbance_sampler is None
    for label, ctrl in controllers.items():
        with ctrl:
            run = snmpc.simulate(ctrl, snmpc.Plant(problem), X0[name], n_steps=2, seed=1)
        kappa = run["info_calibration_kappa"].values
        trials = run["info_calibration_trials"].values
        assert kappa.shape == (2,) and np.all(np.isfinite(kappa)) and np.all(kappa >= 0), label
        assert np.all((trials >= 1) & (trials <= 3)), label
        upper = run["info_calibration_eps_upper"].values
        certified = run["info_calibration_certified"].values.astype(bool)
        np.testing.assert_array_equal(certified, upper <= CALIBRATION["eps_g"])


@pytest.mark.parametrize("kind", ["told", "backoff"])
def test_a_calibrated_update_counts_its_plan_with_the_signals_of_its_time(model, kind):
    """With one trial, the update's share is the hand count of its plan on the calibration's
    draws (those of the pilot's spread, then the trial's), at the update's signals and with
    the controller's disturbance law (the back-off is not told it: nominal values)."""
    name, problem, box = model
    problem = PROBLEMS[name](horizon=4)
    box = snmpc.UniformSampler.relative(problem.w_nominal, 0.2)
    t, N, n = LATER[name], problem.horizon, CALIBRATION["calibration_rollouts"]
    ctrl = _controllers(name, problem, box, calibration_trials=1)[kind]
    ctrl.reset(5)
    with ctrl:
        ctrl.start()
        got = ctrl.plan(X0[name], t)
    assert got.success and got.report.calibration_trials == 1
    law = problem.disturbance_sampler if kind == "told" else "nominal"
    rng = calibration_rng(5)
    _draws(problem, box, rng, n, law)  # the pilot's spread
    W, D = _draws(problem, box, rng, n, law)
    count = _hand_count(problem, X0[name], got.u, W, D, problem.signal_values(t, N + 1), 1e-4)
    assert got.report.calibration_eps_hat == count / n
    early = _hand_count(problem, X0[name], got.u, W, D, problem.signal_values(0.0, N + 1), 1e-4)
    assert early != count


def test_a_calibrations_rollouts_count_the_leading_steps_with_their_signals(model):
    """``calibration_steps`` certifies the first steps: with the first signals, the
    controller's disturbance law or the nominal disturbances."""
    name, problem, box = model
    t, steps = {"building": 7.0, "tanks": 8.0}[name], 2  # the signals move in the first steps
    x0 = {"building": X0["building"], "tanks": np.array([1.2, 0.5])}[name]  # the tank higher
    U = _plan(name, problem, t)
    P = problem.signal_values(t, problem.horizon + 1)
    short = problem.with_horizon(steps)
    for law in (problem.disturbance_sampler, None):
        cal = snmpc.nmpc.Calibration(
            problem, box, eps=0.2, n_rollouts=N_V, steps=steps, disturbance_sampler=law
        )
        k, n = cal.violations(x0, U, np.random.default_rng(8), signals=P)
        W, D = _draws(short, box, np.random.default_rng(8), N_V, "nominal" if law is None else law)
        assert n == N_V
        assert k == _hand_count(short, x0, U, W, D, P[: steps + 1], 1e-4)
        assert k != _hand_count(short, x0, U, W, D, P[1 : steps + 2], 1e-4)


# -- (d) bad input ------------------------------------------------------------------------------
def test_bad_signals_and_disturbance_laws_are_refused_in_one_line(model):
    name, problem, box = model
    N = problem.horizon
    cert = snmpc.Certificate(problem, box, n_samples=N_V)
    x0, U = X0[name], _plan(name, problem, 0.0)
    rng = np.random.default_rng(0)
    P = problem.signal_values(0.0, N + 1)
    plain = tanks_problem(horizon=N)
    plain_box = snmpc.UniformSampler.relative(plain.w_nominal, 0.1)
    plain_cert = snmpc.Certificate(plain, plain_box)
    tanks = tanks_with_signal(horizon=N)
    tanks_box = snmpc.UniformSampler.relative(tanks.w_nominal, 0.1)
    cases = [
        (lambda: cert.check(x0, U, rng), ValueError, r"has signals .*: give the update's time"),
        (lambda: cert.check(x0, U, rng, t=1.0, signals=P), ValueError, "not both"),
        (lambda: cert.check(x0, U, rng, t=float("nan")), ValueError, "t must be finite"),
        (lambda: cert.check(x0, U, rng, t="1"), TypeError, "t must be a real number"),
        (lambda: cert.check(x0, U, rng, signals=P[:-1]), ValueError, "signals must have shape"),
        (lambda: cert.check(x0, U, rng, signals=np.nan * P), ValueError, "not finite"),
        (
            lambda: cert.peaks(x0, U, np.zeros((N_V, problem.nw + 1)), signals=P),
            ValueError,
            "the draws must have",
        ),
        (
            lambda: plain_cert.check([0.5, 0.5], np.zeros((N, 1)), rng, signals=P),
            ValueError,
            "signals given, but problem 'tanks' has no signals",
        ),
        (
            lambda: snmpc.Certificate(plain, plain_box, disturbance_sampler="nominal"),
            ValueError,
            "disturbance_sampler given, but problem 'tanks' has no disturbances",
        ),
        (
            lambda: snmpc.Certificate(problem, box, disturbance_sampler="drawn"),
            ValueError,
            "disturbance_sampler must be a sampler, fn\\(rng, n\\) or 'nominal', got 'drawn'",
        ),
        (
            lambda: snmpc.Certificate(
                problem, box, disturbance_sampler=snmpc.UniformSampler([0] * 5, [1] * 5)
            ),
            ValueError,
            "draws 5 disturbances",
        ),
        (
            lambda: snmpc.simulate(
                snmpc.ConstantInputs(plain, u=[0.05]),
                snmpc.Plant(plain),
                [0.5, 0.5],
                n_steps=1,
                certificate=snmpc.Certificate(tanks, tanks_box),
            ),
            ValueError,
            "of another size than the controller's",
        ),  # fmt: skip
    ]
    for call, error, text in cases:
        with pytest.raises(error, match=text) as info:
            call()
        assert "\n" not in str(info.value), text
