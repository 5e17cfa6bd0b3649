"""The controllers users meet: the nominal MPC and the scenario controllers of Figure 1.

Every update of a :class:`ScenarioMPC` runs the boxes of Figure 1 in order::

    sampler.sample  ->  BatchSolver.solve  ->  FIFOBuffer.push  ->  selector.select
        ->  StochasticNMPC.solve  ->  Plan (first inputs to the plant)

The selection is a strategy object (see :mod:`snmpc._selection`): :class:`ClusteredMPC`
is the scenario controller with the paper's supervised clustering, and the baselines
:class:`UnsupervisedMPC`, :class:`RandomScenarioMPC` and :class:`FullScenarioMPC` are the
same controller with another selector. A rule of your own needs no subclass:
``ScenarioMPC(problem, MySelector(), sampler=...)``.
"""

from __future__ import annotations

import contextlib
import inspect
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._batch import BatchSolver, Deadline, PendingBatch
from ._buffer import BatchStats, FIFOBuffer
from ._calibration import Calibration, CalibrationRecord, calibration_rng
from ._clustering import ScenarioSet
from ._controller import Plan, UpdateReport
from ._deterministic import DeterministicNMPC, Solution
from ._problem import Problem
from ._sampling import Sampler, as_sampler, parameter_sampler
from ._selection import (
    AllSamplesSelector,
    RandomSelector,
    Selector,
    SupervisedSelector,
    UnsupervisedSelector,
)
from ._settings import Settings, names, parameters_doc, resolve, signature
from ._stochastic import StochasticNMPC
from ._transcription import Guess, Refusal, SolverStats
from ._validation import as_finite_vector, check_buffer_size, check_open_unit, check_positive_int

__all__ = [
    "NominalMPC",
    "BackoffMPC",
    "CalibratedBackoffMPC",
    "OracleMPC",
    "ConstantInputs",
    "ScenarioMPC",
    "ClusteredMPC",
    "FullScenarioMPC",
    "RandomScenarioMPC",
    "UnsupervisedMPC",
]


_THREADPOOLS: Any = None


def _one_thread() -> contextlib.AbstractContextManager[Any]:
    """Run KMeans' OpenMP loops on one thread inside the block.

    KMeans on a buffer of a few hundred samples gains nothing from threads, and its
    OpenMP threads compete with the batch workers and with other runs on the same cores
    (benchmarks/README.md); joblib's workers of a campaign already run it on one thread.
    Only OpenMP is limited: its thread count is the calling thread's own, while a BLAS
    limit holds for the whole process, and would throttle the solves of the main thread
    while the background thread of ``mode="async"`` clusters (KMeans limits its BLAS
    calls itself).
    """
    global _THREADPOOLS
    if _THREADPOOLS is None:
        try:
            from threadpoolctl import ThreadpoolController
        except ImportError:  # pragma: no cover - scikit-learn depends on it
            _THREADPOOLS = False
        else:
            _THREADPOOLS = ThreadpoolController()
    if _THREADPOOLS is False:  # pragma: no cover
        return contextlib.nullcontext()
    return _THREADPOOLS.limit(limits=1, user_api="openmp")


def _state_scale(p: Problem) -> np.ndarray:
    """Per state, the width of its bounds (1 where unbounded): a prediction error in units
    that compare across states."""
    width = np.asarray(p.x_ub, dtype=float) - np.asarray(p.x_lb, dtype=float)
    return np.where(np.isfinite(width) & (width > 0), width, 1.0)


def _check_problem(problem: Any) -> Problem:
    if not isinstance(problem, Problem):
        raise TypeError(f"problem must be a snmpc.Problem, got {type(problem).__name__}")
    return problem


def _path_figures(stats: SolverStats) -> dict[str, float]:
    """Whether IPOPT solved after a refused condensed SQP, or without trying it."""
    skipped = stats.refusal is Refusal.SKIPPED
    return {
        "fallback": float(stats.method == "ipopt-fallback" and not skipped),
        "sqp_skipped": float(skipped),
    }


def _calibration(
    problem: Problem, sampler: Any, s: Settings, disturbance_sampler: Any = None
) -> Calibration:
    """The per-update calibration of the margins, with the calibration's settings.

    Its rollouts draw the disturbances from ``disturbance_sampler``, the controller's
    belief about them; without one they hold the nominal values the controller predicts
    with (it calibrates blind to them). Each update passes its signals.
    """
    return Calibration(
        problem,
        sampler,
        eps=s.eps_g,
        beta=s.calibration_beta,
        n_rollouts=s.calibration_rollouts,
        max_trials=s.calibration_trials,
        steps=s.calibration_steps,
        time_budget=None if s.calibration_time_ms is None else s.calibration_time_ms / 1e3,
        violation_tol=s.violation_tol,
        disturbance_sampler=disturbance_sampler,
    )


def _disturbance_sampler(problem: Problem, sampler: Any, known: bool = False) -> Any:
    """``sampler`` checked as a distribution of the problem's disturbances (or ``None``);
    with ``known`` and no sampler of its own, the problem's ``disturbance_sampler``."""
    if sampler is None and known:
        if not problem.n_disturbances:
            raise ValueError(
                f"disturbances_known=True, but problem {problem.name!r} has no disturbances"
            )
        return problem.disturbance_sampler
    if sampler is None:
        return None
    if not problem.n_disturbances:
        raise ValueError(
            f"disturbance_sampler given, but problem {problem.name!r} has no disturbances"
        )
    return as_sampler(
        sampler, problem.n_disturbances, "disturbance_sampler", what="disturbances",
        names=problem.disturbance_names,
    )  # fmt: skip


def _calibration_figures(record: CalibrationRecord) -> dict[str, float]:
    return {
        "calibration_kappa": record.kappa,
        "calibration_trials": float(record.trials),
        "calibration_extra_solves": float(record.extra_solves),
        "calibration_eps_hat": record.eps_hat,
        "calibration_eps_upper": record.eps_upper,
        "calibration_certified": float(record.certified),
        "calibration_budget_exhausted": float(record.budget_exhausted),
        "calibration_fallback": float(record.fallback),
        "calibration_time": record.time,
    }


@dataclass(frozen=True)
class _Ready:
    """What an update needs from its batch: the representatives, and how they came."""

    x: np.ndarray
    pending: PendingBatch
    scenarios: ScenarioSet
    stats: BatchStats
    buffer: FIFOBuffer
    n_samples: int
    next_n_samples: int
    stability: float
    batch_time: float
    clustering_time: float


