r"""The van de Vusse CSTR: a chemical reactor with stiff Arrhenius kinetics.

The benchmark reactor of Chen, Kremling and Allgöwer (1995) and Klatt and Engell
(1998), with the numbers of do-mpc's ``CSTR`` example (Fiedler et al. 2023): the
reactions ``A -> B -> C`` and ``2 A -> D`` run in a jacketed tank; the desired
product is ``B``. States the concentrations ``cA, cB`` (mol/L) and the temperatures
of the reactor and of its cooling jacket ``TR, TK`` (degC); inputs the specific feed
``F`` (1/h, in ``[5, 100]``) and the heat removed by the jacket ``Q`` (kW, in
``[-8500, 0]``); uncertain parameters the factors ``alpha`` on the activation energy
of ``2 A -> D`` and ``beta`` on the rate constant of ``A -> B`` (nominal 1, the
ones do-mpc's robust MPC treats as uncertain). With ``T = TR + 273.15`` and the
Arrhenius rates::

    k1 = beta K0_ab exp(-E_ab / T),  k2 = K0_bc exp(-E_bc / T),
    k3 = K0_ad exp(-alpha E_ad / T)

    dcA/dt = F (cA0 - cA) - k1 cA - k3 cA^2
    dcB/dt = -F cB + k1 cA - k2 cB
    dTR/dt = -(k1 cA H_ab + k2 cB H_bc + k3 cA^2 H_ad) / (rho cp)
             + F (T_in - TR) + K_w A_R (TK - TR) / (rho cp V_R)
    dTK/dt = (Q + K_w A_R (TR - TK)) / (m_k cp_k)

(``E`` in kelvin, i.e. divided by the gas constant; all constants below are do-mpc's).
The rates grow by a factor of about 1.35 per 5 degC. Over the operating range the
Jacobian's eigenvalues lie between about -5 and -185 1/h (time constants from 20 s to
12 min, a stiffness ratio of up to 35): with the sampling period of 18 s (0.005 h)
the controller's RK4 predictor takes two steps per period, ``|lambda h| <= 0.5``, well
inside RK4's stability region; the plant is integrated by CVODES.

The cost is do-mpc's, tracking ``cB_ref = 0.6`` mol/L with its move penalty on the
scaled inputs (``0.1 (dF / 100)^2 + 1e-3 (dQ / 2000)^2``), plus a small reward of
the throughput ``- r_F F / 100`` (ours): ``l = (cB - cB_ref)^2 - r_F F / 100`` and
``lf = (cB - cB_ref)^2``. The path constraint is the reactor temperature
``TR <= TR_max = 135`` degC (do-mpc bounds it at 140 degC, softly), written
``c = TR - TR_max <= 0`` in K. Holding ``cB`` at its reference with a higher feed
needs a faster reaction, hence a hotter reactor: the nominal plan drives the
reactor to the bound within minutes (do-mpc's initial state is at 134.14 degC) and
holds it there. The states keep do-mpc's hard bounds ``0.1 <= cA, cB <= 2``,
``TR >= 50`` and ``50 <= TK <= 140`` degC.

References
----------
H. Chen, A. Kremling and F. Allgöwer, "Nonlinear predictive control of a benchmark
CSTR", Proc. 3rd European Control Conference, Rome, 1995, pp. 3247-3252.

K.-U. Klatt and S. Engell, "Gain-scheduling trajectory control of a continuous
stirred tank reactor", Computers & Chemical Engineering 22(4-5), 1998, pp. 491-502.

F. Fiedler, B. Karg, L. Lüken, D. Brandner, M. Heinlein, F. Brabender and S. Lucia,
"do-mpc: Towards FAIR nonlinear and robust model predictive control", Control
Engineering Practice 140, 2023, 105676 (example ``examples/CSTR``).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import xarray as xr

import snmpc

__all__ = ["NOMINAL", "X0", "SPREAD", "cstr_problem", "experiment"]

NOMINAL = {"alpha": 1.0, "beta": 1.0}  # activation-energy factor of A -> D, rate factor of A -> B
SPREAD = (0.05, 0.1)  # do-mpc's robust MPC: alpha in 1 +- 0.05, beta in 1 +- 0.1
X0 = np.array([0.8, 0.5, 134.14, 130.0])  # do-mpc's initial state: cA, cB (mol/L), TR, TK (degC)

K0_AB, K0_BC, K0_AD = 1.287e12, 1.287e12, 9.043e9  # 1/h, 1/h, L/(mol h)
E_AB, E_BC, E_AD = 9758.3, 9758.3, 8560.0  # activation energies over R, K
H_AB, H_BC, H_AD = 4.2, -11.0, -41.85  # reaction enthalpies, kJ/mol
RHO, CP, CP_K = 0.9342, 3.01, 2.0  # density kg/L; heat capacities of content and coolant, kJ/(kg K)
A_R, V_R, M_K = 0.215, 10.01, 5.0  # wall area m^2, volume L, coolant mass kg
T_IN, K_W = 130.0, 4032.0  # feed temperature degC, heat-transfer coefficient kJ/(h m^2 K)
CA0 = (5.7 + 4.5) / 2.0  # feed concentration of A, mol/L
F_MIN, F_MAX, Q_MIN, Q_MAX = 5.0, 100.0, -8500.0, 0.0
F_SCALE, Q_SCALE = 100.0, 2000.0  # do-mpc's input scaling (its move penalty acts on scaled inputs)


#: The largest weight of a cost term relative to the tracking error's (1): beyond 1/eps the
#: tracking error falls below float64's rounding of that term, which is then the whole cost.
WEIGHT_MAX = 1.0 / np.finfo(float).eps


def cstr_problem(
    *,
    cb_ref: float = 0.6,
    tr_max: float = 135.0,
    r_f: float = 0.01,
    tau: float = 0.005,
    horizon: int = 20,
    substeps: int = 2,
) -> snmpc.Problem:
    """The van de Vusse CSTR: track ``cB`` with the reactor temperature bounded.

    See the module docstring for the equations, the constants and their source.

    Parameters
    ----------
    cb_ref : float, default 0.6
        Reference concentration of the product ``B``, mol/L.
    tr_max : float, default 135.0
        Largest reactor temperature, degC (path constraint ``TR - tr_max <= 0``, in K).
    r_f : float, default 0.01
        Weight of the throughput reward ``- r_f F / 100`` in the stage cost; 0 gives
        do-mpc's cost, under which the constraint is active during the transient only;
        ``|r_f|`` at most ``WEIGHT_MAX``.
    tau : float, default 0.005
        Sampling period, h (18 s, do-mpc's).
    horizon : int, default 20
        Prediction horizon ``N`` (do-mpc's).
    substeps : int, default 2
        RK4 steps per period in the predictor.

    Returns
    -------
    snmpc.Problem
        States ``("cA", "cB", "TR", "TK")``, inputs ``("F", "Q")``, parameters
        ``alpha, beta`` with the :data:`NOMINAL` values, one constraint ``"TR_max"``.

    See Also
    --------
    snmpc.examples.tanks.tanks_problem : Another process, without reactions.

    Examples
    --------
    >>> from snmpc.examples.cstr import cstr_problem
    >>> cstr_problem().constraint_names
    ('TR_max',)
    """
    if isinstance(r_f, bool) or not isinstance(r_f, int | float | np.number):
        raise TypeError(f"r_f must be a number, got {r_f!r}")
    if not np.isfinite(r_f):
        raise ValueError(f"r_f must be a finite number, got {r_f!r}")
    if abs(r_f) > WEIGHT_MAX:
        raise ValueError(
            f"r_f={r_f:.3g} is more than 1/eps = {WEIGHT_MAX:.2g} times the tracking error's "
            "weight in the cost (1): beside it the tracking error is lost to float64 rounding"
        )

    def dynamics(x, u, w):  # noqa: ANN001, ANN202
        alpha, beta = w[0], w[1]
        c_a, c_b, t_r, t_k = x[0], x[1], x[2], x[3]
        feed, heat = u[0], u[1]
        temp = t_r + 273.15
        k1 = beta * K0_AB * ca.exp(-E_AB / temp)
        k2 = K0_BC * ca.exp(-E_BC / temp)
        k3 = K0_AD * ca.exp(-alpha * E_AD / temp)
        reaction_heat = (k1 * c_a * H_AB + k2 * c_b * H_BC + k3 * c_a**2 * H_AD) / (-RHO * CP)
        return ca.vertcat(
            feed * (CA0 - c_a) - k1 * c_a - k3 * c_a**2,
            -feed * c_b + k1 * c_a - k2 * c_b,
            reaction_heat + feed * (T_IN - t_r) + K_W * A_R * (t_k - t_r) / (RHO * CP * V_R),
            (heat + K_W * A_R * (t_r - t_k)) / (M_K * CP_K),
        )

    return snmpc.Problem(
        name="cstr",
        states=("cA", "cB", "TR", "TK"),
        inputs=("F", "Q"),
        parameters=NOMINAL,
        dynamics=dynamics,
        stage_cost=lambda x, u, w: (x[1] - cb_ref) ** 2 - r_f * u[0] / F_SCALE,
        terminal_cost=lambda x, w: (x[1] - cb_ref) ** 2,
        path_constraints=lambda x, u, w: x[2] - tr_max,
        constraint_names=["TR_max"],
        move_penalty=[0.1 / F_SCALE**2, 1e-3 / Q_SCALE**2],
        tau=tau,
        horizon=horizon,
        u_lb=[F_MIN, Q_MIN],
        u_ub=[F_MAX, Q_MAX],
        x_lb=[0.1, 0.1, 50.0, 50.0],
        x_ub=[2.0, 2.0, np.inf, 140.0],
        x_scale=[1.0, 1.0, 100.0, 100.0],
        u_scale=[F_SCALE, Q_SCALE],
        substeps=substeps,
    )


def tracking_rmse(run: xr.Dataset, cb_ref: float = 0.6) -> float:
    """Root-mean-square error of ``cB`` against its reference, in mol/L."""
    c_b = run["x"].sel(state="cB").values[1:]
    return float(np.sqrt(np.mean((c_b - cb_ref) ** 2)))


def mean_feed(run: xr.Dataset) -> float:
    """Mean specific feed ``F`` over the run (the throughput), in 1/h."""
    return float(np.mean(run["u"].sel(input="F").values))


def experiment(
    *,
    spread: float = 1.0,
    cb_ref: float = 0.6,
    tr_max: float = 135.0,
    r_f: float = 0.01,
    duration: float = 0.25,
    horizon: int = 20,
) -> snmpc.Experiment:
    """The van de Vusse CSTR: hold cB at its reference, the reactor below 135 degC.

    The true plants draw ``alpha`` and ``beta`` uniformly in do-mpc's box
    ``1 ± (0.05, 0.1)`` (:data:`SPREAD`, times ``spread``), and the controllers believe
    the same box; every run starts from do-mpc's initial state :data:`X0` and applies
    one input per update (``m = 1``), for do-mpc's 50 periods (0.25 h).

    Parameters
    ----------
    spread : float, default 1.0
        Factor on the half-widths :data:`SPREAD` of the parameter box.
    cb_ref : float, default 0.6
        Reference concentration of ``B``, mol/L.
    tr_max : float, default 135.0
        Largest reactor temperature, degC.
    r_f : float, default 0.01
        Weight of the throughput reward in the stage cost.
    duration : float, default 0.25
        Simulated time of a run, h.
    horizon : int, default 20
        Prediction horizon ``N`` (``tau = 0.005`` h).

    Returns
    -------
    snmpc.Experiment
        The study, with the metrics ``tracking_rmse`` and ``mean_feed``.
    """
    problem = cstr_problem(cb_ref=cb_ref, tr_max=tr_max, r_f=r_f, horizon=horizon)
    box = snmpc.UniformSampler.relative(problem.w_nominal, spread * np.asarray(SPREAD))
    return snmpc.Experiment(
        problem=problem,
        x0=X0,
        duration=duration,
        apply_steps=1,
        plants=box,
        sampler=box,
        metrics=[
            snmpc.Metric(
                "tracking_rmse",
                lambda run: tracking_rmse(run, cb_ref),
                label="Tracking error of cB (RMS)",
                unit="mol/L",
            ),
            snmpc.Metric("mean_feed", mean_feed, label="Mean feed F", unit="1/h"),
        ],
        name="cstr",
        description=(
            "The van de Vusse CSTR (chemical reactor): track cB, reactor temperature "
            "bounded, uncertain Arrhenius kinetics"
        ),
        labels={
            "cA": "cA concentration of A",
            "cB": "cB concentration of B",
            "TR": "TR reactor temperature",
            "TK": "TK jacket temperature",
            "F": "F specific feed",
            "Q": "Q jacket heat flow",
            "TR_max": f"TR <= {tr_max:g} degC",
        },
        units={"cA": "mol/L", "cB": "mol/L", "TR": "degC", "TK": "degC", "F": "1/h", "Q": "kW"},
        time_unit="h",
        parameters={
            "spread": spread,
            "cb_ref": cb_ref,
            "tr_max": tr_max,
            "r_f": r_f,
            "duration": duration,
            "horizon": horizon,
        },
    )
