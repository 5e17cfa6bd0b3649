r"""Three thermal zones of an office floor: comfort at the least energy cost, on a day's weather.

A resistance-capacitance (RC) model of a floor of three office zones over one concrete
slab, the grey-box structure of building control (Bacher and Madsen 2011; the zones'
air and light mass as one capacity each, the slab as a shared slow capacity). States
the zones' air temperatures ``T1, T2, T3`` and the slab's ``Ts`` (°C); inputs the
heating (``> 0``) or cooling (``< 0``) power ``q1, q2, q3`` of each zone's heat pump
(kW of heat, in ``[-Q_MAX, Q_MAX]``); time in hours, energy in kWh::

    C_air f_i dT_i/dt = U_env a_i (T_out - T_i) + H_slab (Ts - T_i)
                        + U_INT sum_j (T_j - T_i) + q_i + G_i occ(t) d_i
    C_SLAB dTs/dt     = H_slab sum_i (T_i - Ts) + U_GROUND (T_GROUND - Ts)

Uncertain parameters (the sampler, ±20 % by default): the envelope conductance of a
zone ``U_env`` (walls, windows and ventilation), its air-and-furniture capacity
``C_air`` and the slab coupling ``H_slab``; the factors ``a_i``, ``f_i`` make the
zones differ (:data:`ZONES`). The nominal values are those of a 100 m² office zone:
an envelope of about 1.2 W/(m² K) with ventilation, an effective capacity of about
30 kJ/(m² K) (air, furniture and interior surfaces), a convective coupling of
6 W/(m² K) to a slab whose first centimetres store about 50 Wh/(m² K) over the
floor's 300 m² (ISO 13790's simple hourly method gives values of the same order).

Known signals: the outdoor temperature ``T_out`` (the forecast), the occupancy
schedule ``occ`` (1 from 8 h to 18 h) and the time-of-use electricity price
``price`` (€/kWh, :data:`PEAK` from 7 h to 22 h). Unknown to the controllers:
the occupancy gains, ``G_i occ(t) d_i`` with ``G_i`` the zone's full-occupancy
gains (people, lighting, equipment, about 10 to 30 W/m²) and ``d_i`` the share
present, drawn per period uniformly in :data:`OCCUPANCY` (the controllers assume
its mean, :data:`D_NOMINAL`, unless told the distribution).

The comfort band is ``[21, 24]`` °C while the floor is occupied and ``[17, 27]`` °C
otherwise (a night set-back), six path constraints written as ``g <= 0`` in tenths
of a kelvin, ``10 (T_lo(occ) - T_i) <= 0`` and ``10 (T_i - T_hi(occ)) <= 0``, so
that the default slack penalty (``rho = 10`` on ``mu^2``) weighs a violation of
0.1 K as much as a few cents. The cost is the electricity bill, the heat
``|q_i|`` delivered at the coefficient of performance :data:`COP` paid at the
period's price (``|q|`` smoothed as ``sqrt(q^2 + eps^2)``), with a small weight on
``(q / Q_MAX)^2``.

Sensors: the temperatures of zones 1 and 3 are measured (outputs ``T1, T3``; a room
sensor's noise of :data:`SENSOR_STD`); zone 2 and the slab are estimated, by the
extended Kalman filter of :func:`snmpc.simulate` by default.

References
----------
P. Bacher and H. Madsen, "Identifying suitable models for the heat dynamics of
buildings", Energy and Buildings 43(7), 2011, pp. 1511-1522 (RC grey-box models).

ISO 13790:2008, "Energy performance of buildings - Calculation of energy use for space
heating and cooling" (the 5R1C simple hourly method: zone capacities and conductances).

D. Sturzenegger, D. Gyalistras, M. Morari and R. S. Smith, "Model predictive climate
control of a Swiss office building: implementation, results, and cost-benefit
analysis", IEEE Transactions on Control Systems Technology 24(1), 2016, pp. 1-12
(comfort bands, weather forecasts and occupancy in building MPC).
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import xarray as xr

import snmpc

__all__ = [
    "NOMINAL",
    "ZONES",
    "X0",
    "Q_MAX",
    "COP",
    "PEAK",
    "OFF_PEAK",
    "OCCUPANCY",
    "D_NOMINAL",
    "SENSOR_STD",
    "MEASURED",
    "building_problem",
    "outdoor_table",
    "daily_weather",
    "comfort_band",
    "experiment",
]

#: Nominal uncertain parameters: envelope conductance of a zone (kW/K), its air and
#: furniture capacity (kWh/K), the zone-slab coupling (kW/K).
NOMINAL = {"U_env": 0.12, "C_air": 0.8, "H_slab": 0.6}
#: Per zone: envelope factor ``a_i`` (exposed walls and glazing), capacity factor
#: ``f_i``, full-occupancy gains ``G_i`` (kW): a south office, a north office, a
#: meeting room.
ZONES = {
    "a": (1.2, 0.8, 1.0),
    "f": (1.0, 1.0, 1.2),
    "G": (1.5, 1.2, 3.0),
}
U_INT = 0.1  # kW/K, through the internal walls between two zones
C_SLAB = 15.0  # kWh/K, the slab's active mass under the three zones
U_GROUND, T_GROUND = 0.05, 10.0  # kW/K, °C: the slab's loss to the ground
#: Largest heating or cooling power of a zone's heat pump, kW of heat.
Q_MAX = 3.0
#: Coefficient of performance (heat delivered per electric energy), heating and cooling alike.
COP = 3.0
#: Electricity price, €/kWh: from 7 h to 22 h, and otherwise.
PEAK, OFF_PEAK = 0.30, 0.12
#: The share of a zone's occupants present in an occupied period: uniform in this range.
OCCUPANCY = (0.2, 1.0)
#: The share the controllers assume when they are not told the distribution: its mean.
D_NOMINAL = 0.5 * (OCCUPANCY[0] + OCCUPANCY[1])
#: Standard deviation of a room temperature sensor, K.
SENSOR_STD = 0.2
#: The measured zones.
MEASURED = ("T1", "T3")
#: The comfort band (°C) when occupied and when not.
BAND_OCCUPIED, BAND_EMPTY = (21.0, 24.0), (17.0, 27.0)
#: Initial state at midnight: the zones at 20 °C, the slab at 19.5 °C.
X0 = np.array([20.0, 20.0, 20.0, 19.5])
SMOOTH_ABS = 0.05  # kW: |q| ~ sqrt(q^2 + eps^2)
DAYS = 3  # the signal tables cover the day, the horizon beyond it, and a second day


def _hour_table(fn, tau: float) -> np.ndarray:  # noqa: ANN001
    """Rows ``(t, fn(t))`` every ``tau`` hours over :data:`DAYS` days (held in between)."""
    t = np.arange(0.0, 24.0 * DAYS, tau)
    return np.column_stack([t, [fn(tk) for tk in t]])


def outdoor_table(mean: float = 12.0, amplitude: float = 6.0, tau: float = 0.5) -> np.ndarray:
    """The outdoor temperature forecast: a daily sinusoid, coldest at 3 h, warmest at 15 h.

    Parameters
    ----------
    mean : float, default 12.0
        Daily mean, °C (a day of spring or autumn).
    amplitude : float, default 6.0
        Half the day's range, K.
    tau : float, default 0.5
        Spacing of the rows, h (the sampling period).

    Returns
    -------
    ndarray, shape (n, 2)
        Rows ``(t, T_out)``, a signal table of :class:`snmpc.Problem`.
    """
    return _hour_table(lambda t: mean - amplitude * math.cos(2 * math.pi * (t - 3.0) / 24.0), tau)


def daily_weather(rng: np.random.Generator) -> np.ndarray:
    """A run's outdoor temperature: a day whose mean and range are drawn per run.

    The mean uniformly in ``[8, 16]`` °C, the amplitude in ``[3, 7]`` K (spring and
    autumn days); a study draws it from each run's own signal stream
    (``Experiment(signals={"T_out": daily_weather})``).

    Parameters
    ----------
    rng : numpy.random.Generator
        The run's signal stream.

    Returns
    -------
    ndarray, shape (n, 2)
        The forecast table of :func:`outdoor_table`.
    """
    return outdoor_table(float(rng.uniform(8.0, 16.0)), float(rng.uniform(3.0, 7.0)))


def _occupied(t: float) -> float:
    return 1.0 if 8.0 <= t % 24.0 < 18.0 else 0.0


def _price(t: float) -> float:
    return PEAK if 7.0 <= t % 24.0 < 22.0 else OFF_PEAK


def comfort_band(occ):  # noqa: ANN001, ANN201  (CasADi or numpy operand)
    """The comfort band ``(T_lo, T_hi)`` in °C for the occupancy ``occ`` (0 or 1)."""
    lo = BAND_EMPTY[0] + (BAND_OCCUPIED[0] - BAND_EMPTY[0]) * occ
    hi = BAND_EMPTY[1] + (BAND_OCCUPIED[1] - BAND_EMPTY[1]) * occ
    return lo, hi


def building_problem(
    *,
    tau: float = 0.5,
    horizon: int = 12,
    r_u: float = 0.01,
    substeps: int = 2,
    measured: tuple[str, ...] | None = MEASURED,
) -> snmpc.Problem:
    """The three-zone comfort problem: signals, occupancy disturbances and sensors.

    See the module docstring for the equations, the numbers and their sources.

    Parameters
    ----------
    tau : float, default 0.5
        Sampling period, h (the signal tables are sampled at it).
    horizon : int, default 12
        Prediction horizon ``N`` (6 h at the default ``tau``).
    r_u : float, default 0.01
        Weight of ``sum_i (q_i / Q_MAX)^2`` in the stage cost, € per period, >= 0.
    substeps : int, default 2
        RK4 steps per period in the predictor.
    measured : tuple of str or None, default ("T1", "T3")
        The zones whose temperature is measured (the outputs); ``None`` measures the
        exact state.

    Returns
    -------
    snmpc.Problem
        States ``("T1", "T2", "T3", "Ts")``, inputs ``("q1", "q2", "q3")``,
        parameters ``U_env, C_air, H_slab`` with the :data:`NOMINAL` values, signals
        ``T_out, occ, price``, disturbances ``d1, d2, d3``, constraints ``lo_1 ..
        lo_3`` then ``hi_1 .. hi_3``.

    Raises
    ------
    ValueError
        If ``r_u`` is negative or not finite, or ``measured`` names no zone.

    See Also
    --------
    snmpc.examples.tanks.tanks_problem : A process-control model without signals.

    Examples
    --------
    >>> from snmpc.examples.building import building_problem
    >>> building_problem().signal_names
    ('T_out', 'occ', 'price')
    """
    if isinstance(r_u, bool) or not isinstance(r_u, int | float | np.number):
        raise TypeError(f"r_u must be a number, got {r_u!r}")
    if not (np.isfinite(r_u) and r_u >= 0):
        raise ValueError(f"r_u must be a finite number >= 0, got {r_u!r}")
    zones = ("T1", "T2", "T3")
    if measured is not None:
        measured = tuple(measured)
        bad = [m for m in measured if m not in zones]
        if bad or not measured:
            raise ValueError(f"measured must name zones of {list(zones)}, got {list(measured)}")
    a, f, G = (ca.DM(ZONES[k]) for k in ("a", "f", "G"))
    tau = float(tau)

    def dynamics(x, u, w, p, d):  # noqa: ANN001, ANN202
        U_env, C_air, H_slab = w[0], w[1], w[2]
        T, Ts = x[:3], x[3]
        T_out, occ = p[0], p[1]
        exchange = ca.vertcat(*[sum(T[j] - T[i] for j in range(3) if j != i) for i in range(3)])
        heat = U_env * a * (T_out - T) + H_slab * (Ts - T) + U_INT * exchange + u + G * occ * d
        dTs = (H_slab * ca.sum1(T - Ts) + U_GROUND * (T_GROUND - Ts)) / C_SLAB
        return ca.vertcat(heat / (C_air * f), dTs)

    def electric(u):  # noqa: ANN001, ANN202
        return ca.sum1(ca.sqrt(u * u + SMOOTH_ABS**2)) / COP  # kW

    def stage_cost(x, u, w, p):  # noqa: ANN001, ANN202
        return p[2] * electric(u) * tau + r_u * ca.sumsqr(u / Q_MAX)

    def comfort(x, u, w, p):  # noqa: ANN001, ANN202
        lo, hi = comfort_band(p[1])
        return 10.0 * ca.vertcat(lo - x[:3], x[:3] - hi)

    occupancy = snmpc.UniformSampler([OCCUPANCY[0]] * 3, [OCCUPANCY[1]] * 3)
    return snmpc.Problem(
        name="building",
        states=("T1", "T2", "T3", "Ts"),
        inputs=("q1", "q2", "q3"),
        parameters=NOMINAL,
        dynamics=dynamics,
        stage_cost=stage_cost,
        path_constraints=comfort,
        constraint_names=["lo_1", "lo_2", "lo_3", "hi_1", "hi_2", "hi_3"],
        tau=tau,
        horizon=horizon,
        u_lb=[-Q_MAX] * 3,
        u_ub=[Q_MAX] * 3,
        x_scale=[20.0] * 4,
        u_scale=[Q_MAX] * 3,
        substeps=substeps,
        signals={
            "T_out": outdoor_table(tau=tau),
            "occ": _hour_table(_occupied, tau),
            "price": _hour_table(_price, tau),
        },
        disturbances={"d1": D_NOMINAL, "d2": D_NOMINAL, "d3": D_NOMINAL},
        disturbance_sampler=occupancy,
        outputs=measured,
    )


def energy_cost(run: xr.Dataset, tau: float = 0.5) -> float:
    """The electricity bill of a run, €: ``sum_k price(t_{k+1}) sum_i |q_i(k)| / COP tau``.

    The price of a period is read at its end, as the stage cost reads its signals.
    """
    t, u = run["step"].values + tau, run["u"].values  # "step": each period's start, h
    price = np.array([_price(tk) for tk in t])
    return float(np.sum(price * np.abs(u).sum(axis=1)) / COP * tau)


def discomfort(run: xr.Dataset) -> float:
    """Kelvin-hours outside the comfort band, summed over the zones.

    Each period's predicted-constraint values ``c`` are in tenths of a kelvin: the
    positive parts over the six constraints, times ``tau / 10``.
    """
    c = run["c"].values
    tau = float(run.attrs.get("tau", 0.5))
    return float(np.sum(np.maximum(c, 0.0)) * tau / 10.0)


def _told_clustered(e: snmpc.Experiment, n_jobs: int) -> snmpc.Controller:
    """The clustered SNMPC told the occupancy's distribution: its samples draw it too."""
    ctrl = snmpc.ClusteredMPC(
        e.problem,
        sampler=e.sampler,
        settings=e.settings,
        n_jobs=n_jobs,
        disturbance_sampler=e.problem.disturbance_sampler,
    )
    ctrl.name = "clustered_told"  # the run records it: told apart from the built-in one
    return ctrl


