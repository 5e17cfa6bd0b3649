r"""Combined chemotherapy/immunotherapy of cancer: the example of the paper's Section 4.

States (normalized, see below): ``x1`` tumor cells, ``x2`` circulating lymphocytes,
``x3`` chemotherapy drug concentration, ``x4`` effector immune cells. Inputs: ``u1``
rate of introduction of immune cells (in ``[0, 5]``), ``u2`` rate of introduction of
chemotherapy (in ``[0, 1]``). The 13 uncertain parameters are those the paper declares
uncertain, ``w = (a, b, c1, k3, delta, k2, s2, gamma0, g, r, p0, k1, s1)``, with the
nominal values of its table of parameters. ``h`` is not uncertain in the paper and stays
fixed.

Un-normalized model (the paper's four model equations), ``X`` in cells (``X3`` in drug
units)::

    dX1/dt = a X1 (1 - b X1) - c1 X4 X1 - k3 X3 X1
    dX2/dt = -delta X2 - k2 X3 X2 + s2
    dX3/dt = -gamma0 X3 + u2
    dX4/dt = g X1 / (h + X1) X4 - r X4 - p0 X4 X1 - k1 X4 X3 + s1 u1

Normalization. With ``X = D x``, ``D = diag(1e9, 1e9, 1, 1e9)`` (the paper's
reference state ``x̄``), ``dx_i/dt = (dX_i/dt) / D_i``. Substituting:

* ``x1``: ``a x1 (1 - (b 1e9) x1) - (c1 1e9) x4 x1 - k3 x3 x1`` — the products
  ``b X1`` and ``c1 X4`` carry one factor 1e9 each, so ``b' = 1e9 b = 1.02e-5`` and
  ``c1' = 1e9 c1 = 0.441``; ``k3`` multiplies ``X3`` which is not scaled.
* ``x2``: ``-delta x2 - k2 x3 x2 + s2 / 1e9``, so ``s2' = s2 / 1e9 = 7.5e-3``.
* ``x3``: unchanged (``D3 = 1``).
* ``x4``: ``g x1 / (h / 1e9 + x1) x4 - r x4 - (p0 1e9) x4 x1 - k1 x4 x3 + (s1 / 1e9) u1``:
  the Michaelis-Menten ratio is dimensionless, so ``h`` (in cells) is divided by
  1e9, ``h' = 2.02e-8``; ``p0' = 1e9 p0 = 0.02``; ``s1' = s1 / 1e9 = 0.012``.

The model keeps the *physical* parameter values in ``w`` (so that the multiplicative
uncertainty ``w = (1 + nu) w̄`` acts on the paper's parameters) and applies these
factors inside the dynamics. :func:`unnormalized_rhs` gives the raw equations for
the test that checks the derivation.

Cost and constraint (paper Section 4.1), ``N = 10``, ``tau = 0.2`` day::

    J = rho_f x1(N) + sum_{i=1..N} [ x1(i) + rho_u |u(i-1)| ],   x2(i) >= x2_min = 0.05

``|u|`` is read as the 1-norm ``u1 + u2`` (both inputs are non-negative, so it is smooth
on the feasible set); ``u_weights`` lets a study weigh the two inputs differently.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np
import xarray as xr

import snmpc

__all__ = [
    "PARAMETER_NAMES",
    "NOMINAL",
    "X0",
    "X2_MIN",
    "TAU",
    "STATE_SCALE",
    "H_CELLS",
    "PRESETS",
    "TUMOR_SMALL",
    "CONSTANT_U",
    "constant_policy",
    "cancer_problem",
    "experiment",
    "unnormalized_rhs",
    "sample_patient",
]

PARAMETER_NAMES = (
    "a", "b", "c1", "k3", "delta", "k2", "s2", "gamma0", "g", "r", "p0", "k1", "s1",
)  # fmt: skip
#: The paper's table of parameters (physical units: day^-1, cell^-1, (cell day)^-1, cell day^-1).
NOMINAL = {
    "a": 0.25,
    "b": 1.02e-14,
    "c1": 4.41e-10,
    "k3": 0.6,
    "delta": 1.2e-2,
    "k2": 0.6,
    "s2": 7.5e6,
    "gamma0": 0.9,
    "g": 1.5e-2,
    "r": 4.0e-2,
    "p0": 2e-11,
    "k1": 0.8,
    "s1": 1.2e7,
}
H_CELLS = 2.02e1
STATE_SCALE = np.array([1e9, 1e9, 1.0, 1e9])
X0 = np.array([1.0, 0.15, 0.0, 1.0])
X2_MIN = 0.05
TAU = 0.2
#: Scale of the constraint indicator for each unit of ``g``.
CONSTRAINT_UNITS = {"normalized": 1.0, "cells": 1e9}
STATES = ("tumor", "lymphocytes", "drug", "effector")
INPUTS = ("immune_rate", "chemo_rate")


def normalized_rhs(x, u, w):  # noqa: ANN001, ANN201  (CasADi or numpy operands)
    """Right-hand side of the normalized model, with physical parameters ``w``."""
    a, b, c1, k3, delta, k2, s2, gamma0, g, r, p0, k1, s1 = (w[i] for i in range(13))
    s = 1e9
    x1, x2, x3, x4 = x[0], x[1], x[2], x[3]
    dx1 = a * x1 * (1 - (b * s) * x1) - (c1 * s) * x4 * x1 - k3 * x3 * x1
    dx2 = -delta * x2 - k2 * x3 * x2 + s2 / s
    dx3 = -gamma0 * x3 + u[1]
    dx4 = (
        g * x1 / (H_CELLS / s + x1) * x4
        - r * x4
        - (p0 * s) * x4 * x1
        - k1 * x4 * x3
        + (s1 / s) * u[0]
    )
    return ca.vertcat(dx1, dx2, dx3, dx4)


def unnormalized_rhs(X: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The paper's four model equations in physical units, for numpy arrays."""
    a, b, c1, k3, delta, k2, s2, gamma0, g, r, p0, k1, s1 = w
    X1, X2, X3, X4 = X
    return np.array(
        [
            a * X1 * (1 - b * X1) - c1 * X4 * X1 - k3 * X3 * X1,
            -delta * X2 - k2 * X3 * X2 + s2,
            -gamma0 * X3 + u[1],
            g * X1 / (H_CELLS + X1) * X4 - r * X4 - p0 * X4 * X1 - k1 * X4 * X3 + s1 * u[0],
        ]
    )


