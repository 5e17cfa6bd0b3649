"""Named examples, controller factory and experiment settings shared by the CLI and campaigns.

Seed streams. A study seed ``s`` fixes everything through :class:`numpy.random.SeedSequence`
children with fixed spawn keys, so that a run's randomness depends only on ``s`` and on
the patient index, never on which worker runs it or in which order:

* patient ``i``'s true parameters: ``SeedSequence(s, spawn_key=(PATIENT_STREAM, i))``;
* the controller's own samples in that run: ``SeedSequence(s, spawn_key=(CONTROLLER_STREAM, i))``.

The two streams are independent, as in the paper ("fired independently").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import xarray as xr

from ._controller import Controller, NominalMPC, close_controller
from ._plant import Plant
from ._problem import Problem
from ._sampling import GaussianSampler
from ._simulate import run_summary, simulate
from ._validation import (
    check_buffer_size,
    check_choice,
    check_nonnegative_real,
    check_open_unit,
    check_positive_int,
    check_positive_real,
)
from .examples import cancer

__all__ = [
    "Settings",
    "PRESETS",
    "preset_settings",
    "EXAMPLES",
    "CONTROLLERS",
    "make_problem",
    "make_controller",
    "patient_parameters",
    "patient_seed",
    "controller_seed",
    "run_closed_loop",
    "run_metrics",
]

PATIENT_STREAM = 0
CONTROLLER_STREAM = 1

EXAMPLES = ("cancer",)

#: Named readings of the paper's settings. ``literal`` is Section 4.2 as written; every
#: other preset lists what it changes (REPRODUCTION.md gives the evidence for each).
PRESETS: dict[str, dict[str, Any]] = {
    "literal": {},
    # A near-hard lymphocyte bound (rho = 1e7 instead of 10) and |u| weighing only the
    # chemotherapy (u1 free): the paper's nominal profile then has u1 = 5 throughout and
    # x2 on its bound, as in its Figure TheUnominal.
    "paper": {"rho": 1e7, "u_weights": (0.0, 1.0)},
}
DEFAULT_PRESET = "paper"
CONTROLLERS = ("nominal", "clustered", "full", "random", "unsupervised")


@dataclass(frozen=True, kw_only=True)
class Settings:
    """Every setting of a closed-loop experiment; the defaults are the paper's (Section 4.2).

    Parameters
    ----------
    example : {"cancer"}, default "cancer"
        Named example problem.
    days : float, default 40
        Duration of a closed loop, in days; rounded up to whole sampling periods.
    n_clusters : int, default 3
        ``n_cl``, the number of representatives in the stochastic problem.
    n_samples : int, default 25
        ``N_n``, deterministic problems solved per update.
    buffer_batches : int, default 4
        ``q``; the buffer holds ``n_b = q * N_n`` samples.
    eps_j, eps_g : float, default 0.1
        Confidence parameters of the cost and constraint variance terms, in (0, 1).
    rho : float, default 10
        Slack penalty weight of every controller's problems.
    rho_f : float, default 1000
        Weight of the terminal tumor size in the cost.
    rho_u : float, default 1
        Weight of the input effort ``|u|`` in the cost.
    sigma : float, default 0.2
        Standard deviation of the multiplicative Gaussian ``nu``, both for the
        patients' true parameters and for the controllers' samples.
    apply_steps : int, default 5
        ``m``, inputs applied per update; at most ``horizon``.
    horizon : int, default 10
        Prediction horizon ``N`` in sampling periods.
    slack : {"vector", "scalar"}, default "vector"
        One slack per constraint component, or one shared.
    nominal_penalty : {"quadratic", "linear"}, default "quadratic"
        Slack penalty form of the nominal MPC and of the batch problems.
    stochastic_penalty : {"quadratic", "linear"}, default "linear"
        Slack penalty form of the stochastic problem.
    u_weights : pair of float, default (1, 1)
        Non-negative per-input weights inside ``|u|``.
    constraint_unit : {"normalized", "cells"}, default "normalized"
        Unit of the lymphocyte constraint indicator ``g`` (see
        :func:`snmpc.examples.cancer.cancer_problem`).
    seed : int, default 0
        Study seed: with the patient index it fixes the patient's true parameters and
        the controller's own draws (see the module docstring).
    solver : str, default "fast"
        NLP solver of every controller's problems: ``"fast"`` (a condensed SQP kept only
        when it converges with the constraints satisfied, else IPOPT; see
        :class:`snmpc.ScenarioTranscription`), or a CasADi ``nlpsol`` plugin name such as
        ``"ipopt"``, the paper's solver. The library's own classes default to IPOPT; the
        experiment defaults to the fast path, measured on this example against IPOPT
        (REPRODUCTION.md, benchmarks/README.md).

    Raises
    ------
    TypeError
        If a count is not an integer or a real setting is not a real number.
    ValueError
        If a choice is unknown, a value is out of its range, ``apply_steps`` exceeds
        ``horizon``, ``n_clusters`` exceeds ``n_b``, ``seed`` is not a non-negative
        integer or ``u_weights`` is not two non-negative numbers.
    """

    example: str = "cancer"
    days: float = 40.0
    n_clusters: int = 3
    n_samples: int = 25
    buffer_batches: int = 4
    eps_j: float = 0.1
    eps_g: float = 0.1
    rho: float = 10.0
    rho_f: float = 1000.0
    rho_u: float = 1.0
    sigma: float = 0.2
    apply_steps: int = 5
    horizon: int = 10
    slack: str = "vector"
    nominal_penalty: str = "quadratic"
    stochastic_penalty: str = "linear"
    u_weights: tuple[float, float] = (1.0, 1.0)
    constraint_unit: str = "normalized"
    seed: int = 0
    solver: str = "fast"

    def __post_init__(self) -> None:
        check_choice("example", self.example, EXAMPLES)
        check_positive_real("days", self.days)
        check_positive_int("n_clusters", self.n_clusters)
        check_positive_int("n_samples", self.n_samples)
        check_positive_int("buffer_batches", self.buffer_batches)
        check_open_unit("eps_j", self.eps_j)
        check_open_unit("eps_g", self.eps_g)
        check_nonnegative_real("rho", self.rho)
        check_nonnegative_real("rho_f", self.rho_f)
        check_nonnegative_real("rho_u", self.rho_u)
        check_nonnegative_real("sigma", self.sigma)
        check_positive_int("apply_steps", self.apply_steps)
        check_positive_int("horizon", self.horizon)
        check_choice("slack", self.slack, ("vector", "scalar"))
        check_choice("nominal_penalty", self.nominal_penalty, ("quadratic", "linear"))
        check_choice("stochastic_penalty", self.stochastic_penalty, ("quadratic", "linear"))
        check_choice("constraint_unit", self.constraint_unit, tuple(cancer.CONSTRAINT_UNITS))
        if self.apply_steps > self.horizon:
            raise ValueError(f"apply_steps={self.apply_steps} exceeds the horizon {self.horizon}")
        check_buffer_size(self.n_clusters, self.n_samples, self.buffer_batches)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        uw = tuple(float(v) for v in self.u_weights)
        if len(uw) != 2 or any(not np.isfinite(v) or v < 0 for v in uw):
            raise ValueError(f"u_weights must be two non-negative numbers, got {self.u_weights!r}")
        object.__setattr__(self, "u_weights", uw)
        _check_solver(self.solver)

    def replace(self, **changes: Any) -> Settings:
        """Return a copy with some settings changed, validated again.

        Parameters
        ----------
        **changes : Any
            New values of settings, by field name.

        Returns
        -------
        Settings
            The copy; this instance is unchanged.

        Raises
        ------
        TypeError
            If a name is not a setting, or a new value has the wrong type.
        ValueError
            If a new value is refused, as by :class:`Settings`.
        """
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Return the settings in plain-JSON form.

        Returns
        -------
        dict
            One entry per field, ``u_weights`` as a list.
        """
        d = dataclasses.asdict(self)
        d["u_weights"] = list(self.u_weights)
        return d


