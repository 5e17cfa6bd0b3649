"""Deterministic NMPC: the problem of the paper's Section 3.1 for one known parameter vector."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._problem import Problem
from ._transcription import Guess, PenaltyForm, ScenarioTranscription, SlackMode, SolverStats
from ._validation import as_finite_vector, short_repr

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


class InitialGuess:
    """A guess of one's own for the solves that have no earlier solution to start from.

    The forms follow the peers': do-mpc's constant ``u0`` (``MPC.set_initial_guess``),
    acados's inputs and states per stage (``AcadosOcpSolver.set(k, "u" | "x", ...)``),
    or a function of the measured state that returns either. It is checked for shape
    and finiteness when given (a function: each time it returns), so that a bad guess
    fails with its value before a solver sees it.

    Parameters
    ----------
    problem : Problem
        The problem the guess is for (its horizon ``N``, ``nu`` and ``nx``).
    value : array_like, mapping, Guess or callable
        One of

        * shape ``(nu,)``: one input held over the horizon, states its rollout;
        * shape ``(N, nu)``: an input sequence, states its rollout;
        * a mapping with ``"u"`` (either of the above) and optionally ``"x"``, shape
          ``(N+1, nx)``: the inputs and the states of a whole trajectory;
        * a ``Guess`` (an earlier solution's ``guess``): its inputs and states (those
          of its first scenario);
        * a callable ``fn(x)`` of the measured state, shape ``(nx,)``, returning one of
          the above.

    Raises
    ------
    TypeError
        If ``value`` is none of these forms or is not numeric.
    ValueError
        If its inputs or states have another shape than the problem's, or a value that
        is not finite.
    """

    def __init__(self, problem: Problem, value: Any) -> None:
        self.problem = problem
        self.fn: Callable[[np.ndarray], Any] | None = None
        self.fixed: tuple[np.ndarray, np.ndarray | None] | None = None
        if callable(value) and not isinstance(value, Guess):
            self.fn = value
        else:
            self.fixed = self._check(value, "initial_guess")

    def at(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The guess at the measured state ``x``.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            The state of the solve (a checked one).

        Returns
        -------
        u : ndarray, shape (N, nu)
            The inputs.
        x : ndarray, shape (N+1, nx) or None
            The states, their first replaced by ``x``; ``None`` when the guess gives
            inputs only (the solver then starts from their rollout).
        """
        if self.fn is None:
            assert self.fixed is not None
            U, X = self.fixed
        else:
            label = f"initial_guess(x) at x={short_repr(x.tolist())}"
            U, X = self._check(self.fn(np.array(x, dtype=float)), label)
        U = U.copy()
        if X is not None:
            X = X.copy()
            X[0] = x
        return U, X

    def _check(self, value: Any, label: str) -> tuple[np.ndarray, np.ndarray | None]:
        p = self.problem
        states: Any = None
        if isinstance(value, Guess):
            inputs = value.u
            gx = np.asarray(value.x, dtype=float)
            states = gx[0] if gx.ndim == 3 and gx.shape[0] else None
        elif isinstance(value, Mapping):
            unknown = sorted(str(k) for k in value if k not in ("u", "x"))
            if unknown or "u" not in value:
                raise ValueError(
                    f'{label}: a trajectory is a mapping with "u" and optionally "x", got '
                    f"keys {sorted(map(str, value))}"
                )
            inputs, states = value["u"], value.get("x")
        else:
            inputs = value
        U = self._array(label, "inputs", inputs)
        N = p.horizon
        if U.ndim == 1 and U.shape == (p.nu,):
            U = np.tile(U, (N, 1))
        if U.shape != (N, p.nu):
            raise ValueError(
                f"{label}: the inputs must have shape (N, nu) = {(N, p.nu)} or (nu,) = "
                f"({p.nu},), got shape {U.shape}"
            )
        _check_finite(label, "u", U, p.inputs)
        if states is None:
            return U, None
        X = self._array(label, "states", states)
        if X.shape != (N + 1, p.nx):
            raise ValueError(
                f"{label}: the states must have shape (N+1, nx) = {(N + 1, p.nx)}, got "
                f"shape {X.shape}"
            )
        _check_finite(label, "x", X, p.states)
        return U, X

    @staticmethod
    def _array(label: str, what: str, value: Any) -> np.ndarray:
        if isinstance(value, str | bytes) or value is None:
            raise TypeError(f"{label}: the {what} must be numeric, got {short_repr(value)}")
        try:
            return np.array(value, dtype=float)
        except (TypeError, ValueError):
            raise TypeError(
                f"{label}: the {what} must be a numeric array, got {short_repr(value)}"
            ) from None