class _Ahead:
    """The next update's batch and clustering, run by a thread while the plant runs.

    The thread also predicts the state and starts the batch, so that the inputs of the
    update reach the plant first; with ``async_refresh`` it first solves the update's
    own batch again at the measured state, for the buffer of the updates after it.
    """

    def __init__(
        self,
        ctrl: ScenarioMPC,
        x: np.ndarray,
        t: float,
        u: np.ndarray,
        refresh: PendingBatch | None,
    ) -> None:
        self._ctrl = ctrl
        self._pending: list[PendingBatch] = []
        self._cancelled = False
        self._lock = threading.Lock()
        self._out: _Ready | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(
            target=self._run, args=(x, t, u, refresh), name="snmpc-ahead", daemon=True
        )
        self._thread.start()

    def _started(self, pending: PendingBatch | None) -> bool:
        with self._lock:
            if pending is not None:
                self._pending.append(pending)
            if self._cancelled or pending is None:
                for p in self._pending:
                    self._ctrl.batch.discard(p)
                return False
        return True

    def _run(self, x: np.ndarray, t: float, u: np.ndarray, refresh: PendingBatch | None) -> None:
        ctrl = self._ctrl
        try:
            again = None
            if refresh is not None:  # the same samples, warm start and input, at x
                again = ctrl.batch.submit(
                    x, refresh.W, t=refresh.t, u_guess=refresh.u_guess, u_prev=refresh.u_prev,
                    **ctrl._signals(refresh.t),
                )  # fmt: skip
                if not self._started(again):
                    return
            pending = ctrl._submit_next(x, t, u)
            if not self._started(pending):
                return
            # into a copy: the update that uses it makes it the buffer, and an update
            # that never comes (the end of a run) leaves the buffer as it was
            buffer = ctrl.buffer.copy()
            if again is not None:
                buffer.replace_newest(ctrl.batch.collect(again)[0])
            self._out = ctrl._gather(pending, buffer)  # type: ignore[arg-type]
        except BaseException as exc:  # raised in the update that needs it
            self._error = exc

    def result(self) -> _Ready | None:
        """The batch and its representatives; ``None`` when there was nothing to start."""
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._out

    def abandon(self) -> None:
        """Cancel what has not started, and wait for the thread to end."""
        with self._lock:
            self._cancelled = True
            for p in self._pending:
                self._ctrl.batch.discard(p)
        self._thread.join()


class _LastGoodPlan:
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


class _Loop:
    """The loop of a plant that runs on its own clock: ``start()``, ``update(x, t)``, ``close()``.

    :func:`snmpc.simulate` calls :meth:`plan` and applies the inputs itself; a real
    plant calls :meth:`update` at each update time and applies what it returns.
    """

    problem: Problem
    apply_steps: int
    _started: bool = False
    _applied: np.ndarray | None = None
    #: The plan of the last :meth:`update` (``None`` before any).
    last_plan: Plan | None = None

    def _init_loop(self, apply_steps: int) -> None:
        self.apply_steps = check_positive_int("apply_steps", apply_steps)
        if self.apply_steps > self.problem.horizon:
            raise ValueError(
                f"apply_steps={self.apply_steps} exceeds the prediction horizon "
                f"N={self.problem.horizon}"
            )

    def _start(self) -> float:
        return 0.0

    def _prepare(self) -> None:
        """Build what the solvers put off until first needed (nothing here)."""

    def prepare(self) -> float:
        """Build now what the solvers put off until first needed.

        ``solver="fast"`` builds its IPOPT fallback at the first fallback and the
        exact-Hessian SQP of its Hessian choice at the third update, which can take
        seconds on a large problem (benchmarks/README.md, "Start-up"). A loop on a
        plant's clock calls this once before its first update, so that no later update
        is late for a build; :func:`snmpc.realtime.run_realtime` does. The plans are the
        same either way.

        Returns
        -------
        float
            Wall seconds it took.
        """
        t0 = time.perf_counter()
        self._prepare()
        return time.perf_counter() - t0

    def signals_at(self, t: float) -> np.ndarray | None:
        """The known signals over the horizon of an update at ``t`` (``None`` without).

        Parameters
        ----------
        t : float
            Time of the update since the start of the run (units of ``problem.tau``).

        Returns
        -------
        ndarray, shape (N+1, n_signals), or None
            ``Problem.signal_values`` at ``t .. t + N tau``.
        """
        p = self.problem
        return p.signal_values(t, p.horizon + 1) if p.n_signals else None

    def _signals(self, t: float) -> dict[str, np.ndarray]:
        """``signals=`` for the solves of an update at ``t``; nothing without signals."""
        return {"signals": self.signals_at(t)} if self.problem.n_signals else {}

    def follow_signals(self, problem: Problem) -> None:
        """Predict with the signals of ``problem`` from the next update on.

        A study that draws each run's signals (a meal time, a load profile) gives the
        controller the run's problem; everything else of the controller stays built.

        Parameters
        ----------
        problem : Problem
            The controller's problem with other signal sources
            (``Problem.with_signals``).

        Raises
        ------
        ValueError
            If ``problem`` is not this controller's problem with other signals.
        """
        if not isinstance(problem, Problem) or problem.f is not self.problem.f:
            raise ValueError(
                f"follow_signals takes the controller's problem {self.problem.name!r} with "
                "other signals (problem.with_signals(...)), got another problem"
            )
        self.problem = problem

    def start(self) -> float:
        """Get ready for the first update: start the workers and build their solvers.

        Returns
        -------
        float
            Wall seconds it took (0 when there is nothing to start).
        """
        elapsed = self._start()
        self._started = True
        return elapsed

    def update(self, x: Any, t: float, *, u_prev: Any = None) -> np.ndarray:
        """Return the inputs to apply from time ``t`` until the next update.

        Parameters
        ----------
        x : array_like, shape (nx,)
            State measured on the plant at ``t``.
        t : float
            Time of the measurement since the start of the run (units of
            ``problem.tau``); the next update is expected ``apply_steps`` periods later.
        u_prev : array_like, shape (nu,), optional
            The input applied last on the plant; the last one this controller returned
            when omitted (before any: the problem's default previous input).

        Returns
        -------
        ndarray, shape (apply_steps, nu)
            One input per sampling period, clipped to the input bounds; the plan it
            comes from is :attr:`last_plan`.

        Raises
        ------
        RuntimeError
            If :meth:`start` was not called (or :meth:`close` was called since).
        """
        if not self._started:
            raise RuntimeError(
                f"{type(self).__name__}.update() before start(): call start() once before "
                "the loop, so that the first update does not pay for starting the workers"
            )
        if u_prev is None and self._applied is not None:
            u_prev = self._applied
        plan = self.plan(  # type: ignore[attr-defined] - every controller defines it
            np.asarray(x, dtype=float), float(t), u_prev=u_prev
        )
        p = self.problem
        U = np.clip(plan.u[: self.apply_steps], p.u_lb, p.u_ub)
        self._applied = U[-1].copy()
        self.last_plan = plan
        return U

    def derived(self) -> dict[str, list[float]]:
        """The settings this controller derived from its problem, by name (none here).

        Returns
        -------
        dict of str to list of float
            For instance the back-off's ``delta``; empty for a controller that derives
            nothing. A study stores them beside each run's results.
        """
        return {}

    def _forget_loop(self) -> None:
        self._applied = None
        self.last_plan = None

    def close(self) -> None:
        """Stop what :meth:`start` started; :meth:`update` needs :meth:`start` again."""
        self._started = False

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: The settings of the nominal MPC (and the back-off): its slack, its solver, its loop.
NOMINAL_SETTINGS = (
    *(n for n in names("soft") if n != "stochastic_penalty"),
    *names("solving"),
    "apply_steps",
)
#: The settings every scenario controller uses; the clustering's come on top.
SCENARIO_SETTINGS = names("sampling", "margins", "soft", "solving", "timing")

