"""Solvers of the NLP forms: small objects behind one interface, and their composition.

A solver takes a form (``snmpc._nlp``), an :class:`~snmpc._nlp.Instance` of it and a
:class:`~snmpc._nlp.Guess`, and returns an :class:`Outcome`: the inputs, the states
where it solved them, the slack, its multipliers and a :class:`SolverStats`, whose
``refusal`` says why a result was refused. Solvers wrap solvers, as in
diffrax (an ``AbstractWrappedSolver``): :class:`Fallback` tries its primary and, when it
refuses its result, solves with its secondary; its :class:`FastGate` stops trying a
primary that keeps being refused.

* :class:`IpoptSolver` -- any CasADi ``nlpsol`` plugin (IPOPT by default) on the
  multiple-shooting form;
* :class:`CondensedSQP` -- ``sqpmethod`` with dense QPs (DAQP, or qpOASES with a linear
  slack penalty) on the condensed form; its result is accepted only when the solver
  reports success *and* every constraint holds within ``1e-8`` *and* no neighbouring
  vertex is better (after at most ``FAST_FLIP_ROUNDS`` restarts from one). The
  life of its compiled copy (``snmpc._compiled``) and its choice of Hessian
  (``snmpc._hessian``) are objects of their own, so that this class is the SQP and its
  acceptance test alone;
* :class:`StructuredSolver` -- fatrop, or ``sqpmethod`` with HPIPM QPs, on the
  stage-wise form (the multiple-shooting NLP ordered stage by stage);
* :class:`Fallback` -- ``solver="fast"`` is ``Fallback(CondensedSQP(), IpoptSolver())``.

On non-convex problems the two methods can stop at different local optima from the same
guess (on some of the cancer example's paper-preset problems: benchmarks/README.md).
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
from dataclasses import dataclass, field, replace
from typing import Any

import casadi as ca
import numpy as np

from ._compiled import CompiledCopy
from ._hessian import EXACT_HESSIAN as EXACT_HESSIAN
from ._hessian import HESSIAN_CALIBRATION as HESSIAN_CALIBRATION
from ._hessian import HESSIAN_MARGIN as HESSIAN_MARGIN
from ._hessian import HessianChoice
from ._interrupt import shielded
from ._nlp import (
    FAST_MAX_VIOLATION,
    Buffered,
    CondensedForm,
    Guess,
    Instance,
    MultipleShootingForm,
    StagewiseForm,
)
from ._problem import Problem
from ._validation import check_positive_int

__all__ = [
    "CondensedSQP",
    "FastGate",
    "Fallback",
    "IpoptSolver",
    "Outcome",
    "Refusal",
    "Solver",
    "SolverStats",
    "StructuredSolver",
]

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
    # 5 instead of CasADi's 10: fewer iterations and faster on the paper preset's
    # deterministic problems, with the same optima, while 20 made some of them fail
    # (benchmarks/README.md, "What each lever measured").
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
#: slack's curvature then comes from BFGS alone, with gradients of order rho) it often
#: stops on its iteration limit on the paper preset's stochastic problems, where qpOASES
#: converges on all (benchmarks/README.md, "The fast path"). qpOASES, however, hot-starts
#: each QP from the working set of the previous one, across calls too: its results
#: depend, in the last digits, on what was solved before (see
#: ``ScenarioTranscription.forget``).
_FAST_QPSOL: dict[str, tuple[str, dict[str, Any]]] = {
    # DAQP's default tolerances (1e-6 primal, 1e-12 zero) are loose for these SQPs: once
    # a state of the cancer example is below 1e-8 the QP gradients are that small, and
    # the SQP often ran to its iteration limit in such solves, each then paid again by
    # IPOPT (benchmarks/README.md, "The fast path").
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
#: Memories kept checked out by ``ScenarioTranscription.forget`` before a rebuild.
FAST_FORGET_REBUILD = 64


class Refusal(enum.Enum):
    """Why ``solver="fast"`` did not keep the condensed SQP's result.

    Recorded per solve as the ``refusal`` of :class:`SolverStats`; each member's value
    is its message. :attr:`NONE` when the SQP was accepted or is not used (another solver).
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
    it is refused in most solves the fast path costs more than IPOPT alone. The rule:

    * **calibration**: the first ``calibrate`` solves try it; from then on it is tried
      while at least ``min_acceptance`` of the last ``window`` attempts were accepted
      (so three refusals in the first three solves close the gate at once);
    * **probes**: a closed gate tries one solve after ``probe_every`` solves; each
      refused probe doubles that interval, up to ``probe_max``, so that a model on which
      the SQP never pays soon costs IPOPT's time alone; an accepted probe reopens the
      gate, which calibrates again;
    * **prior**: while calibrating, a gate follows a closed ``prior`` gate (the scenario
      problem of a controller follows its batch, which has seen ``N_n`` solves of the
      same model by its first update).

    The rule counts outcomes, never times: which path solves, and so every result,
    depends on the sequence of problems alone, not on the machine's load.

    Parameters
    ----------
    window : int, default 20
        Attempts the acceptance rate is taken over.
    min_acceptance : float, default 0.5
        Acceptance rate below which the SQP is only probed.
    probe_every : int, default 20
        Solves from the gate's closing to its first probe.
    calibrate : int, default 3
        Attempts before the acceptance rate decides, ``<= window``.
    probe_max : int, default 320
        Longest interval between probes, ``>= probe_every``.
    prior : FastGate, optional
        The gate a calibrating gate follows when it is closed.
    """

    def __init__(
        self,
        window: int = 20,
        min_acceptance: float = 0.5,
        probe_every: int = 20,
        *,
        calibrate: int = 3,
        probe_max: int = 320,
        prior: FastGate | None = None,
    ):
        self.window = check_positive_int("window", window)
        self.min_acceptance = float(min_acceptance)
        if not 0.0 <= self.min_acceptance <= 1.0:
            raise ValueError(f"min_acceptance must be in [0, 1], got {min_acceptance!r}")
        self.probe_every = check_positive_int("probe_every", probe_every)
        self.calibrate = check_positive_int("calibrate", calibrate)
        if self.calibrate > self.window:
            raise ValueError(f"calibrate={calibrate} exceeds window={window}")
        self.probe_max = check_positive_int("probe_max", probe_max)
        if self.probe_max < self.probe_every:
            raise ValueError(f"probe_max={probe_max} is below probe_every={probe_every}")
        if prior is not None and not isinstance(prior, FastGate):
            raise TypeError(f"prior must be a FastGate, got {type(prior).__name__}")
        self.prior = prior
        self.reset()

    def reset(self) -> None:
        """Forget every outcome: the next solves calibrate afresh."""
        self._outcomes: deque[bool] = deque(maxlen=self.window)
        self._since_probe = 0
        self._interval = self.probe_every

    @property
    def acceptance(self) -> float:
        """Share of the last ``window`` attempts accepted (``nan`` before any)."""
        return float(np.mean(self._outcomes)) if self._outcomes else float("nan")

    @property
    def open(self) -> bool:
        """Whether every solve tries the SQP (calibrating, or accepted often enough)."""
        if len(self._outcomes) < self.calibrate:
            # a closed prior rules until this gate's own SQP has been accepted once
            follows = self.prior is not None and self.prior is not self and not any(self._outcomes)
            return not follows or self.prior.open
        return self.acceptance >= self.min_acceptance

    @property
    def probe_interval(self) -> int:
        """Solves between two probes of a closed gate, now."""
        return self._interval

    def attempts(self, n: int) -> np.ndarray:
        """Which of the next solves try the SQP (then :meth:`record` them).

        Parameters
        ----------
        n : int
            The next solves, in the order they are recorded.

        Returns
        -------
        ndarray of bool, shape (n,)
            Whether each tries the condensed SQP (a closed gate: at most one probe).
        """
        if self.open:
            return np.ones(n, dtype=bool)
        mask = np.zeros(n, dtype=bool)
        # the first solve at or past the interval: a batch longer than the interval,
        # or one that ends past it, probes too (an exact match could be skipped over)
        k = max(0, self._interval - self._since_probe - 1)
        if k < n:
            mask[k] = True
        return mask

    def record(self, tried: np.ndarray, accepted: np.ndarray) -> None:
        """Count the outcomes of the solves of :meth:`attempts`, in their order.

        Parameters
        ----------
        tried : array_like of bool
            The plan of these solves.
        accepted : array_like of bool
            Whether each one's SQP result was accepted (ignored where not tried).
        """
        tried = np.asarray(tried, dtype=bool).reshape(-1)
        accepted = np.asarray(accepted, dtype=bool).reshape(-1)
        if self.open:
            for ok in accepted[tried]:
                self._outcomes.append(bool(ok))
            if not self.open:  # just closed: the probes start from here
                self._since_probe, self._interval = 0, self.probe_every
            return
        probes = np.flatnonzero(tried)
        if probes.size == 0:
            self._since_probe += tried.size
            return
        j = int(probes[0])
        self._since_probe = tried.size - 1 - j
        if accepted[j]:  # the SQP pays again: calibrate afresh, from this success
            self._outcomes.clear()
            self._outcomes.append(True)
            self._interval = self.probe_every
        else:
            self._outcomes.append(False)
            self._interval = min(2 * self._interval, self.probe_max)


def last_line(exc: BaseException) -> str:
    """What went wrong in a CasADi error, in one line, without source locations.

    CasADi's messages carry C++ file names and stack lines that mean nothing to a user;
    every solver that reports a refused option (and the transcription) words it with
    this. An unknown option gets its name and CasADi's closest suggestion.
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
def silenced_stdout() -> Iterator[None]:
    """Send what C code prints to stdout to /dev/null, around building a solver.

    qpOASES prints a banner for every new memory, past Python's ``sys.stdout``; the
    solvers here and the transcription build theirs inside this.
    """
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
        Which solver produced the result: the ``nlpsol`` plugin name for
        :class:`IpoptSolver`, ``"sqp"`` for :class:`CondensedSQP`; a :class:`Fallback`
        whose secondary solved appends ``"-fallback"`` (``solver="fast"``:
        ``"ipopt-fallback"``).
    refusal : Refusal, default Refusal.NONE
        Why the result of a refusing solver (the condensed SQP) was refused: for a
        :class:`Fallback` whose secondary solved, the primary's reason, or
        :attr:`Refusal.SKIPPED` when the gate left it out.
    """

    success: bool
    status: str
    iterations: int
    solve_time: float  # wall seconds spent in the solver call(s)
    method: str = "ipopt"
    refusal: Refusal = Refusal.NONE


@dataclass(frozen=True)
class Outcome:
    """What one solver call gives.

    Parameters
    ----------
    u : ndarray, shape (N, nu), or None
        Optimal inputs in physical units, inside their bounds; ``None`` when the solver
        refused its result (then the ``refusal`` of :class:`SolverStats` says why).
    x : ndarray, shape (n_s, N+1, nx), or None
        The predicted states the solver computed (the multiple-shooting states), or
        ``None`` where they are the predictor's rollout of ``u`` (a condensed solver).
    slack : ndarray or None
        Optimal slack.
    raw : dict of str to ndarray
        Warm-start data for the next solve (IPOPT's multipliers ``lam_x0``, ``lam_g0``).
    stats : SolverStats
        How the solve went.
    """

    u: np.ndarray | None
    x: np.ndarray | None
    slack: np.ndarray | None
    raw: dict[str, np.ndarray]
    stats: SolverStats

    @property
    def accepted(self) -> bool:
        """Whether the solver kept its result (``u`` is given)."""
        return self.u is not None


class Solver:
    """The solvers' interface: :meth:`~Solver.setup` for a form, :meth:`~Solver.solve` it.

    A solver is made from its options alone; :meth:`setup` builds (or compiles) what it
    needs for one :class:`~snmpc._nlp.MultipleShootingForm`, once, and :meth:`solve`
    calls it on an instance. One solver object serves one form at a time (a
    :meth:`solve` with another form sets it up again).
    """

    #: The name recorded as the ``method`` of :class:`SolverStats`.
    name = "solver"
    #: Whether the solver has just changed how it solves (a :class:`Fallback` wrapping
    #: it then forgets its gate's outcomes and clears this).
    rechosen = False

    def setup(self, form: MultipleShootingForm) -> None:
        """Build what solving ``form`` needs (done once per form).

        Parameters
        ----------
        form : MultipleShootingForm
            The problem's multiple-shooting form (a condensed solver condenses it).
        """
        raise NotImplementedError

    def defer(self, form: MultipleShootingForm) -> None:
        """Get ready to solve ``form``, building what it needs only if that is cheap.

        A solver that may never be called (the fallback of :class:`Fallback`) builds at
        its first :meth:`solve` instead, where that is dear; a refused option is still
        reported here. By default the same as :meth:`setup`.

        Parameters
        ----------
        form : MultipleShootingForm
            The problem.
        """
        self.setup(form)

    def prepare(self, form: MultipleShootingForm) -> None:
        """Build now everything solving ``form`` may need, put off or not.

        A loop on a plant's clock calls it before its first update, so that no update
        pays for a build put off until it was needed. By default :meth:`setup`.

        Parameters
        ----------
        form : MultipleShootingForm
            The problem.
        """
        self.setup(form)

    def solve(self, form: MultipleShootingForm, instance: Instance, guess: Guess) -> Outcome:
        """Solve ``instance`` of ``form`` from ``guess``.

        Parameters
        ----------
        form : MultipleShootingForm
            The problem.
        instance : Instance
            State, scenarios and parameter vector.
        guess : Guess
            Primal warm start (and multipliers in ``guess.extra``).

        Returns
        -------
        Outcome
            The result, or a refusal.
        """
        raise NotImplementedError

    @property
    def remembers(self) -> bool:
        """Whether a solve can depend on the solves before it (see :meth:`forget`)."""
        return False

    def forget(self) -> None:
        """Make the next solve independent of every solve before it."""


class IpoptSolver(Solver):
    """A CasADi ``nlpsol`` plugin (IPOPT by default) on the multiple-shooting form.

    Starts from the guess's inputs and states (the rollout of the inputs when it has
    none) and IPOPT's multipliers when the guess has them; its result is never refused.

    Parameters
    ----------
    plugin : str, default "ipopt"
        Any ``nlpsol`` plugin name.
    options : dict, optional
        Its options, merged over ``{"expand": True}`` and, for IPOPT, quiet defaults.
    """

    def __init__(self, plugin: str = "ipopt", options: dict[str, Any] | None = None) -> None:
        if not isinstance(plugin, str):
            raise TypeError(f"solver must be a CasADi nlpsol plugin name, got {plugin!r}")
        self.plugin = plugin
        self.name = plugin
        #: The options given to ``nlpsol``, defaults included.
        self.options = self.settings(plugin, options)
        #: The ``nlpsol`` Function, once set up.
        self.function: ca.Function | None = None
        self._form: MultipleShootingForm | None = None

    @staticmethod
    def settings(plugin: str, options: dict[str, Any] | None) -> dict[str, Any]:
        """The options ``nlpsol`` gets: ``options`` over the defaults.

        Parameters
        ----------
        plugin : str
            The ``nlpsol`` plugin.
        options : dict, optional
            The caller's options.

        Returns
        -------
        dict
            ``{"expand": True}``, IPOPT's quiet defaults for ``"ipopt"``, then
            ``options``.
        """
        opts: dict[str, Any] = {"expand": True}
        if plugin == "ipopt":
            opts.update(_IPOPT_DEFAULTS)
        opts.update(options or {})
        return opts

    def setup(self, form: MultipleShootingForm) -> None:
        """Create the ``nlpsol`` Function of ``form`` (once).

        Parameters
        ----------
        form : MultipleShootingForm
            The problem.

        Raises
        ------
        ValueError
            If the plugin refuses an option.
        """
        if form is self._form:
            return
        self.function = self._nlpsol("snmpc_nlp", form.nlp)
        self._form = form
        self._bounds = form.bounds
        self._nz, self._ng = form.n_z, form.lbg.size

    def defer(self, form: MultipleShootingForm) -> None:
        """Check the options now, build ``form``'s ``nlpsol`` at the first solve.

        The build of a large multiple-shooting NLP (with IPOPT, its exact Hessian) can
        take longer than the rest of a controller's construction; as the fallback of the
        fast path it is often never needed. The options are tried on a one-variable
        problem, which CasADi checks as it would ``form``'s.

        Parameters
        ----------
        form : MultipleShootingForm
            The problem.

        Raises
        ------
        ValueError
            If the plugin refuses an option.
        """
        if form is self._form:
            return
        x = ca.SX.sym("x")
        self._nlpsol("snmpc_probe", {"x": x, "f": x**2, "g": x})

    def _nlpsol(self, name: str, nlp: dict[str, ca.SX]) -> ca.Function:
        """``nlpsol`` of ``nlp`` with this solver's plugin and options; a refused option
        (an unknown one, a bad value) raises a one-line error naming it."""
        try:
            return ca.nlpsol(name, self.plugin, nlp, self.options)
        except RuntimeError as exc:
            raise ValueError(
                f"solver {self.plugin!r} refused its options: {last_line(exc)}"
            ) from None

    def solve(self, form: MultipleShootingForm, instance: Instance, guess: Guess) -> Outcome:
        """Solve the multiple-shooting NLP from ``guess``.

        Parameters
        ----------
        form : MultipleShootingForm
            The problem.
        instance : Instance
            State, scenarios and parameter vector.
        guess : Guess
            Primal warm start; ``lam_x0`` and ``lam_g0`` in ``guess.extra`` are passed on.

        Returns
        -------
        Outcome
            Inputs, shooting states, slack and multipliers; ``stats.success`` false when
            the plugin did not converge, raised, or returned non-finite inputs.
        """
        t0 = time.perf_counter()
        self.setup(form)
        assert self.function is not None
        z0 = form.start(instance, guess)
        args: dict[str, Any] = {"x0": z0, "p": instance.par, **self._bounds}
        for key in ("lam_x0", "lam_g0"):
            if key in guess.extra:
                args[key] = guess.extra[key]
        try:
            with shielded():  # a Ctrl-C waits for the solve instead of failing it
                out = self.function(**args)
            stats = self.function.stats()
            success = bool(stats.get("success", False))
            status = str(stats.get("return_status", "unknown"))
            iters = int(stats.get("iter_count", -1))
        except RuntimeError as exc:  # e.g. NaN in a function evaluation
            out = {
                "x": ca.DM(z0),
                "lam_x": ca.DM.zeros(self._nz),
                "lam_g": ca.DM.zeros(self._ng),
            }
            success, status, iters = False, f"error: {exc}".splitlines()[0][:200], -1
        raw = {
            "lam_x0": np.asarray(out["lam_x"]).reshape(-1),
            "lam_g0": np.asarray(out["lam_g"]).reshape(-1),
        }
        U, X, slack = form.split(np.asarray(out["x"]).reshape(-1), instance.x)
        if not np.all(np.isfinite(U)):
            success, status = False, "non-finite solution"
        stats = SolverStats(
            success=success,
            status=status,
            iterations=iters,
            solve_time=time.perf_counter() - t0,
            method=self.name,
        )
        return Outcome(U, X, slack, raw, stats)


#: Methods of :class:`StructuredSolver`: the ``nlpsol`` plugin and its default options.
STRUCTURED_METHODS: dict[str, tuple[str, dict[str, Any]]] = {
    "fatrop": (
        "fatrop",
        {"fatrop": {"print_level": 0, "tol": 1e-8, "max_iter": 500}},
    ),
    "sqp-hpipm": (
        "sqpmethod",
        {
            "hessian_approximation": "exact",
            "max_iter": 100,
            "tol_pr": 1e-10,
            "tol_du": 1e-6,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
        },
    ),
}


class StructuredSolver(Solver):
    """A structure-exploiting method on the stage-wise form of the problem.

    ``method="fatrop"`` (``solver="fatrop"``): fatrop's interior-point method;
    ``"sqp-hpipm"``: ``sqpmethod`` with the exact Hessian and HPIPM's Riccati-based QPs,
    which is not offered by name: it often fails to converge on the cancer example's
    problems (benchmarks/README.md). Both take the problem ordered stage by stage
    (:class:`~snmpc._nlp.StagewiseForm`) with its stage sizes, and never refuse a result
    (``stats.success`` says whether they converged).

    Parameters
    ----------
    method : {"fatrop", "sqp-hpipm"}, default "fatrop"
        The method.
    options : dict, optional
        ``nlpsol`` options over its defaults.
    """

    def __init__(self, method: str = "fatrop", options: dict[str, Any] | None = None):
        if method not in STRUCTURED_METHODS:
            raise ValueError(f"method must be one of {sorted(STRUCTURED_METHODS)}, got {method!r}")
        self.name = method
        self.plugin, defaults = STRUCTURED_METHODS[method]
        self.user_options = dict(options or {})
        self._defaults = defaults
        #: The ``nlpsol`` Function, once set up.
        self.function: ca.Function | None = None
        self._form: MultipleShootingForm | None = None

    def _options(self, sf: StagewiseForm) -> dict[str, Any]:
        shape = {"N": sf.N, "nx": sf.nx, "nu": sf.nu, "ng": sf.ng}
        opts: dict[str, Any] = {"expand": True, "print_time": False, **self._defaults}
        if self.plugin == "fatrop":
            opts.update(structure_detection="manual", equality=sf.equality, **shape)
        else:
            opts.update(qpsol="hpipm", qpsol_options={"error_on_fail": False, **shape})
        opts.update(self.user_options)
        return opts

    def setup(self, form: MultipleShootingForm) -> None:
        """Reorder ``form`` stage by stage and create the solver (once).

        Parameters
        ----------
        form : MultipleShootingForm
            The problem.

        Raises
        ------
        ValueError
            If the solver refuses an option.
        """
        if form is self._form:
            return
        sf = form.stagewise
        try:
            self.function = ca.nlpsol("snmpc_structured", self.plugin, sf.nlp, self._options(sf))
        except RuntimeError as exc:
            raise ValueError(
                f"solver {self.name!r} refused its options: {last_line(exc)}"
            ) from None
        self._stagewise = sf
        self._bounds = sf.bounds
        self._form = form

    def solve(self, form: MultipleShootingForm, instance: Instance, guess: Guess) -> Outcome:
        """Solve the stage-wise NLP from ``guess``.

        Parameters
        ----------
        form : MultipleShootingForm
            The problem.
        instance : Instance
            State, scenarios and parameter vector.
        guess : Guess
            Primal warm start.

        Returns
        -------
        Outcome
            Inputs, states and slack; ``stats.success`` false when the method did not
            converge or raised.
        """
        t0 = time.perf_counter()
        self.setup(form)
        assert self.function is not None
        z0 = self._stagewise.start(instance, guess)
        try:
            with shielded():
                out = self.function(x0=z0, p=instance.par, **self._bounds)
            stats = self.function.stats()
            success = bool(stats.get("success", False))
            status = str(stats.get("return_status", "unknown"))
            iters = int(stats.get("iter_count", -1))
            z = np.asarray(out["x"]).reshape(-1)
        except RuntimeError as exc:
            z, success, status, iters = z0, False, f"error: {exc}".splitlines()[0][:200], -1
        U, X, slack = self._stagewise.split(z)
        if not np.all(np.isfinite(U)):
            success, status = False, "non-finite solution"
        stats = SolverStats(
            success=success,
            status=status,
            iterations=iters,
            solve_time=time.perf_counter() - t0,
            method=self.name,
        )
        return Outcome(U, X, slack, {}, stats)


_Bounds = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _vertex_bounds(problem: Problem, bounds: _Bounds) -> _Bounds:
    """What the vertex check compares a solution's inputs with, fixed per problem:
    ``(lb, ub, tolerance, both bounds finite)`` of the scaled inputs."""
    nU = problem.nu * problem.horizon
    lb, ub = bounds[0][:nU], bounds[1][:nU]
    return lb, ub, 1e-9 * np.maximum(1.0, ub - lb), np.isfinite(lb) & np.isfinite(ub)


@dataclass(frozen=True)
class _Calls:
    """The SQP Functions in use, each with a memory of its own (bounds set).

    A function and its memory change together: when the compiled copy is adopted, when
    :meth:`CondensedSQP.forget` renews the memories and at a rebuild.
    """

    function: ca.Function
    exact_function: ca.Function | None
    #: the limited-memory SQP's (or, with the user's options, their own) buffered call
    sqp: Buffered
    #: the exact-Hessian SQP's, where ``hessian="auto"`` chooses
    exact: Buffered | None

    @classmethod
    def of(
        cls,
        function: ca.Function,
        exact_function: ca.Function | None,
        bounds: _Bounds,
    ) -> _Calls:
        """``function`` and ``exact_function`` (if any), each with a new memory."""
        with silenced_stdout():  # qpOASES prints a banner for every new memory
            sqp = Buffered(function)
            exact = None if exact_function is None else Buffered(exact_function)
        # The bounds never change: set once (x0 and p are written at every call).
        for call in (sqp, exact):
            if call is not None:
                call.set(None, None, *bounds)
        return cls(function, exact_function, sqp, exact)

    def renewed(self, bounds: _Bounds) -> _Calls:
        """The same functions with new memories."""
        return _Calls.of(self.function, self.exact_function, bounds)

    def with_exact(self, exact_function: ca.Function, bounds: _Bounds) -> _Calls:
        """These calls, the limited-memory SQP's memory kept, and the exact-Hessian SQP
        (built late) with a new memory."""
        with silenced_stdout():
            exact = Buffered(exact_function)
        exact.set(None, None, *bounds)
        return replace(self, exact_function=exact_function, exact=exact)


@dataclass(eq=False)
class _FormState:
    """One form set up for the condensed SQP: made by :meth:`CondensedSQP.setup`.

    The form, options, bounds and compiled copy are fixed for the form; the calls, the
    Hessian choice and the retired memories change as it solves.
    """

    form: MultipleShootingForm
    condensed: CondensedForm
    options: dict[str, Any]
    #: whether ``hessian="auto"`` chooses on this form
    auto: bool
    copy: CompiledCopy
    #: ``(lbz, ubz, lbg, ubg)`` of the condensed form
    bounds: _Bounds
    #: what the vertex check compares a solution's inputs with (:func:`_vertex_bounds`)
    vertex: _Bounds
    calls: _Calls
    choice: HessianChoice
    #: memories kept checked out by :meth:`CondensedSQP.forget`
    retired: list[Buffered] = field(default_factory=list)


class CondensedSQP(Solver):
    """``sqpmethod`` with dense QPs on the condensed form, refusing doubtful results.

    Accepted means: ``sqpmethod`` reports success, the constraints and bounds hold within
    ``FAST_MAX_VIOLATION``, and no single input at a bound does better at its other
    bound (the problems often have bang-bang optima, and an active-set SQP started from a
    shifted plan can stop one switching period away from a better one). When one does,
    the SQP restarts from it, at most ``FAST_FLIP_ROUNDS`` times. Otherwise the
    :class:`Outcome` carries the :class:`Refusal`.

    The SQP itself is here; the life of its compiled copy and the choice of the Hessian
    it solves with are objects of their own, private to the package.

    Parameters
    ----------
    options : dict, optional
        Merged over the ``sqpmethod`` defaults (limited-memory BFGS, DAQP QPs for a
        quadratic slack penalty, qpOASES for a linear one).
    compile : bool, optional
        Whether to compile the solver (from the cache of ``snmpc._jit``); by default
        where it pays and is safe: DAQP QPs and no ``"jit"`` option.
    hessian : {"auto", "limited-memory"}, default "auto"
        ``"auto"``, for problems of several scenarios whose QPs qpOASES solves (the
        scenario problems) and unless ``options`` set ``"hessian_approximation"``: the first
        ``HESSIAN_CALIBRATION`` attempts also solve with the exact Hessian
        (the options ``EXACT_HESSIAN``), their results being the limited-memory SQP's; from then
        on the exact Hessian is used if it was accepted on all of them and its work,
        iterations times the instructions of the functions an iteration evaluates, was
        at most 1 / ``HESSIAN_MARGIN`` of the limited-memory SQP's (a refusal
        counting ``max_iter`` iterations). Counts, not times: the choice depends on the
        problems alone. :meth:`forget` makes it again. The exact-Hessian SQP is built
        only when the last of these attempts is counted, and solved then on each of them
        in turn (``snmpc._hessian``): a problem on which the SQP is never tried never
        builds it, and the solves before are not held up by it.
    """

    name = "sqp"

    def __init__(
        self,
        options: dict[str, Any] | None = None,
        *,
        compile: bool | None = None,
        hessian: str = "auto",
    ):
        if options is not None and not isinstance(options, dict):
            raise TypeError(f"solver_options['sqp'] must be a dict, got {type(options).__name__}")
        if hessian not in ("auto", "limited-memory"):
            raise ValueError(f"hessian must be 'auto' or 'limited-memory', got {hessian!r}")
        self.user_options = dict(options or {})
        self._compile_choice = compile
        self._hessian = hessian
        self._state: _FormState | None = None

    @staticmethod
    def settings(penalty: str, options: dict[str, Any] | None) -> dict[str, Any]:
        """The ``sqpmethod`` options: ``options`` over the defaults of the penalty form.

        Parameters
        ----------
        penalty : {"quadratic", "linear"}
            The slack penalty form, which chooses the QP solver.
        options : dict, optional
            The caller's options.

        Returns
        -------
        dict
            The options ``nlpsol`` gets.
        """
        qpsol, qpsol_options = _FAST_QPSOL[penalty]
        return {
            "expand": True,
            **_FAST_SQP_OPTIONS,
            "qpsol": qpsol,
            "qpsol_options": qpsol_options,
            **(options or {}),
        }

    @property
    def options(self) -> dict[str, Any] | None:
        """The ``sqpmethod`` options, defaults included (``None`` until set up)."""
        return None if self._state is None else self._state.options

    @property
    def function(self) -> ca.Function | None:
        """The ``sqpmethod`` Function in use (``None`` until set up)."""
        return None if self._state is None else self._state.calls.function

    @property
    def compile(self) -> bool:
        """Whether the function is compiled where possible (``False`` until set up)."""
        return self._state is not None and self._state.copy.enabled

    @property
    def compiled(self) -> bool:
        """Whether the solver in use is the compiled one."""
        return self._state is not None and self._state.copy.compiled

    @property
    def hessian(self) -> str | None:
        """Which Hessian solves: ``"limited-memory"``, ``"exact"``, or ``None`` while
        ``hessian="auto"`` calibrates."""
        return "limited-memory" if self._state is None else self._state.choice.hessian

    @property
    def _current(self) -> _FormState:
        """The form set up, with what solving it needs."""
        if self._state is None:
            raise RuntimeError("CondensedSQP.setup(form) must come before solving")
        return self._state

    @property
    def _sqp(self) -> Buffered:
        """The default SQP's buffered call (a benchmark swaps in a timed one)."""
        return self._current.calls.sqp

    @_sqp.setter
    def _sqp(self, call: Buffered) -> None:
        self._current.calls = replace(self._current.calls, sqp=call)

    def setup(self, form: MultipleShootingForm) -> None:
        """Condense ``form`` and create (or load compiled) its SQP, once.

        Parameters
        ----------
        form : MultipleShootingForm
            The problem.

        Raises
        ------
        ValueError
            If ``sqpmethod`` refuses an option.
        """
        if self._state is not None and form is self._state.form:
            return
        options = self.settings(form.penalty, self.user_options)
        auto = self._chooses_hessian(form, options)
        cf = form.condensed
        bounds = (cf.lbz, cf.ubz, cf.lbg, cf.ubg)
        label = f"problem {form.problem.name!r}"
        copy = CompiledCopy(cf.nlp, options, label=label, enabled=self._compiles(options))
        calls, choice = self._build(cf, options, auto, copy, bounds)
        self._state = _FormState(
            form=form,
            condensed=cf,
            options=options,
            auto=auto,
            copy=copy,
            bounds=bounds,
            vertex=_vertex_bounds(form.problem, bounds),
            calls=calls,
            choice=choice,
        )
        if copy.prepare(calls.function):
            self._request()

    def _compiles(self, options: dict[str, Any]) -> bool:
        """Whether to ask for a compiled copy (unless the caller said).

        Where it pays and is safe: with DAQP, whose QPs are a small part of an iteration
        (with qpOASES they dominate, and the compiled scenario problems measured no
        faster: benchmarks/README.md) and which survives a save and load; never when the
        caller set ``"jit"`` itself.
        """
        if self._compile_choice is not None:
            return bool(self._compile_choice)
        return options["qpsol"] in _STATELESS_QPSOL and "jit" not in self.user_options

    def _chooses_hessian(self, form: MultipleShootingForm, options: dict[str, Any]) -> bool:
        """Whether ``hessian="auto"`` chooses on ``form``.

        Only on the scenario problems (a controller solves them itself, in their order,
        where a batch's problems are spread over its workers), with qpOASES QPs, and
        where the caller left the Hessian to it.
        """
        return (
            self._hessian == "auto"
            and form.n_scenarios > 1
            and options["qpsol"] == "qpoases"
            and "hessian_approximation" not in self.user_options
        )

    def _build(
        self,
        cf: CondensedForm,
        options: dict[str, Any],
        auto: bool,
        copy: CompiledCopy,
        bounds: _Bounds,
    ) -> tuple[_Calls, HessianChoice]:
        """The SQP (a new instance of the compiled copy once there is one), fresh
        memories, and an undecided choice of Hessian; where ``auto`` chooses, the choice
        builds the exact-Hessian twin when it counts its trials (:meth:`_exact_sqp`)."""
        with silenced_stdout():  # qpOASES prints a banner for every new memory
            function = copy.reload()
            if function is None:
                try:
                    function = ca.nlpsol("snmpc_fast", "sqpmethod", cf.nlp, options)
                except RuntimeError as exc:
                    raise ValueError(
                        f"the fast solver refused its options (solver_options['sqp']): "
                        f"{last_line(exc)}"
                    ) from None
        if auto:
            choice = HessianChoice.counted(function, self._exact_sqp, options["max_iter"])
        else:
            own = "exact" if options["hessian_approximation"] == "exact" else "limited-memory"
            choice = HessianChoice(own)
        return _Calls.of(function, None, bounds), choice

    def prepare(self, form: MultipleShootingForm) -> None:
        """Set ``form`` up and build the exact-Hessian twin now if the choice of Hessian
        will need it; the choice counts and solves as it would have (the same bits).

        Parameters
        ----------
        form : MultipleShootingForm
            The problem.
        """
        self.setup(form)
        if self._current.choice.late:
            self._exact_sqp()

    def _exact_sqp(self) -> ca.Function:
        """The exact-Hessian twin of the SQP in use, built at the first call (it can take
        longer than the rest of the solver's set-up), with a memory of its own."""
        state = self._current
        if state.calls.exact_function is None:
            with silenced_stdout():
                exact = ca.nlpsol(
                    "snmpc_fast_exact",
                    "sqpmethod",
                    state.condensed.nlp,
                    {**state.options, **EXACT_HESSIAN},
                )
            state.calls = state.calls.with_exact(exact, state.bounds)
        assert state.calls.exact_function is not None
        return state.calls.exact_function

    def _request(self) -> None:
        """Ask for the compiled solver (once): from the cache, or compiled meanwhile."""
        state = self._state
        if state is not None and state.copy.unasked:
            with silenced_stdout():
                self._adopt(state.copy.request(state.calls.function))

    def _adopt(self, compiled: ca.Function | None) -> None:
        """Solve with the compiled solver from now on (it gives the same bits)."""
        if compiled is not None:
            state = self._current
            state.calls = _Calls.of(compiled, state.calls.exact_function, state.bounds)
            state.retired = []

    def wait_compiled(self, timeout: float | None = None) -> bool:
        """Ask for the compiled solver, wait for it and use it; whether it is in use.

        Parameters
        ----------
        timeout : float, optional
            Seconds to wait at most.

        Returns
        -------
        bool
            :attr:`compiled`.
        """
        self._request()
        if self._state is not None and self._state.copy.job is not None:
            with silenced_stdout():
                self._adopt(self._state.copy.wait(timeout))
        return self.compiled

    def solve(self, form: MultipleShootingForm, instance: Instance, guess: Guess) -> Outcome:
        """Solve the condensed NLP from the guess's inputs and slack.

        Parameters
        ----------
        form : MultipleShootingForm
            The problem (condensed here).
        instance : Instance
            State, scenarios and parameter vector.
        guess : Guess
            Warm start; its states are not used.

        Returns
        -------
        Outcome
            Inputs and slack, the states left to the rollout (``x=None``); or, refused,
            ``u=None`` and the reason in ``stats.refusal``.
        """
        t0 = time.perf_counter()
        self.setup(form)
        state = self._current
        if state.copy.due:  # compiled in the background: swap it in when ready
            with silenced_stdout():  # a new qpOASES prints a banner
                self._adopt(state.copy.poll())
        zf0 = state.condensed.start(guess)
        result = self._chosen(state, zf0, instance.par)
        elapsed = time.perf_counter() - t0
        if isinstance(result, Refusal):
            stats = SolverStats(
                success=False,
                status=result.name,
                iterations=-1,
                solve_time=elapsed,
                method=self.name,
                refusal=result,
            )
            return Outcome(None, None, None, {}, stats)
        self._request()  # the SQP pays on this problem: compile it
        zf, status, iters = result
        p = form.problem
        nU = p.nu * p.horizon
        U = np.clip(zf[:nU].reshape(p.horizon, p.nu) * p.u_scale, p.u_lb, p.u_ub)
        stats = SolverStats(
            success=True, status=status, iterations=iters, solve_time=elapsed, method=self.name
        )
        return Outcome(U, None, zf[nU:].copy(), {}, stats)

    def _chosen(
        self, state: _FormState, zf0: np.ndarray, par: np.ndarray
    ) -> tuple[np.ndarray, str, int] | Refusal:
        """:meth:`attempt` with the chosen Hessian; while it is being chosen, a trial."""
        choice, exact = state.choice, state.calls.exact
        if exact is not None and choice.hessian == "exact":
            return self.attempt(zf0, par, exact)
        result = self.attempt(zf0, par)
        if choice.hessian is None:  # calibrating: the exact Hessian's work is counted
            # kept until the choice counts it (snmpc._hessian): its own copies
            z_trial, p_trial = np.array(zf0, copy=True), np.array(par, copy=True)

            def exact_iterations() -> int | None:
                r = self.attempt(z_trial, p_trial, state.calls.exact)
                return None if isinstance(r, Refusal) else r[2]

            iterations = None if isinstance(result, Refusal) else result[2]
            verdict = choice.trial(iterations, exact_iterations)
            if verdict is not None:
                self.rechosen = verdict  # switched to the exact Hessian, or not
        return result

    def attempt(
        self, zf0: np.ndarray, par: np.ndarray, sqp: Buffered | None = None
    ) -> tuple[np.ndarray, str, int] | Refusal:
        """The SQP with its acceptance checks: ``(z*, status, iterations)``, or why not.

        Parameters
        ----------
        zf0 : ndarray
            Start, a point of the condensed form inside its bounds.
        par : ndarray
            The NLP parameter vector.
        sqp : Buffered, optional
            The SQP to call (the limited-memory one by default).

        Returns
        -------
        tuple or Refusal
            The accepted point, the return status and the iterations of every restart;
            or the :class:`Refusal`.
        """
        iters = 0
        for _ in range(FAST_FLIP_ROUNDS + 1):
            z = self.once(zf0, par, sqp)
            if isinstance(z, Refusal):
                return z
            iters += z[3]
            better = self._better_vertex(z[0], z[1], par)
            if better is None:
                return z[0], z[2], iters
            zf0 = better
        return Refusal.BETTER_VERTEX

    def once(
        self, zf0: np.ndarray, par: np.ndarray, sqp: Buffered | None = None
    ) -> tuple[np.ndarray, float, str, int] | Refusal:
        """One ``sqpmethod`` call, without the vertex check.

        Parameters
        ----------
        zf0 : ndarray
            Start, a point of the condensed form inside its bounds.
        par : ndarray
            The NLP parameter vector.
        sqp : Buffered, optional
            The SQP to call (the limited-memory one by default).

        Returns
        -------
        tuple or Refusal
            ``(z, f, status, iterations)``, or why the result is refused.
        """
        state = self._current
        sqp = state.calls.sqp if sqp is None else sqp
        try:
            with shielded():
                z, f, g = sqp(zf0, par)[:3]
            stats = sqp.stats()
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
        lbz, ubz, lbg, ubg = state.bounds
        if lbg.size:
            viol = np.max(np.maximum(g - ubg, lbg - g))
            if not viol <= FAST_MAX_VIOLATION:
                return Refusal.INFEASIBLE
        bound_viol = np.max(np.maximum(z - ubz, lbz - z))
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
        state = self._current
        lb, ub, tol, finite = state.vertex
        N, nu = state.form.problem.horizon, state.form.problem.nu
        u = z[: lb.size]
        at_lb = finite & (u - lb <= tol)
        at_ub = finite & (ub - u <= tol)
        lb2, ub2 = at_lb.reshape(N, nu), at_ub.reshape(N, nu)
        # same[k]: periods k-1 and k on the same bound (none before the first, after the
        # last); a candidate is on a bound and differs from the previous or the next period
        same = np.ones((N + 1, nu), dtype=bool)
        same[1:N] = (lb2[1:] & lb2[:-1]) | (ub2[1:] & ub2[:-1])
        if N == 1:
            same[:] = False
        idx = np.flatnonzero((at_lb | at_ub) & ~(same[:-1] & same[1:]).reshape(-1))
        if idx.size == 0:
            return None
        cf = state.condensed
        best, best_phi = None, f - 1e-8 * max(1.0, abs(f))
        k = cf.vertex_batch
        for start in range(0, idx.size, k):
            chunk = idx[start : start + k]
            cand = np.repeat(u[:, None], k, axis=1)
            cols = np.arange(chunk.size)
            cand[chunk, cols] = np.where(at_lb[chunk], ub[chunk], lb[chunk])
            # cand is (nU, k): its column-major nonzeros are cand.T row by row.
            phi, viol, mu = cf.vertex_objectives(cand.T, par)
            phi, viol = phi[: chunk.size], viol[: chunk.size]
            phi = np.where(viol <= FAST_MAX_VIOLATION, phi, np.inf)
            j = int(np.argmin(phi))
            if phi[j] < best_phi:
                best_phi = phi[j]
                best = np.concatenate([cand[:, j], mu.reshape(k, cf.n_slack)[j]])
        return best

    @property
    def remembers(self) -> bool:
        """Whether a solve can depend on the solves before it (see :meth:`forget`)."""
        qpsol = (self.options or self.settings("quadratic", self.user_options))["qpsol"]
        return qpsol not in _STATELESS_QPSOL

    def forget(self) -> None:
        """Make the next solve independent of every solve before it.

        DAQP keeps nothing between calls. qpOASES (the QP solver with a linear slack
        penalty) starts each QP from the working set of the previous one, including the
        last QP of the previous call, which changes a result in its last digits
        (benchmarks/README.md, "The fast path"); through the clustering and the closed
        loop such differences can grow.

        A CasADi function hands a released memory to its next user as it is, so the
        current one is kept checked out and a new one, initialized afresh, takes its
        place; every ``FAST_FORGET_REBUILD`` calls the SQP is rebuilt, which frees
        them all (a rebuild costs far more than a fresh memory, hence not at every call:
        benchmarks/README.md, "The fast path").
        """
        state = self._state
        if state is None:
            return
        state.choice.reset()  # the Hessian is chosen again from this run's problems
        if not self.remembers:
            return
        if len(state.retired) >= FAST_FORGET_REBUILD:
            state.calls, state.choice = self._build(
                state.condensed, state.options, state.auto, state.copy, state.bounds
            )
            state.retired = []
            if state.copy.prepare(state.calls.function):
                self._request()
        else:
            calls = state.calls
            state.retired += [calls.sqp] + ([calls.exact] if calls.exact is not None else [])
            state.calls = calls.renewed(state.bounds)