def experiment(
    *,
    spread: float = 0.2,
    duration: float = 24.0,
    horizon: int = 12,
    weather: str = "drawn",
) -> snmpc.Experiment:
    """Three office zones over a day: the comfort band at the least electricity cost.

    The true plants draw ``U_env, C_air, H_slab`` uniformly within ``± spread`` of their
    nominal values, and the controllers believe the same box; every run starts at
    midnight from :data:`X0` and applies one input per update. Each period's
    occupancy shares are drawn by the plant (:data:`OCCUPANCY`); the built-in
    controllers assume their mean, and the study's own controller ``clustered_told``
    (the clustered SNMPC told their distribution) draws them in its samples too. The
    sensors measure :data:`MEASURED` with the noise :data:`SENSOR_STD` (the setting
    ``measurement_std``); the controllers act on the extended Kalman filter's
    estimate. The scenario controllers draw ``N_n = 10`` samples per update; the
    certificate judges every plan against the occupancy the plants draw.

    Parameters
    ----------
    spread : float, default 0.2
        Relative half-width of the parameter box, in ``[0, 1)``.
    duration : float, default 24.0
        Simulated time of a run, h.
    horizon : int, default 12
        Prediction horizon ``N`` (``tau = 0.5`` h).
    weather : {"drawn", "fixed"}, default "drawn"
        Whether each run's outdoor temperature is a day drawn from its own signal
        stream (:func:`daily_weather`), or the default forecast (:func:`outdoor_table`).

    Returns
    -------
    snmpc.Experiment
        The study, with the metrics ``energy_cost`` (€) and ``discomfort`` (K h).

    Raises
    ------
    TypeError
        If ``spread`` is not a number.
    ValueError
        If ``weather`` is neither choice, or ``spread`` is outside ``[0, 1)``.
    """
    if weather not in ("drawn", "fixed"):
        raise ValueError(f"weather must be 'drawn' or 'fixed', got {weather!r}")
    if isinstance(spread, bool) or not isinstance(spread, int | float | np.number):
        raise TypeError(f"spread must be a number, got {spread!r}")
    if not 0 <= spread < 1:
        raise ValueError(f"spread must be in [0, 1) to keep each parameter's sign, got {spread!r}")
    problem = building_problem(horizon=horizon)
    box = snmpc.UniformSampler.relative(problem.w_nominal, spread)
    zone = {f"T{i}": f"T{i} zone {i} air" for i in (1, 2, 3)}
    return snmpc.Experiment(
        problem=problem,
        x0=X0,
        duration=duration,
        apply_steps=1,
        plants=box,
        sampler=box,
        measurement_std=SENSOR_STD,
        n_samples=10,
        signals={"T_out": daily_weather} if weather == "drawn" else None,
        controllers={"clustered_told": _told_clustered},
        metrics=[
            snmpc.Metric(
                "energy_cost",
                lambda run: energy_cost(run, problem.tau),
                label="Electricity bill",
                unit="€",
            ),
            snmpc.Metric("discomfort", discomfort, label="Time outside the band", unit="K h"),
        ],
        typical_by="energy_cost",
        name="building",
        description=(
            "Three office zones over a slab (building climate): comfort band, weather "
            "forecast and prices known, occupancy gains unknown, two noisy sensors"
        ),
        labels={
            **zone,
            "Ts": "Ts slab",
            "q1": "q1 zone 1 heat pump",
            "q2": "q2 zone 2 heat pump",
            "q3": "q3 zone 3 heat pump",
            **{f"lo_{i}": f"T{i} >= band (in 0.1 K)" for i in (1, 2, 3)},
            **{f"hi_{i}": f"T{i} <= band (in 0.1 K)" for i in (1, 2, 3)},
        },
        units={"T1": "°C", "T2": "°C", "T3": "°C", "Ts": "°C", "q1": "kW", "q2": "kW", "q3": "kW"},
        time_unit="h",
        run_label="day",
        parameters={
            "spread": spread,
            "duration": duration,
            "horizon": horizon,
            "weather": weather,
        },
    )