_SETTINGS_DOC = """\
    settings : Settings, optional
        The settings (:class:`~snmpc.Settings`); the keywords below change some of them."""


def _document(
    cls: type,
    summary: str,
    own: str,
    uses: tuple[str, ...],
    raises: str,
    leading: list[inspect.Parameter],
) -> None:
    """A controller's docstring and signature (its own parameters ``leading``, after the
    problem, then its settings): both generated from its settings' declarations."""
    cls.__doc__ = (
        f"{summary}\n\n    Parameters\n    ----------\n    problem : Problem\n"
        f"        The optimal control problem.\n{own.rstrip()}\n{_SETTINGS_DOC}\n"
        f"{parameters_doc(uses)}\n\n{raises}\n    "
    )
    problem = inspect.Parameter("problem", inspect.Parameter.POSITIONAL_OR_KEYWORD)
    cls.__init__.__signature__ = signature([problem, *leading], uses)  # type: ignore[misc]


def _keywords(*spec: tuple[str, Any]) -> list[inspect.Parameter]:
    return [inspect.Parameter(n, inspect.Parameter.KEYWORD_ONLY, default=d) for n, d in spec]


def _check_name(name: Any) -> str:
    if not isinstance(name, str) or not name:
        raise TypeError(f"name must be a non-empty string, got {name!r}")
    return name


class NominalMPC(_Loop):
    name = "nominal"
    _uses = NOMINAL_SETTINGS

    def __init__(
        self,
        problem: Problem,
        *,
        settings: Settings | None = None,
        w: Any = None,
        tightening: Any = None,
        name: str | None = None,
        **shortcuts: Any,
    ) -> None:
        self.problem = _check_problem(problem)
        self.settings = s = resolve(type(self).__name__, self._uses, settings, shortcuts)
        self._init_loop(s.apply_steps)
        self.w = problem.w_nominal.copy() if w is None else problem.check_parameters(w)
        self.nmpc = DeterministicNMPC(
            problem,
            rho=s.soft.rho_deterministic,
            penalty=s.deterministic_penalty,  # type: ignore[arg-type]
            slack=s.slack,  # type: ignore[arg-type]
            solver=s.solver,
            solver_options=s.solver_options,
            tightening=tightening,
        )
        if name is not None:
            self.name = _check_name(name)
        self.solver = s.solver
        self._memory = _LastGoodPlan(problem)

    def _prepare(self) -> None:
        self.nmpc.prepare()

    def reset(self, seed: int | np.random.SeedSequence | None = None) -> None:
        """Forget the warm start and the fallback plan.

        Parameters
        ----------
        seed : int, SeedSequence or None, optional
            Accepted for the :class:`~snmpc.Controller` interface and not used: the
            nominal MPC draws nothing.
        """
        self._memory.reset()
        self.nmpc.forget()
        self._forget_loop()

    def set_initial_guess(self, guess: Any) -> None:
        """Begin the first solve of each run (and any without a plan to shift) from ``guess``.

        Parameters
        ----------
        guess : array_like, mapping, callable or None
            An input ``(nu,)``, inputs ``(N, nu)``, a trajectory ``{"u", "x"}`` or a
            function of the state returning one
            (:meth:`~snmpc.nmpc.DeterministicNMPC.set_initial_guess`); ``None`` for
            mid-range inputs. Later updates start from the shifted last plan.
        """
        self.nmpc.set_initial_guess(guess)

    def plan(self, x: np.ndarray, t: float, *, u_prev: np.ndarray | None = None) -> Plan:
        """Solve the nominal problem at ``x``, warm-started from the shifted last plan.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            State measured on the plant.
        t : float
            Time of the update since the start of the run (units of ``problem.tau``).
        u_prev : ndarray, shape (nu,), optional
            Input applied last on the plant (seen by a move penalty).

        Returns
        -------
        Plan
            The plan, with the predicted cost ``J*`` as ``report.predicted_cost``
            (and, with ``solver="fast"``, ``report.fallback``: 1 when IPOPT solved);
            the ``batch`` and ``clustering`` timings are zero.

        Raises
        ------
        TypeError
            If ``x`` is not numeric.
        ValueError
            If ``x`` does not have ``nx`` finite entries.
        """
        t0 = time.perf_counter()
        sol, figures = self._solve(x, t, u_prev)
        u = self._memory.settle(t, sol.success, sol.u, sol.guess)
        elapsed = time.perf_counter() - t0
        figures["predicted_cost"] = sol.cost
        if self.solver == "fast":
            figures.update(_path_figures(sol.stats))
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
                "latency": elapsed,
            },
            report=UpdateReport(**figures),
        )

    def _solve(
        self, x: np.ndarray, t: float, u_prev: np.ndarray | None
    ) -> tuple[Solution, dict[str, float]]:
        """The solve of an update, and the figures it adds to the report."""
        guess = self._memory.shifted_guess(t)
        sol = self.nmpc.solve(x, self.w, guess=guess, u_prev=u_prev, **self._signals(t))
        return sol, {}