def _check_solver(name: object) -> None:
    """``"fast"`` or the name of an NLP solver plugin CasADi can load."""
    if not isinstance(name, str):
        raise TypeError(f"solver must be a string, got {type(name).__name__}")
    if name == "fast":
        return
    import casadi as ca

    try:
        available = ca.has_nlpsol(name)
    except Exception:  # an unknown name can raise instead of returning False
        available = False
    if not available:
        raise ValueError(
            f"unknown solver {name!r}: give 'fast' or a CasADi nlpsol plugin (e.g. 'ipopt')"
        )


def preset_settings(name: str, **overrides: Any) -> Settings:
    """Return the settings of preset ``name`` with some values overridden.

    Parameters
    ----------
    name : str
        A key of :data:`PRESETS`: ``"literal"`` (Section 4.2 as written) or
        ``"paper"``.
    **overrides : Any
        Settings to set over the preset's, by field name.

    Returns
    -------
    Settings
        The :class:`Settings` defaults, then the preset's changes, then ``overrides``.

    Raises
    ------
    TypeError
        If an override is not a setting, or has the wrong type.
    ValueError
        If ``name`` is not a preset, or a value is refused by :class:`Settings`.
    """
    check_choice("preset", name, PRESETS)
    return Settings(**{**PRESETS[name], **overrides})


