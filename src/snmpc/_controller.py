"""The controller interface of the closed loop, and the nominal MPC."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ._deterministic import DeterministicNMPC, Solution
from ._problem import Problem
from ._transcription import Guess

__all__ = ["Controller", "Plan", "NominalMPC", "TIMING_PARTS"]

#: Per-update timing parts every controller reports, in seconds.
TIMING_PARTS = ("batch", "clustering", "solve", "update")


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
        Seconds spent in each part of :data:`TIMING_PARTS`; ``update`` is the whole call.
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

    def plan(self, x: np.ndarray, t: float) -> Plan:
        """Return the input sequence to apply from state ``x`` at time ``t``.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            State measured on the plant.
        t : float
            Time of the update since the start of the run (units of ``problem.tau``);
            tells how far to shift the previous plan for the warm start and the
            fallback.

        Returns
        -------
        Plan
            The input sequence over the horizon and how it was obtained.
        """
        ...


def close_controller(ctrl: object) -> None:
    """Stop what a controller runs besides itself (its batch workers), if it has any."""
    close = getattr(ctrl, "close", None)
    if callable(close):
        close()


class _Fallback:
    """Keeps the last good plan and returns it shifted when a solve fails."""

    def __init__(self, problem: Problem) -> None:
        self.problem = problem
        self.reset()

    def reset(self) -> None:
        self.u: np.ndarray | None = None
        self.t: float = 0.0
        self.guess: Guess | None = None

    def steps_since(self, t: float) -> int:
        return max(0, int(round((t - self.t) / self.problem.tau)))

    def shifted_guess(self, t: float) -> Guess | None:
        return None if self.guess is None else self.guess.shifted(self.steps_since(t))

    def settle(self, t: float, success: bool, u: np.ndarray, guess: Guess) -> np.ndarray:
        """The inputs to apply at ``t``: a converged plan is kept and returned; after a
        failed solve, the previous plan shifted to ``t`` (the failed iterate, clipped to
        the bounds, when there is none)."""
        if success:
            self.u, self.guess, self.t = u, guess, t
            return u
        if self.u is None:
            return np.clip(u, self.problem.u_lb, self.problem.u_ub)
        k = min(self.steps_since(t), self.u.shape[0])
        return np.concatenate([self.u[k:], np.repeat(self.u[-1:], k, axis=0)], axis=0)


class NominalMPC:
    """Deterministic NMPC with the nominal parameters: the paper's baseline.

    Parameters
    ----------
    problem : Problem
        The optimal control problem.
    rho : float, default 10
        Slack penalty weight.
    penalty : {"quadratic", "linear"}, default "quadratic"
        ``rho * mu**2`` (the paper's eq. nominalPb) or ``rho * mu``.
    slack : {"vector", "scalar"}, default "vector"
        One slack per constraint component or one shared slack.
    solver : str, default "ipopt"
        CasADi ``nlpsol`` plugin, passed to :class:`DeterministicNMPC`.
    solver_options : dict, optional
        Its options, passed to :class:`DeterministicNMPC`.
    w : array_like, optional
        The parameter vector the controller believes in; nominal when omitted.
    """

    name = "nominal"

    def __init__(
        self,
        problem: Problem,
        *,
        rho: float = 10.0,
        penalty: str = "quadratic",
        slack: str = "vector",
        solver: str = "ipopt",
        solver_options: dict[str, Any] | None = None,
        w: Any = None,
    ) -> None:
        self.problem = problem
        self.w = problem.w_nominal.copy() if w is None else problem.check_parameters(w)
        self.nmpc = DeterministicNMPC(
            problem,
            rho=rho,
            penalty=penalty,  # type: ignore[arg-type]
            slack=slack,  # type: ignore[arg-type]
            solver=solver,
            solver_options=solver_options,
        )
        self._memory = _Fallback(problem)

    def reset(self, seed: int | np.random.SeedSequence | None = None) -> None:
        """Forget the warm start and the fallback plan.

        Parameters
        ----------
        seed : int, SeedSequence or None, optional
            Accepted for the :class:`Controller` interface and not used: the nominal
            MPC draws nothing.
        """
        self._memory.reset()
        self.nmpc.forget()

    def plan(self, x: np.ndarray, t: float) -> Plan:
        """Solve the nominal problem at ``x``, warm-started from the shifted last plan.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            State measured on the plant.
        t : float
            Time of the update since the start of the run (units of ``problem.tau``).

        Returns
        -------
        Plan
            The plan, with the predicted cost ``J*`` as ``info["predicted_cost"]``;
            the ``batch`` and ``clustering`` timings are zero.

        Raises
        ------
        TypeError
            If ``x`` is not numeric.
        ValueError
            If ``x`` does not have ``nx`` finite entries.
        """
        t0 = time.perf_counter()
        sol: Solution = self.nmpc.solve(x, self.w, guess=self._memory.shifted_guess(t))
        u = self._memory.settle(t, sol.success, sol.u, sol.guess)
        elapsed = time.perf_counter() - t0
        return Plan(
            u=u,
            success=sol.success,
            status=sol.stats.status,
            iterations=sol.stats.iterations,
            slack=sol.slack,
            timings={
                "batch": 0.0,
                "clustering": 0.0,
                "solve": sol.stats.solve_time,
                "update": elapsed,
            },
            info={"predicted_cost": sol.cost},
        )
