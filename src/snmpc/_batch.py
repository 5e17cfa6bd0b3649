"""The batch of deterministic problems (paper Section 3.1): one NMPC solve per sample.

The N_n problems are decoupled, so they run in parallel worker processes. CasADi
solvers cannot be pickled and IPOPT is not thread-safe, so each worker process builds
its own :class:`DeterministicNMPC` once, in the pool initializer, and keeps it for
every later update. Every sample is warm-started from the same shifted plan, rolled
out with that sample's parameters, so a sample's result does not depend on which
worker solved it nor on what that worker solved before: the batch is the same for
any number of workers.
"""

from __future__ import annotations

import io
import multiprocessing
import multiprocessing.context
import multiprocessing.util
import os
import pickle
import signal
import time
import warnings
from collections import Counter
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._buffer import Batch, BatchStats
from ._deterministic import DeterministicNMPC
from ._interrupt import OWNER_WATCH, watch_owner
from ._problem import Problem
from ._transcription import FastGate, Guess, Refusal
from ._validation import check_positive_int

__all__ = ["BatchSolver", "Deadline", "PendingBatch"]

_WORKER: DeterministicNMPC | None = None


def _init_worker(problem: Problem, options: dict[str, Any]) -> None:
    global _WORKER
    # Ctrl-C is the owner's to handle (it stops the loop and the pool); a worker whose
    # owner is killed exits instead of waiting for work that never comes.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    watch_owner()
    _WORKER = DeterministicNMPC(problem, **options)


#: The first code a batch worker runs, before it imports anything of its own (snmpc,
#: CasADi, NumPy: seconds, minutes with many workers on few cores): a thread that ends
#: the worker once its owner is gone, so that a killed owner leaves no worker importing
#: for minutes. Only then are the initializer and its arguments unpickled, and run. The
#: parent's main module (a user's script, or the ``snmpc`` command) is not run in the
#: worker (see ``_SpawnWithoutMain``), unless the arguments hold one of its objects.
_EARLY_START = (
    """
import signal
signal.signal(signal.SIGINT, signal.SIG_IGN)  # the owner's to handle, also while importing
"""
    + OWNER_WATCH
    + """
import pickle
try:
    init, args = pickle.loads(blob)
except AttributeError:  # an object of the parent's main module, a Problem of its own
    if not main:
        raise
    from multiprocessing import spawn
    spawn.prepare(main)  # run that module now, as spawn would have before the watcher
    init, args = pickle.loads(blob)
init(*args)
"""
)

#: The entries of spawn's preparation data that run the parent's main module in a child.
_MAIN_KEYS = ("init_main_from_name", "init_main_from_path")


def _parent_main() -> dict[str, str]:
    """How a spawned child would run this process's main module (empty for ``python -c``)."""
    from multiprocessing import spawn

    data = spawn.get_preparation_data("snmpc-batch")
    return {k: data[k] for k in _MAIN_KEYS if k in data}


if os.name == "posix":
    from multiprocessing import popen_spawn_posix

    class _SpawnWithoutMain(popen_spawn_posix.Popen):
        """CPython's POSIX spawn, without the parent's main module in the child's
        preparation.

        ``multiprocessing.spawn.prepare`` runs the parent's main module in the child
        (``_fixup_main_from_path``) before the child unpickles its process object, so
        before any initializer: a user's script that imports snmpc and builds a model
        takes seconds there, during which a killed owner left the worker alive. The
        batch's workers need nothing of it. ``_launch`` is CPython's (the same from 3.8
        to 3.13) but for the two entries dropped.
        """

        def _launch(self, process_obj: Any) -> None:
            from multiprocessing import resource_tracker, spawn, util
            from multiprocessing.context import reduction, set_spawning_popen

            tracker_fd = resource_tracker.getfd()
            self._fds.append(tracker_fd)
            prep_data = spawn.get_preparation_data(process_obj._name)
            for key in _MAIN_KEYS:
                prep_data.pop(key, None)
            fp = io.BytesIO()
            set_spawning_popen(self)
            try:
                reduction.dump(prep_data, fp)
                reduction.dump(process_obj, fp)
            finally:
                set_spawning_popen(None)
            parent_r = child_w = child_r = parent_w = None
            try:
                parent_r, child_w = os.pipe()
                child_r, parent_w = os.pipe()
                cmd = spawn.get_command_line(tracker_fd=tracker_fd, pipe_handle=child_r)
                self._fds.extend([child_r, child_w])
                self.pid = util.spawnv_passfds(spawn.get_executable(), cmd, self._fds)
                self.sentinel = parent_r
                with open(parent_w, "wb", closefd=False) as f:
                    f.write(fp.getbuffer())
            finally:
                fds_to_close = [fd for fd in (parent_r, parent_w) if fd is not None]
                self.finalizer = util.Finalize(self, util.close_fds, fds_to_close)
                for fd in (child_r, child_w):
                    if fd is not None:
                        os.close(fd)

    class _WorkerProcess(multiprocessing.context.SpawnProcess):
        @staticmethod
        def _Popen(process_obj: Any) -> _SpawnWithoutMain:  # noqa: N802 - multiprocessing's
            return _SpawnWithoutMain(process_obj)

        def __reduce_ex__(self, protocol: Any) -> tuple[Any, ...]:
            # sent as the standard library's process: the child unpickles it before the
            # watcher starts, and this class would import snmpc there
            return object.__new__, (multiprocessing.context.SpawnProcess,), self.__dict__

    class _WorkerContext(multiprocessing.context.SpawnContext):
        Process = _WorkerProcess

    def _worker_context() -> multiprocessing.context.BaseContext:
        return _WorkerContext()

