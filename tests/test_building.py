"""The building's thermal zones: known signals, occupancy disturbances, noisy sensors, the EKF.

The model builds with its names and physically sensible rates, its comfort band is six
``g <= 0`` expressions in tenths of a kelvin, a short closed loop runs with the weather
and the prices known, the occupancy drawn by the plant, two noisy sensors and the
default extended Kalman filter, reproducible from its seed; the study draws a day's
weather per run and tells its own scenario controller the occupancy's distribution;
bad values are refused in one line.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from numpydoc.validate import validate

import snmpc
from snmpc.examples import building
from snmpc.experiment import load_experiment, registered_experiments

MEASURED = [building.building_problem().states.index(n) for n in building.MEASURED]


def _occupied(problem: snmpc.Problem) -> snmpc.Problem:
    """The problem with the floor occupied all day: the occupancy gains count from t = 0."""
    return problem.with_signals({"occ": 1.0})


@pytest.fixture(scope="module")
def problem():
    return building.building_problem(horizon=6)


def _loop(problem: snmpc.Problem, seed: int, n_steps: int = 5):
    occupied = _occupied(problem)
    plant = snmpc.Plant(
        occupied, w=1.1 * problem.w_nominal, measurement_std=[building.SENSOR_STD] * 2
    )
    return snmpc.simulate(
        snmpc.NominalMPC(occupied), plant, building.X0, n_steps=n_steps, seed=seed
    )


# -- the model -------------------------------------------------------------------------
def test_the_model_builds_with_its_names_signals_disturbances_and_sensors(problem):
    assert problem.name == "building"
    assert problem.states == ("T1", "T2", "T3", "Ts") and problem.inputs == ("q1", "q2", "q3")
    assert problem.parameters == tuple(building.NOMINAL)
    assert problem.signal_names == ("T_out", "occ", "price")
    assert problem.disturbance_names == ("d1", "d2", "d3")
    assert problem.output_names == building.MEASURED and problem.disturbance_every == "period"
    np.testing.assert_array_equal(problem.d_nominal, [building.D_NOMINAL] * 3)
    assert np.all(problem.u_lb == -building.Q_MAX) and np.all(problem.u_ub == building.Q_MAX)
    # the signals: coldest before dawn, warmest in the afternoon; occupied 8 h - 18 h; the
    # peak price by day
    P = problem.signal_values(0.0, 48)
    hours = np.arange(48) * problem.tau
    assert hours[np.argmin(P[:, 0])] == 3.0 and hours[np.argmax(P[:, 0])] == 15.0
    np.testing.assert_array_equal(P[:, 1], ((hours >= 8) & (hours < 18)).astype(float))
    np.testing.assert_array_equal(
        P[:, 2], np.where((hours >= 7) & (hours < 22), building.PEAK, building.OFF_PEAK)
    )


def test_the_zones_cool_towards_outside_and_heat_with_their_pumps(problem):
    """Heating raises each zone's rate by q / (C_air f_i); the occupancy gains by G_i d_i."""
    x = np.array([21.0, 21.0, 21.0, 21.0])
    column = problem.stage_parameters(problem.w_nominal, [11.0, 1.0, 0.3], [0.0, 0.0, 0.0])
    idle = np.asarray(problem.f(x, np.zeros(3), column)).ravel()
    assert np.all(idle[:3] < 0) and idle[3] < 0  # 10 K colder outside, the ground below
    C = building.NOMINAL["C_air"] * np.asarray(building.ZONES["f"])
    heated = np.asarray(problem.f(x, np.ones(3), column)).ravel()
    np.testing.assert_allclose(heated[:3] - idle[:3], 1.0 / C, rtol=1e-12)
    busy = problem.stage_parameters(problem.w_nominal, [11.0, 1.0, 0.3], [1.0, 1.0, 1.0])
    gains = np.asarray(problem.f(x, np.zeros(3), busy)).ravel() - idle
    np.testing.assert_allclose(gains[:3], np.asarray(building.ZONES["G"]) / C, rtol=1e-12)
    empty = problem.stage_parameters(problem.w_nominal, [11.0, 0.0, 0.3], [1.0, 1.0, 1.0])
    np.testing.assert_allclose(np.asarray(problem.f(x, np.zeros(3), empty)).ravel(), idle)
    # about an hour's time constant for the air, many hours for the slab (a linear model):
    # every mode decays, and the fastest is well within RK4's reach at tau / substeps
    xs = ca.SX.sym("x", 4)
    J = np.asarray(ca.evalf(ca.jacobian(problem.f(xs, np.zeros(3), column), xs)))
    rates = np.sort(-np.linalg.eigvals(J).real)
    assert np.all(rates > 0)
    assert 1 / rates[-1] > 0.5 and 1 / rates[0] > 5.0  # h
    assert rates[-1] * problem.tau / problem.substeps < 1.0


