r"""Two cascaded water tanks: a small process-control example with nothing of cancer in it.

A pump feeds the upper tank, which drains through an orifice into the lower tank,
which drains in turn. States ``h1, h2`` (levels, m), input ``q`` (pump command,
m^3/s, in ``[0, q_max]``), uncertain parameters the outlet coefficients ``a1, a2``
(effective orifice areas, m^2) and the pump gain ``k``. With Torricelli's law::

    A dh1/dt = k q - a1 sqrt(2 g h1)
    A dh2/dt = a1 sqrt(2 g h1) - a2 sqrt(2 g h2)

``sqrt`` is replaced by the smooth odd ``h / (h^2 + eps)^(1/4)`` (relative error
``eps / (4 h^2)``): defined for every ``h``, so no NaN near an empty tank.

The cost tracks a reference level of the lower tank with a small input weight,
``l = (h2 - h2_ref)^2 + r_u (q / q_max)^2`` and ``lf = rho_f (h2 - h2_ref)^2``; the
path constraint ``h1 <= h1_max`` prevents the upper tank from overflowing. It is
written in millimetres, ``c = 1000 (h1 - h1_max) <= 0``, so that the NMPC's default
slack penalty (``rho = 10`` on ``mu^2``) keeps a predicted violation below 1e-4 mm.
From the low initial state :data:`X0` the fastest way to raise ``h2`` is to over-fill
``h1``, so the overflow constraint is active during the transient; a start above
``h1_max`` violates it for the first periods whatever the pump does.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np
import xarray as xr

import snmpc

__all__ = [
    "NOMINAL", "X0", "GRAVITY", "AREA", "SENSOR_STD", "tanks_problem", "smooth_sqrt", "experiment",
]  # fmt: skip

NOMINAL = {"a1": 0.02, "a2": 0.02, "k": 1.0}  # outlet coefficients (m^2), pump gain
X0 = np.array([0.1, 0.1])  # initial levels (m): both tanks nearly empty
GRAVITY, AREA, EPS = 9.81, 1.0, 1e-4  # m/s^2; tank cross-section, m^2; sqrt smoothing, m^2


def smooth_sqrt(h, eps: float = EPS):  # noqa: ANN001, ANN201  (CasADi or numpy operand)
    """Smooth odd approximation ``h / (h^2 + eps)^(1/4)`` of ``sqrt(h)`` (CasADi or numpy)."""
    return h / (h * h + eps) ** 0.25


#: A level sensor's noise (standard deviation), m.
SENSOR_STD = 0.01
#: The largest weight of a cost term relative to the tracking error's (1): beyond 1/eps the
#: tracking error falls below float64's rounding of that term, which is then the whole cost.
WEIGHT_MAX = 1.0 / np.finfo(float).eps


def tanks_problem(
    *,
    h2_ref: float = 1.0,
    h1_max: float = 1.3,
    q_max: float = 0.15,
    r_u: float = 0.01,
    rho_f: float = 5.0,
    tau: float = 2.0,
    horizon: int = 15,
    substeps: int = 2,
) -> snmpc.Problem:
    """The two-tank level-control problem.

    Same structure as the cancer example (dynamics, cost, one path constraint, uncertain
    parameters), from another field; see the module docstring for the equations.

    Parameters
    ----------
    h2_ref : float, default 1.0
        Reference level of the lower tank, m.
    h1_max : float, default 1.3
        Overflow level of the upper tank, m (path constraint
        ``1000 (h1 - h1_max) <= 0``, in mm).
    q_max : float, default 0.15
        Largest pump command, m^3/s.
    r_u : float, default 0.01
        Weight of the normalized input ``(q / q_max)^2`` in the stage cost, in
        ``[0, WEIGHT_MAX]``.
    rho_f : float, default 5.0
        Weight of the terminal tracking error, in ``[0, WEIGHT_MAX]``.
    tau : float, default 2.0
        Sampling period, s.
    horizon : int, default 15
        Prediction horizon ``N``.
    substeps : int, default 2
        RK4 steps per period in the predictor.

    Returns
    -------
    snmpc.Problem
        States ``("h1", "h2")``, input ``("q",)``, parameters ``a1, a2, k`` with the
        :data:`NOMINAL` values, one constraint ``"overflow"``.

    See Also
    --------
    snmpc.examples.cancer.cancer_problem : The paper's example.

    Examples
    --------
    >>> from snmpc.examples.tanks import tanks_problem
    >>> tanks_problem().constraint_names
    ('overflow',)
    """
    for name, value in (("r_u", r_u), ("rho_f", rho_f)):
        if isinstance(value, bool) or not isinstance(value, int | float | np.number):
            raise TypeError(f"{name} must be a number, got {value!r}")
        if not (np.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if value > WEIGHT_MAX:
            raise ValueError(
                f"{name}={value:.3g} is more than 1/eps = {WEIGHT_MAX:.2g} times the tracking "
                "error's weight in the cost (1): beside it the tracking error is lost to "
                "float64 rounding"
            )
    c = np.sqrt(2.0 * GRAVITY)

    def dynamics(x, u, w):  # noqa: ANN001, ANN202
        a1, a2, k = w[0], w[1], w[2]
        out1 = a1 * c * smooth_sqrt(x[0])
        out2 = a2 * c * smooth_sqrt(x[1])
        return ca.vertcat((k * u[0] - out1) / AREA, (out1 - out2) / AREA)

    return snmpc.Problem(
        name="tanks",
        states=("h1", "h2"),
        inputs=("q",),
        parameters=NOMINAL,
        dynamics=dynamics,
        stage_cost=lambda x, u, w: (x[1] - h2_ref) ** 2 + r_u * (u[0] / q_max) ** 2,
        terminal_cost=lambda x, w: rho_f * (x[1] - h2_ref) ** 2,
        path_constraints=lambda x, u, w: 1000.0 * (x[0] - h1_max),
        constraint_names=["overflow"],
        tau=tau,
        horizon=horizon,
        u_lb=[0.0],
        u_ub=[q_max],
        u_scale=[q_max],
        substeps=substeps,
    )


def tracking_rmse(run: xr.Dataset, h2_ref: float = 1.0) -> float:
    """Root-mean-square error of the lower tank's level against its reference, in m."""
    h2 = run["x"].sel(state="h2").values[1:]
    return float(np.sqrt(np.mean((h2 - h2_ref) ** 2)))