else:  # pragma: no cover - Windows spawns its own way

    def _worker_context() -> multiprocessing.context.BaseContext:
        return multiprocessing.get_context("spawn")


_warned_cores = False


def _check_cores(n_jobs: int) -> None:
    """Warn, once per process, when ``n_jobs`` exceeds the machine's cores."""
    global _warned_cores
    cores = os.cpu_count() or 1
    if n_jobs > cores and not _warned_cores:
        _warned_cores = True
        warnings.warn(
            f"n_jobs={n_jobs} exceeds the {cores} cores of this machine: the extra batch "
            "workers share the cores (each takes memory and start-up time) and solve "
            "no faster",
            RuntimeWarning,
            stacklevel=3,
        )


#: The start methods a child of ``multiprocessing`` knows.
_PLAIN_METHODS = (None, "spawn", "fork", "forkserver")

#: Seconds :meth:`BatchSolver.start` waits for every worker to answer.
_START_TIMEOUT = 120.0


def _worker_ready() -> int:
    """A worker's process id, once its initializer has built its solver."""
    if _WORKER is None:  # pragma: no cover - the initializer always runs first
        raise RuntimeError("batch worker used before its initializer ran")
    time.sleep(0.005)  # long enough that an idle sibling takes the next ping
    return os.getpid()