def make_problem(settings: Settings) -> Problem:
    """The example's problem with the settings' weights and horizon."""
    return cancer.cancer_problem(
        rho_f=settings.rho_f,
        rho_u=settings.rho_u,
        horizon=settings.horizon,
        u_weights=settings.u_weights,
        constraint_unit=settings.constraint_unit,
    )


def initial_state(settings: Settings) -> np.ndarray:
    """The example's initial state."""
    return cancer.X0.copy()


def patient_seed(seed: int, index: int) -> np.random.SeedSequence:
    """Seed of patient ``index``'s true parameters in a study with seed ``seed``."""
    return np.random.SeedSequence(seed, spawn_key=(PATIENT_STREAM, index))


def controller_seed(seed: int, index: int) -> np.random.SeedSequence:
    """Seed of the controller's own draws in run ``index`` of a study with seed ``seed``."""
    return np.random.SeedSequence(seed, spawn_key=(CONTROLLER_STREAM, index))


def patient_parameters(
    problem: Problem, patient: int | None, sigma: float, seed: int = 0
) -> np.ndarray:
    """True parameters: nominal for ``None``, else patient ``patient`` of study ``seed``.

    Drawn as in the paper, ``w = (1 + nu) w̄``, ``nu ~ N(0, sigma^2)``, from
    :func:`patient_seed`, so ``snmpc simulate --patient K --seed S`` replays run ``K`` of
    ``snmpc campaign --seed S``.
    """
    if patient is None:
        return problem.w_nominal.copy()
    if isinstance(patient, bool) or not isinstance(patient, int | np.integer) or patient < 0:
        raise ValueError(f"patient must be 'nominal' or a non-negative integer, got {patient!r}")
    rng = np.random.default_rng(patient_seed(seed, int(patient)))
    return GaussianSampler(problem.w_nominal, sigma=sigma).sample(rng, 1)[0]


def make_controller(
    name: str, problem: Problem, settings: Settings, *, n_jobs: int = 1
) -> Controller:
    """Build a controller by name with the settings' parameters.

    ``n_jobs`` worker processes solve the batch of a scenario controller; it changes
    the speed, never the results.
    """
    check_choice("controller", name, CONTROLLERS)
    if name == "nominal":
        return NominalMPC(
            problem,
            rho=settings.rho,
            penalty=settings.nominal_penalty,
            slack=settings.slack,
            solver=settings.solver,
        )
    from ._controllers import make_stochastic_controller

    return make_stochastic_controller(name, problem, settings, n_jobs=n_jobs)


def run_closed_loop(
    settings: Settings,
    controller: str | Controller,
    w_true: np.ndarray,
    *,
    seed: int | np.random.SeedSequence | None = None,
    n_jobs: int = 1,
) -> xr.Dataset:
    """One closed loop of the example with a patient ``w_true``; returns the run Dataset."""
    problem = make_problem(settings)
    if isinstance(controller, str):
        ctrl = make_controller(controller, problem, settings, n_jobs=n_jobs)
    else:
        ctrl = controller
    try:
        run = simulate(
            ctrl,
            Plant(problem, w_true),
            initial_state(settings),
            duration=settings.days,
            apply_steps=settings.apply_steps,
            seed=seed,
        )
    finally:
        if isinstance(controller, str):  # built here: stopped here
            close_controller(ctrl)
    run.attrs["settings_json"] = __import__("json").dumps(settings.to_dict())
    return run


def run_metrics(run: xr.Dataset) -> dict[str, float]:
    """:func:`run_summary` plus the example's own figures (terminal tumor for the cancer)."""
    out = run_summary(run)
    if run.attrs.get("problem") == "cancer":
        x = run["x"].values
        out["terminal_tumor"] = float(x[-1, 0])
        out["min_lymphocytes"] = float(x[:, 1].min())
    return out
