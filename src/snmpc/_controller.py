"""The controller interface of the closed loop: what :func:`snmpc.simulate` calls."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ._problem import Problem

__all__ = [
    "Controller",
    "Clairvoyant",
    "Plan",
    "TIMING_PARTS",
    "close_controller",
    "start_controller",
]

#: Per-update timing parts every controller reports, in seconds; ``latency`` (from the
#: measurement to the inputs) is ``update`` where a controller does not give it.
TIMING_PARTS = ("batch", "clustering", "solve", "update", "latency")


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
        Seconds spent in each part of :data:`TIMING_PARTS`; ``update`` is the whole call,
        ``latency`` the part of it before the inputs were known (work the controller
        does after that for its next update, such as starting the next batch in the
        background, is not latency).
    info : dict, optional
        Controller-specific figures (failed batch samples, buffer size, ...); the
        closed loop records the scalar ones as ``info_<key>``.
    """

    u: np.ndarray
    success: bool
    status: str
    iterations: int
    slack: np.ndarray
    timings: dict[str, float]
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


def close_controller(ctrl: object) -> None:
    """Stop what a controller runs besides itself (its batch workers), if it has any."""
    close = getattr(ctrl, "close", None)
    if callable(close):
        close()
