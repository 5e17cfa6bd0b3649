"""The scenario problem as the NMPC classes use it: a form and a solver, behind one facade.

:class:`ScenarioTranscription` puts together what ``snmpc._nlp`` and ``snmpc._solvers``
keep apart: the problem's :class:`~snmpc._nlp.MultipleShootingForm` (built once; a new
problem instance is a re-solve, never a rebuild) and the solver named by ``solver``:

* any CasADi ``nlpsol`` plugin (``"ipopt"`` by default): an
  :class:`~snmpc._solvers.IpoptSolver` on the multiple-shooting form;
* ``"fatrop"``: a :class:`~snmpc._solvers.StructuredSolver`, fatrop on the
  :class:`~snmpc._nlp.StagewiseForm` (the multiple-shooting NLP stage by stage);
* ``"fast"``: ``Fallback(CondensedSQP(), IpoptSolver())`` -- the condensed SQP, whose
  result is accepted only when the solver reports success *and* every constraint holds
  within ``1e-8``, else IPOPT on the multiple-shooting NLP from the same guess (built at
  the first such solve: many problems never need it); :attr:`SolverStats.method` tells
  which path solved and :attr:`SolverStats.refusal` why the SQP's result was refused.
  On a problem where the SQP is refused in most solves, a :class:`FastGate` stops
  trying it (one solve in 20 probes it), so that ``"fast"`` costs little more than
  IPOPT alone.

On top of the solver's result it computes ``J(u*, w_i)`` and ``g(u*, w_i)`` on the
predictor's rollout, which is how the paper defines them.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ._nlp import FAST_MAX_VIOLATION as FAST_MAX_VIOLATION
from ._nlp import Guess as Guess
from ._nlp import MultipleShootingForm
from ._nlp import PenaltyForm as PenaltyForm
from ._nlp import SlackMode as SlackMode
from ._problem import Problem
from ._solvers import FAST_FLIP_ROUNDS as FAST_FLIP_ROUNDS
from ._solvers import FAST_FORGET_REBUILD as FAST_FORGET_REBUILD
from ._solvers import (
    CondensedSQP,
    Fallback,
    IpoptSolver,
    Solver,
    StructuredSolver,
)
from ._solvers import FastGate as FastGate
from ._solvers import Refusal as Refusal
from ._solvers import SolverStats as SolverStats
from ._solvers import last_line as _last_line
from ._solvers import silenced_stdout as _silenced_stdout

#: The ``solver`` name of the condensed SQP with IPOPT fallback.
FAST = "fast"


@dataclass(frozen=True)
class SolveResult:
    """Everything one solve gives, with ``J(u*, w_i)`` and ``g(u*, w_i)`` of every scenario."""

    u: np.ndarray  # (N, nu)
    x: np.ndarray  # (n_s, N+1, nx)
    slack: np.ndarray
    stats: SolverStats
    raw: dict[str, np.ndarray]
    cost: np.ndarray  # (n_s,)
    g: np.ndarray  # (n_s, nc): maximum over the horizon


def _solver_settings(
    solver: str, solver_options: dict[str, Any] | None, penalty: str
) -> tuple[str, dict[str, Any], dict[str, Any] | None]:
    """The NLP plugin, its options and (``solver="fast"``) the SQP's options."""
    fast = solver == FAST
    user = dict(solver_options or {})
    sqp_user = user.pop("sqp", None) if fast else None
    if sqp_user is not None and not isinstance(sqp_user, dict):
        raise TypeError(f"solver_options['sqp'] must be a dict, got {type(sqp_user).__name__}")
    plugin = "ipopt" if fast else solver
    opts = IpoptSolver.settings(plugin, user)
    if not fast:
        return plugin, opts, None
    return plugin, opts, CondensedSQP.settings(penalty, sqp_user)