#: The largest weight of a cost term, relative to the tumor's (1): beyond 1/eps the
#: tumor's term falls below float64's rounding of that one, which is then the whole cost
#: (the solves fail, or the doses decide alone).
WEIGHT_MAX = 1.0 / np.finfo(float).eps


def cancer_problem(
    *,
    rho_f: float = 1000.0,
    rho_u: float = 1.0,
    horizon: int = 10,
    tau: float = TAU,
    x2_min: float = X2_MIN,
    u_weights: Sequence[float] = (1.0, 1.0),
    constraint_unit: str = "normalized",
    substeps: int = 2,
) -> snmpc.Problem:
    """The paper's cancer-therapy problem.

    Parameters
    ----------
    rho_f : float, default 1000
        Weight of the terminal tumor size, at most ``WEIGHT_MAX``.
    rho_u : float, default 1
        Weight of the input effort ``|u|``; ``rho_u`` times each of ``u_weights`` at
        most ``WEIGHT_MAX``.
    horizon : int, default 10
        Prediction horizon ``N``.
    tau : float, default 0.2
        Sampling period in days.
    x2_min : float, default 0.05
        Lower bound on the normalized lymphocyte population.
    u_weights : pair of float, default (1, 1)
        Per-input weights inside ``|u|`` (the literal reading is (1, 1)).
    constraint_unit : {"normalized", "cells"}, default "normalized"
        Unit of the constraint indicator ``g = x2_min - x2``: normalized (``x2`` in
        units of 1e9 cells, the literal reading) or cells. In cells ``g``, the slack
        and the within-cluster deviation of ``g*`` are 1e9 times larger, so that with
        the paper's ``rho = 10`` the slack penalty dominates the cost: a near-hard
        constraint. The feasible set, hence the margins' effect, is the same.
    substeps : int, default 2
        RK4 steps per period in the predictor.

    Returns
    -------
    snmpc.Problem
        The problem, named ``"cancer"``.
    """
    for name, value in (("rho_f", rho_f), ("rho_u", rho_u)):
        # a negative weight rewards the tumor's growth or the doses: a study of nothing
        if isinstance(value, bool) or not isinstance(value, int | float | np.number):
            raise TypeError(f"{name} must be a number, got {value!r}")
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    uw = np.asarray(u_weights, dtype=float).reshape(-1)
    if uw.shape != (2,) or not np.all(np.isfinite(uw)) or np.any(uw < 0):
        raise ValueError(f"u_weights must be two finite non-negative numbers, got {u_weights!r}")
    with np.errstate(over="ignore"):  # an overflowing product is refused below
        weights = {
            "rho_f": rho_f, "rho_u": rho_u, "u_weights[0]": uw[0], "u_weights[1]": uw[1],
            "rho_u * u_weights[0]": rho_u * uw[0], "rho_u * u_weights[1]": rho_u * uw[1],
        }  # fmt: skip
    for name, value in weights.items():
        if value > WEIGHT_MAX:
            raise ValueError(
                f"{name}={value:.3g} is more than 1/eps = {WEIGHT_MAX:.2g} times the "
                "tumor's weight in the stage cost (1): beside it the cost's other terms "
                "are lost to float64 rounding"
            )
    if constraint_unit not in CONSTRAINT_UNITS:
        raise ValueError(
            f"unknown constraint_unit {constraint_unit!r}; "
            f"choose one of {', '.join(CONSTRAINT_UNITS)}"
        )
    g_scale = CONSTRAINT_UNITS[constraint_unit]
    return snmpc.Problem(
        name="cancer",
        states=STATES,
        inputs=INPUTS,
        parameters=NOMINAL,
        dynamics=normalized_rhs,
        stage_cost=lambda x, u, w: x[0] + rho_u * (uw[0] * u[0] + uw[1] * u[1]),
        terminal_cost=lambda x, w: rho_f * x[0],
        path_constraints=lambda x, u, w: g_scale * (x2_min - x[1]),
        constraint_names=["lymphocytes_min"],
        tau=tau,
        horizon=horizon,
        u_lb=[0.0, 0.0],
        u_ub=[5.0, 1.0],
        substeps=substeps,
    )