def test_the_comfort_band_is_six_expressions_g_le_0_in_tenths_of_a_kelvin(problem):
    def g(x, occ):
        column = problem.stage_parameters(problem.w_nominal, [10.0, occ, 0.3])
        return np.asarray(problem.constraints(x, np.zeros(3), column)).ravel()

    assert problem.constraint_names == ("lo_1", "lo_2", "lo_3", "hi_1", "hi_2", "hi_3")
    inside = np.array([22.5, 22.0, 23.0, 20.0])
    assert np.all(g(inside, 1.0) < 0) and np.all(g(inside, 0.0) < 0)
    # 0.3 K below the occupied band in zone 2: +3 on lo_2, and the distances elsewhere
    cold = np.array([21.5, 20.7, 23.5, 20.0])
    np.testing.assert_allclose(g(cold, 1.0), 10 * np.r_[21 - cold[:3], cold[:3] - 24], atol=1e-12)
    assert g(cold, 1.0)[1] == pytest.approx(3.0)
    # the night's band is wider: 17-27 degC, the same state inside it
    np.testing.assert_allclose(g(cold, 0.0), 10 * np.r_[17 - cold[:3], cold[:3] - 27], atol=1e-12)
    # an expression of the state, not a comparison: its derivative is the band's scale
    xs = ca.SX.sym("x", 4)
    column = problem.stage_parameters(problem.w_nominal, [10.0, 1.0, 0.3])
    dg = np.asarray(ca.evalf(ca.jacobian(problem.constraints(xs, np.zeros(3), column), xs)))
    np.testing.assert_array_equal(dg[:, :3], np.vstack([-10 * np.eye(3), 10 * np.eye(3)]))


def test_the_experiment_is_registered_and_documented():
    assert registered_experiments()["building"] == "snmpc.examples.building:experiment"
    study = load_experiment("building")
    assert study.name == "building" and "clustered_told" in study.controller_names
    assert study.settings.certify_samples > 0 and study.settings.n_samples == 10
    assert study.settings.measurement_std == building.SENSOR_STD  # its sensors are noisy
    assert study.problem.fingerprint() == building.building_problem().fingerprint()
    assert building.__doc__ and "References" in building.__doc__
    for fn in ("experiment", "building_problem", "outdoor_table", "daily_weather"):
        report = validate(f"snmpc.examples.building.{fn}")
        checked = {"GL08", "PR01", "PR02", "SS01", "GL02", "GL03"}
        assert not [e for e in report["errors"] if e[0] in checked], (fn, report["errors"])


# -- the closed loop -----------------------------------------------------------------------
def test_a_short_closed_loop_runs_with_signals_disturbances_noise_and_the_ekf(problem):
    run = _loop(problem, seed=3)
    assert run.attrs["controlled_state"] == "estimated"
    assert "ExtendedKalmanFilter" in run.attrs["estimator"]
    assert bool(run["success"].all())
    X, Y, XH, D, U = (run[k].values for k in ("x", "y", "x_estimate", "d", "u"))
    assert Y.shape == (6, 2) and XH.shape == (6, 4) and D.shape == (5, 3)
    # the occupancy drawn per period within its range, one value per zone and period
    assert np.all((D >= building.OCCUPANCY[0]) & (D <= building.OCCUPANCY[1]))
    assert len(np.unique(D)) == D.size
    # the sensors: the measured zones plus noise of about SENSOR_STD
    noise = Y - X[:, MEASURED]
    assert 0.02 < np.std(noise) < 5 * building.SENSOR_STD
    # the plant moved with the recorded occupancy, signals and its true parameters
    occupied = _occupied(problem)
    P = occupied.signal_values(0.0, 5)
    w = 1.1 * problem.w_nominal
    xs = ca.SX.sym("x", 4)
    for k in range(5):
        column = occupied.stage_parameters(w, P[k], D[k])
        F = ca.integrator(
            "hand", "cvodes", {"x": xs, "ode": occupied.f(xs, U[k], column)}, 0.0,
            occupied.tau, {"abstol": 1e-10, "reltol": 1e-10},
        )  # fmt: skip
        np.testing.assert_allclose(X[k + 1], np.asarray(F(x0=X[k])["xf"]).ravel(), atol=1e-6)
    # the controller planned on the estimate: the unmeasured zone's within a kelvin
    assert np.max(np.abs(XH[:, 1] - X[:, 1])) < 1.0
    assert np.all(U >= -building.Q_MAX - 1e-9) and np.all(U <= building.Q_MAX + 1e-9)


