"""Multiple-shooting transcription shared by the deterministic and the scenario NMPC.

One NLP with ``n_s`` scenario predictions that share a single input sequence. The
deterministic problem of the paper (eq. nominalPb) is the case ``n_s = 1`` with a
quadratic slack penalty; the stochastic one (eqs. defdeEaJ-defdeEag) is ``n_s = n_cl``
with a linear penalty and per-scenario constraint margins. The NLP is built once;
the state, the scenarios' parameters, weights and margins are NLP parameters, so a
new problem instance is a re-solve, never a rebuild.

``solver="fast"`` adds a second, *condensed* form of the same problem: the decision
variables are the inputs and the slack only, the states being the predictor's rollout.
Its cost and constraints are the very expressions of the multiple-shooting NLP (both are
built by :meth:`ScenarioTranscription._objective_and_constraints`), with the states
substituted by the rollout. ``sqpmethod`` with dense QPs (DAQP, or qpOASES with a linear
slack penalty) solves it; its result is accepted only when the solver reports success
*and* every constraint holds within ``1e-8``. Otherwise the multiple-shooting NLP is
solved by IPOPT from the same guess; :attr:`SolverStats.method` tells which path solved
and :attr:`SolverStats.refusal` why the SQP's result was refused. On a problem where the
SQP is refused in most solves, a :class:`FastGate` stops trying it (one solve in 20
probes it), so that ``"fast"`` costs little more than IPOPT alone.
On non-convex problems the two methods can stop at different local optima from the same
guess (about 1 % of the cancer example's paper-preset problems, benchmarks/README.md).
"""

from __future__ import annotations

import contextlib
import ctypes
import enum
import os
import sys
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np

from . import _jit
from ._interrupt import shielded
from ._problem import Problem
from ._validation import check_choice, check_nonnegative_real, check_positive_int

SlackMode = Literal["scalar", "vector", "stepwise"]
PenaltyForm = Literal["quadratic", "linear"]

#: The ``solver`` name of the condensed SQP with IPOPT fallback.
FAST = "fast"

_IPOPT_DEFAULTS: dict[str, Any] = {
    # IPOPT steps through regions where the model is not defined (an exponential that
    # overflows): it recovers, and the warnings would flood the user's terminal.
    "show_eval_warnings": False,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "ipopt.tol": 1e-8,
    "ipopt.max_iter": 500,
    "print_time": False,
}

# Condensed SQP of ``solver="fast"``: dense QPs in (U, mu) with a limited-memory BFGS
# Hessian (benchmarks/README.md: with the exact Hessian, eigen-clipping often fails to
# converge on the near-zero curvature of these problems, and costs more per iteration).
# The dual tolerance is absolute: with slack weights up to 1e7 the multipliers make a
# Lagrangian gradient below 1e-10 unreachable in double precision, and the SQP would stop
# on a tiny step instead (min_step_size 0: stop on the KKT tolerance or max_iter only).
_FAST_SQP_OPTIONS: dict[str, Any] = {
    "hessian_approximation": "limited-memory",
    # 5 instead of CasADi's 10: 11 % faster on the paper preset's deterministic problems
    # (12.5 instead of 13.4 iterations), the same optima; 20 made 5 % of them fail.
    "lbfgs_memory": 5,
    "max_iter": 100,
    "min_step_size": 0.0,
    "tol_pr": 1e-10,
    "tol_du": 1e-6,
    "print_header": False,
    "print_iteration": False,
    "print_status": False,
    "print_time": False,
    "show_eval_warnings": False,  # a rejected SQP is silent: IPOPT takes over
}
#: QP solver of the condensed SQP, by slack penalty form. DAQP keeps no state between
#: calls, so a solve never depends on the solves before it; with a linear penalty (the
#: slack's curvature then comes from BFGS alone, with gradients of order rho) it stops
#: on its iteration limit in 40-55 % of the paper preset's stochastic problems, where
#: qpOASES converges on all (benchmarks/README.md). qpOASES, however, hot-starts each QP
#: from the working set of the previous one, across calls too: its results depend, in
#: the last digits, on what was solved before (see :meth:`ScenarioTranscription.forget`).
_FAST_QPSOL: dict[str, tuple[str, dict[str, Any]]] = {
    # DAQP's default tolerances (1e-6 primal, 1e-12 zero) are loose for these SQPs: once
    # a state of the cancer example is below 1e-8 the QP gradients are that small, and
    # the SQP ran to its iteration limit in a quarter of such solves.
    "quadratic": (
        "daqp",
        {
            "error_on_fail": False,
            "daqp": {"primal_tol": 1e-12, "dual_tol": 1e-14, "zero_tol": 1e-14},
        },
    ),
    "linear": ("qpoases", {"printLevel": "none", "sparse": False, "error_on_fail": False}),
}
#: QP solvers measured to give the same result whatever was solved before.
_STATELESS_QPSOL = frozenset({"daqp", "qrqp"})
#: Restarts of the SQP from a better neighbouring vertex before giving up on it.
FAST_FLIP_ROUNDS = 3
#: Memories kept checked out by :meth:`ScenarioTranscription.forget` before a rebuild.
FAST_FORGET_REBUILD = 64
#: Largest constraint violation (scaled units) at which an SQP result is accepted.
FAST_MAX_VIOLATION = 1e-8


class Refusal(enum.Enum):
    """Why ``solver="fast"`` did not keep the condensed SQP's result.

    Recorded per solve in :attr:`SolverStats.refusal`; each member's value is its
    message. :attr:`NONE` when the SQP was accepted or is not used (another solver).
    """

    NONE = "accepted, or the condensed SQP is not used"
    ITERATION_LIMIT = "the SQP reached its iteration limit"
    QP_FAILURE = "the SQP stopped before converging (a QP failed)"
    EVALUATION_ERROR = "a function evaluation failed (NaN or inf in the model)"
    NON_FINITE = "the SQP returned a point that is not finite"
    INFEASIBLE = "a constraint is violated by more than FAST_MAX_VIOLATION"
    OUT_OF_BOUNDS = "a bound is violated by more than FAST_MAX_VIOLATION"
    BETTER_VERTEX = "a neighbouring vertex stayed better after FAST_FLIP_ROUNDS restarts"
    SKIPPED = "not tried: the SQP was refused in most recent solves of this problem"

    @property
    def message(self) -> str:
        """The reason, in words."""
        return self.value