def sample_patient(seed: int | np.random.SeedSequence, sigma: float = 0.2) -> np.ndarray:
    """A patient's true parameters ``w = (1 + nu) w̄``, ``nu ~ N(0, sigma^2)`` per parameter.

    Uses the same multiplicative Gaussian (with the same positivity rule) as
    :class:`snmpc.GaussianSampler`, from its own seed.
    """
    w_bar = np.array([NOMINAL[k] for k in PARAMETER_NAMES])
    rng = np.random.default_rng(seed)
    return snmpc.GaussianSampler(w_bar, sigma=sigma).sample(rng, 1)[0]


# -- the study of the paper's Section 4 ----------------------------------------------------

#: Terminal tumor size counted as "vanished" (the paper's 81 % of tumors below 0.01).
TUMOR_SMALL = 0.01

#: Named readings of the paper's settings. ``literal`` is Section 4.2 as written; every
#: other preset lists what it changes (REPRODUCTION.md gives the evidence for each).
PRESETS: dict[str, dict[str, Any]] = {
    "literal": {},
    # A near-hard lymphocyte bound (rho = 1e7 instead of 10) and |u| weighing only the
    # chemotherapy (u1 free): the paper's nominal profile then has u1 = 5 throughout and
    # x2 on its bound, as in its figure "Typical drug delivery under nominal MPC".
    "paper": {"rho": 1e7, "u_weights": (0.0, 1.0)},
    # The same near-hard bound, with each input relative to its upper bound in |u|
    # (u1/5 + u2/1): the immunotherapy is cheap but not free.
    "relative": {"rho": 1e7, "u_weights": (0.2, 1.0)},
    # The same near-hard bound with |u| = u1 + u2 as written, and a 10-day horizon
    # (N = 50) instead of 2 days. With N = 10 the MPCs are myopic: the terminal weight on
    # x1(N) makes chemotherapy look worth its cost within 2 days, and even the MPC told
    # the patient's parameters loses to the constant policy CONSTANT_U. The paper remarks
    # that a longer horizon would have kept its nominal controller out of that trap. Under
    # this reading the decision is not trivial: whom to treat, with how much immunotherapy,
    # and whether to give chemotherapy. The MPC told the parameters gives chemotherapy to
    # some patients, late, and beats the constant policy; the nominal MPC loses to it on
    # the patients whose tumor grows without therapy (REPRODUCTION.md,
    # scripts/cancer_presets.py).
    "long_horizon": {"rho": 1e7, "horizon": 50},
}