class BackoffMPC(NominalMPC):
    name = "backoff"

    def __init__(
        self,
        problem: Problem,
        *,
        delta: Any,
        settings: Settings | None = None,
        name: str | None = None,
        **shortcuts: Any,
    ) -> None:
        delta = as_finite_vector("delta", delta, _check_problem(problem).nc)
        if np.any(delta < 0):
            raise ValueError(f"delta must be >= 0, got {delta.tolist()}")
        settings = resolve(type(self).__name__, self._uses, settings, shortcuts)
        super().__init__(problem, settings=settings, tightening=delta, name=name)
        self.delta = delta

    def derived(self) -> dict[str, list[float]]:
        """The back-off ``delta`` (one entry per constraint component).

        Returns
        -------
        dict of str to list of float
            ``{"delta": [...]}``.
        """
        return {"delta": self.delta.tolist()}

    @staticmethod
    def calibrate(
        problem: Problem,
        x0: Any,
        sampler: Any,
        *,
        eps_g: float = 0.1,
        n_draws: int = 200,
        seed: int | np.random.SeedSequence = 0,
        settings: Settings | None = None,
        **shortcuts: Any,
    ) -> np.ndarray:
        """A back-off under which the nominal plan at ``x0`` holds with probability 1 - eps_g.

        The nominal MPC's plan ``U*`` at ``x0`` is rolled out with ``n_draws`` draws of
        ``sampler``; ``delta_j`` is the ``1 - eps_g`` quantile, over the draws, of how
        much each constraint component's largest value along the horizon exceeds the
        nominal prediction's, ``g_j(U*, w) - g_j(U*, w_bar)`` (at least zero). With that
        back-off the nominal prediction keeps, at ``x0``, the margin that ``1 - eps_g`` of
        the sampled plants need: an offline, one-state calibration, not a guarantee along
        the run.

        Parameters
        ----------
        problem : Problem
            The optimal control problem.
        x0 : array_like, shape (nx,)
            The state to calibrate at (the study's initial state).
        sampler : Sampler
            What the controller believes about ``w``.
        eps_g : float, default 0.1
            Probability of violation the back-off is calibrated for.
        n_draws : int, default 200
            Draws of ``sampler``.
        seed : int or SeedSequence, default 0
            Seed of the draws.
        settings : Settings, optional
            Settings of the nominal MPC whose plan is calibrated.
        **shortcuts : Any
            Some of them by name (``rho``, ``deterministic_penalty``, ``slack``,
            ``solver``, ``solver_options``).

        Returns
        -------
        ndarray, shape (nc,)
            ``delta``.
        """
        eps_g = check_open_unit("eps_g", eps_g)
        n_draws = check_positive_int("n_draws", n_draws)
        x0 = problem.check_state(x0, "x0")
        sampler = parameter_sampler(sampler, problem, "sampler")
        nominal = NominalMPC(problem, settings=settings, **shortcuts)
        nmpc = nominal.nmpc
        signals = nominal.signals_at(0.0)
        plan = nmpc.solve(x0, signals=signals)
        W = sampler.sample(np.random.default_rng(seed), n_draws)
        tr = nmpc.transcription
        g0 = tr.evaluate(x0, plan.u, problem.w_nominal, signals=signals)[1]
        excess = np.array([tr.evaluate(x0, plan.u, w, signals=signals)[1] - g0 for w in W])
        if excess.size == 0:
            return np.zeros(problem.nc)
        return np.maximum(0.0, np.quantile(excess, 1.0 - eps_g, axis=0))


#: The settings of the back-off recalibrated at every update.
CALIBRATED_BACKOFF_SETTINGS = (
    *NOMINAL_SETTINGS,
    "eps_g",
    *(n for n in names("margins") if n.startswith("calibration_")),
)


class CalibratedBackoffMPC(NominalMPC):
    name = "backoff_calibrated"
    _uses = CALIBRATED_BACKOFF_SETTINGS

    def __init__(
        self,
        problem: Problem,
        *,
        sampler: Sampler | Any,
        name: str | None = None,
        settings: Settings | None = None,
        **shortcuts: Any,
    ) -> None:
        settings = resolve(type(self).__name__, self._uses, settings, shortcuts)
        super().__init__(problem, settings=settings, name=name)
        self.sampler = parameter_sampler(sampler, problem, "sampler")
        self.calibration = _calibration(problem, self.sampler, settings)
        self._calibration_rng = calibration_rng(0)

    def reset(self, seed: int | np.random.SeedSequence | None = None) -> None:
        """Forget the warm start, the fallback plan and the calibration's last back-off.

        Parameters
        ----------
        seed : int, SeedSequence or None, optional
            Seed of the calibration's draws (a child of it); fresh entropy when ``None``.
        """
        super().reset(seed)
        self._calibration_rng = calibration_rng(seed)
        self.calibration.reset()

    def _solve(
        self, x: np.ndarray, t: float, u_prev: np.ndarray | None
    ) -> tuple[Solution, dict[str, float]]:
        sol, record = self.calibration.solve_nominal(
            self.nmpc,
            x,
            self._calibration_rng,
            w=self.w,
            guess=self._memory.shifted_guess(t),
            u_prev=u_prev,
            **self._signals(t),
        )
        return sol, _calibration_figures(record)


class OracleMPC(NominalMPC):
    name = "oracle"

    def reveal(self, w: Any) -> None:
        """Be told the true parameters of the plant of the next run.

        Parameters
        ----------
        w : array_like, shape (nw,)
            The plant's true parameter vector.

        Raises
        ------
        ValueError
            If ``w`` does not have ``nw`` finite entries.
        """
        self.w = self.problem.check_parameters(w)


