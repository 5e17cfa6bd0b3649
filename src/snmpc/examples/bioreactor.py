r"""A fed-batch bioreactor producing penicillin: a bioprocess with a biomass limit.

The fed-batch fermentation of do-mpc's ``batch_reactor`` example (Fiedler et al.
2023), the penicillin benchmark of Srinivasan, Palanki and Bonvin (2003): biomass
``X`` grows on the substrate ``S`` with substrate-inhibited (Haldane) kinetics and
makes the product ``P``; a feed of flow ``F`` at the inlet concentration ``S_in``
fills the volume ``V``. States ``X, S, P`` (concentrations) and ``V``; input ``F``
(in ``[0, 0.2]``); uncertain parameters the largest growth rate ``mu_m``, the
biomass yield ``Y_x`` and the inlet concentration ``S_in`` (do-mpc's robust MPC
treats ``Y_x`` and ``S_in`` as uncertain). With do-mpc's constants::

    mu(S) = mu_m S / (K_m + S + S^2 / K_i)
    dX/dt = mu(S) X - (F / V) X
    dS/dt = -mu(S) X / Y_x - v X / Y_p + (F / V) (S_in - S)
    dP/dt = v X - (F / V) P
    dV/dt = F

``K_m = 0.05``, ``K_i = 5``, ``v = 0.004``, ``Y_p = 1.2`` and the nominal ``mu_m =
0.02``, ``Y_x = 0.5``, ``S_in = 200``; time in hours, the concentrations and the volume
in the units of do-mpc's example.

The cost is do-mpc's: maximize the product, ``l = lf = -P``, with the move penalty
``(F - F_prev)^2``. do-mpc bounds the biomass by ``X <= 3.7``; here that bound is the
path constraint, ``c = 1000 (X - X_max) <= 0`` (in thousandths, so that the default
slack penalty, ``rho = 10`` on ``mu^2``, weighs a violation strongly), beside do-mpc's
hard bounds ``X, P, V >= 0``, ``S >= -0.01`` and ``P <= 3``. The nominal controller
keeps the substrate near the Haldane optimum ``sqrt(K_m K_i) = 0.5``, where the
biomass grows fastest, then lets it run out so that ``X`` stops at the limit, and
feeds just enough to hold it there: from do-mpc's initial state the constraint is
reached part-way through the batch and stays active to its end (150 h).

References
----------
B. Srinivasan, S. Palanki and D. Bonvin, "Dynamic optimization of batch processes:
I. Characterization of the nominal solution", Computers & Chemical Engineering
27(1), 2003, pp. 1-26 (the fed-batch penicillin fermentation).

F. Fiedler, B. Karg, L. Lüken, D. Brandner, M. Heinlein, F. Brabender and S. Lucia,
"do-mpc: Towards FAIR nonlinear and robust model predictive control", Control
Engineering Practice 140, 2023, 105676 (example ``examples/batch_reactor``).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import xarray as xr

import snmpc

__all__ = ["NOMINAL", "X0", "SPREAD", "bioreactor_problem", "experiment"]

NOMINAL = {"mu_m": 0.02, "Y_x": 0.5, "S_in": 200.0}  # growth rate 1/h, yield, inlet conc.
SPREAD = (0.1, 0.2, 0.1)  # relative half-widths of the parameter box
X0 = np.array([1.0, 0.5, 0.0, 120.0])  # do-mpc's initial state: X, S, P, V
K_M, K_I, V_PAR, Y_P = 0.05, 5.0, 0.004, 1.2  # do-mpc's certain kinetic parameters
F_MAX = 0.2  # largest feed flow


#: The largest weight of a cost term relative to the product's (1): beyond 1/eps the
#: product falls below float64's rounding of that term, which is then the whole cost.
WEIGHT_MAX = 1.0 / np.finfo(float).eps


def bioreactor_problem(
    *,
    x_max: float = 3.7,
    r_u: float = 1.0,
    tau: float = 1.0,
    horizon: int = 20,
    substeps: int = 2,
) -> snmpc.Problem:
    """The fed-batch penicillin fermentation: most product, biomass below its limit.

    See the module docstring for the equations, the constants and their source.

    Parameters
    ----------
    x_max : float, default 3.7
        Largest biomass concentration (path constraint ``1000 (X - x_max) <= 0``).
    r_u : float, default 1.0
        Weight of the move penalty ``(F - F_prev)^2`` (do-mpc's ``rterm``), in
        ``[0, WEIGHT_MAX]``.
    tau : float, default 1.0
        Sampling period, h (do-mpc's).
    horizon : int, default 20
        Prediction horizon ``N`` (do-mpc's).
    substeps : int, default 2
        RK4 steps per period in the predictor.

    Returns
    -------
    snmpc.Problem
        States ``("X", "S", "P", "V")``, input ``("F",)``, parameters ``mu_m, Y_x,
        S_in`` with the :data:`NOMINAL` values, one constraint ``"biomass_max"``.

    Examples
    --------
    >>> from snmpc.examples.bioreactor import bioreactor_problem
    >>> bioreactor_problem().constraint_names
    ('biomass_max',)
    """
    if isinstance(r_u, bool) or not isinstance(r_u, int | float | np.number):
        raise TypeError(f"r_u must be a number, got {r_u!r}")
    if not (np.isfinite(r_u) and r_u >= 0):
        raise ValueError(f"r_u must be a finite number >= 0, got {r_u!r}")
    if r_u > WEIGHT_MAX:
        raise ValueError(
            f"r_u={r_u:.3g} is more than 1/eps = {WEIGHT_MAX:.2g} times the product's weight "
            "in the cost (1): beside it the product is lost to float64 rounding"
        )

    def dynamics(x, u, w):  # noqa: ANN001, ANN202
        mu_m, y_x, s_in = w[0], w[1], w[2]
        biomass, substrate, product, volume = x[0], x[1], x[2], x[3]
        feed = u[0]
        mu = mu_m * substrate / (K_M + substrate + substrate**2 / K_I)
        dilution = feed / volume
        return ca.vertcat(
            mu * biomass - dilution * biomass,
            -mu * biomass / y_x - V_PAR * biomass / Y_P + dilution * (s_in - substrate),
            V_PAR * biomass - dilution * product,
            feed,
        )

    return snmpc.Problem(
        name="bioreactor",
        states=("X", "S", "P", "V"),
        inputs=("F",),
        parameters=NOMINAL,
        dynamics=dynamics,
        stage_cost=lambda x, u, w: -x[2],
        terminal_cost=lambda x, w: -x[2],
        path_constraints=lambda x, u, w: 1000.0 * (x[0] - x_max),
        constraint_names=["biomass_max"],
        move_penalty=r_u,
        tau=tau,
        horizon=horizon,
        u_lb=[0.0],
        u_ub=[F_MAX],
        x_lb=[0.0, -0.01, 0.0, 0.0],
        x_ub=[np.inf, np.inf, 3.0, np.inf],
        x_scale=[1.0, 0.1, 1.0, 100.0],
        u_scale=[F_MAX],
        substeps=substeps,
    )


def final_product(run: xr.Dataset) -> float:
    """Product concentration at the end of the run."""
    return float(run["x"].sel(state="P").values[-1])


def experiment(
    *,
    spread: float = 1.0,
    x_max: float = 3.7,
    duration: float = 150.0,
    horizon: int = 20,
) -> snmpc.Experiment:
    """A fed-batch penicillin fermentation: most product, biomass below its limit.

    The true plants draw ``mu_m``, ``Y_x`` and ``S_in`` uniformly within ``± (0.1, 0.2,
    0.1)`` of their nominal values (:data:`SPREAD`, times ``spread``), and the
    controllers believe the same box; every run starts from do-mpc's initial state
    :data:`X0` and applies one input per update (``m = 1``), for do-mpc's 150 h batch.

    Parameters
    ----------
    spread : float, default 1.0
        Factor on the half-widths :data:`SPREAD` of the parameter box (each below 1
        after the factor).
    x_max : float, default 3.7
        Largest biomass concentration.
    duration : float, default 150.0
        Simulated time of a run, h.
    horizon : int, default 20
        Prediction horizon ``N`` (``tau = 1`` h).

    Returns
    -------
    snmpc.Experiment
        The study, with the metric ``final_product``.
    """
    problem = bioreactor_problem(x_max=x_max, horizon=horizon)
    box = snmpc.UniformSampler.relative(problem.w_nominal, spread * np.asarray(SPREAD))
    return snmpc.Experiment(
        problem=problem,
        x0=X0,
        duration=duration,
        apply_steps=1,
        plants=box,
        sampler=box,
        metrics=[snmpc.Metric("final_product", final_product, label="Product at the end")],
        typical_by="final_product",
        name="bioreactor",
        description=(
            "A fed-batch penicillin fermentation (bioprocess): most product, biomass "
            "limit, uncertain growth rate, yield and feed concentration"
        ),
        labels={
            "X": "X biomass",
            "S": "S substrate",
            "P": "P product",
            "V": "V volume",
            "F": "F feed flow",
            "biomass_max": f"X <= {x_max:g} (in thousandths)",
        },
        time_unit="h",
        run_label="batch",
        parameters={
            "spread": spread,
            "x_max": x_max,
            "duration": duration,
            "horizon": horizon,
        },
    )