#: Section 4.2 of the paper: the values of the ``literal`` preset.
_PAPER_MODEL = {
    "sigma": 0.2,
    "rho_f": 1000.0,
    "rho_u": 1.0,
    "u_weights": (1.0, 1.0),
    "constraint_unit": "normalized",
    "horizon": 10,
}


#: The constant reference policy: full immunotherapy, no chemotherapy, at every period.
CONSTANT_U = (5.0, 0.0)


def constant_policy(e: snmpc.Experiment, n_jobs: int) -> snmpc.ConstantInputs:
    """The ``constant`` controller of the study: :data:`CONSTANT_U` at every period.

    Parameters
    ----------
    e : snmpc.Experiment
        The study (its problem and ``apply_steps``).
    n_jobs : int
        Not used (no batch).

    Returns
    -------
    snmpc.ConstantInputs
        The policy, named ``"constant"``.
    """
    return snmpc.ConstantInputs(e.problem, u=list(CONSTANT_U), apply_steps=e.apply_steps)


def terminal_tumor(run: xr.Dataset) -> float:
    """The tumor size at the end of a run, ``x1(T)`` (normalized)."""
    return float(run["x"].values[-1, 0])


def min_lymphocytes(run: xr.Dataset) -> float:
    """The smallest lymphocyte population of a run, ``min_t x2(t)`` (normalized)."""
    return float(run["x"].values[:, 1].min())