def experiment(
    *,
    spread: float = 0.2,
    h2_ref: float = 1.0,
    h1_max: float = 1.3,
    duration: float = 240.0,
    horizon: int = 15,
    measured: str | Sequence[str] | None = None,
    sensor_std: float = SENSOR_STD,
) -> snmpc.Experiment:
    """Two cascaded water tanks: fill the lower one to its reference without overflowing.

    The true plants draw the outlet coefficients and the pump gain uniformly within
    ``± spread`` of their nominal values (:meth:`snmpc.UniformSampler.relative`), and the
    controllers believe the same box; every run starts from nearly empty tanks
    (:data:`X0`) and applies one input per update (``m = 1``), as process control does.
    With ``measured``, level sensors with the noise ``sensor_std`` read those tanks only
    and the controllers act on the extended Kalman filter's estimate (``--set
    measured=h2`` on the command line: the overflow bound is then on an estimated level).

    Parameters
    ----------
    spread : float, default 0.2
        Relative half-width of the parameter box, in ``[0, 1)``.
    h2_ref : float, default 1.0
        Reference level of the lower tank, m.
    h1_max : float, default 1.3
        Overflow level of the upper tank, m.
    duration : float, default 240
        Simulated time of a run, s.
    horizon : int, default 15
        Prediction horizon ``N`` (``tau = 2`` s).
    measured : str or sequence of str, optional
        The levels with a sensor (``"h2"``, or ``["h1", "h2"]``); the exact state is
        measured when omitted.
    sensor_std : float, default 0.01
        The standard deviation of each sensor's noise, m (with ``measured`` only).

    Returns
    -------
    snmpc.Experiment
        The study, with the metric ``tracking_rmse``.
    """
    problem = tanks_problem(h2_ref=h2_ref, h1_max=h1_max, horizon=horizon)
    box = snmpc.UniformSampler.relative(problem.w_nominal, spread)
    recorded: dict[str, Any] = {}
    if measured is not None:
        problem = problem.with_outputs(measured)
        recorded = {"measured": list(problem.output_names)}  # the noise: a setting, recorded
    elif sensor_std != SENSOR_STD:
        raise ValueError(f"sensor_std={sensor_std!r} needs measured=[...], the levels sensed")
    return snmpc.Experiment(
        problem=problem,
        x0=X0,
        duration=duration,
        apply_steps=1,
        measurement_std=sensor_std if measured is not None else None,
        plants=box,
        sampler=box,
        metrics=[
            snmpc.Metric(
                "tracking_rmse",
                lambda run: tracking_rmse(run, h2_ref),
                label="Tracking error of h2 (RMS)",
                unit="m",
            )
        ],
        name="tanks",
        description=(
            "Two cascaded water tanks (process control): level tracking, overflow "
            "constraint, uncertain outlets and pump gain"
        ),
        labels={
            "h1": "h1 upper tank level",
            "h2": "h2 lower tank level",
            "q": "q pump command",
            "overflow": f"h1 <= {h1_max:g} m (in mm)",
        },
        units={"h1": "m", "h2": "m", "q": "m^3/s"},
        time_unit="s",
        parameters={
            "spread": spread,
            "h2_ref": h2_ref,
            "h1_max": h1_max,
            "duration": duration,
            "horizon": horizon,
            **recorded,
        },
    )