class ConstantInputs(_Loop):
    """Reference: the same inputs at every period, whatever the state.

    What a policy without feedback achieves (a fixed dose, a constant valve opening): a
    controller that cannot beat it shows no skill on the study.

    Parameters
    ----------
    problem : Problem
        The optimal control problem (its input bounds and horizon).
    u : array_like, shape (nu,)
        The inputs, inside their bounds.
    name : str, default "constant"
        The controller's label in runs and reports.
    apply_steps : int, default 1
        Inputs :meth:`update` returns, one per period until the next update.

    Raises
    ------
    ValueError
        If ``u`` does not have ``nu`` finite entries inside the input bounds.
    """

    name = "constant"

    def __init__(
        self, problem: Problem, *, u: Any, name: str | None = None, apply_steps: int = 1
    ) -> None:
        self.problem = _check_problem(problem)
        self._init_loop(apply_steps)
        self.u = problem.check_inputs(as_finite_vector("u", u, problem.nu)[None, :], "u")[0]
        if name is not None:
            self.name = _check_name(name)

    def reset(self, seed: int | np.random.SeedSequence | None = None) -> None:
        """Nothing to forget.

        Parameters
        ----------
        seed : int, SeedSequence or None, optional
            Accepted for the :class:`~snmpc.Controller` interface and not used.
        """
        self._forget_loop()

    def plan(self, x: np.ndarray, t: float, *, u_prev: np.ndarray | None = None) -> Plan:
        """Return the constant inputs over the horizon.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            State measured on the plant (not used).
        t : float
            Time of the update (not used).
        u_prev : ndarray, shape (nu,), optional
            Input applied last (not used).

        Returns
        -------
        Plan
            The inputs, always a success, with zero timings.
        """
        zero = dict.fromkeys(("batch", "clustering", "solve", "update", "latency"), 0.0)
        return Plan(
            u=np.repeat(self.u[None, :], self.problem.horizon, axis=0),
            success=True,
            status="constant",
            iterations=0,
            slack=np.zeros(0),
            timings=zero,
        )


_SCENARIO_RAISES = """\
    Raises
    ------
    TypeError
        If ``problem`` is not a :class:`~snmpc.Problem`, ``sampler`` is neither a
        sampler nor a function, the selector lacks a method, ``clusterer`` has no
        ``fit_predict`` method, a keyword is no setting of the controller, or a count
        is not an integer.
    ValueError
        If a count is below one, the number of representatives exceeds the buffer
        size ``n_b``, the sampler draws another number of parameters than the problem
        has, ``eps_j`` or ``eps_g`` is outside (0, 1), ``apply_steps`` exceeds the
        horizon, ``deadline_ms`` on the simulated clock lacks ``iteration_ms``, or
        ``disturbance_sampler`` or ``disturbances_known=True`` is given for a problem
        without disturbances, or the sampler draws another number of them."""

_SCENARIO_OWN = """\
    sampler : Sampler or callable
        Draws the ``N_n`` new uncertainties of each update: what the controller
        believes about ``w`` (a :class:`~snmpc.GaussianSampler`,
        :class:`~snmpc.UniformSampler`, :class:`~snmpc.DataSampler`, any object with
        ``nw`` and ``sample(rng, n)``, or a function ``fn(rng, n)``). Required: no
        distribution suits every model.
    n_jobs : int, default 1
        Processes solving the batch (the results do not depend on it); with
        ``solver="fast"`` the plan's ``report`` counts the solves IPOPT made.
    disturbance_sampler : Sampler or callable, optional
        Tells the controller the distribution of the problem's disturbances (its
        ``disturbance_sampler``, or a belief of one's own): each sample of the batch,
        and so each scenario, then carries a disturbance sequence over the horizon
        (``Problem.disturbance_sequences``) after its parameters, and the clustering's
        centers include it. Without it (and without ``disturbances_known``) the
        controller predicts with their nominal values."""