def make_solver(solver: str, solver_options: dict[str, Any] | None) -> Solver:
    """The solver object a ``solver`` name stands for.

    Parameters
    ----------
    solver : str
        An ``nlpsol`` plugin name, or ``"fast"``.
    solver_options : dict, optional
        Options of the plugin; with ``"fast"``, of the IPOPT fallback, and an ``"sqp"``
        entry for the condensed SQP.

    Returns
    -------
    Solver
        :class:`IpoptSolver`; for ``"fatrop"`` a :class:`StructuredSolver` (the
        plugin needs the problem's stages); for ``"fast"``
        ``Fallback(CondensedSQP(...), IpoptSolver(...))``.
    """
    if not isinstance(solver, str):
        raise TypeError(f"solver must be a CasADi nlpsol plugin name, got {solver!r}")
    if solver_options is not None and not isinstance(solver_options, dict):
        raise TypeError(f"solver_options must be a dict, got {type(solver_options).__name__}")
    if solver == "fatrop":  # only with the structure it needs
        return StructuredSolver(solver, solver_options)
    if solver != FAST:
        return IpoptSolver(solver, solver_options)
    user = dict(solver_options or {})
    sqp_user = user.pop("sqp", None)
    return Fallback(CondensedSQP(sqp_user), IpoptSolver("ipopt", user))


def check_solver_options(
    solver: str, solver_options: dict[str, Any] | None, penalty: str = "quadratic"
) -> None:
    """Raise, naming the option, if the solver refuses ``solver_options``.

    Tried on a one-variable problem (no model, nothing compiled): CasADi checks the
    options' names and types when a solver is made, whatever its problem.

    Raises
    ------
    TypeError
        If ``solver_options`` (or its ``"sqp"`` entry) is not a dict.
    ValueError
        If the solver refuses an option.
    """
    if solver_options is not None and not isinstance(solver_options, dict):
        raise TypeError(f"solver_options must be a dict, got {type(solver_options).__name__}")
    if solver == "fatrop":  # its options are checked with the problem's stages
        return
    plugin, opts, sqp = _solver_settings(solver, solver_options, penalty)
    x = ca.SX.sym("x")
    nlp = {"x": x, "f": (x - 1) ** 2, "g": x}
    user = {k: v for k, v in (solver_options or {}).items() if k != "sqp"}
    try:
        ca.nlpsol("snmpc_probe", plugin, nlp, opts)
    except RuntimeError as exc:

        def alone(one: dict[str, Any]) -> None:
            ca.nlpsol("snmpc_probe", plugin, nlp, _solver_settings(solver, one, penalty)[1])

        raise ValueError(f"solver {plugin!r} {_refused_option(exc, user, alone)}") from None
    if sqp is not None:
        sqp = {k: v for k, v in sqp.items() if k not in ("jit", "jit_options", "compiler")}
        given = (solver_options or {}).get("sqp") or {}

        def alone_sqp(one: dict[str, Any]) -> None:
            opts = CondensedSQP.settings(penalty, one)
            opts = {k: v for k, v in opts.items() if k not in ("jit", "jit_options", "compiler")}
            ca.nlpsol("snmpc_probe", "sqpmethod", nlp, opts)

        with _silenced_stdout():
            try:
                ca.nlpsol("snmpc_probe", "sqpmethod", nlp, sqp)
            except RuntimeError as exc:
                what = _refused_option(exc, given, alone_sqp, "solver_options['sqp']")
                raise ValueError(f"the fast solver {what}") from None


#: What CasADi's failed type assertions mean, as the user would say it.
_EXPECTED = {
    "is_int()": "an integer",
    "is_double()": "a number",
    "is_string()": "a string",
    "is_bool()": "a bool",
    "is_dict()": "a dict",
}


