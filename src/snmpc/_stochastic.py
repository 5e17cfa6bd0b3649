"""The scenario-based stochastic NMPC of the paper's Section 3.4.

::

    min_{u, mu}  sum_i p_i [ J(u, w_i) + (1 - eps_J)/eps_J * sqrt(sigma_J_i) ] + rho * mu
    s.t.         g(u, w_i) + (1 - eps_g)/eps_g * sqrt(sigma_g_i) <= mu,  mu >= 0,  every i

(``sum_i p_i rho mu = rho mu`` since the weights sum to one.) The variance terms of the
cost do not depend on ``u``: they shift the optimal value, not the optimizer, and are
added to the reported objective. The constraint margins do act: each cluster's
constraint is tightened by ``(1 - eps_g)/eps_g`` times its within-cluster standard
deviation of ``g*``, per constraint component. With a vector slack the penalty is
``rho * sum_j mu_j``.

Margin rules. The factor ``k(eps)`` in front of ``sqrt(sigma)`` is a choice
(:data:`MARGINS`), for the cost terms (``eps_J``) and the constraints (``eps_g``) alike:

* ``"paper"``: ``k = (1 - eps)/eps``, the paper's (9 at ``eps = 0.1``);
* ``"cantelli"``: ``k = sqrt((1 - eps)/eps)`` (3 at 0.1). Cantelli's one-sided
  Chebyshev inequality, ``P(X - E X >= k std X) <= 1 / (1 + k^2)``, makes
  ``P(g > g_bar + k std g) <= eps`` for *any* distribution of ``g`` with that mean and
  standard deviation when ``1 / (1 + k^2) = eps``: the distribution-free guarantee the
  paper invokes through Mesbah (2014), with a third of its margin;
* ``"gaussian"``: ``k = Phi^-1(1 - eps)`` (1.28 at 0.1), exact when ``g`` is Gaussian.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ._clustering import ScenarioSet
from ._deterministic import DeterministicNMPC, InitialGuess
from ._problem import Problem
from ._solvers import FastGate
from ._transcription import Guess, ScenarioTranscription, SolverStats
from ._validation import check_choice, check_open_unit, check_positive_int

__all__ = ["StochasticNMPC", "ScenarioSolution", "MARGINS", "margin_factor"]

#: The margin rules: the factor ``k(eps)`` in front of a within-cluster standard deviation.
MARGINS = ("paper", "cantelli", "gaussian")


def margin_factor(rule: str, eps: float) -> float:
    """The factor ``k(eps)`` of margin rule ``rule`` (see the module docstring).

    Parameters
    ----------
    rule : {"paper", "cantelli", "gaussian"}
        The rule.
    eps : float
        The confidence parameter, in (0, 1).

    Returns
    -------
    float
        ``(1 - eps)/eps``, ``sqrt((1 - eps)/eps)`` or ``Phi^-1(1 - eps)``.
    """
    check_choice("margin", rule, MARGINS)
    if rule == "paper":
        return (1.0 - eps) / eps
    if rule == "cantelli":
        return float(np.sqrt((1.0 - eps) / eps))
    from scipy.stats import norm

    return float(norm.ppf(1.0 - eps))


@dataclass(frozen=True, kw_only=True)
class ScenarioSolution:
    """One solve of the scenario NMPC.

    Parameters
    ----------
    u : ndarray, shape (N, nu)
        The shared optimal input sequence.
    x : ndarray, shape (n, N+1, nx)
        Predicted states at each scenario.
    cost : ndarray, shape (n,)
        ``J(u*, w_i)`` at each scenario.
    g : ndarray, shape (n, nc)
        ``g(u*, w_i)`` at each scenario (before margins).
    margins : ndarray, shape (n, nc)
        Constraint tightening ``(1 - eps_g)/eps_g * sqrt(sigma_g)``.
    slack : ndarray
        Optimal slack ``mu`` (one entry, or one per constraint component).
    objective : float
        The value of the paper's cost (Section 3.4), variance terms and penalty included.
    stats : SolverStats
        Solver outcome.
    guess : Guess
        Warm start for the next solve.
    """

    u: np.ndarray
    x: np.ndarray
    cost: np.ndarray
    g: np.ndarray
    margins: np.ndarray
    slack: np.ndarray
    objective: float
    stats: SolverStats
    guess: Guess

    @property
    def success(self) -> bool:
        """Whether the solver reported convergence."""
        return self.stats.success


def _check_margins(margins: Any, n: int, nc: int) -> np.ndarray:
    """``margins`` as a float array of shape ``(n, nc)``, finite and >= 0, or raise."""
    try:
        M = np.array(margins, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"margins must be a numeric array, got {margins!r}") from None
    if M.shape != (n, nc):
        raise ValueError(f"margins must have shape {(n, nc)}, got {M.shape}")
    if not np.all(np.isfinite(M)) or np.any(M < 0):
        raise ValueError(f"margins must be finite and >= 0, got {M.tolist()}")
    return M


class StochasticNMPC:
    """Scenario NMPC over at most ``n_scenarios`` representatives, built once.

    Parameters
    ----------
    problem : Problem
        The optimal control problem.
    n_scenarios : int
        Number of scenario predictions in the NLP (``n_cl``). A :class:`ScenarioSet`
        with fewer representatives (a degenerate clustering) is padded with copies of
        its heaviest one at weight zero: a copy adds no cost and repeats a constraint.
        One with more (a user clusterer that chose its own number of clusters) gets an
        NLP of its own size, built on first use and kept.
    eps_j, eps_g : float, default 0.1
        Confidence parameters in (0, 1).
    margin : {"paper", "cantelli", "gaussian"}, default "paper"
        Margin rule: the factor in front of the within-cluster standard deviations of
        ``J*`` and ``g*`` (see the module docstring).
    rho : float, default 10
        Slack penalty weight.
    penalty : {"linear", "quadratic"}, default "linear"
        The paper's stochastic problem uses ``rho * mu``.
    slack : {"vector", "scalar", "stepwise"}, default "vector"
        One slack per constraint component, one shared, or one per prediction step
        (``"stepwise"``, shared by the components of that step).
    solver : str, default "ipopt"
        Any CasADi ``nlpsol`` plugin, or ``"fast"`` (the condensed SQP, its result
        refused where doubtful and IPOPT solving from the same guess, see
        :class:`~snmpc.nmpc.Fallback`).
    solver_options : dict, optional
        Its options.
    initial_guess : array_like, mapping, Guess or callable, optional
        Where a solve without a warm start begins, for every scenario: an input held
        over the horizon (shape ``(nu,)``), an input sequence ``(N, nu)`` (the states
        its rollout at each scenario), a trajectory ``{"u": (N, nu), "x": (N+1, nx)}``
        (the same states for every scenario), an earlier solution's ``guess``, or a
        function ``fn(x)`` of the measured state returning one of them. Mid-range
        inputs when omitted; see :meth:`set_initial_guess`.
    """

    def __init__(
        self,
        problem: Problem,
        *,
        n_scenarios: int,
        eps_j: float = 0.1,
        eps_g: float = 0.1,
        margin: str = "paper",
        rho: float = 10.0,
        penalty: str = "linear",
        slack: str = "vector",
        solver: str = "ipopt",
        solver_options: dict[str, Any] | None = None,
        initial_guess: Any = None,
    ) -> None:
        self.problem = problem
        self.n_scenarios = check_positive_int("n_scenarios", n_scenarios)
        self.eps_j = check_open_unit("eps_j", eps_j)
        self.eps_g = check_open_unit("eps_g", eps_g)
        self.margin = check_choice("margin", margin, MARGINS)
        # the paper's rule keeps its exact expression (the studies' results to the bit)
        self._k_g = margin_factor(self.margin, self.eps_g)
        self._k_j = margin_factor(self.margin, self.eps_j)
        self._options: dict[str, Any] = {
            "rho": rho,
            "penalty": penalty,
            "slack": slack,
            "solver": solver,
            "solver_options": solver_options,
        }
        self.transcription = ScenarioTranscription(
            problem, n_scenarios=self.n_scenarios, **self._options
        )
        self._larger: dict[int, ScenarioTranscription] = {}
        self._gate_prior: FastGate | None = None
        self.initial_guess: InitialGuess | None = None
        self.set_initial_guess(initial_guess)

    # the same guess, checked the same way, as the deterministic problem's
    set_initial_guess = DeterministicNMPC.set_initial_guess

    def initial_inputs(self, x: Any) -> np.ndarray | None:
        """The inputs of the initial guess at state ``x``, ``None`` without one.

        What the deterministic solves of the same update (the batch) may start from.

        Parameters
        ----------
        x : array_like, shape (nx,)
            The measured state.

        Returns
        -------
        ndarray, shape (N, nu), or None
            The guess's inputs at ``x``.
        """
        if self.initial_guess is None:
            return None
        return self.initial_guess.at(self.problem.check_state(x))[0]

    def _transcription_for(self, n: int) -> ScenarioTranscription:
        if n <= self.n_scenarios:
            return self.transcription
        if n not in self._larger:
            self._larger[n] = ScenarioTranscription(self.problem, n_scenarios=n, **self._options)
            self._larger[n].gate.prior = self._gate_prior
        return self._larger[n]

    def follow_gate(self, prior: FastGate | None) -> None:
        """Let the fast path's gates follow ``prior`` while they calibrate.

        Parameters
        ----------
        prior : FastGate or None
            Typically the gate of the batch of the same controller (see
            :class:`~snmpc.nmpc.FastGate`); ``None`` to calibrate alone.
        """
        if prior is not None and not isinstance(prior, FastGate):
            raise TypeError(f"prior must be a FastGate, got {type(prior).__name__}")
        self._gate_prior = prior
        for tr in (self.transcription, *self._larger.values()):
            tr.gate.prior = prior

    def forget(self) -> None:
        """Make the next solve independent of the solves before it.

        The solver's memory between calls (the working set of the fast path's QPs) and
        the calibration of its gate start afresh, for every scenario count built; the
        controllers call this in ``reset``, so that a run does not depend on the runs
        solved before it.
        """
        for tr in (self.transcription, *self._larger.values()):
            tr.forget()

    def prepare(self) -> None:
        """Build now what the solvers put off until first needed.

        ``solver="fast"`` builds its IPOPT fallback at the first fallback and the
        exact-Hessian SQP of its Hessian choice at the choice's last trial, which can
        take seconds on a large problem: a loop on a plant's clock calls this before its
        first update, so that no update pays for them. The solves are the same.
        """
        for tr in (self.transcription, *self._larger.values()):
            tr.prepare()

    @staticmethod
    def _cold_start(
        tr: ScenarioTranscription,
        x: np.ndarray,
        W: np.ndarray,
        signals: Any,
        given: InitialGuess | None,
    ) -> Guess:
        if given is None:
            return tr.initial_guess(x, W, signals)
        U, X = given.at(x)
        if X is None:
            return tr.guess_from_inputs(x, W, U, signals)
        return Guess(u=U, x=np.repeat(X[None], tr.n_scenarios, axis=0))

    def margins(self, scenarios: ScenarioSet) -> np.ndarray:
        """Return the constraint margins ``k(eps_g) * sqrt(var_g)`` of the margin rule.

        Parameters
        ----------
        scenarios : ScenarioSet
            Representatives; their within-cluster variances ``var_g`` of ``g*`` set
            the margins.

        Returns
        -------
        ndarray, shape (n, nc)
            How much each representative's constraints are tightened.
        """
        if self.margin == "paper":
            return (1.0 - self.eps_g) / self.eps_g * np.sqrt(scenarios.var_g)
        return self._k_g * np.sqrt(scenarios.var_g)

    def solve(
        self,
        x: Any,
        scenarios: ScenarioSet,
        *,
        guess: Guess | None = None,
        u_prev: Any = None,
        margins: Any = None,
        signals: Any = None,
    ) -> ScenarioSolution:
        """Solve at state ``x`` over the representatives ``scenarios``.

        Parameters
        ----------
        x : array_like, shape (nx,)
            Current state.
        scenarios : ScenarioSet
            Centers, weights and within-cluster variances (the paper's D).
        guess : Guess, array_like, mapping or callable, optional
            Warm start: an earlier solution's ``guess``, or a guess in any form of
            ``initial_guess``; without it the constructor's ``initial_guess``, or
            mid-range inputs.
        u_prev : array_like, shape (nu,), optional
            Input applied last on the plant, seen by a stage cost with a move penalty;
            :meth:`Problem.default_previous_input` when omitted.
        margins : array_like, shape (n, nc), optional
            This solve's constraint margins, >= 0, in place of the margin rule's
            (:meth:`margins`): how a calibration (:class:`~snmpc.nmpc.Calibration`)
            tries one tightening after another on the same NLP. The variance terms of the cost
            still follow the margin rule.
        signals : array_like, shape (N+1, n_signals), optional
            The known signals at the update's time and the horizon's
            (``Problem.signal_values``); needed where the problem has signals.

        Returns
        -------
        ScenarioSolution
            The shared input sequence and its cost and constraints at each scenario.

        Raises
        ------
        TypeError
            If ``scenarios`` is not a :class:`ScenarioSet` or ``x`` is not numeric.
        ValueError
            If ``x`` is not a finite state, or ``scenarios`` has another number of
            parameters or constraint components than the problem, ``margins`` is not
            an ``(n, nc)`` array of finite values >= 0, or a guess is not of the
            horizon's shape or not finite.
        """
        p = self.problem
        x = p.check_state(x)
        if not isinstance(scenarios, ScenarioSet):
            raise TypeError(f"scenarios must be a ScenarioSet, got {type(scenarios).__name__}")
        n = scenarios.n
        # the parameters, each followed by its disturbance sequence where it has one
        widths = {p.nw, p.nw + p.n_disturbances * p.horizon}
        if scenarios.w.shape[1] not in widths or scenarios.var_g.shape[1] != p.nc:
            raise ValueError(
                f"scenarios have nw={scenarios.w.shape[1]}, nc={scenarios.var_g.shape[1]}; "
                f"the problem has nw={p.nw}, nc={p.nc}"
            )
        margins = self.margins(scenarios) if margins is None else _check_margins(margins, n, p.nc)
        W, weights, M = scenarios.w, scenarios.weights, margins
        tr = self._transcription_for(n)
        if n < tr.n_scenarios:
            pad = tr.n_scenarios - n
            k = int(np.argmax(weights))
            W = np.concatenate([W, np.repeat(W[k : k + 1], pad, axis=0)])
            weights = np.concatenate([weights, np.zeros(pad)])
            M = np.concatenate([M, np.repeat(M[k : k + 1], pad, axis=0)])
        if guess is None or not isinstance(guess, Guess):
            given = self.initial_guess if guess is None else InitialGuess(p, guess)
            guess = self._cold_start(tr, x, W, signals, given)
        elif guess.x.shape[0] != tr.n_scenarios:
            guess = tr.guess_from_inputs(x, W, guess.u, signals)
        r = tr.solve_predicted(
            x, W, weights=weights, margins=M, guess=guess,
            u_prev=p.check_previous_input(u_prev), signals=signals,
        )  # fmt: skip
        U, X, slack = r.u, r.x, r.slack
        # The first n rows of the padded W are the scenarios' own parameters.
        costs, gs = r.cost[:n].copy(), r.g[:n].copy()
        if self.margin == "paper":
            variance_terms = (1.0 - self.eps_j) / self.eps_j * np.sqrt(scenarios.var_cost)
        else:
            variance_terms = self._k_j * np.sqrt(scenarios.var_cost)
        pen = tr.rho * float(np.sum(slack**2) if tr.penalty == "quadratic" else np.sum(slack))
        objective = float(np.sum(scenarios.weights * (costs + variance_terms))) + pen
        return ScenarioSolution(
            u=U,
            x=X[:n],
            cost=costs,
            g=gs,
            margins=margins,
            slack=slack,
            objective=objective,
            stats=r.stats,
            guess=Guess(u=U, x=X, slack=slack, extra=r.raw),
        )