def _solve_chunk(
    nmpc: DeterministicNMPC | None,
    x: np.ndarray,
    W: np.ndarray,
    U0: np.ndarray | None,
    u_prev: np.ndarray | None = None,
    try_sqp: np.ndarray | None = None,
    stop_at: float | None = None,
    signals: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Solve the rows of ``W`` in order; with ``stop_at`` (``time.time()`` seconds, one
    clock for every process of the machine), none is started after it."""
    nmpc = nmpc if nmpc is not None else _WORKER
    if nmpc is None:  # pragma: no cover - the initializer always runs first
        raise RuntimeError("batch worker used before its initializer ran")
    p = nmpc.problem
    n = W.shape[0]
    out = {
        "u": np.full((n, p.horizon, p.nu), np.nan),
        "cost": np.full(n, np.nan),
        "g": np.full((n, p.nc), np.nan),
        "success": np.zeros(n, dtype=bool),
        "solved": np.zeros(n, dtype=bool),
        "time": np.zeros(n),
        "iterations": np.zeros(n, dtype=int),
        "fallback": np.zeros(n, dtype=bool),
        "refusal": np.full(n, Refusal.NONE.name, dtype=object),
    }
    tr = nmpc.transcription
    # The condensed SQP of solver="fast" starts from the inputs alone: the states of the
    # warm start are rolled out only if the IPOPT fallback needs them.
    lazy = None if U0 is None else Guess(u=U0, x=np.zeros((0, p.horizon + 1, p.nx)))
    for j, w in enumerate(W):
        if stop_at is not None and time.time() >= stop_at:
            break  # the deadline passed: the rest of the chunk is missed
        if U0 is None or tr.fast:
            guess = lazy
        else:
            guess = tr.guess_from_inputs(x, w, U0, signals)
        sol = nmpc.solve(
            x, w, guess=guess, u_prev=u_prev, try_sqp=None if try_sqp is None else try_sqp[j],
            signals=signals,
        )  # fmt: skip
        out["u"][j] = sol.u
        out["cost"][j] = sol.cost
        out["g"][j] = sol.g
        out["success"][j] = sol.success and np.isfinite(sol.cost) and np.all(np.isfinite(sol.g))
        out["time"][j] = sol.stats.solve_time
        out["iterations"][j] = sol.stats.iterations
        out["fallback"][j] = sol.stats.method == "ipopt-fallback"
        out["refusal"][j] = sol.stats.refusal.name
        out["solved"][j] = True
    return out


@dataclass(frozen=True)
class Deadline:
    """The time a batch may take: what is solved by then is used, the rest is missed.

    Parameters
    ----------
    ms : float
        The budget, in milliseconds, from the batch's start.
    iteration_ms : float, optional
        With it, the *simulated* clock: every sample is solved, and a sample counts as
        ready when the solver iterations of the samples before it and its own, at
        ``iteration_ms`` each (the batch's cost per iteration on the machine modelled,
        its workers included), fit in ``ms`` -- deterministic, the same on every
        machine and for any number of workers. Without it, the wall clock: a sample not
        started by the deadline is not solved.
    """

    ms: float
    iteration_ms: float | None = None

    @property
    def simulated(self) -> bool:
        """Whether the simulated clock decides what is ready."""
        return self.iteration_ms is not None

    def ready(self, solved: np.ndarray, iterations: np.ndarray) -> np.ndarray:
        """Which samples count as solved by the deadline.

        Parameters
        ----------
        solved : ndarray of bool, shape (n,)
            The samples whose solve ran, in sample order.
        iterations : ndarray of int, shape (n,)
            Their solver iterations.

        Returns
        -------
        ndarray of bool, shape (n,)
            The samples ready by the deadline.
        """
        if not self.simulated:
            return solved.copy()
        spent = np.cumsum(np.maximum(iterations, 1)) * float(self.iteration_ms)
        return solved & (spent <= self.ms + 1e-12)


@dataclass(eq=False)
class PendingBatch:
    """A batch started by :meth:`BatchSolver.submit`; :meth:`BatchSolver.collect` ends it.

    Attributes
    ----------
    x : ndarray, shape (nx,)
        The state every problem starts from.
    W : ndarray, shape (n, nw)
        The samples.
    t : float
        Time of the update it is for.
    submitted : float
        ``time.perf_counter()`` at its start.
    """

    x: np.ndarray
    W: np.ndarray
    t: float
    submitted: float
    chunks: list[np.ndarray]
    futures: list[Future[dict[str, np.ndarray]]]
    local: dict[str, np.ndarray] | None
    tried: np.ndarray | None
    deadline: Deadline | None
    u_guess: np.ndarray | None = None
    u_prev: np.ndarray | None = None


class BatchSolver:
    """Solves the deterministic problems of a batch of samples at one state.

    Parameters
    ----------
    problem : Problem
        The optimal control problem.
    n_jobs : int, default 1
        Processes solving the batch: the calling one and ``n_jobs - 1`` worker
        processes; ``1`` solves in the calling process only. With ``background``,
        ``n_jobs`` worker processes and none of it in the calling process. No more
        workers start than ``max_batch`` gives a chunk to; more than the machine's
        cores are started, with a warning.
    background : bool, default False
        Solve every batch in worker processes, so that :meth:`submit` returns at once
        and the caller is free until :meth:`collect` (the ``mode="async"`` of the
        scenario controllers).
    rho, penalty, slack, solver, solver_options
        Passed to :class:`DeterministicNMPC` (the paper: ``rho * mu**2``).
    max_batch : int, optional
        The largest batch it will be given (the controller's ``N_n``): a batch of
        ``n`` samples is split into at most ``n`` chunks, one per process, so workers
        beyond that would never get one.

    Notes
    -----
    Use it as a context manager, or call :meth:`close`, to stop the workers.
    """

    def __init__(
        self,
        problem: Problem,
        *,
        n_jobs: int = 1,
        background: bool = False,
        rho: float = 10.0,
        penalty: str = "quadratic",
        slack: str = "vector",
        solver: str = "ipopt",
        solver_options: dict[str, Any] | None = None,
        max_batch: int | None = None,
    ) -> None:
        self.problem = problem
        self.n_jobs = check_positive_int("n_jobs", n_jobs)
        if not isinstance(background, bool | np.bool_):
            raise TypeError(f"background must be a bool, got {background!r}")
        self.background = bool(background)
        self._workers = self.n_jobs if self.background else self.n_jobs - 1
        if max_batch is not None:  # the calling process solves a chunk unless background
            useful = check_positive_int("max_batch", max_batch) - (not self.background)
            self._workers = min(self._workers, useful)
        _check_cores(self.n_jobs)
        self._options = {
            "rho": rho,
            "penalty": penalty,
            "slack": slack,
            "solver": solver,
            "solver_options": solver_options,
        }
        # Built here even with workers: it validates the options before any process
        # starts and gives the rollouts used for warm starts.
        self._local = DeterministicNMPC(problem, **self._options)
        self._pool: ProcessPoolExecutor | None = None
        # Decided here for the whole batch, from the outcomes in sample order: a
        # worker's own gate would see the solves that worker happened to get.
        self.gate = FastGate()

    def _executor(self) -> ProcessPoolExecutor:
        if self._pool is None:
            if multiprocessing.current_process().daemon:
                raise RuntimeError(
                    f"{self._workers} batch worker process(es) cannot start in a daemonic "
                    "process (a Dask worker, by default): use n_jobs=1 in mode='sync' there, "
                    "run the campaign with --jobs, or set distributed.worker.daemon to False"
                )
            if multiprocessing.get_start_method(allow_none=True) not in _PLAIN_METHODS:
                # in a joblib (loky) worker: a spawned child is told to start the way
                # its parent does, and a plain child knows no "loky"
                multiprocessing.set_start_method("spawn", force=True)
            # "spawn": forking a process that already runs threads (dask, joblib, BLAS)
            # can deadlock; the one-off start cost is paid once per controller.
            init = pickle.dumps((_init_worker, (self.problem, self._options)))
            early = {"blob": init, "owner": os.getpid(), "main": _parent_main()}
            self._pool = ProcessPoolExecutor(
                max_workers=self._workers,
                mp_context=_worker_context(),
                initializer=exec,
                initargs=(_EARLY_START, early),
            )
            # A process that multiprocessing (or joblib) started joins its children at
            # exit before Python shuts executors down: without this a campaign worker
            # whose cached controller still has its workers waits for them forever.
            self._finalizer = multiprocessing.util.Finalize(
                None, self._pool.shutdown, kwargs={"cancel_futures": True}, exitpriority=100
            )
        return self._pool

    def solve(
        self,
        x: np.ndarray,
        W: np.ndarray,
        *,
        t: float = 0.0,
        u_guess: np.ndarray | None = None,
        u_prev: np.ndarray | None = None,
        deadline: Deadline | None = None,
        signals: np.ndarray | None = None,
    ) -> tuple[Batch, BatchStats]:
        """Solve one deterministic problem per row of ``W`` at state ``x``.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            State of the update.
        W : ndarray, shape (n, nw)
            Parameter samples.
        t : float
            Time of the update, stored in the batch.
        u_guess : ndarray, shape (N, nu), optional
            Input sequence every sample is warm-started from.
        u_prev : ndarray, shape (nu,), optional
            Input applied last on the plant, seen by a stage cost with a move penalty.
        deadline : Deadline, optional
            Use what is solved by then (see :class:`Deadline`).
        signals : ndarray, shape (N+1, n_signals), optional
            The known signals over the horizon (where the problem has them).

        Returns
        -------
        batch : Batch
            The samples whose solve succeeded (by the deadline), with their ``u*``,
            ``J*`` and ``g*``.
        stats : BatchStats
            Failed and missed samples, solve time and iterations, the solves IPOPT
            made with ``solver="fast"`` (0 with another solver), the wait in
            :meth:`collect` and the refusals by :class:`Refusal` name.
        """
        return self.collect(
            self.submit(
                x, W, t=t, u_guess=u_guess, u_prev=u_prev, deadline=deadline, signals=signals
            )
        )

    def submit(
        self,
        x: np.ndarray,
        W: np.ndarray,
        *,
        t: float = 0.0,
        u_guess: np.ndarray | None = None,
        u_prev: np.ndarray | None = None,
        deadline: Deadline | None = None,
        signals: np.ndarray | None = None,
    ) -> PendingBatch:
        """Start a batch; :meth:`collect` gives its result.

        With ``background`` every problem goes to the workers and this returns at
        once; otherwise the calling process solves its share here.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            State every problem starts from.
        W : ndarray, shape (n, nw)
            Parameter samples.
        t : float
            Time of the update the batch is for.
        u_guess : ndarray, shape (N, nu), optional
            Input sequence every sample is warm-started from.
        u_prev : ndarray, shape (nu,), optional
            Input applied last on the plant.
        deadline : Deadline, optional
            The batch's budget from now.
        signals : ndarray, shape (N+1, n_signals), optional
            The known signals over the horizon (where the problem has them).

        Returns
        -------
        PendingBatch
            The batch under way.
        """
        p = self.problem
        x = p.check_state(x)
        u_prev = p.check_previous_input(u_prev)
        W = np.asarray(W, dtype=float)
        # parameters, each followed by its disturbances over the horizon where it has them
        width = (p.nw + p.n_disturbances * p.horizon) if W.ndim == 2 and p.n_disturbances else p.nw
        if W.ndim != 2 or W.shape[1] not in (p.nw, width) or W.shape[0] < 1:
            raise ValueError(f"W must have shape (n >= 1, {p.nw}), got {W.shape}")
        if deadline is not None and not isinstance(deadline, Deadline):
            raise TypeError(f"deadline must be a Deadline, got {deadline!r}")
        if p.n_signals:  # checked here, once, rather than in every worker
            self._local.transcription.form.scenarios(W[:1], signals)
            signals = np.asarray(signals, dtype=float)
        else:
            signals = None
        submitted = time.perf_counter()
        wall = deadline is not None and not deadline.simulated
        stop_at = time.time() + deadline.ms / 1e3 if wall else None  # type: ignore[union-attr]
        fast = self._local.transcription.fast
        tried = self.gate.attempts(W.shape[0]) if fast else None
        mask = (lambda idx: None) if tried is None else (lambda idx: tried[idx])
        n = W.shape[0]
        pending = PendingBatch(
            x, W, float(t), submitted, [], [], None, tried, deadline, u_guess, u_prev
        )
        if self._workers == 0 or (n == 1 and not self.background):
            pending.chunks = [np.arange(n)]
            pending.local = _solve_chunk(
                self._local, x, W, u_guess, u_prev, mask(np.arange(n)), stop_at, signals
            )
            return pending
        # Without background workers the calling process solves the first chunk itself
        # while the workers solve the others: it would only wait otherwise, and one chunk
        # fewer crosses a pipe.
        chunks = np.array_split(np.arange(n), min(self._workers + (not self.background), n))
        remote = chunks if self.background else chunks[1:]
        pending.chunks = chunks
        pending.futures = [
            self._executor().submit(
                _solve_chunk, None, x, W[idx], u_guess, u_prev, mask(idx), stop_at, signals
            )
            for idx in remote
        ]
        if not self.background:
            pending.local = _solve_chunk(
                self._local, x, W[chunks[0]], u_guess, u_prev, mask(chunks[0]), stop_at,
                signals,
            )  # fmt: skip
        return pending

    def collect(self, pending: PendingBatch) -> tuple[Batch, BatchStats]:
        """Wait for a batch started by :meth:`submit` and return it.

        Parameters
        ----------
        pending : PendingBatch
            What :meth:`submit` returned.

        Returns
        -------
        batch : Batch
            As :meth:`solve` returns it.
        stats : dict
            As :meth:`solve` returns them.
        """
        t0 = time.perf_counter()
        parts = [] if pending.local is None else [pending.local]
        try:
            parts += [f.result() for f in pending.futures]
        except BrokenProcessPool:  # a worker died: the next batch starts a new pool
            self._discard_pool()
            raise
        finally:
            pending.futures = []
        wait = time.perf_counter() - t0
        res = {k: np.concatenate([part[k] for part in parts]) for k in parts[0]}
        solved = res["solved"]
        skipped = res["refusal"] == Refusal.SKIPPED.name
        if pending.tried is not None:  # the gate counts what was tried, whenever it ended
            self.gate.record(pending.tried[solved], (res["refusal"] == Refusal.NONE.name)[solved])
        ready = (
            solved
            if pending.deadline is None
            else pending.deadline.ready(solved, res["iterations"])
        )
        ok = res["success"] & ready
        W = pending.W
        batch = Batch(
            t=pending.t,
            x=pending.x,
            w=W[ok],
            u=res["u"][ok],
            cost=res["cost"][ok],
            g=res["g"][ok],
            n_failed=int(np.sum(ready & ~res["success"])),
        )
        stats = BatchStats(
            n_failed=float(np.sum(ready & ~res["success"])),
            n_missed=float(np.sum(~ready)),
            solve_time_sum=float(np.sum(res["time"])),
            iterations_mean=float(np.mean(res["iterations"][solved])) if solved.any() else 0.0,
            n_fallback=float(np.sum(res["fallback"] & ~skipped & ready)),
            n_sqp_skipped=float(np.sum(skipped & ready)),
            wait_time=wait,
            refusals=dict(Counter(res["refusal"][solved].tolist())),
        )
        return batch, stats

    def discard(self, pending: PendingBatch | None) -> None:
        """Drop a batch under way (its workers' chunks are cancelled or left to end).

        Parameters
        ----------
        pending : PendingBatch or None
            What :meth:`submit` returned; nothing happens for ``None``.
        """
        if pending is None:
            return
        for f in pending.futures:
            f.cancel()
        pending.futures = []

    def predict_state(
        self, x: np.ndarray, U: np.ndarray, steps: int, signals: np.ndarray | None = None
    ) -> np.ndarray:
        """The state the nominal model predicts after the first ``steps`` rows of ``U``.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            Initial state.
        U : ndarray, shape (N, nu)
            Input sequence over the horizon.
        steps : int
            Sampling periods to predict, at most ``N``.
        signals : ndarray, shape (N+1, n_signals), optional
            The known signals over the horizon (where the problem has them).

        Returns
        -------
        ndarray, shape (nx,)
            The predicted state, with the controller's own predictor.
        """
        p = self.problem
        guess = self._local.transcription.guess_from_inputs(x, p.w_nominal, U, signals)
        return np.asarray(guess.x[0, steps], dtype=float)

    def start(self) -> float:
        """Start the worker processes and wait until each has built its solver.

        Returns
        -------
        float
            Wall seconds it took; 0 without workers or when they are running already.
        """
        if self._workers == 0 or self._pool is not None:
            return 0.0
        t0 = time.perf_counter()
        try:
            pool, seen = self._executor(), set()
            # Each worker answers once its initializer has built the solver; a worker
            # that is ready early may answer several pings, so ask until all have.
            while len(seen) < self._workers:
                left = _START_TIMEOUT - (time.perf_counter() - t0)
                if left <= 0:
                    raise RuntimeError(
                        f"{self._workers - len(seen)} of the {self._workers} batch "
                        f"workers did not start within {_START_TIMEOUT:g} s"
                    )
                pings = [pool.submit(_worker_ready) for _ in range(self._workers)]
                seen.update(f.result(timeout=left) for f in pings)
        except BaseException:  # a broken or interrupted start: the next call starts afresh
            self._discard_pool()
            raise
        return time.perf_counter() - t0

    def _discard_pool(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
            self._finalizer.cancel()

    def prepare(self) -> None:
        """Build now what the caller's own solver put off until first needed.

        The workers' solvers build theirs at their first need.
        """
        self._local.prepare()

    def forget(self) -> None:
        """Make the next batch independent of the batches before it, in this process.

        With the default QP solver of the deterministic problems (DAQP) nothing is
        remembered between solves, so the results never depend on ``n_jobs``; a QP
        solver that hot-starts across calls (qpOASES, chosen through
        ``solver_options``) makes them depend, in the last digits, on which process
        solved what before (see :meth:`snmpc.nmpc.DeterministicNMPC.forget`).
        """
        self._local.forget()
        self.gate.reset()

    def close(self) -> None:
        """Stop the worker processes (they restart on the next parallel solve)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
            self._finalizer.cancel()

    def __enter__(self) -> BatchSolver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort at interpreter exit
        try:
            self.close()
        except Exception:
            pass