class ScenarioMPC(_Loop):
    name = "scenario"
    _uses = SCENARIO_SETTINGS

    def __init__(
        self,
        problem: Problem,
        selector: Selector,
        *,
        sampler: Sampler | Any,
        settings: Settings | None = None,
        n_jobs: int = 1,
        name: str | None = None,
        disturbance_sampler: Any = None,
        **shortcuts: Any,
    ) -> None:
        self.problem = _check_problem(problem)
        self.settings = s = resolve(type(self).__name__, self._uses, settings, shortcuts)
        if not isinstance(selector, Selector):
            raise TypeError(
                "selector must have max_scenarios(n_b) and select(data, rng) methods, "
                f"got {selector!r}"
            )
        self.selector = selector
        if name is not None:
            self.name = _check_name(name)
        self.sample_size, low, high = s.sampling.sample_size(s.timing)
        #: ``N_n`` of the next update (with ``n_samples="auto"``, the policy's choice).
        self.n_samples = low if self.sample_size is None else self.sample_size.start
        self.buffer_batches = s.buffer_batches
        check_buffer_size(1, high, self.buffer_batches)
        n_b = high * self.buffer_batches
        n_scenarios = selector.max_scenarios(n_b)
        check_positive_int(f"{type(selector).__name__}.max_scenarios({n_b})", n_scenarios)
        self.sampler = parameter_sampler(sampler, problem, "sampler")
        self.disturbance_sampler = _disturbance_sampler(
            problem, disturbance_sampler, s.disturbances_known
        )
        self._init_loop(s.apply_steps)
        self.mode, self.deadline_ms = s.mode, s.deadline_ms
        self.iteration_ms, self.clock = s.iteration_ms, s.clock
        self.async_refresh = s.async_refresh
        self.solver = s.solver
        common = {"slack": s.slack, "solver": s.solver, "solver_options": s.solver_options}
        self.calibration = (
            _calibration(problem, self.sampler, s, self.disturbance_sampler)
            if s.margin == "calibrated"
            else None
        )
        self.stochastic = StochasticNMPC(
            problem,
            n_scenarios=n_scenarios,
            eps_j=s.eps_j,
            eps_g=s.eps_g,
            # calibrated: the rule sets the cost's variance terms alone (they move the
            # objective, not the optimizer); the calibration sets the constraint margins
            margin="paper" if self.calibration is not None else s.margin,
            rho=s.rho,
            penalty=s.stochastic_penalty,
            **common,
        )
        self.batch = BatchSolver(
            problem,
            n_jobs=n_jobs,
            max_batch=high,
            background=self.mode == "async",
            rho=s.soft.rho_deterministic,
            penalty=s.deterministic_penalty,
            **common,
        )
        # The scenario problem calibrates on the batch's solves of the same model: by the
        # first scenario solve the batch has tried the fast path N_n times.
        self.stochastic.follow_gate(self.batch.gate)
        self.buffer_reading = s.buffer_reading
        self.buffer = FIFOBuffer(self.buffer_batches)
        self._memory = _LastGoodPlan(problem)
        self._rng = np.random.default_rng(0)
        self._calibration_rng = calibration_rng(0)
        self._ahead: _Ahead | None = None

    def _prepare(self) -> None:
        self.stochastic.prepare()
        self.batch.prepare()

    # -- controller interface ------------------------------------------------------------
    def reset(self, seed: int | np.random.SeedSequence | None = None) -> None:
        """Empty the buffer, forget the warm start, and re-seed the controller's generator.

        Parameters
        ----------
        seed : int, SeedSequence or None, optional
            Seed of the generator behind every draw of the controller: the sampler's
            ``N_n`` uncertainties at each update (and the selector's, for a random
            selection); fresh entropy when ``None``.
        """
        self._drop_pending()  # first: its thread may still push into the buffer
        self.buffer.clear()
        if self.sample_size is not None:
            self.sample_size.reset()
            self.n_samples = self.sample_size.n
        self._memory.reset()
        self._rng = np.random.default_rng(seed)
        self._calibration_rng = calibration_rng(seed)
        if self.calibration is not None:
            self.calibration.reset()
        self.batch.forget()
        self.stochastic.forget()
        self._forget_loop()

    def set_initial_guess(self, guess: Any) -> None:
        """Begin the first solves of each run (and any without a plan to shift) from ``guess``.

        The scenario problem starts from it, and the batch's deterministic solves from
        its inputs.

        Parameters
        ----------
        guess : array_like, mapping, callable or None
            An input ``(nu,)``, inputs ``(N, nu)``, a trajectory ``{"u", "x"}`` or a
            function of the state returning one
            (:meth:`~snmpc.nmpc.StochasticNMPC.set_initial_guess`); ``None`` for
            mid-range inputs. Later updates start from the shifted last plan.
        """
        self.stochastic.set_initial_guess(guess)

    def plan(self, x: np.ndarray, t: float, *, u_prev: np.ndarray | None = None) -> Plan:
        """Run one update of Figure 1 at state ``x`` and time ``t``.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            State measured on the plant; every deterministic and the stochastic
            problem start from it.
        t : float
            Time of the update since the start of the run (units of ``problem.tau``);
            tells how far to shift the previous plan for the warm start and the
            fallback, and stamps the batch pushed into the buffer.
        u_prev : ndarray, shape (nu,), optional
            Input applied last on the plant (seen by a move penalty).

        Returns
        -------
        Plan
            The plan; its ``report`` holds ``failed_samples`` (batch solves that failed),
            ``buffer_size``, ``n_scenarios``, ``objective`` (of the stochastic problem)
            and ``max_margin`` (largest constraint tightening).

        Raises
        ------
        TypeError
            If ``x`` is not numeric.
        ValueError
            If ``x`` does not have ``nx`` finite entries.
        """
        t0 = time.perf_counter()
        p = self.problem
        x = p.check_state(x)
        u_prev = p.check_previous_input(u_prev)
        prev = self._memory.shifted_guess(t)
        signals = self._signals(t)  # the batch and the scenario problem share them
        ahead, self._ahead = self._ahead, None
        # the batch and the clustering ran while the plant did
        ready = None if ahead is None else ahead.result()
        prefetched = ready is not None
        if ready is not None:
            self.buffer = ready.buffer
        else:
            W = self._draw(self.n_samples)
            u_guess = self.stochastic.initial_inputs(x) if prev is None else prev.u
            ready = self._gather(
                self.batch.submit(
                    x, W, t=t, u_guess=u_guess, u_prev=u_prev, deadline=self._deadline(),
                    **signals,
                ),
                self.buffer,
            )  # fmt: skip
        self.n_samples = ready.next_n_samples
        t1 = time.perf_counter()
        calibrated = None
        if self.calibration is None:
            sol = self.stochastic.solve(x, ready.scenarios, guess=prev, u_prev=u_prev, **signals)
        else:
            sol, calibrated = self.calibration.solve_scenarios(
                self.stochastic, x, ready.scenarios, self._calibration_rng,
                guess=prev, u_prev=u_prev, **signals,
            )  # fmt: skip
        u = self._memory.settle(t, sol.success, sol.u, sol.guess)
        t2 = time.perf_counter()
        if self.mode == "async":
            refresh = ready.pending if prefetched and self.async_refresh else None
            self._ahead = _Ahead(self, x, t, u, refresh)
        t3 = time.perf_counter()
        stats = ready.stats
        figures: dict[str, float] = {
            "failed_samples": stats.n_failed,
            "buffer_size": float(len(self.buffer)),
            "n_scenarios": float(ready.scenarios.n),
            "objective": sol.objective,
            "max_margin": float(sol.margins.max()) if sol.margins.size else 0.0,
            **self._fast_figures(stats, sol.stats),
        }
        if self.deadline_ms is not None:
            figures["batch_missed"] = stats.n_missed
        if self.sample_size is not None:
            figures["n_samples"] = float(ready.n_samples)
            figures["cluster_stability"] = ready.stability
        if calibrated is not None:
            figures.update(_calibration_figures(calibrated))
        if self.mode == "async":
            figures["batch_wait_ms"] = 1e3 * (t1 - t0) if prefetched else 0.0
            figures["prefetched"] = float(prefetched)
            figures["prediction_error"] = (
                float(np.linalg.norm((ready.x - x) / _state_scale(p))) if prefetched else 0.0
            )
        return Plan(
            u=u,
            success=sol.success,
            status=sol.stats.status,
            iterations=sol.stats.iterations,
            slack=sol.slack,
            timings={
                "batch": ready.batch_time,
                "clustering": ready.clustering_time,
                "solve": sol.stats.solve_time if calibrated is None else calibrated.time,
                "update": t3 - t0,
                "latency": (t2 if self.mode == "async" else t3) - t0,
            },
            report=UpdateReport(**figures),
        )

    def _gather(self, pending: PendingBatch, buffer: FIFOBuffer) -> _Ready:
        """Wait for a batch, push it into ``buffer`` and select the representatives:
        everything of an update that does not depend on its measured state."""
        p = self.problem
        batch, stats = self.batch.collect(pending)
        previous = self.buffer_reading == "previous" and len(buffer) > 0
        if not previous:
            buffer.push(batch)
        t1 = time.perf_counter()
        if len(buffer):
            with _one_thread():
                scenarios = self.selector.select(buffer.data(), self._rng)
        else:  # every sample failed so far: fall back on the nominal parameters
            scenarios = ScenarioSet(
                w=p.w_nominal[None, :],
                weights=np.ones(1),
                var_cost=np.zeros(1),
                var_g=np.zeros((1, p.nc)),
            )
        if previous:
            buffer.push(batch)
        next_n, stability = pending.W.shape[0], math.nan
        if self.sample_size is not None:
            next_n = self.sample_size.update(
                buffer.data() if len(buffer) else None, scenarios, stats
            )
            stability = self.sample_size.stability
        return _Ready(
            x=pending.x,
            pending=pending,
            scenarios=scenarios,
            stats=stats,
            buffer=buffer,
            n_samples=pending.W.shape[0],
            next_n_samples=next_n,
            stability=stability,
            batch_time=t1 - pending.submitted,  # in "async", while the plant ran
            clustering_time=time.perf_counter() - t1,
        )

    def _draw(self, n: int) -> np.ndarray:
        """The ``n`` uncertainties of an update: parameters, each followed by a disturbance
        sequence over the horizon where the controller is told their distribution."""
        W = self.sampler.sample(self._rng, n)
        if self.disturbance_sampler is None:
            return W
        D = self.problem.disturbance_sequences(self._rng, n, self.disturbance_sampler)
        return np.hstack([W, D])

    def _deadline(self) -> Deadline | None:
        if self.deadline_ms is None:
            return None
        return Deadline(self.deadline_ms, self.iteration_ms if self.clock == "simulated" else None)

    def _submit_next(self, x: np.ndarray, t: float, u: np.ndarray) -> PendingBatch | None:
        """Start the next update's batch, at the state predicted ``apply_steps`` periods on
        (``None`` when the prediction is not finite: the next update solves at its
        measurement).

        The draws are the ones the next update would make in ``"sync"`` (the same
        generator, in the same order: the batch's samples here, the selector's in the
        thread, before the next update draws again), and so are the warm start and the
        previous input: only the starting state differs, predicted instead of measured.
        """
        p, m = self.problem, self.apply_steps
        U = np.clip(u, p.u_lb, p.u_ub)
        x_next = self.batch.predict_state(x, U, m, **self._signals(t))
        if not np.all(np.isfinite(x_next)):
            return None
        t_next = t + m * p.tau
        prev = self._memory.shifted_guess(t_next)
        W = self._draw(self.n_samples)
        return self.batch.submit(
            x_next, W, t=t_next, u_prev=U[m - 1],
            u_guess=self.stochastic.initial_inputs(x_next) if prev is None else prev.u,
            deadline=self._deadline(), **self._signals(t_next),
        )  # fmt: skip

    def _drop_pending(self) -> None:
        ahead, self._ahead = self._ahead, None
        if ahead is not None:
            ahead.abandon()

    def _fast_figures(self, batch_stats: BatchStats, stats: SolverStats) -> dict[str, float]:
        """With ``solver="fast"``: how many solves IPOPT made, and why (else nothing)."""
        if self.solver != "fast":
            return {}
        return {
            "batch_fallbacks": batch_stats.n_fallback,
            "batch_sqp_skipped": batch_stats.n_sqp_skipped,
            **_path_figures(stats),
        }

    def _start(self) -> float:
        # Otherwise the first update pays for the workers (process start, imports,
        # solver builds: benchmarks/README.md, "What each lever measured"), which is
        # start-up, not control.
        return self.batch.start()

    def close(self) -> None:
        """Stop the batch worker processes, dropping a batch under way."""
        self._drop_pending()
        self.batch.close()
        super().close()


