"""The controller interface of the closed loop: what :func:`snmpc.simulate` calls."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ._problem import Problem

__all__ = [
    "Controller",
    "Clairvoyant",
    "Plan",
    "UpdateReport",
    "TIMING_PARTS",
    "close_controller",
    "start_controller",
    "derived_settings",
]

#: Per-update timing parts every controller reports, in seconds; ``latency`` (from the
#: measurement to the inputs) is ``update`` where a controller does not give it.
TIMING_PARTS = ("batch", "clustering", "solve", "update", "latency")


@dataclass(frozen=True, kw_only=True)
class UpdateReport:
    """What snmpc's controllers report at one update besides the plan, one field a figure.

    A field left ``None`` does not apply to the controller (a nominal MPC has no
    buffer); the closed loop records every other one as the run variable
    ``info_<field>`` (:meth:`variable`), with the scalar entries of :attr:`Plan.info`.

    Parameters
    ----------
    predicted_cost : float, optional
        ``J*`` of the nominal problem's plan.
    failed_samples : float, optional
        Batch solves that failed.
    buffer_size : float, optional
        Samples in the buffer after the update.
    n_scenarios : float, optional
        Representatives of the scenario problem.
    objective : float, optional
        The scenario problem's objective, variance terms and penalty included.
    max_margin : float, optional
        The largest constraint tightening of the scenario problem.
    batch_fallbacks, batch_sqp_skipped : float, optional
        With ``solver="fast"``: batch solves IPOPT made after a refused SQP, and without
        trying it.
    fallback, sqp_skipped : float, optional
        The same for the final solve (1 or 0).
    batch_missed : float, optional
        Batch samples not solved by the deadline.
    n_samples, cluster_stability : float, optional
        With an adaptive ``N_n``: the batch size, and how stable the clustering was.
    batch_wait_ms, prefetched, prediction_error : float, optional
        In ``mode="async"``: the wait for the background batch, whether it was ready,
        and how far the predicted state was from the measured one (scaled).
    calibration_kappa, calibration_trials, calibration_extra_solves : float, optional
        With calibrated margins: the tightening chosen (in units of its scale), the
        trials of the update and the solves beyond an uncalibrated update's.
    calibration_eps_hat, calibration_eps_upper, calibration_certified : float, optional
        The chosen plan's share of violating rollouts, its bound, and whether it was
        certified at ``eps_g`` (1 or 0).
    calibration_budget_exhausted, calibration_fallback, calibration_time : float, optional
        Whether the trial or time budget stopped the search, whether no trial was
        certified (the least violating plan was used), and its seconds.
    """

    predicted_cost: float | None = None
    failed_samples: float | None = None
    buffer_size: float | None = None
    n_scenarios: float | None = None
    objective: float | None = None
    max_margin: float | None = None
    batch_fallbacks: float | None = None
    batch_sqp_skipped: float | None = None
    fallback: float | None = None
    sqp_skipped: float | None = None
    batch_missed: float | None = None
    n_samples: float | None = None
    cluster_stability: float | None = None
    batch_wait_ms: float | None = None
    prefetched: float | None = None
    prediction_error: float | None = None
    calibration_kappa: float | None = None
    calibration_trials: float | None = None
    calibration_extra_solves: float | None = None
    calibration_eps_hat: float | None = None
    calibration_eps_upper: float | None = None
    calibration_certified: float | None = None
    calibration_budget_exhausted: float | None = None
    calibration_fallback: float | None = None
    calibration_time: float | None = None

    def figures(self) -> dict[str, float]:
        """Return the fields that apply, by name.

        Returns
        -------
        dict of str to float
            Every field that is not ``None``, as a float.
        """
        return {
            f.name: float(getattr(self, f.name))
            for f in fields(self)
            if getattr(self, f.name) is not None
        }

    @staticmethod
    def variable(name: str) -> str:
        """Return the run variable a field is recorded as.

        Parameters
        ----------
        name : str
            A field of :class:`UpdateReport`.

        Returns
        -------
        str
            ``info_<name>``.

        Raises
        ------
        ValueError
            If ``name`` is no field.
        """
        if name not in _REPORT_FIELDS:
            raise ValueError(f"{name!r} is no field of UpdateReport")
        return f"info_{name}"


_REPORT_FIELDS = frozenset(f.name for f in fields(UpdateReport))


@dataclass(frozen=True, kw_only=True)
class Plan:
    """What a controller returns at one update.

    Parameters
    ----------
    u : ndarray, shape (N, nu)
        Input sequence; the closed loop applies its first ``m`` rows, clipped to the
        input bounds.
    success : bool
        Whether the final optimization converged. When it did not, ``u`` is the
        fallback: the last successful plan shifted to the current time or, before any
        success, the failed iterate clipped to the input bounds.
    status : str
        Solver return status of the final optimization.
    iterations : int
        Solver iterations of the final optimization.
    slack : ndarray
        Optimal slack ``mu`` of the final optimization (empty without constraints).
    timings : dict of str to float
        Seconds spent in each part: ``batch``, ``clustering``, ``solve``, ``update``
        (the whole call) and ``latency``, the part of it before the inputs were known
        (work the controller does after that for its next update, such as starting the
        next batch in the background, is not latency).
    report : UpdateReport, optional
        The figures of the update of snmpc's controllers, typed.
    info : dict, optional
        Figures of a controller of one's own; the closed loop records the scalar ones as
        ``info_<key>``, beside the report's.
    """

    u: np.ndarray
    success: bool
    status: str
    iterations: int
    slack: np.ndarray
    timings: dict[str, float]
    report: UpdateReport = field(default_factory=lambda: UpdateReport())
    info: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
# The (*args, **kwargs) signature numpydoc reads here is typing.Protocol's placeholder
# __init__: a protocol is never instantiated, so there is no parameter to document.
class Controller(Protocol):  # numpydoc ignore=PR01
    """A receding-horizon controller: ``reset`` it, then ask for a :class:`Plan` at ``(x, t)``.

    Attributes
    ----------
    name : str
        Short label, recorded as the ``controller`` attribute of a closed-loop run.
    problem : Problem
        The optimal control problem the controller plans for.
    """

    name: str
    problem: Problem

    def reset(self, seed: int | np.random.SeedSequence | None = None) -> None:
        """Forget every past update before a new closed loop.

        Parameters
        ----------
        seed : int, SeedSequence or None, optional
            Seed of the controller's own random draws (its uncertainty samples), so
            that a run can be replayed; fresh entropy when ``None``.
        """
        ...

    def plan(self, x: np.ndarray, t: float, *, u_prev: np.ndarray | None = None) -> Plan:
        """Return the input sequence to apply from state ``x`` at time ``t``.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            State measured on the plant.
        t : float
            Time of the update since the start of the run (units of ``problem.tau``);
            tells how far to shift the previous plan for the warm start and the
            fallback.
        u_prev : ndarray, shape (nu,), optional
            The input applied last on the plant (before the run: the one the run was
            started with), which a stage cost with a move penalty sees;
            :func:`snmpc.simulate` always passes it.

        Returns
        -------
        Plan
            The input sequence over the horizon and how it was obtained.
        """
        ...


@runtime_checkable
class Clairvoyant(Protocol):  # numpydoc ignore=PR01
    """A reference controller that a study tells each plant's true parameters."""

    def reveal(self, w: np.ndarray) -> None:
        """Be told the true parameters of the plant of the next run.

        Parameters
        ----------
        w : ndarray, shape (nw,)
            The plant's parameters.
        """
        ...


def start_controller(ctrl: object) -> float:
    """Start what a controller runs besides itself, if it can; the seconds it took."""
    start = getattr(ctrl, "start", None)
    return float(start()) if callable(start) else 0.0


def prepare_controller(ctrl: object) -> float:
    """Build what a controller put off until first needed, if it can; the seconds it took."""
    prepare = getattr(ctrl, "prepare", None)
    return float(prepare()) if callable(prepare) else 0.0


def close_controller(ctrl: object) -> None:
    """Stop what a controller runs besides itself (its batch workers), if it has any."""
    close = getattr(ctrl, "close", None)
    if callable(close):
        close()


def derived_settings(ctrl: object) -> dict[str, list[float]]:
    """What a controller derived from its problem (its ``derived()``), or nothing.

    A controller of one's own need not have ``derived``; the values are made plain lists
    of floats so that they can be stored beside a run's results.
    """
    derived = getattr(ctrl, "derived", None)
    if not callable(derived):
        return {}
    return {
        str(k): np.atleast_1d(np.asarray(v, dtype=float)).tolist()
        for k, v in dict(derived()).items()
    }