def _refused_option(
    exc: RuntimeError,
    given: dict[str, Any],
    alone: Callable[[dict[str, Any]], None],
    where: str = "solver_options",
) -> str:
    """``refused option 'k'=v (<why>)``: the option named, even where CasADi does not.

    IPOPT's type errors ("type mismatch") do not name the option; each option given is
    then tried alone, on the same one-variable problem, until one is refused.
    """
    why = _last_line(exc)
    text = str(exc)
    named = [k for k in given if re.search(rf"\b{re.escape(str(k).split('.')[-1])}\b", why)]
    if not named:
        for key, value in given.items():
            try:
                with _silenced_stdout():
                    alone({key: value})
            except RuntimeError as refusal:
                named, why, text = [key], _last_line(refusal), str(refusal)
                break
    expected = next((v for k, v in _EXPECTED.items() if f'"{k}"' in text), None)
    if expected is not None and why == "type mismatch":
        why = f"type mismatch, {expected} is expected"
    if len(named) == 1:
        key = named[0]
        return f"refused option {key!r}={given[key]!r} ({where}): {why}"
    return f"refused its options {given} ({where}): {why}"


class ScenarioTranscription:
    """The scenario problem's form and its solver, as the NMPC classes use them.

    A thin facade: :attr:`form` is the problem's
    :class:`~snmpc._nlp.MultipleShootingForm` (``n_scenarios`` predictions sharing one
    input sequence), :attr:`backend` the solver object ``solver`` names
    (:func:`make_solver`); :meth:`solve` hands an instance of the form to the solver and
    adds ``J(u*, w_i)`` and ``g(u*, w_i)`` on the predictor's rollout.

    Parameters
    ----------
    problem : Problem
        The optimal control problem.
    n_scenarios : int
        Number of parallel predictions (1 for the deterministic problem).
    rho : float
        Slack penalty weight (>= 0).
    penalty : {"quadratic", "linear"}
        ``rho * sum(mu**2)`` or ``rho * sum(mu)``.
    slack : {"scalar", "vector", "stepwise"}
        One slack shared by every constraint component (the paper's notation), one per
        component (its vectorized implementation) or one per prediction step.
    solver : str
        Any CasADi ``nlpsol`` plugin, ``"ipopt"`` by default; or ``"fast"``: the
        condensed SQP (DAQP QPs; qpOASES with ``penalty="linear"``), accepted only when
        it converges with the constraints satisfied, else IPOPT on the
        multiple-shooting NLP from the same guess; or ``"fatrop"``: fatrop on the
        problem's stage-wise form.
    solver_options : dict, optional
        Options passed to ``nlpsol``; IPOPT's are merged over quiet defaults. With
        ``"fast"`` they go to the IPOPT fallback, except an ``"sqp"`` entry: a dict
        merged over the condensed ``sqpmethod``'s options.
    """

    def __init__(
        self,
        problem: Problem,
        *,
        n_scenarios: int,
        rho: float,
        penalty: PenaltyForm,
        slack: SlackMode = "vector",
        solver: str = "ipopt",
        solver_options: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(problem, Problem):
            raise TypeError(f"problem must be a snmpc.Problem, got {type(problem).__name__}")
        backend = make_solver(solver, solver_options)
        #: The problem's multiple-shooting form (and, through it, the condensed one).
        self.form = MultipleShootingForm(
            problem, n_scenarios=n_scenarios, rho=rho, penalty=penalty, slack=slack
        )
        self.problem = problem
        self.n_scenarios = self.form.n_scenarios
        self.rho = self.form.rho
        self.penalty = self.form.penalty
        self.slack_mode = self.form.slack_mode
        self.n_slack = self.form.n_slack
        self.rollout = self.form.rollout
        self.solver_name = solver
        self.fast = solver == FAST
        #: The solver object: an :class:`IpoptSolver`, or with ``"fast"`` a
        #: :class:`Fallback` of the condensed SQP and IPOPT.
        self.backend = backend
        backend.setup(self.form)
        #: Whether the sequential solves of this transcription try the condensed SQP
        #: (a batch solver decides for its solves with a gate of its own).
        self.gate = backend.gate if isinstance(backend, Fallback) else FastGate()
        base = backend.secondary if isinstance(backend, Fallback) else backend
        self._base = base
        self.solver_options = (
            base.options if isinstance(base, IpoptSolver) else dict(solver_options or {})
        )
        sqp = backend.primary if isinstance(backend, Fallback) else None
        self.sqp = sqp if isinstance(sqp, CondensedSQP) else None
        self.sqp_options = None if self.sqp is None else self.sqp.options
        self._compile = self.sqp is not None and self.sqp.compile

    def prepare(self) -> None:
        """Build now what the solver put off until first needed.

        The fallback and the exact-Hessian twin: for a loop on a plant's clock, before
        its first update.
        """
        self.backend.prepare(self.form)

    @property
    def solver(self) -> ca.Function:
        """The ``nlpsol`` Function of the multiple-shooting NLP (IPOPT with ``"fast"``,
        built here if no solve has needed it yet)."""
        self._base.setup(self.form)
        function = getattr(self._base, "function", None)
        assert isinstance(function, ca.Function)
        return function

    @property
    def fast_solver(self) -> ca.Function | None:
        """The condensed ``sqpmethod`` Function of ``"fast"`` (``None`` otherwise)."""
        return None if self.sqp is None else self.sqp.function

    # -- helpers -----------------------------------------------------------------------
    def initial_guess(self, x: np.ndarray, w: np.ndarray, signals: Any = None) -> Guess:
        """Mid-range inputs and their prediction: :meth:`MultipleShootingForm.initial_guess`."""
        return self.form.initial_guess(x, w, signals)

    def guess_from_inputs(
        self, x: np.ndarray, w: np.ndarray, U: np.ndarray, signals: Any = None
    ) -> Guess:
        """``U`` and its rollout at ``w``: :meth:`MultipleShootingForm.guess_from_inputs`."""
        return self.form.guess_from_inputs(x, w, U, signals)

    def _predict(
        self,
        x: np.ndarray,
        U: np.ndarray,
        W: np.ndarray,
        u_prev: np.ndarray | None = None,
        signals: Any = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """States ``(n_s, N+1, nx)``, ``J (n_s,)`` and ``g (n_s, nc)`` of ``U`` at the rows of W."""
        return self.form.predict(x, U, W, u_prev, signals)

    def _parameters(
        self,
        x: np.ndarray,
        W: np.ndarray,
        weights: np.ndarray,
        margins: np.ndarray,
        u_prev: np.ndarray | None = None,
        signals: Any = None,
    ) -> np.ndarray:
        return self.form.parameters(x, self.form.scenarios(W, signals), weights, margins, u_prev)

    def solve(
        self,
        x: np.ndarray,
        w: np.ndarray,
        *,
        weights: np.ndarray,
        margins: np.ndarray,
        guess: Guess,
        u_prev: np.ndarray | None = None,
        signals: Any = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, SolverStats, dict[str, np.ndarray]]:
        """Solve at state ``x`` for scenarios ``w`` of shape ``(n_s, nw)``.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            Initial state.
        w : ndarray, shape (n_s, nw)
            Parameters of each scenario.
        weights : ndarray, shape (n_s,)
            Scenario probabilities weighing the costs.
        margins : ndarray, shape (n_s, nc)
            Constraint tightening of each scenario.
        guess : Guess
            Primal warm start (and the multipliers in ``guess.extra`` for IPOPT).
        u_prev : ndarray, shape (nu,), optional
            Input applied before the first period, seen by a move penalty;
            :meth:`Problem.default_previous_input` when omitted.
        signals : ndarray, shape (N+1, n_signals), optional
            The known signals over the horizon (needed where the problem has them).

        Returns
        -------
        u : ndarray, shape (N, nu)
            Optimal inputs, inside their bounds.
        x : ndarray, shape (n_s, N+1, nx)
            Predicted states: the shooting states of the NLP, or the rollout of ``u``
            when the condensed SQP solved.
        slack : ndarray
            Optimal slack.
        stats : SolverStats
            Solver statistics, with the path that solved.
        raw : dict of str to ndarray
            ``lam_x0`` and ``lam_g0``: the multipliers of the multiple-shooting NLP
            (empty when the condensed SQP solved).
        """
        r = self.solve_predicted(
            x, w, weights=weights, margins=margins, guess=guess, u_prev=u_prev, predict=False,
            signals=signals,
        )  # fmt: skip
        return r.u, r.x, r.slack, r.stats, r.raw

    def objective(
        self,
        x: np.ndarray,
        w: np.ndarray,
        *,
        weights: np.ndarray,
        margins: np.ndarray,
        u: np.ndarray,
        u_prev: np.ndarray | None = None,
        signals: Any = None,
    ) -> float:
        """The objective at ``u``, slack at its best (:meth:`MultipleShootingForm.objective`)."""
        return self.form.objective(
            x, w, weights=weights, margins=margins, u=u, u_prev=u_prev, signals=signals
        )

    def solve_predicted(
        self,
        x: np.ndarray,
        w: np.ndarray,
        *,
        weights: np.ndarray,
        margins: np.ndarray,
        guess: Guess,
        u_prev: np.ndarray | None = None,
        predict: bool = True,
        try_sqp: bool | None = None,
        signals: Any = None,
    ) -> SolveResult:
        """:meth:`solve`, plus ``J(u*, w_i)`` and ``g(u*, w_i)`` when ``predict``.

        ``try_sqp`` (``solver="fast"``): whether to try the condensed SQP; ``None``
        asks :attr:`gate` and records the outcome there.
        """
        p = self.problem
        inst = self.form.instance(
            x, w, weights=weights, margins=margins, u_prev=u_prev, signals=signals
        )
        if isinstance(self.backend, Fallback):
            out = self.backend.solve(self.form, inst, guess, attempt=try_sqp)
        else:
            out = self.backend.solve(self.form, inst, guess)
        assert out.u is not None and out.slack is not None
        if out.x is None:  # a condensed solver: the states are the rollout
            X, J, g = self.form.predict(x, out.u, inst.W, inst.u_prev)
        else:
            X = out.x
            if predict:
                _, J, g = self.form.predict(x, out.u, inst.W, inst.u_prev)
            else:
                J, g = np.zeros(0), np.zeros((0, p.nc))
        return SolveResult(out.u, X, out.slack, out.stats, out.raw, J, g)

    @property
    def remembers(self) -> bool:
        """Whether a solve can depend on the solves before it (see :meth:`forget`)."""
        return self.backend.remembers

    def forget(self) -> None:
        """Make the next solve independent of every solve before it.

        IPOPT and the DAQP QPs of the fast path keep nothing between calls. qpOASES
        (the fast path's QP solver with a linear slack penalty) starts each QP from the
        working set of the previous one, including the last QP of the previous call,
        which changes a result in its last digits (benchmarks/README.md, "The fast
        path"); through the clustering and the closed loop such differences can grow.
        The controllers call this in ``reset``, so that a run does not depend on the
        runs solved before it with the same controller. The :attr:`gate` starts
        calibrating afresh, for the same reason (see
        :meth:`CondensedSQP.forget <snmpc._solvers.CondensedSQP.forget>`).
        """
        self.gate.reset()
        self.backend.forget()

    def evaluate(
        self,
        x: np.ndarray,
        U: np.ndarray,
        w: np.ndarray,
        u_prev: np.ndarray | None = None,
        signals: Any = None,
    ) -> tuple[float, np.ndarray]:
        """``J(u, w)`` and ``g(u, w)`` from state ``x``: :meth:`MultipleShootingForm.evaluate`."""
        return self.form.evaluate(x, U, w, u_prev, signals)