def _check_finite(label: str, key: str, arr: np.ndarray, names: tuple[str, ...]) -> None:
    bad = np.argwhere(~np.isfinite(arr))
    if bad.size:
        k, j = (int(i) for i in bad[0])
        raise ValueError(f"{label}: {key}[{k}, {j}] ({names[j]}) is {arr[k, j]}, not finite")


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
    initial_guess : array_like, mapping, Guess or callable, optional
        Where a solve without a warm start begins: an input held over the horizon
        (shape ``(nu,)``), an input sequence ``(N, nu)``, a trajectory
        ``{"u": (N, nu), "x": (N+1, nx)}``, an earlier solution's ``guess``, or a
        function ``fn(x)`` of the measured state returning one of them. Mid-range
        inputs and their predicted states when omitted; see :meth:`set_initial_guess`.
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
        initial_guess: Any = None,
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
        self.initial_guess: InitialGuess | None = None
        self.set_initial_guess(initial_guess)

    def set_initial_guess(self, guess: Any) -> None:
        """Begin every solve without a warm start from ``guess``.

        A solve given an earlier solution's guess (the shifted plan of a closed loop)
        still starts from it: this replaces only the mid-range inputs of a cold start.

        Parameters
        ----------
        guess : array_like, mapping, Guess, callable or None
            The forms of the constructor's ``initial_guess``; ``None`` goes back to
            mid-range inputs and their predicted states.

        Raises
        ------
        TypeError
            If ``guess`` is not one of the forms, or not numeric.
        ValueError
            If its inputs or states do not have the horizon's shape, or hold a value
            that is not finite.
        """
        self.initial_guess = None if guess is None else InitialGuess(self.problem, guess)

    def forget(self) -> None:
        """Make the next solve independent of the solves before it.

        The solver's memory between calls (the working set of the fast path's QPs) and
        the calibration of its gate start afresh; the controllers call this in
        ``reset``, so that a run does not depend on the runs solved before it.
        """
        self.transcription.forget()

    def prepare(self) -> None:
        """Build now what the solver put off until first needed.

        See :meth:`snmpc.nmpc.StochasticNMPC.prepare`.
        """
        self.transcription.prepare()

    def _cold_start(
        self, x: np.ndarray, w: np.ndarray, signals: Any, given: InitialGuess | None
    ) -> Guess:
        tr = self.transcription
        if given is None:
            return tr.initial_guess(x, w, signals)
        U, X = given.at(x)
        if X is None:
            return tr.guess_from_inputs(x, w[None, :], U, signals)
        return Guess(u=U, x=X[None])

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
        w : array_like, shape (nw,) or (nw + N * n_disturbances,), optional
            Parameter vector (followed by a disturbance sequence over the horizon,
            ``Problem.disturbance_sequences``, where the problem has disturbances; their
            nominal values when not); the problem's nominal values when omitted.
        guess : Guess, array_like, mapping or callable, optional
            Warm start: the ``guess`` of an earlier :class:`Solution`, typically
            ``previous.guess.shifted(m)``, or a guess in any form of
            ``initial_guess``; without it the solver starts from the constructor's
            ``initial_guess``, or from mid-range inputs and their predicted states.
        u_prev : array_like, shape (nu,), optional
            Input applied last on the plant, seen by a stage cost with a move penalty;
            :meth:`Problem.default_previous_input` when omitted.
        try_sqp : bool, optional
            With ``solver="fast"``: whether this solve tries the condensed SQP before
            IPOPT; by default the transcription's :class:`FastGate` decides.
        tightening : array_like, shape (nc,), optional
            This solve's back-off, >= 0, in place of the constant one of the
            constructor: the margins are parameters of the NLP, so a back-off
            recalibrated at every update (:class:`~snmpc.nmpc.Calibration`) is a
            re-solve, not a rebuild.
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
            If ``x`` or ``w`` has the wrong length or a value that is not finite,
            ``tightening`` has not ``nc`` finite entries >= 0, or a guess not of the
            horizon's shape or not finite.
        """
        p = self.problem
        x = p.check_state(x)
        w = p.w_nominal if w is None else p.check_uncertainty(w)
        tr = self.transcription
        if guess is None:
            guess = self._cold_start(x, w, signals, self.initial_guess)
        elif not isinstance(guess, Guess):
            guess = self._cold_start(x, w, signals, InitialGuess(p, guess))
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
