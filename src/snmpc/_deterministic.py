"""Deterministic NMPC: the problem of the paper's Section 3.1 for one known parameter vector."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ._problem import Problem
from ._transcription import Guess, PenaltyForm, ScenarioTranscription, SlackMode, SolverStats
from ._validation import as_finite_vector

__all__ = ["DeterministicNMPC", "Solution"]


@dataclass(frozen=True, kw_only=True)
class Solution:
    """One solve of a deterministic NMPC problem.

    Parameters
    ----------
    u : ndarray, shape (N, nu)
        Optimal input sequence ``u*``.
    x : ndarray, shape (N+1, nx)
        Predicted states, ``x[0]`` being the measured state.
    cost : float
        ``J* = J(u*, w)`` on the prediction, without the slack penalty.
    g : ndarray, shape (nc,)
        ``g*``: for each constraint component, its maximum over the horizon
        (``<= 0`` means satisfied).
    slack : ndarray
        Optimal slack ``mu`` (one entry, or one per constraint component).
    objective : float
        ``J* + penalty(mu)``: what the solver minimized.
    stats : SolverStats
        Success flag, status, iterations and wall time.
    guess : Guess
        The solution as a warm start for the next solve.
    """

    u: np.ndarray
    x: np.ndarray
    cost: float
    g: np.ndarray
    slack: np.ndarray
    objective: float
    stats: SolverStats
    guess: Guess

    @property
    def success(self) -> bool:
        """Whether the solver reported convergence."""
        return self.stats.success


def _check_tightening(tightening: Any, nc: int) -> np.ndarray:
    """The back-off as the margins of the one-scenario NLP, shape ``(1, nc)``, or raise."""
    delta = as_finite_vector("tightening", tightening, nc)
    if np.any(delta < 0):
        raise ValueError(f"tightening must be >= 0, got {delta.tolist()}")
    return delta[None, :]


class DeterministicNMPC:
    """``min_u J(u, w) + rho * ||mu||^2`` subject to ``c(x(i), u(i-1), w) <= mu, mu >= 0``.

    Built once; :meth:`solve` re-solves for any state and parameter vector.

    Parameters
    ----------
    problem : Problem
        The optimal control problem.
    rho : float, default 10.0
        Slack penalty weight.
    penalty : {"quadratic", "linear"}, default "quadratic"
        The paper's deterministic problem uses ``rho * mu**2``.
    slack : {"vector", "scalar", "stepwise"}, default "vector"
        One slack per constraint component, one shared, or one per prediction step
        (``"stepwise"``, shared by the components of that step).
    solver : str, default "ipopt"
        Any CasADi ``nlpsol`` plugin, or ``"fast"``: a condensed SQP (qpOASES) whose
        result is kept only if it converged with the constraints satisfied, else IPOPT
        from the same guess (``stats.method`` tells which).
    solver_options : dict, optional
        Options for ``nlpsol`` (merged over quiet IPOPT defaults); with ``"fast"``,
        for the IPOPT fallback, and an ``"sqp"`` entry for the ``sqpmethod``.
    tightening : array_like, shape (nc,), optional
        A constant back-off ``delta``: the constraints become ``c + delta <= mu``
        (``g*`` is still reported untightened). Zero when omitted.
    """

    def __init__(
        self,
        problem: Problem,
        *,
        rho: float = 10.0,
        penalty: PenaltyForm = "quadratic",
        slack: SlackMode = "vector",
        solver: str = "ipopt",
        solver_options: dict[str, Any] | None = None,
        tightening: Any = None,
    ) -> None:
        self.problem = problem
        self.transcription = ScenarioTranscription(
            problem,
            n_scenarios=1,
            rho=rho,
            penalty=penalty,
            slack=slack,
            solver=solver,
            solver_options=solver_options,
        )
        self._weights = np.ones(1)
        if tightening is None:
            self._margins = np.zeros((1, problem.nc))
        else:
            self._margins = _check_tightening(tightening, problem.nc)

    def forget(self) -> None:
        """Make the next solve independent of the solves before it.

        See :meth:`ScenarioTranscription.forget`.
        """
        self.transcription.forget()

    def solve(
        self,
        x: Any,
        w: Any = None,
        *,
        guess: Guess | None = None,
        u_prev: Any = None,
        try_sqp: bool | None = None,
        tightening: Any = None,
        signals: Any = None,
    ) -> Solution:
        """Solve at state ``x`` for parameters ``w`` (nominal when ``None``).

        Parameters
        ----------
        x : array_like, shape (nx,)
            Current state.
        w : array_like, shape (nw,), optional
            Parameter vector; the problem's nominal values when omitted.
        guess : Guess, optional
            Warm start: the ``guess`` of an earlier :class:`Solution`, typically
            ``previous.guess.shifted(m)``; without it the solver starts from mid-range
            inputs and their predicted states.
        u_prev : array_like, shape (nu,), optional
            Input applied last on the plant, seen by a stage cost with a move penalty;
            :meth:`Problem.default_previous_input` when omitted.
        try_sqp : bool, optional
            With ``solver="fast"``: whether this solve tries the condensed SQP before
            IPOPT; by default the transcription's :class:`FastGate` decides.
        tightening : array_like, shape (nc,), optional
            This solve's back-off, >= 0, in place of the constant one of the
            constructor: the margins are parameters of the NLP, so a back-off
            recalibrated at every update (:mod:`snmpc._calibration`) is a re-solve, not
            a rebuild.
        signals : array_like, shape (N+1, n_signals), optional
            The known signals at the update's time and the horizon's
            (``Problem.signal_values``); needed where the problem has signals.

        Returns
        -------
        Solution
            The optimal inputs, their prediction, ``J*`` and ``g*``.

        Raises
        ------
        TypeError
            If ``x`` or ``w`` is not numeric.
        ValueError
            If ``x`` or ``w`` has the wrong length or a value that is not finite, or
            ``tightening`` has not ``nc`` finite entries >= 0.
        """
        p = self.problem
        x = p.check_state(x)
        w = p.w_nominal if w is None else p.check_parameters(w)
        tr = self.transcription
        if guess is None:
            guess = tr.initial_guess(x, w, signals)
        r = tr.solve_predicted(
            x,
            w[None, :],
            weights=self._weights,
            margins=self._margins if tightening is None else _check_tightening(tightening, p.nc),
            guess=guess,
            u_prev=p.check_previous_input(u_prev),
            try_sqp=try_sqp,
            signals=signals,
        )
        U, X, slack = r.u, r.x, r.slack
        cost, g = float(r.cost[0]), r.g[0]
        pen = 0.0
        if slack.size:
            pen = tr.rho * float(np.sum(slack**2) if tr.penalty == "quadratic" else np.sum(slack))
        return Solution(
            u=U,
            x=X[0],
            cost=cost,
            g=g,
            slack=slack,
            objective=cost + pen,
            stats=r.stats,
            guess=Guess(u=U, x=X, slack=slack, extra=r.raw),
        )