_CLUSTERER_DOC = """\
    clusterer : object with ``fit_predict``, optional
        Replaces KMeans inside the clustering (``n_init`` and ``random_state`` then
        do not apply)."""


class ClusteredMPC(ScenarioMPC):
    name = "clustered"
    _selector = SupervisedSelector
    _uses = (*SCENARIO_SETTINGS, *names("clustering"))

    def __init__(
        self,
        problem: Problem,
        *,
        sampler: Sampler | Any,
        settings: Settings | None = None,
        clusterer: Any = None,
        n_jobs: int = 1,
        disturbance_sampler: Any = None,
        **shortcuts: Any,
    ) -> None:
        s = resolve(type(self).__name__, self._uses, settings, shortcuts)
        s.check_buffer()
        self.n_clusters = s.n_clusters
        selector = self._selector(
            s.n_clusters,
            clusterer=clusterer,
            random_state=s.random_state,
            standardize=s.standardize,
            n_init=s.n_init,
        )
        super().__init__(
            problem, selector, sampler=sampler, settings=s, n_jobs=n_jobs,
            disturbance_sampler=disturbance_sampler,
        )  # fmt: skip


class UnsupervisedMPC(ClusteredMPC):
    name = "unsupervised"
    _selector = UnsupervisedSelector


class RandomScenarioMPC(ScenarioMPC):
    name = "random"
    _uses = (*SCENARIO_SETTINGS, "n_clusters")

    def __init__(
        self,
        problem: Problem,
        *,
        sampler: Sampler | Any,
        settings: Settings | None = None,
        n_jobs: int = 1,
        disturbance_sampler: Any = None,
        **shortcuts: Any,
    ) -> None:
        s = resolve(type(self).__name__, self._uses, settings, shortcuts)
        s.check_buffer()
        self.n_clusters = s.n_clusters
        super().__init__(
            problem, RandomSelector(s.n_clusters), sampler=sampler, settings=s, n_jobs=n_jobs,
            disturbance_sampler=disturbance_sampler,
        )  # fmt: skip


class FullScenarioMPC(ScenarioMPC):
    name = "full"

    def __init__(
        self,
        problem: Problem,
        *,
        sampler: Sampler | Any,
        settings: Settings | None = None,
        n_jobs: int = 1,
        disturbance_sampler: Any = None,
        **shortcuts: Any,
    ) -> None:
        settings = resolve(type(self).__name__, self._uses, settings, shortcuts)
        super().__init__(
            problem, AllSamplesSelector(), sampler=sampler, settings=settings, n_jobs=n_jobs,
            disturbance_sampler=disturbance_sampler,
        )  # fmt: skip


# -- generated docstrings and signatures ---------------------------------------------------
_P = inspect.Parameter
_SAMPLER = _P("sampler", _P.KEYWORD_ONLY)
_NOMINAL_OWN = _keywords(("w", None), ("tightening", None), ("name", None), ("settings", None))
_NOMINAL_RAISES = """\
    Raises
    ------
    TypeError
        If ``problem`` is not a :class:`Problem`, ``w`` is not numeric, or a keyword is
        no setting of the nominal MPC.
    ValueError
        If a setting is refused, or ``w`` does not have ``nw`` finite entries."""