def experiment(
    *,
    preset: str = "literal",
    sigma: float | None = None,
    rho_f: float | None = None,
    rho_u: float | None = None,
    u_weights: Sequence[float] | None = None,
    constraint_unit: str | None = None,
    horizon: int | None = None,
) -> snmpc.Experiment:
    """The paper's cancer-therapy study: chemo/immunotherapy of 40-day patients.

    100 patients ``w = (1 + nu) w̄``, ``nu ~ N(0, sigma^2)`` on all 13 parameters, from
    :data:`X0`, ``m = 5`` inputs applied per update, the controllers believing the same
    distribution; the paper's controller settings (``n_cl = 3``, ``N_n = 25``, ``q = 4``,
    ``eps = 0.1``); solved with ``solver="fast"`` (measured against IPOPT on this
    example: REPRODUCTION.md). A preset fills every value left ``None``; experiment
    settings (``rho``, ``n_clusters``, ``duration``, ...) are changed afterwards with
    :meth:`snmpc.Experiment.replace`, or ``--set`` on the command line.

    Parameters
    ----------
    preset : {"literal", "paper", "relative", "long_horizon"}, default "literal"
        ``literal`` is Section 4.2 as written; ``paper`` sets ``rho = 1e7`` and
        ``u_weights = (0, 1)``, the reading under which the paper's figures appear
        (REPRODUCTION.md); ``relative`` keeps ``rho = 1e7`` and weighs each input by
        its upper bound, ``u_weights = (0.2, 1)``; ``long_horizon`` keeps ``rho = 1e7``
        and ``|u| = u1 + u2`` and predicts 10 days (``horizon = 50``), the reading under
        which a controller has something to decide (see :data:`PRESETS`).
    sigma : float, optional
        Standard deviation of ``nu``, for the patients and for the controllers' samples.
    rho_f : float, optional
        Weight of the terminal tumor size in the cost.
    rho_u : float, optional
        Weight of the input effort ``|u|`` in the cost.
    u_weights : pair of float, optional
        Per-input weights inside ``|u|``.
    constraint_unit : {"normalized", "cells"}, optional
        Unit of the lymphocyte constraint indicator (see :func:`cancer_problem`).
    horizon : int, optional
        Prediction horizon ``N``.

    Returns
    -------
    snmpc.Experiment
        The study, with the metrics ``terminal_tumor`` (threshold 0.01) and
        ``min_lymphocytes``, and the controller ``constant`` (:func:`constant_policy`)
        beside the built-in ones.

    Raises
    ------
    ValueError
        If ``preset`` is unknown or a value is refused.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    given = {
        "sigma": sigma,
        "rho_f": rho_f,
        "rho_u": rho_u,
        "u_weights": u_weights,
        "constraint_unit": constraint_unit,
        "horizon": horizon,
    }
    chosen = {**PRESETS[preset], **{k: v for k, v in given.items() if v is not None}}
    model = {k: chosen.get(k, v) for k, v in _PAPER_MODEL.items()}
    settings = {k: v for k, v in chosen.items() if k not in _PAPER_MODEL}
    u_weights_ = tuple(float(v) for v in model["u_weights"])
    problem = cancer_problem(
        rho_f=model["rho_f"],
        rho_u=model["rho_u"],
        horizon=model["horizon"],
        u_weights=u_weights_,
        constraint_unit=model["constraint_unit"],
    )
    study = snmpc.Experiment(
        problem=problem,
        x0=X0,
        duration=40.0,
        apply_steps=5,
        plants=snmpc.GaussianSampler(problem.w_nominal, sigma=model["sigma"]),
        sampler=snmpc.GaussianSampler(problem.w_nominal, sigma=model["sigma"]),
        solver="fast",
        metrics=[
            snmpc.Metric(
                "terminal_tumor",
                terminal_tumor,
                label="Terminal tumor size x1(T)",
                unit="-",
                thresholds=(TUMOR_SMALL,),
            ),
            snmpc.Metric(
                "min_lymphocytes", min_lymphocytes, label="Minimal lymphocytes min x2", unit="-"
            ),
        ],
        name="cancer",
        description=(
            "The paper's cancer chemo/immunotherapy study (Section 4): 4 states, "
            "2 inputs, 13 uncertain parameters, x2 >= 0.05"
        ),
        labels={
            "tumor": "x1 tumor cells",
            "lymphocytes": "x2 circulating lymphocytes",
            "drug": "x3 chemotherapy drug",
            "effector": "x4 effector immune cells",
            "immune_rate": "u1 immunotherapy rate",
            "chemo_rate": "u2 chemotherapy rate",
            "lymphocytes_min": "x2 >= 0.05",
        },
        units={"tumor": "-", "lymphocytes": "-", "drug": "-", "effector": "-"},
        time_unit="day",
        run_label="patient",
        typical_by="terminal_tumor",
        controllers={"constant": constant_policy},
        parameters={"preset": preset, **model, "u_weights": list(u_weights_)},
    )
    return study.replace(**settings) if settings else study