class Fallback(Solver):
    """Try ``primary``; where it refuses its result, solve with ``secondary``.

    A solver that wraps two solvers (diffrax's ``AbstractWrappedSolver``):
    ``solver="fast"`` is ``Fallback(CondensedSQP(), IpoptSolver())``. Both start from the
    same guess, so a refused or skipped primary gives the secondary's own result. A
    refused primary is paid on top of the secondary, so ``gate`` stops trying a primary
    that keeps being refused (:class:`FastGate`).

    Parameters
    ----------
    primary : Solver
        Tried first.
    secondary : Solver
        Solves where the primary refused or was not tried.
    gate : FastGate, optional
        When the primary is tried; a new :class:`FastGate` when omitted.
    """

    def __init__(self, primary: Solver, secondary: Solver, gate: FastGate | None = None):
        for role, s in (("primary", primary), ("secondary", secondary)):
            if not isinstance(s, Solver):
                raise TypeError(f"{role} must be a snmpc solver, got {type(s).__name__}")
        self.primary = primary
        self.secondary = secondary
        self.gate = FastGate() if gate is None else gate
        self.name = f"{primary.name}|{secondary.name}"

    def setup(self, form: MultipleShootingForm) -> None:
        """Set the primary up for ``form``; the secondary only checks its options and
        builds at its first solve (:meth:`Solver.defer`), where that is dear.

        Parameters
        ----------
        form : MultipleShootingForm
            The problem.
        """
        self.secondary.defer(form)
        self.primary.setup(form)

    def prepare(self, form: MultipleShootingForm) -> None:
        """Build both solvers for ``form`` now, the secondary's put-off build included.

        Parameters
        ----------
        form : MultipleShootingForm
            The problem.
        """
        self.primary.prepare(form)
        self.secondary.setup(form)

    def solve(
        self,
        form: MultipleShootingForm,
        instance: Instance,
        guess: Guess,
        attempt: bool | None = None,
    ) -> Outcome:
        """The primary's result if it keeps it, else the secondary's.

        Parameters
        ----------
        form : MultipleShootingForm
            The problem.
        instance : Instance
            State, scenarios and parameter vector.
        guess : Guess
            Warm start, the same for both.
        attempt : bool, optional
            Whether to try the primary; by default the ``gate`` (:class:`FastGate`)
            decides and records the outcome.

        Returns
        -------
        Outcome
            The primary's, or the secondary's with ``"-fallback"`` appended to its
            method and the primary's refusal (:attr:`Refusal.SKIPPED` when not tried).
        """
        t0 = time.perf_counter()
        gated = attempt is None
        if gated:
            attempt = bool(self.gate.attempts(1)[0])
        refusal = Refusal.SKIPPED
        if attempt:
            first = self.primary.solve(form, instance, guess)
            refusal = Refusal.NONE if first.accepted else first.stats.refusal
        if gated:
            self.gate.record(np.array([attempt]), np.array([refusal is Refusal.NONE]))
            if self.primary.rechosen:
                # The primary now solves another way, accepted on every problem it was
                # tried on: its earlier refusals say nothing, and (counted as one
                # success) a closed gate of another problem no longer rules it.
                self.primary.rechosen = False
                self.gate.reset()
                self.gate.record(np.ones(1, dtype=bool), np.ones(1, dtype=bool))
        if refusal is Refusal.NONE:
            return first
        second = self.secondary.solve(form, instance, guess)
        stats = replace(
            second.stats,
            solve_time=time.perf_counter() - t0,
            method=f"{second.stats.method}-fallback",
            refusal=refusal if second.accepted else second.stats.refusal,
        )
        return Outcome(second.u, second.x, second.slack, second.raw, stats)

    @property
    def remembers(self) -> bool:
        """Whether either solver remembers (see :meth:`Solver.forget`)."""
        return self.primary.remembers or self.secondary.remembers

    def forget(self) -> None:
        """Reset the gate (it calibrates afresh) and make both solvers forget."""
        self.gate.reset()
        self.primary.forget()
        self.secondary.forget()