_document(
    NominalMPC,
    "Deterministic NMPC with the nominal parameters: the paper's baseline.",
    """\
    w : array_like, optional
        The parameter vector the controller believes in; nominal when omitted.
    tightening : array_like, shape (nc,), optional
        A constant back-off of the constraints (see :class:`BackoffMPC`).
    name : str, optional
        The controller's label in runs and reports; ``"nominal"`` by default.""",
    NOMINAL_SETTINGS,
    _NOMINAL_RAISES,
    _NOMINAL_OWN,
)
_document(
    BackoffMPC,
    """Baseline: the nominal MPC with its constraints tightened by a constant back-off.

    What a control engineer tries first: ``c(x, u, w_bar) + delta <= mu`` in every
    prediction, ``delta`` fixed before the run. :meth:`calibrate` chooses it from samples.""",
    """\
    delta : array_like, shape (nc,)
        The back-off of each constraint component, >= 0.
    name : str, optional
        The controller's label in runs and reports; ``"backoff"`` by default.""",
    NOMINAL_SETTINGS,
    _NOMINAL_RAISES.replace("``w`` does not", "``delta`` does not").replace(
        "finite entries.", "finite entries >= 0."
    ),
    [_P("delta", _P.KEYWORD_ONLY), *_keywords(("name", None), ("settings", None))],
)
_document(
    CalibratedBackoffMPC,
    """Baseline: the nominal MPC with a back-off recalibrated at every update.

    At each update, the least back-off ``kappa * s`` of the constraints whose nominal
    plan is certified at ``eps_g`` on the belief (``sampler``): the per-update
    calibration of the scenario controllers with ``margin="calibrated"``, on the nominal
    problem (see :mod:`snmpc.nmpc`); recorded per update as ``calibration_*``.""",
    """\
    sampler : Sampler or callable
        What the controller believes about ``w``: the calibration's rollouts draw it.
    name : str, optional
        The controller's label in runs and reports; ``"backoff_calibrated"`` by default.""",
    CALIBRATED_BACKOFF_SETTINGS,
    _NOMINAL_RAISES,
    [_P("sampler", _P.KEYWORD_ONLY), *_keywords(("name", None), ("settings", None))],
)
_document(
    OracleMPC,
    """Reference: the nominal MPC told each plant's true parameters (clairvoyant).

    The same MPC without the uncertainty: before a run, the study calls :meth:`reveal`
    with the plant's parameters, and the controller plans with them, so that a
    controller's closed-loop cost gap to it is what the uncertainty costs that
    controller. It is not an optimum: a receding-horizon plan can still lose to a policy
    that looks further ahead. A study builds it with the exact (linear) slack penalty of
    its stochastic problem, whatever ``deterministic_penalty``: with a quadratic one the
    oracle would keep a little slack on every active constraint and violate it by a
    hair.""",
    """\
    w : array_like, optional
        The parameters until :meth:`reveal` is called; nominal when omitted.
    tightening : array_like, shape (nc,), optional
        A constant back-off of the constraints.
    name : str, optional
        The controller's label in runs and reports; ``"oracle"`` by default.""",
    NOMINAL_SETTINGS,
    _NOMINAL_RAISES,
    _NOMINAL_OWN,
)
_document(
    ScenarioMPC,
    """Stochastic NMPC over representatives chosen from a buffer of solved samples.

    The update of the paper's Figure 1 with any selection rule: ``N_n`` samples
    drawn and their deterministic problems solved, the batch pushed into a
    buffer of the last ``q`` batches, ``selector.select`` choosing the
    representatives, one scenario NMPC solved over them.""",
    """\
    selector : Selector
        The selection rule: an object with ``max_scenarios(n_b)`` and
        ``select(data, rng)`` (see :func:`~snmpc.clustering.check_selector`).
"""
    + _SCENARIO_OWN
    + """
    name : str, default "scenario"
        The controller's label in runs and reports.""",
    SCENARIO_SETTINGS,
    _SCENARIO_RAISES,
    [
        _P("selector", _P.POSITIONAL_OR_KEYWORD),
        _SAMPLER,
        *_keywords(("n_jobs", 1), ("name", None), ("disturbance_sampler", None)),
        *_keywords(("settings", None)),
    ],
)
for _cls, _summary in (
    (
        ClusteredMPC,
        """Stochastic NMPC by supervised clustering: the paper's controller.

    A :class:`ScenarioMPC` whose selector is
    :class:`~snmpc.clustering.SupervisedSelector`: the buffer is clustered on the
    labels ``(u*, J*, g*)`` and each cluster gives one representative (its
    center in ``w``-space, its weight, the variances of ``J*`` and ``g*``).""",
    ),
    (
        UnsupervisedMPC,
        """Baseline: KMeans on the samples ``w`` themselves instead of on ``(u*, J*, g*)``.

    A :class:`ScenarioMPC` with :class:`~snmpc.clustering.UnsupervisedSelector`.""",
    ),
):
    _document(
        _cls,
        _summary,
        _SCENARIO_OWN + "\n" + _CLUSTERER_DOC,
        _cls._uses,
        _SCENARIO_RAISES,
        [
            _SAMPLER,
            *_keywords(("n_jobs", 1), ("clusterer", None), ("disturbance_sampler", None)),
            *_keywords(("settings", None)),
        ],
    )
_document(
    RandomScenarioMPC,
    """Baseline: ``n_cl`` buffer samples drawn at random, equal weights, no variance terms.

    A :class:`ScenarioMPC` with :class:`~snmpc.clustering.RandomSelector`; the
    draw comes from the generator seeded by :meth:`reset`; ``n_clusters`` samples are
    drawn at each update (every sample while the buffer holds fewer).""",
    _SCENARIO_OWN,
    RandomScenarioMPC._uses,
    _SCENARIO_RAISES,
    [_SAMPLER, *_keywords(("n_jobs", 1), ("disturbance_sampler", None), ("settings", None))],
)
_document(
    FullScenarioMPC,
    """Baseline: every buffer sample is a scenario with weight ``1/n_b`` (no clustering).

    The costly method the paper avoids: the stochastic NLP has ``n_b``
    predictions. A :class:`ScenarioMPC` with
    :class:`~snmpc.clustering.AllSamplesSelector`.""",
    _SCENARIO_OWN,
    SCENARIO_SETTINGS,
    _SCENARIO_RAISES,
    [_SAMPLER, *_keywords(("n_jobs", 1), ("disturbance_sampler", None), ("settings", None))],
)