def test_the_same_seed_gives_the_same_run_and_another_seed_another(problem):
    a, b, c = _loop(problem, 5, 3), _loop(problem, 5, 3), _loop(problem, 6, 3)
    for var in ("x", "y", "d", "u", "x_estimate"):
        np.testing.assert_array_equal(a[var].values, b[var].values)
    assert not np.array_equal(a["d"].values, c["d"].values)
    assert not np.array_equal(a["y"].values, c["y"].values)


def test_the_study_draws_a_days_weather_per_run_and_pairs_the_controllers():
    study = building.experiment(duration=1.0, horizon=4)
    days = [study.run_problem(i, seed=2).signal_values(0.0, 48)[:, 0] for i in (0, 1)]
    assert not np.array_equal(days[0], days[1])
    np.testing.assert_array_equal(
        days[0], study.run_problem(0, seed=2).signal_values(0.0, 48)[:, 0]
    )
    for day in days:  # a spring or autumn day, coldest before dawn
        assert 8 - 7 <= day.min() <= day.max() <= 16 + 7 and np.argmin(day) == 6
    fixed = building.experiment(weather="fixed", duration=1.0, horizon=4)
    assert fixed.run_problem(0, seed=2) is fixed.problem
    nominal = study.run("nominal", 1, seed=2)
    np.testing.assert_array_equal(nominal["p"].values[:, 0], days[1][:2])
    assert np.isfinite(building.energy_cost(nominal)) and building.discomfort(nominal) >= 0


def test_the_told_controller_plans_over_scenarios_carrying_the_occupancy():
    study = building.experiment(duration=1.0, horizon=4, weather="fixed").replace(
        n_samples=4, buffer_batches=1, n_clusters=2
    )
    told = study.controller("clustered_told")
    plain = study.controller("clustered")
    try:
        assert told.name == "clustered_told" and plain.name == "clustered"
        seen = []
        solve = told.stochastic.solve

        def spy(x, sc, _solve=solve, **kw):
            seen.append(sc.w.copy())
            return _solve(x, sc, **kw)

        told.stochastic.solve = spy
        told.reset(0)
        told.plan(building.X0, 0.0)
        W = seen[0]
        p = study.problem
        assert W.shape[1] == p.nw + p.horizon * p.n_disturbances
        D = W[:, p.nw :]
        assert np.all((D >= building.OCCUPANCY[0]) & (D <= building.OCCUPANCY[1]))
        assert not np.allclose(D, building.D_NOMINAL)
    finally:
        for ctrl in (told, plain):
            ctrl.close()


# -- refusals ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("call", "error", "text"),
    [
        (lambda: building.building_problem(r_u=-1.0), ValueError, "r_u must be a finite"),
        (lambda: building.building_problem(r_u="0.1"), TypeError, "r_u must be a number"),
        (lambda: building.building_problem(measured=("Ts",)), ValueError, "measured must name"),
        (lambda: building.building_problem(measured=()), ValueError, "measured must name"),
        (lambda: building.experiment(weather="rainy"), ValueError, "weather must be"),
        (lambda: building.experiment(spread=1.5), ValueError, r"spread must be in \[0, 1\)"),
        (
            lambda: snmpc.Plant(building.building_problem(), measurement_std=[0.2] * 3),
            ValueError,
            "measurement_std",
        ),
        (
            lambda: snmpc.Plant(building.building_problem(measured=None), measurement_std=[0.2]),
            ValueError,
            "measurement_std needs outputs",
        ),
        (
            lambda: building.building_problem().with_signals({"wind": 3.0}),
            ValueError,
            "'wind' is not a signal",
        ),
    ],
)
def test_bad_values_are_refused_in_one_line(call, error, text):
    with pytest.raises(error, match=text) as info:
        call()
    assert "\n" not in str(info.value)


def test_without_sensors_the_loop_measures_the_exact_state():
    problem = building.building_problem(horizon=4, measured=None)
    assert not problem.has_outputs
    run = snmpc.simulate(
        snmpc.NominalMPC(problem), snmpc.Plant(problem), building.X0, n_steps=2, seed=0
    )
    assert run.attrs["controlled_state"] == "true" and "y" not in run