class FastGate:
    """When ``solver="fast"`` tries the condensed SQP before IPOPT.

    A refused SQP is paid on top of the IPOPT solve that follows, so on a problem where
    it is refused in most solves the fast path costs more than IPOPT alone. The gate
    tries it in every solve until ``window`` attempts are known (the calibration), then
    as long as at least ``min_acceptance`` of the last ``window`` attempts were
    accepted; below that it tries one solve in ``probe_every`` only, so that it
    notices when the SQP starts being accepted again (as in a transient that ends).

    The rule counts outcomes, never times: which path solves, and so every result,
    depends on the sequence of problems alone, not on the machine's load.

    Parameters
    ----------
    window : int, default 20
        Attempts the acceptance rate is taken over.
    min_acceptance : float, default 0.5
        Acceptance rate below which the SQP is only probed.
    probe_every : int, default 20
        While probing, one solve in this many tries the SQP (a cost of at most
        ``1 / probe_every`` of the solves twice paid).
    """

    def __init__(self, window: int = 20, min_acceptance: float = 0.5, probe_every: int = 20):
        self.window = check_positive_int("window", window)
        self.min_acceptance = float(min_acceptance)
        if not 0.0 <= self.min_acceptance <= 1.0:
            raise ValueError(f"min_acceptance must be in [0, 1], got {min_acceptance!r}")
        self.probe_every = check_positive_int("probe_every", probe_every)
        self.reset()

    def reset(self) -> None:
        """Forget every outcome: the next solves calibrate afresh."""
        self._outcomes: deque[bool] = deque(maxlen=self.window)
        self._since_probe = 0

    @property
    def acceptance(self) -> float:
        """Share of the last ``window`` attempts accepted (``nan`` before any)."""
        return float(np.mean(self._outcomes)) if self._outcomes else float("nan")

    @property
    def open(self) -> bool:
        """Whether every solve tries the SQP (calibrating, or accepted often enough)."""
        return len(self._outcomes) < self.window or self.acceptance >= self.min_acceptance

    def plan(self, n: int) -> np.ndarray:
        """Which of the next solves try the SQP (then :meth:`record` them).

        Parameters
        ----------
        n : int
            Solves to plan, in the order they are recorded.

        Returns
        -------
        ndarray of bool, shape (n,)
            Whether each tries the condensed SQP.
        """
        if self.open:
            return np.ones(n, dtype=bool)
        ticks = self._since_probe + 1 + np.arange(n)
        return ticks % self.probe_every == 0

    def record(self, tried: np.ndarray, accepted: np.ndarray) -> None:
        """Count the outcomes of solves planned by :meth:`plan`, in their order.

        Parameters
        ----------
        tried : array_like of bool
            The plan of these solves.
        accepted : array_like of bool
            Whether each one's SQP result was accepted (ignored where not tried).
        """
        tried = np.asarray(tried, dtype=bool).reshape(-1)
        if not self.open:
            self._since_probe = (self._since_probe + tried.size) % self.probe_every
        for ok in np.asarray(accepted, dtype=bool).reshape(-1)[tried]:
            self._outcomes.append(bool(ok))


def _last_line(exc: BaseException) -> str:
    """What went wrong in a CasADi error, in one line, without source locations.

    An unknown option gets its name and CasADi's closest suggestion.
    """
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    for k, line in enumerate(lines):
        if "Unknown option" in line or "No such" in line:
            text = line.rsplit(".cpp:", 1)[-1].split(": ", 1)[-1]
            near = [ln for ln in lines[k + 1 :] if ln.startswith(">")]
            if near:
                text += f" (did you mean {near[0][1:].split()[0]}?)"
            return text
    text = lines[-1] if lines else type(exc).__name__
    return text.rsplit(".cpp:", 1)[-1].split(": ", 1)[-1] if ".cpp:" in text else text


@contextlib.contextmanager
def _silenced_stdout() -> Iterator[None]:
    """Send what C code prints to stdout to /dev/null (qpOASES prints a banner when built)."""
    try:
        fd = sys.__stdout__.fileno() if sys.__stdout__ is not None else 1
        saved = os.dup(fd)
    except (OSError, ValueError, AttributeError):  # no usable stdout: nothing to silence
        yield
        return
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    libc.fflush(None)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        libc.fflush(None)
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


class _Buffered:
    """A CasADi Function called through preallocated arrays (``Function.buffer``).

    A call from Python converts every argument and result: about 40 us for a small
    function, 100 us for the SQP (benchmarks/README.md). Through the buffer it costs a
    few microseconds. Dense inputs and outputs only; :attr:`res` holds views of the
    results, valid until the next call.
    """

    def __init__(self, f: ca.Function) -> None:
        dense = all(f.sparsity_in(i).is_dense() for i in range(f.n_in())) and all(
            f.sparsity_out(i).is_dense() for i in range(f.n_out())
        )
        if not dense:  # pragma: no cover - every function buffered here is dense
            raise ValueError(f"{f.name()} has a sparse input or output")
        self.function = f
        self._buf, self._eval = f.buffer()
        self.args = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self.res = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self.res):
            self._buf.set_res(i, memoryview(r))

    def set(self, *args: np.ndarray | None) -> None:
        """Write the inputs (column-major nonzeros; ``None`` keeps the current value)."""
        for dst, src in zip(self.args, args, strict=False):
            if src is not None:
                dst[:] = np.ravel(src)

    def __call__(self, *args: np.ndarray | None) -> list[np.ndarray]:
        """Evaluate at ``args`` (as :meth:`set`) and return the results."""
        self.set(*args)
        self._eval()
        return self.res

    def stats(self) -> dict[str, Any]:
        """The statistics of the last call."""
        return self._buf.stats()


