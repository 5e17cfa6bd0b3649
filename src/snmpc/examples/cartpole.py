r"""A cart-pole moved fast along its track: a mechanical system with a swing constraint.

A cart of mass ``M`` carries a pole (a point mass ``m`` at distance ``l`` from the
pivot) hanging below it, as an overhead crane carries its load; a force ``F`` on the
cart, against a viscous friction ``b v``, moves it from ``p = 0`` to ``p_ref``. States
the cart position ``p`` (m), the pole angle ``theta`` from the hanging position (rad,
positive when the pole swings towards ``+p``), the velocities ``v`` (m/s) and
``omega`` (rad/s); input ``F`` (N, in ``[-F_max, F_max]``); uncertain parameters the
pole mass ``m``, its length ``l`` and the friction coefficient ``b``. The cart-pole
equations of Tedrake's *Underactuated Robotics* (chapter 3, ``theta = 0`` hanging),
with ``s = sin(theta)``, ``c = cos(theta)`` and ``f = F - b v``::

    dv/dt     = (f + m s (l omega^2 + g c)) / (M + m s^2)
    domega/dt = -(f c + m l omega^2 c s + (M + m) g s) / (l (M + m s^2))

with the masses and length of acados' "pendulum on cart" example (``M = 1`` kg,
``m = 0.1`` kg, ``l = 0.8`` m); the friction (``b = 0.5`` N s/m), the force bound and
the task are ours. Upright (``theta = pi``) the same model is acados' swing-up test;
it is not used here because the scenario NMPC applies one open-loop input sequence to
every scenario, and over a one-second horizon an unstable pole of another length
drifts away from the others: in our trials the scenario plans gave up the bound and
the pole fell.

The cost tracks the target with the pole at rest, ``l = 10 (p - p_ref)^2 + 10 theta^2
+ 0.1 (v^2 + omega^2) + 1e-4 F^2`` and ``lf = 5 (10 (p - p_ref)^2 + 10 theta^2 + 0.1
(v^2 + omega^2))``; the path constraints bound the swing, ``|theta| <= theta_max``,
written in milliradians, ``c = 1000 (± theta - theta_max) <= 0`` (``swing_pos``,
``swing_neg``), so that the default slack penalty (``rho = 10`` on ``mu^2``) weighs a
predicted violation strongly. A fast transfer accelerates the cart until the pole
lags at ``-theta_max`` and brakes until it leads at ``+theta_max``: both components
are active in closed loop.

References
----------
R. Tedrake, *Underactuated Robotics: Algorithms for Walking, Running, Swimming,
Flying, and Manipulation*, course notes for MIT 6.832, chapter 3 "Acrobots,
Cart-Poles, and Quadrotors", https://underactuated.csail.mit.edu.

R. Verschueren, G. Frison, D. Kouzoupis, J. Frey, N. van Duijkeren, A. Zanelli,
B. Novoselnik, T. Albin, R. Quirynen and M. Diehl, "acados -- a modular open-source
framework for fast embedded optimal control", Mathematical Programming Computation
14, 2022, pp. 147-183 (example ``pendulum_on_cart``).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import xarray as xr

import snmpc

__all__ = ["NOMINAL", "X0", "GRAVITY", "CART_MASS", "cartpole_problem", "experiment"]

NOMINAL = {"m": 0.1, "l": 0.8, "b": 0.5}  # pole mass kg, pole length m, cart friction N s/m
X0 = np.array([0.0, 0.0, 0.0, 0.0])  # cart at the origin, pole hanging at rest
GRAVITY, CART_MASS = 9.81, 1.0  # m/s^2, kg


def cartpole_problem(
    *,
    p_ref: float = 1.0,
    theta_max: float = 0.1,
    f_max: float = 10.0,
    tau: float = 0.05,
    horizon: int = 20,
    substeps: int = 2,
) -> snmpc.Problem:
    """The cart-pole transfer: move the cart to ``p_ref`` with the swing bounded.

    See the module docstring for the equations, the constants and their source.

    Parameters
    ----------
    p_ref : float, default 1.0
        Target position of the cart, m.
    theta_max : float, default 0.1
        Largest swing angle, rad (path constraints ``1000 (± theta - theta_max) <= 0``,
        in mrad).
    f_max : float, default 10.0
        Largest force on the cart, N.
    tau : float, default 0.05
        Sampling period, s.
    horizon : int, default 20
        Prediction horizon ``N`` (one second).
    substeps : int, default 2
        RK4 steps per period in the predictor.

    Returns
    -------
    snmpc.Problem
        States ``("p", "theta", "v", "omega")``, input ``("F",)``, parameters
        ``m, l, b`` with the :data:`NOMINAL` values, constraints ``"swing_pos"`` and
        ``"swing_neg"``.

    Examples
    --------
    >>> from snmpc.examples.cartpole import cartpole_problem
    >>> cartpole_problem().constraint_names
    ('swing_pos', 'swing_neg')
    """

    def dynamics(x, u, w):  # noqa: ANN001, ANN202
        m, length, b = w[0], w[1], w[2]
        theta, v, omega = x[1], x[2], x[3]
        force = u[0] - b * v
        s, c = ca.sin(theta), ca.cos(theta)
        den = CART_MASS + m * s**2
        acc = (force + m * s * (length * omega**2 + GRAVITY * c)) / den
        alpha = -(force * c + m * length * omega**2 * c * s + (CART_MASS + m) * GRAVITY * s) / (
            length * den
        )
        return ca.vertcat(v, omega, acc, alpha)

    def state_cost(x):  # noqa: ANN001, ANN202
        return 10.0 * (x[0] - p_ref) ** 2 + 10.0 * x[1] ** 2 + 0.1 * (x[2] ** 2 + x[3] ** 2)

    return snmpc.Problem(
        name="cartpole",
        states=("p", "theta", "v", "omega"),
        inputs=("F",),
        parameters=NOMINAL,
        dynamics=dynamics,
        stage_cost=lambda x, u, w: state_cost(x) + 1e-4 * u[0] ** 2,
        terminal_cost=lambda x, w: 5.0 * state_cost(x),
        path_constraints=lambda x, u, w: 1000.0 * ca.vertcat(x[1] - theta_max, -x[1] - theta_max),
        constraint_names=["swing_pos", "swing_neg"],
        tau=tau,
        horizon=horizon,
        u_lb=[-f_max],
        u_ub=[f_max],
        x_scale=[1.0, 0.1, 1.0, 1.0],
        u_scale=[f_max],
        substeps=substeps,
    )


def position_rmse(run: xr.Dataset, p_ref: float = 1.0) -> float:
    """Root-mean-square error of the cart position against its target, in m."""
    p = run["x"].sel(state="p").values[1:]
    return float(np.sqrt(np.mean((p - p_ref) ** 2)))


def max_swing(run: xr.Dataset) -> float:
    """Largest swing angle of the pole over the run, in degrees."""
    return float(np.degrees(np.max(np.abs(run["x"].sel(state="theta").values))))


def experiment(
    *,
    spread: float = 0.2,
    p_ref: float = 1.0,
    theta_max: float = 0.1,
    f_max: float = 10.0,
    duration: float = 4.0,
    horizon: int = 20,
) -> snmpc.Experiment:
    """A cart-pole moved fast along its track, its pole's swing bounded.

    The true plants draw the pole mass, the pole length and the friction uniformly
    within ``± spread`` of their nominal values (:meth:`snmpc.UniformSampler.relative`),
    and the controllers believe the same box; every run starts at rest at the origin
    (:data:`X0`) and applies one input per update (``m = 1``).

    Parameters
    ----------
    spread : float, default 0.2
        Relative half-width of the parameter box, in ``[0, 1)``.
    p_ref : float, default 1.0
        Target position of the cart, m.
    theta_max : float, default 0.1
        Largest swing angle, rad.
    f_max : float, default 10.0
        Largest force on the cart, N.
    duration : float, default 4.0
        Simulated time of a run, s.
    horizon : int, default 20
        Prediction horizon ``N`` (``tau = 0.05`` s).

    Returns
    -------
    snmpc.Experiment
        The study, with the metrics ``position_rmse`` and ``max_swing``.
    """
    problem = cartpole_problem(p_ref=p_ref, theta_max=theta_max, f_max=f_max, horizon=horizon)
    box = snmpc.UniformSampler.relative(problem.w_nominal, spread)
    limit = f"{1000 * theta_max:g} mrad"
    return snmpc.Experiment(
        problem=problem,
        x0=X0,
        duration=duration,
        apply_steps=1,
        plants=box,
        sampler=box,
        metrics=[
            snmpc.Metric(
                "position_rmse",
                lambda run: position_rmse(run, p_ref),
                label="Position error of the cart (RMS)",
                unit="m",
            ),
            snmpc.Metric("max_swing", max_swing, label="Largest swing angle", unit="deg"),
        ],
        name="cartpole",
        description=(
            "A cart-pole (mechanics): fast transfer of the cart, swing angle bounded, "
            "uncertain pole mass, length and friction"
        ),
        labels={
            "p": "p cart position",
            "theta": "theta swing angle",
            "v": "v cart velocity",
            "omega": "omega angular velocity",
            "F": "F force on the cart",
            "swing_pos": f"theta <= {limit} (in mrad)",
            "swing_neg": f"theta >= -{limit} (in mrad)",
        },
        units={"p": "m", "theta": "rad", "v": "m/s", "omega": "rad/s", "F": "N"},
        time_unit="s",
        run_label="cart",
        parameters={
            "spread": spread,
            "p_ref": p_ref,
            "theta_max": theta_max,
            "f_max": f_max,
            "duration": duration,
            "horizon": horizon,
        },
    )