@dataclass(frozen=True, kw_only=True)
class SolverStats:
    """How one NLP solve went.

    Parameters
    ----------
    success : bool
        Whether the solver that produced the result reported convergence.
    status : str
        That solver's return status (or the error that stopped it).
    iterations : int
        Its iteration count (-1 when it raised).
    solve_time : float
        Wall seconds spent in the solver calls, an SQP attempt and its fallback
        included.
    method : str, default "ipopt"
        Which path solved: the ``nlpsol`` plugin name on the plain path; with
        ``solver="fast"``, ``"sqp"`` when the condensed SQP was accepted and
        ``"ipopt-fallback"`` when IPOPT solved the multiple-shooting NLP instead.
    refusal : Refusal, default Refusal.NONE
        With ``solver="fast"`` and ``method="ipopt-fallback"``: why the condensed SQP's
        result was refused, or :attr:`Refusal.SKIPPED` when it was not tried.
    """

    success: bool
    status: str
    iterations: int
    solve_time: float  # wall seconds spent in the solver call(s)
    method: str = "ipopt"
    refusal: Refusal = Refusal.NONE


@dataclass(frozen=True, kw_only=True)
class Guess:
    """A primal initial guess in physical units.

    Parameters
    ----------
    u : ndarray, shape (N, nu)
        Input sequence.
    x : ndarray, shape (n_s, N+1, nx)
        Predicted states at each scenario, ``x[:, 0]`` being the initial state; a
        single scenario is repeated for a transcription with more. With no scenario
        (shape ``(0, N+1, nx)``) the states are the rollout of ``u`` at each scenario,
        computed only if a solver needs them (the condensed SQP does not).
    slack : ndarray, optional
        Slack values; zero when omitted or of another size than the NLP's.
    extra : dict of str to ndarray, optional
        Solver warm-start data, ``lam_x0`` and ``lam_g0`` (the multipliers of the
        multiple-shooting NLP), passed to IPOPT when present.
    """

    u: np.ndarray
    x: np.ndarray
    slack: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def shifted(self, steps: int) -> Guess:
        """Drop the first ``steps`` periods and repeat the last input and state.

        Parameters
        ----------
        steps : int
            Sampling periods elapsed since the guess was made; ``<= 0`` returns the
            guess itself.

        Returns
        -------
        Guess
            The shifted inputs, states and the same slack, without ``extra`` (the
            multipliers belong to the unshifted problem).
        """
        if steps <= 0:
            return self
        n = self.u.shape[0]
        k = min(steps, n)
        u = np.concatenate([self.u[k:], np.repeat(self.u[-1:], k, axis=0)], axis=0)
        x = np.concatenate([self.x[:, k:], np.repeat(self.x[:, -1:], k, axis=1)], axis=1)
        return Guess(u=u, x=x, slack=self.slack)


@dataclass(frozen=True)
class _Result:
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
    opts: dict[str, Any] = {"expand": True}
    if plugin == "ipopt":
        opts.update(_IPOPT_DEFAULTS)
    opts.update(user)
    if not fast:
        return plugin, opts, None
    qpsol, qpsol_options = _FAST_QPSOL[penalty]
    sqp = {
        "expand": True,
        **_FAST_SQP_OPTIONS,
        "qpsol": qpsol,
        "qpsol_options": qpsol_options,
        **(sqp_user or {}),
    }
    return plugin, opts, sqp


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
    plugin, opts, sqp = _solver_settings(solver, solver_options, penalty)
    x = ca.SX.sym("x")
    nlp = {"x": x, "f": (x - 1) ** 2, "g": x}
    try:
        ca.nlpsol("snmpc_probe", plugin, nlp, opts)
    except RuntimeError as exc:
        given = {k: v for k, v in (solver_options or {}).items() if k != "sqp"}
        raise ValueError(
            f"solver {plugin!r} refused its options {given}: {_last_line(exc)}"
        ) from None
    if sqp is not None:
        sqp = {k: v for k, v in sqp.items() if k not in ("jit", "jit_options", "compiler")}
        with _silenced_stdout():
            try:
                ca.nlpsol("snmpc_probe", "sqpmethod", nlp, sqp)
            except RuntimeError as exc:
                raise ValueError(
                    f"the fast solver refused its options (solver_options['sqp']): "
                    f"{_last_line(exc)}"
                ) from None


class ScenarioTranscription:
    """Multiple-shooting NLP over ``n_scenarios`` predictions sharing one input sequence.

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
    slack : {"scalar", "vector"}
        One slack shared by every constraint component (the paper's notation) or one
        per component (its vectorized implementation).
    solver : str
        Any CasADi ``nlpsol`` plugin, ``"ipopt"`` by default; or ``"fast"``: the
        condensed SQP (DAQP QPs; qpOASES with ``penalty="linear"``), accepted only when
        it converges with the constraints satisfied, else IPOPT on the
        multiple-shooting NLP from the same guess.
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
        self.problem = problem
        self.n_scenarios = check_positive_int("n_scenarios", n_scenarios)
        self.rho = check_nonnegative_real("rho", rho)
        self.penalty = check_choice("penalty", penalty, ("quadratic", "linear"))
        self.slack_mode = check_choice("slack", slack, ("scalar", "vector", "stepwise"))
        if not isinstance(solver, str):
            raise TypeError(f"solver must be a CasADi nlpsol plugin name, got {solver!r}")
        if solver_options is not None and not isinstance(solver_options, dict):
            raise TypeError(f"solver_options must be a dict, got {type(solver_options).__name__}")
        self.solver_name = solver
        self.fast = solver == FAST
        #: Whether the sequential solves of this transcription try the condensed SQP
        #: (a batch solver decides for its solves with a gate of its own).
        self.gate = FastGate()
        self._nlp_plugin, self.solver_options, self.sqp_options = _solver_settings(
            solver, solver_options, self.penalty
        )
        # Compiled (from the cache of snmpc._jit) where it pays and is safe: the
        # deterministic problems, solved 25 times per update, with DAQP (a deserialized
        # qpOASES loses its print level); never when the caller set "jit" itself.
        self._compile = (
            self.sqp_options is not None
            and self.n_scenarios == 1
            and self.sqp_options["qpsol"] == "daqp"
            and "jit" not in (solver_options or {}).get("sqp", {})
        )
        self._build()

    # -- construction ------------------------------------------------------------------
    def _objective_and_constraints(
        self,
        U: ca.SX,
        mu: ca.SX,
        x0: ca.SX,
        W: ca.SX,
        prob: ca.SX,
        margin: ca.SX,
        u_prev: ca.SX,
        X: list[ca.SX] | None,
    ) -> tuple[ca.SX, list[ca.SX], list[np.ndarray], list[np.ndarray]]:
        """Cost and constraints of the NLP, in the multiple-shooting or the condensed form.

        With ``X`` (one ``(nx, N)`` block of scaled shooting states per scenario), the
        states are decision variables and the dynamics defects are constraints; with
        ``X=None`` each state is the predictor's step from the previous one, and
        finite state bounds become constraints. Cost, path constraints, margins and
        slack are the same expressions in both forms. ``u_prev`` is the input applied
        before the first period (physical units), seen by a stage cost with a move
        penalty only.
        """
        p = self.problem
        N, ns, nx, nc = p.horizon, self.n_scenarios, p.nx, p.nc
        xs, us = p.x_scale, p.u_scale
        if self.slack_mode == "stepwise":  # step k's slack relaxes all of step k's rows
            mu_step = [ca.repmat(mu[k], nc, 1) for k in range(N)] if nc else []
        else:
            mu_c = ca.repmat(mu, nc, 1) if self.n_slack == 1 else mu
            mu_step = [mu_c] * N
        x_bounded = np.flatnonzero(np.isfinite(p.x_lb) | np.isfinite(p.x_ub))
        g_parts: list[ca.SX] = []
        lbg: list[np.ndarray] = []
        ubg: list[np.ndarray] = []
        cost = ca.SX(0)
        for s in range(ns):
            w = W[:, s]
            xk = x0
            J = ca.SX(0)
            for k in range(N):
                uk = U[:, k] * us
                uk_prev = u_prev if k == 0 else U[:, k - 1] * us
                if X is None:
                    xn = p.step(xk, uk, w)
                    if x_bounded.size:
                        g_parts.append(xn[x_bounded.tolist()] / xs[x_bounded])
                        lbg.append(p.x_lb[x_bounded] / xs[x_bounded])
                        ubg.append(p.x_ub[x_bounded] / xs[x_bounded])
                else:
                    xn = X[s][:, k] * xs
                    g_parts.append((p.step(xk, uk, w) - xn) / xs)
                    lbg.append(np.zeros(nx))
                    ubg.append(np.zeros(nx))
                J += p.stage(xn, uk, w, uk_prev)
                if nc:
                    g_parts.append(p.constraints(xn, uk, w) + margin[:, s] - mu_step[k])
                    lbg.append(np.full(nc, -np.inf))
                    ubg.append(np.zeros(nc))
                xk = xn
            J += p.terminal(xk, w)
            cost += prob[s] * J
        if self.n_slack:
            cost += self.rho * (ca.sumsqr(mu) if self.penalty == "quadratic" else ca.sum1(mu))
        return cost, g_parts, lbg, ubg

    def _build(self) -> None:
        p = self.problem
        N, ns, nx, nu, nw, nc = p.horizon, self.n_scenarios, p.nx, p.nu, p.nw, p.nc
        self.n_slack = 0 if nc == 0 else {"scalar": 1, "vector": nc, "stepwise": N}[self.slack_mode]
        xs, us = p.x_scale, p.u_scale

        U = ca.SX.sym("U", nu, N)
        X = [ca.SX.sym(f"X{s}", nx, N) for s in range(ns)]  # x(1..N), scaled
        mu = ca.SX.sym("mu", self.n_slack)
        x0 = ca.SX.sym("x0", nx)
        W = ca.SX.sym("W", nw, ns)
        prob = ca.SX.sym("p", ns)
        margin = ca.SX.sym("m", nc, ns)
        # The previous input is an NLP parameter only where the stage cost sees it, so
        # that every other problem keeps exactly its NLP (and its compiled solver).
        u_prev = ca.SX.sym("u_prev", nu) if p.uses_previous_input else ca.SX.zeros(nu)

        cost, g_parts, lbg, ubg = self._objective_and_constraints(
            U, mu, x0, W, prob, margin, u_prev, X
        )
        z = ca.vertcat(ca.vec(U), *[ca.vec(Xs) for Xs in X], mu)
        par = ca.vertcat(x0, ca.vec(W), prob, ca.vec(margin))
        if p.uses_previous_input:
            par = ca.vertcat(par, u_prev)
        nlp = {"x": z, "p": par, "f": cost, "g": ca.vertcat(*g_parts)}
        try:
            self.solver = ca.nlpsol("snmpc_nlp", self._nlp_plugin, nlp, self.solver_options)
        except RuntimeError as exc:  # an unknown option, a bad value: name it
            raise ValueError(
                f"solver {self._nlp_plugin!r} refused its options: {_last_line(exc)}"
            ) from None
        self._lbg = np.concatenate(lbg) if lbg else np.zeros(0)
        self._ubg = np.concatenate(ubg) if ubg else np.zeros(0)

        x_lb = np.where(np.isfinite(p.x_lb), p.x_lb / xs, -np.inf)
        x_ub = np.where(np.isfinite(p.x_ub), p.x_ub / xs, np.inf)
        self._lbz = np.concatenate(
            [np.tile(p.u_lb / us, N), np.tile(x_lb, N * ns), np.zeros(self.n_slack)]
        )
        self._ubz = np.concatenate(
            [np.tile(p.u_ub / us, N), np.tile(x_ub, N * ns), np.full(self.n_slack, np.inf)]
        )
        self._nz = z.numel()
        self._bounds = {"lbx": self._lbz, "ubx": self._ubz, "lbg": self._lbg, "ubg": self._ubg}

        self._sym = (U, mu, x0, W, prob, margin, u_prev, par)
        self._condensed_nlp: dict[str, ca.SX] | None = None
        self.fast_solver: ca.Function | None = None
        if self.fast:
            self._build_sqp()

        # Single-shooting rollout of the predictor: J* and g* are *defined* as J(u*, w)
        # and g(u*, w), so they are evaluated on the prediction from x, not on the
        # shooting variables, which differ from it when a solve stops early.
        x0r = ca.SX.sym("x0", nx)
        Ur = ca.SX.sym("U", nu, N)
        wr = ca.SX.sym("w", nw)
        upr = ca.SX.sym("u_prev", nu)
        xk = x0r
        Jr = ca.SX(0)
        traj = [x0r]
        cons = []
        for k in range(N):
            xk = p.step(xk, Ur[:, k], wr)
            traj.append(xk)
            Jr += p.stage(xk, Ur[:, k], wr, upr if k == 0 else Ur[:, k - 1])
            cons.append(p.constraints(xk, Ur[:, k], wr))
        Jr += p.terminal(xk, wr)
        C = ca.horzcat(*cons) if nc else ca.SX(0, N)
        self.rollout = ca.Function(
            "rollout",
            [x0r, Ur, wr, upr],
            [ca.horzcat(*traj), Jr, C],
            ["x0", "U", "w", "u_prev"],
            ["X", "J", "C"],
        )
        # The same rollout at every scenario in one call (the rollout inlined n_s
        # times: the same operations, so the same values as n_s calls of it).
        Wr = ca.SX.sym("W", nw, ns)
        per = [self.rollout(x0r, Ur, Wr[:, s], upr) for s in range(ns)]
        self._rollout_all = ca.Function(
            "rollout_all",
            [x0r, Ur, Wr, upr],
            [
                ca.horzcat(*[r[0] for r in per]),
                ca.horzcat(*[r[1] for r in per]),
                ca.horzcat(*[r[2] for r in per]),
            ],
        )
        self._rollout_buf = _Buffered(self._rollout_all)

    def _condensed(self) -> dict[str, ca.SX]:
        """The condensed NLP in ``(U, mu)``, its bounds and vertex objective (built once)."""
        if self._condensed_nlp is None:
            p = self.problem
            U, mu, x0, W, prob, margin, u_prev, par = self._sym
            cost, g_c, lbg_c, ubg_c = self._objective_and_constraints(
                U, mu, x0, W, prob, margin, u_prev, None
            )
            g = ca.vertcat(*g_c) if g_c else ca.SX(0, 1)
            nU = p.nu * p.horizon
            self._fast_lbz = np.concatenate([self._lbz[:nU], self._lbz[self._nz - self.n_slack :]])
            self._fast_ubz = np.concatenate([self._ubz[:nU], self._ubz[self._nz - self.n_slack :]])
            self._fast_lbg = np.concatenate(lbg_c) if lbg_c else np.zeros(0)
            self._fast_ubg = np.concatenate(ubg_c) if ubg_c else np.zeros(0)
            self._fast_bounds = {
                "lbx": self._fast_lbz,
                "ubx": self._fast_ubz,
                "lbg": self._fast_lbg,
                "ubg": self._fast_ubg,
            }
            self._build_vertex_check(U, mu, par, cost, g)
            self._condensed_nlp = {"x": ca.vertcat(ca.vec(U), mu), "p": par, "f": cost, "g": g}
        return self._condensed_nlp

    def _build_vertex_check(self, U: ca.SX, mu: ca.SX, par: ca.SX, cost: ca.SX, g: ca.SX) -> None:
        """The condensed objective with the slack at its optimum, at many inputs in one call.

        For inputs ``U`` the best slack is ``mu_j = max(0, max of the rows of g that
        contain mu_j, at mu = 0)`` (the penalty grows with ``mu``), so
        ``phi(U) = cost(U, mu*(U))`` is the objective the SQP minimizes, with the slack
        eliminated. Rows without a slack (state bounds) give a violation instead.
        """
        nU = U.numel()
        zero = ca.SX.zeros(self.n_slack)
        g0 = ca.substitute(g, mu, zero)
        pattern = np.asarray(ca.DM(ca.jacobian(g, mu).sparsity(), 1)) != 0
        if pattern.size:
            mu_star = ca.vertcat(
                *[ca.fmax(0, ca.mmax(g0[np.flatnonzero(col).tolist()])) for col in pattern.T]
            )
        else:
            mu_star = zero
        phi = ca.substitute(cost, mu, mu_star)
        free = np.flatnonzero(~pattern.any(axis=1)) if pattern.size else np.arange(g.numel())
        if free.size:
            gf = g0[free.tolist()]
            viol = ca.mmax(ca.fmax(gf - self._fast_ubg[free], self._fast_lbg[free] - gf))
        else:
            viol = ca.SX(0)
        zU = ca.vec(U)
        phi_f = ca.Function("vertex_objective", [zU, par], [phi, viol, mu_star])
        self._vertex_objective = phi_f
        # A few candidates per call (see _better_vertex); the parameters are shared.
        self._vertex_batch = min(nU, 4)
        self._vertex_map = phi_f.map(self._vertex_batch, [False, True], [False, False, False])
        self._vertex_buf = _Buffered(self._vertex_map)
        self._objective_buf = _Buffered(phi_f)

    # -- helpers -----------------------------------------------------------------------
    def initial_guess(self, x: np.ndarray, w: np.ndarray) -> Guess:
        """Inputs at mid-range, states from the rollout of that input at each scenario.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            Initial state.
        w : ndarray, shape (nw,) or (n, nw)
            Parameters of each scenario.

        Returns
        -------
        Guess
            Mid-range inputs and their predicted states, one prediction per row of
            ``w``.
        """
        p = self.problem
        u_mid = np.clip(0.5 * (p.u_lb + p.u_ub), p.u_lb, p.u_ub)
        U = np.tile(u_mid, (p.horizon, 1))
        return self.guess_from_inputs(x, w, U)

    def guess_from_inputs(self, x: np.ndarray, w: np.ndarray, U: np.ndarray) -> Guess:
        """A guess that follows the predictor's rollout of ``U`` in every scenario.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            Initial state.
        w : ndarray, shape (nw,) or (n, nw)
            Parameters of each scenario.
        U : ndarray, shape (N, nu)
            Input sequence.

        Returns
        -------
        Guess
            ``U`` and its predicted states ``(n, N+1, nx)``, without slack.
        """
        w2 = np.atleast_2d(w)
        if w2.shape[0] == self.n_scenarios:
            return Guess(u=U, x=self._predict(x, U, w2)[0])
        up = self.problem.check_previous_input(None)  # the states do not depend on it
        xs = np.stack([np.asarray(self.rollout(x, U.T, wi, up)[0]).T for wi in w2])
        return Guess(u=U, x=xs)

    def _predict(
        self, x: np.ndarray, U: np.ndarray, W: np.ndarray, u_prev: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """States ``(n_s, N+1, nx)``, ``J (n_s,)`` and ``g (n_s, nc)`` of ``U`` at the rows of W."""
        p = self.problem
        N, ns, nx, nc = p.horizon, self.n_scenarios, p.nx, p.nc
        up = p.check_previous_input(None) if u_prev is None else u_prev
        # Column-major nonzeros: U.T (nu, N) is U row by row, W.T (nw, n_s) W row by row;
        # X (nx, (N+1) n_s) comes back time step by time step, C (nc, N n_s) likewise.
        Xo, Jo, Co = self._rollout_buf(x, U, W, up)
        X = Xo.reshape(ns, N + 1, nx).copy()
        J = Jo.copy()
        g = Co.reshape(ns, N, nc).max(axis=1) if nc else np.zeros((ns, 0))
        return X, J, g

    def solve(
        self,
        x: np.ndarray,
        w: np.ndarray,
        *,
        weights: np.ndarray,
        margins: np.ndarray,
        guess: Guess,
        u_prev: np.ndarray | None = None,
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
        r = self._solve(
            x, w, weights=weights, margins=margins, guess=guess, u_prev=u_prev, predict=False
        )
        return r.u, r.x, r.slack, r.stats, r.raw

    def _parameters(
        self,
        x: np.ndarray,
        W: np.ndarray,
        weights: np.ndarray,
        margins: np.ndarray,
        u_prev: np.ndarray | None = None,
    ) -> np.ndarray:
        # vec() of the (nw, n_s) and (nc, n_s) symbols stacks columns, i.e. scenarios,
        # which is the row-major flattening of the (n_s, nw) and (n_s, nc) arrays.
        parts = [x, W.reshape(-1), weights, np.asarray(margins, float).reshape(-1)]
        if self.problem.uses_previous_input:
            parts.append(self.problem.check_previous_input(u_prev))
        return np.concatenate(parts)

    def objective(
        self,
        x: np.ndarray,
        w: np.ndarray,
        *,
        weights: np.ndarray,
        margins: np.ndarray,
        u: np.ndarray,
        u_prev: np.ndarray | None = None,
    ) -> float:
        """The NLP's objective at inputs ``u``, with the slack at its best value for them.

        ``sum_i p_i J(u, w_i) + penalty(mu*)`` where ``mu*`` is the smallest slack that
        satisfies the (tightened) constraints along the rollouts of ``u``: the value
        every solver of this problem minimizes, so a fair measure of how good a
        returned ``u`` is, whatever its solver did with the slack (IPOPT may return a
        slack slightly below zero, within its bound relaxation).

        Parameters
        ----------
        x : ndarray, shape (nx,)
            Initial state.
        w : ndarray, shape (n_s, nw)
            Parameters of each scenario.
        weights : ndarray, shape (n_s,)
            Scenario probabilities.
        margins : ndarray, shape (n_s, nc)
            Constraint tightening of each scenario.
        u : ndarray, shape (N, nu)
            Input sequence.
        u_prev : ndarray, shape (nu,), optional
            Input applied before the first period (see :meth:`solve`).

        Returns
        -------
        float
            The objective; ``inf`` if ``u`` violates a state bound on a rollout.
        """
        self._condensed()
        p = self.problem
        W = np.asarray(w, float).reshape(self.n_scenarios, p.nw)
        par = self._parameters(x, W, weights, margins, u_prev)
        phi, viol, _ = self._objective_buf((np.asarray(u) / p.u_scale).reshape(-1), par)
        return float(phi[0]) if viol[0] <= FAST_MAX_VIOLATION else float("inf")

    def _solve(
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
    ) -> _Result:
        """:meth:`solve`, plus ``J(u*, w_i)`` and ``g(u*, w_i)`` when ``predict``.

        ``try_sqp`` (``solver="fast"``): whether to try the condensed SQP; ``None``
        asks :attr:`gate` and records the outcome there.
        """
        p = self.problem
        N, nu = p.horizon, p.nu
        W = np.asarray(w, float).reshape(self.n_scenarios, p.nw)
        u_prev = p.check_previous_input(u_prev)
        par = self._parameters(x, W, weights, margins, u_prev)
        slack0 = (
            guess.slack
            if guess.slack is not None and guess.slack.size == self.n_slack
            else np.zeros(self.n_slack)
        )
        t0 = time.perf_counter()
        refusal = Refusal.NONE
        if self.fast:
            gated = try_sqp is None
            if gated:
                try_sqp = bool(self.gate.plan(1)[0])
            refusal = Refusal.SKIPPED
            if try_sqp:
                zf0 = np.concatenate([(guess.u / p.u_scale).reshape(-1), slack0])
                sqp = self._solve_sqp(np.clip(zf0, self._fast_lbz, self._fast_ubz), par)
                refusal = sqp if isinstance(sqp, Refusal) else Refusal.NONE
            if gated:
                self.gate.record(np.array([try_sqp]), np.array([refusal is Refusal.NONE]))
            if refusal is Refusal.NONE:
                zf, status, iters = sqp
                elapsed = time.perf_counter() - t0
                U = np.clip(zf[: nu * N].reshape(N, nu) * p.u_scale, p.u_lb, p.u_ub)
                X, J, g = self._predict(x, U, W, u_prev)
                stats = SolverStats(
                    success=True, status=status, iterations=iters, solve_time=elapsed, method="sqp"
                )
                return _Result(U, X, zf[nu * N :].copy(), stats, {}, J, g)
        zopt, raw, success, status, iters = self._solve_nlp(x, W, guess, slack0, par)
        elapsed = time.perf_counter() - t0
        # IPOPT relaxes bounds by ~1e-8 (bound_relax_factor): clip so a plan is always
        # inside the input bounds it promises.
        U = np.clip(zopt[: nu * N].reshape(N, nu) * p.u_scale, p.u_lb, p.u_ub)
        ns, nx = self.n_scenarios, p.nx
        Xs = zopt[nu * N : nu * N + nx * N * ns].reshape(ns, N, nx) * p.x_scale
        X = np.concatenate([np.broadcast_to(x, (ns, 1, nx)), Xs], axis=1)
        slack = zopt[nu * N + nx * N * ns :].copy()
        if not np.all(np.isfinite(U)):
            success, status = False, "non-finite solution"
        method = "ipopt-fallback" if self.fast else self.solver_name
        stats = SolverStats(
            success=success,
            status=status,
            iterations=iters,
            solve_time=elapsed,
            method=method,
            refusal=refusal,
        )
        if predict:
            _, J, g = self._predict(x, U, W, u_prev)
        else:
            J, g = np.zeros(0), np.zeros((0, p.nc))
        return _Result(U, X, slack, stats, raw, J, g)

    def _solve_nlp(
        self, x: np.ndarray, W: np.ndarray, guess: Guess, slack0: np.ndarray, par: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray], bool, str, int]:
        """The multiple-shooting NLP from ``guess``: ``(z*, multipliers, success, status, it)``."""
        p = self.problem
        ns = self.n_scenarios
        gx = guess.x
        if gx.shape[0] == 0:  # states left to the rollout of the inputs
            gx = self._predict(x, guess.u, W)[0]
        if gx.shape[0] != ns:  # a deterministic guess reused for several scenarios
            gx = np.repeat(gx[:1], ns, axis=0)
        z0 = np.concatenate(
            [(guess.u / p.u_scale).reshape(-1), (gx[:, 1:, :] / p.x_scale).reshape(-1), slack0]
        )
        z0 = np.clip(z0, self._lbz, self._ubz)
        args: dict[str, Any] = {"x0": z0, "p": par, **self._bounds}
        for key in ("lam_x0", "lam_g0"):
            if key in guess.extra:
                args[key] = guess.extra[key]
        try:
            with shielded():  # a Ctrl-C waits for the solve instead of failing it
                out = self.solver(**args)
            stats = self.solver.stats()
            success = bool(stats.get("success", False))
            status = str(stats.get("return_status", "unknown"))
            iters = int(stats.get("iter_count", -1))
        except RuntimeError as exc:  # e.g. NaN in a function evaluation
            out = {
                "x": ca.DM(z0),
                "lam_x": ca.DM.zeros(self._nz),
                "lam_g": ca.DM.zeros(self._lbg.size),
            }
            success, status, iters = False, f"error: {exc}".splitlines()[0][:200], -1
        raw = {
            "lam_x0": np.asarray(out["lam_x"]).reshape(-1),
            "lam_g0": np.asarray(out["lam_g"]).reshape(-1),
        }
        return np.asarray(out["x"]).reshape(-1), raw, success, status, iters

    def _solve_sqp(self, zf0: np.ndarray, par: np.ndarray) -> tuple[np.ndarray, str, int] | Refusal:
        """The condensed SQP: ``(z*, status, iterations)`` if accepted, else why not.

        Accepted means: ``sqpmethod`` reports success, the constraints and bounds hold
        within :data:`FAST_MAX_VIOLATION`, and no single input at a bound does better
        at its other bound (:meth:`_better_vertex`). When one does, the SQP restarts
        from it, at most :data:`FAST_FLIP_ROUNDS` times.
        """
        assert self.fast_solver is not None
        iters = 0
        for _ in range(FAST_FLIP_ROUNDS + 1):
            z = self._sqp_once(zf0, par)
            if isinstance(z, Refusal):
                return z
            iters += z[3]
            better = self._better_vertex(z[0], z[1], par)
            if better is None:
                return z[0], z[2], iters
            zf0 = better
        return Refusal.BETTER_VERTEX

    def _sqp_once(
        self, zf0: np.ndarray, par: np.ndarray
    ) -> tuple[np.ndarray, float, str, int] | Refusal:
        """One ``sqpmethod`` call: ``(z, f, status, iterations)``, or why it is refused."""
        try:
            with shielded():
                z, f, g = self._sqp(zf0, par)[:3]
            stats = self._sqp.stats()
        except RuntimeError:  # a NaN in a function evaluation; stats() without a status
            return Refusal.EVALUATION_ERROR
        # The return status can read Solve_Succeeded after a failed QP: trust "success"
        # and check the constraints ourselves.
        if not stats.get("success", False):
            limit = "Maximum_Iterations" in str(stats.get("return_status", ""))
            return Refusal.ITERATION_LIMIT if limit else Refusal.QP_FAILURE
        z = z.copy()
        if not np.all(np.isfinite(z)):
            return Refusal.NON_FINITE
        if self._fast_lbg.size:
            viol = np.max(np.maximum(g - self._fast_ubg, self._fast_lbg - g))
            if not viol <= FAST_MAX_VIOLATION:
                return Refusal.INFEASIBLE
        bound_viol = np.max(np.maximum(z - self._fast_ubz, self._fast_lbz - z))
        if not bound_viol <= FAST_MAX_VIOLATION:
            return Refusal.OUT_OF_BOUNDS
        status = str(stats.get("return_status", "Solve_Succeeded"))
        return z, float(f[0]), status, int(stats["iter_count"])

    def _better_vertex(self, z: np.ndarray, f: float, par: np.ndarray) -> np.ndarray | None:
        """A start for the SQP at a neighbouring vertex with a lower objective, or ``None``.

        The problems here often have bang-bang optima, and an active-set SQP started
        from a shifted plan can stop at a local optimum whose switching time is one
        period away from a better one, which IPOPT, from the same guess, finds. Each
        input on a bound next to a switch (the same input at the previous or next
        period is not on that bound) is moved to its other bound, and the
        slack-eliminated objective of these candidates is evaluated, a few per call;
        the best that lowers the SQP's objective ``f`` by more than ``1e-8``
        (relative) is returned.
        """
        p = self.problem
        nu, N = p.nu, p.horizon
        nU = nu * N
        u = z[:nU]
        lb, ub = self._fast_lbz[:nU], self._fast_ubz[:nU]
        tol = 1e-9 * np.maximum(1.0, ub - lb)
        finite = np.isfinite(lb) & np.isfinite(ub)
        at_lb = (finite & (u - lb <= tol)).reshape(N, nu)
        at_ub = (finite & (ub - u <= tol)).reshape(N, nu)
        # On a bound, and the previous or the next period is not on the same bound.
        same_prev = np.ones((N, nu), dtype=bool)
        same_next = np.ones((N, nu), dtype=bool)
        same_prev[1:] = (at_lb[1:] & at_lb[:-1]) | (at_ub[1:] & at_ub[:-1])
        same_next[:-1] = (at_lb[:-1] & at_lb[1:]) | (at_ub[:-1] & at_ub[1:])
        if N == 1:
            same_prev[:] = same_next[:] = False
        idx = np.flatnonzero(((at_lb | at_ub) & ~(same_prev & same_next)).reshape(-1))
        if idx.size == 0:
            return None
        at_lb_flat = at_lb.reshape(-1)
        best, best_phi = None, f - 1e-8 * max(1.0, abs(f))
        k = self._vertex_batch
        for start in range(0, idx.size, k):
            chunk = idx[start : start + k]
            cand = np.repeat(u[:, None], k, axis=1)
            cols = np.arange(chunk.size)
            cand[chunk, cols] = np.where(at_lb_flat[chunk], ub[chunk], lb[chunk])
            # cand is (nU, k): its column-major nonzeros are cand.T row by row.
            phi, viol, mu = self._vertex_buf(cand.T, par)
            phi, viol = phi[: chunk.size], viol[: chunk.size]
            phi = np.where(viol <= FAST_MAX_VIOLATION, phi, np.inf)
            j = int(np.argmin(phi))
            if phi[j] < best_phi:
                best_phi = phi[j]
                best = np.concatenate([cand[:, j], mu.reshape(k, self.n_slack)[j]])
        return best

    def _build_sqp(self) -> None:
        """Create the condensed SQP solver, with a fresh memory for its QP solver."""
        nlp, opts = self._condensed(), self.sqp_options
        with _silenced_stdout():  # qpOASES prints a banner for every new memory
            try:
                self.fast_solver = ca.nlpsol("snmpc_fast", "sqpmethod", nlp, opts)
            except RuntimeError as exc:
                raise ValueError(
                    f"the fast solver refused its options (solver_options['sqp']): "
                    f"{_last_line(exc)}"
                ) from None
            if self._compile:
                fast = _jit.compiled(
                    self.fast_solver,
                    lambda: ca.nlpsol(
                        "snmpc_fast", "sqpmethod", nlp, {**opts, **_jit.jit_options()}
                    ),
                    label=f"problem {self.problem.name!r}",
                )
                if fast is not None:
                    self.fast_solver = fast
        self._retired: list[_Buffered] = []
        self._new_sqp_memory()

    def _new_sqp_memory(self) -> None:
        with _silenced_stdout():
            self._sqp = _Buffered(self.fast_solver)
        # The bounds never change: set once (x0 and p are written at every call).
        self._sqp.set(None, None, self._fast_lbz, self._fast_ubz, self._fast_lbg, self._fast_ubg)

    @property
    def remembers(self) -> bool:
        """Whether a solve can depend on the solves before it (see :meth:`forget`)."""
        if self.sqp_options is None:  # IPOPT (or another nlpsol) only
            return False
        return self.sqp_options.get("qpsol") not in _STATELESS_QPSOL

    def forget(self) -> None:
        """Make the next solve independent of every solve before it.

        IPOPT and the DAQP QPs of the fast path keep nothing between calls. qpOASES
        (the fast path's QP solver with a linear slack penalty) starts each QP from the
        working set of the previous one, including the last QP of the previous call,
        which changes a result in its last digits (about 1e-13); through the clustering
        and the closed loop such differences can grow. The controllers call this in
        ``reset``, so that a run does not depend on the runs solved before it with the
        same controller. The :attr:`gate` starts calibrating afresh, for the same reason.

        A CasADi function hands a released memory to its next user as it is, so the
        current one is kept checked out and a new one, initialized afresh, takes its
        place; every :data:`FAST_FORGET_REBUILD` calls the SQP is rebuilt (80 ms for a
        3-scenario problem of the cancer example), which frees them all.
        """
        self.gate.reset()
        if not self.remembers:
            return
        if len(self._retired) >= FAST_FORGET_REBUILD:
            self._build_sqp()
        else:
            self._retired.append(self._sqp)
            self._new_sqp_memory()

    def evaluate(
        self, x: np.ndarray, U: np.ndarray, w: np.ndarray, u_prev: np.ndarray | None = None
    ) -> tuple[float, np.ndarray]:
        """``J(u, w)`` and ``g(u, w)`` (one entry per constraint component) from state ``x``.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            Initial state.
        U : ndarray, shape (N, nu)
            Input sequence.
        w : ndarray, shape (nw,)
            Parameters.
        u_prev : ndarray, shape (nu,), optional
            Input applied before the first period (see :meth:`solve`).

        Returns
        -------
        cost : float
            ``J(u, w)`` on the rollout, without slack penalty.
        g : ndarray, shape (nc,)
            Each constraint component's maximum over the horizon.
        """
        _, J, C = self.rollout(x, U.T, w, self.problem.check_previous_input(u_prev))
        C = np.asarray(C)
        g = C.max(axis=1) if C.size else np.zeros(0)
        return float(J), g
