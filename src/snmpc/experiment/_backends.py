"""Where a campaign's tasks run: joblib (loky processes), an existing Dask scheduler or a
local Dask cluster started and closed here.

Apart from the tasks and the folder because each backend has its own way to fail (a
loky worker that dies, a Dask future that is cancelled, a scheduler that is gone) and
its own way to stop on Ctrl-C; all of them hand every task's small result to one
callback, in the order the tasks end.
"""

from __future__ import annotations

import contextlib
import errno
import importlib.util
import inspect
import logging
import os
import signal
import sys
import threading
import time
import uuid
import warnings
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from .._interrupt import OWNER_WATCH, shielded
from ._storage import read_record, record_path
from ._task import Task, error_text, lost, quiet_closed_loop, run_task, task_result

OnResult = Callable[[dict[str, Any]], None]


#: Tasks handed to a backend at a time: a campaign of a million runs never holds a
#: million tasks (nor a million futures) in memory.
CHUNK = 5000


def _chunks(tasks: Iterable[Task]) -> Iterator[list[Task]]:
    chunk: list[Task] = []
    for t in tasks:
        chunk.append(t)
        if len(chunk) == CHUNK:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


def run_joblib(tasks: Iterable[Task], jobs: int, on_result: OnResult) -> None:
    """Run the tasks in ``jobs`` loky processes (in this process for ``jobs=1``).

    A task never raises; only a worker process that dies (a crash in native code) breaks
    a round. Then the tasks whose record was written are done, and the others run again:
    in parallel, once more even when the round finished none (a worker killed once, for
    memory, say). A second round without progress means that a task kills its worker: it
    is one of those in flight, the first ``2 * jobs`` not done (joblib's pre-dispatch),
    which then run one at a time; the one that kills its worker is stored as failed,
    and the rest goes on in parallel.
    """
    for chunk in _chunks(tasks):
        _run_joblib_chunk(chunk, jobs, on_result)


def _run_joblib_chunk(tasks: list[Task], jobs: int, on_result: OnResult) -> None:
    from joblib import Parallel, delayed

    remaining = {t.key: t for t in tasks}
    suspects = 0  # tasks still to run alone
    stalled = False  # the last round crashed without finishing a task
    while remaining:
        batch = list(remaining.values())[:1] if suspects else list(remaining.values())
        before = len(remaining)
        try:
            with warnings.catch_warnings():
                # an interrupt closes the generator with tasks in flight: joblib's warning
                # that it cancelled them would add lines to the campaign's one-line message
                warnings.filterwarnings("ignore", message=r".*tasks which were still being")
                results = Parallel(n_jobs=jobs, return_as="generator_unordered", **_watched())(
                    delayed(run_task)(t) for t in batch
                )
                for res in results:
                    remaining.pop((res["controller"], res["index"]))
                    on_result(res)
            suspects = max(0, suspects - 1)
        except Exception as exc:  # a worker process died; the pool is gone
            for key, task in list(remaining.items()):
                # its record was written before the crash reached us: the run is done
                record = read_record(record_path(task.out_dir, *key))
                if record is not None:
                    remaining.pop(key)
                    failed = int(record.get("metrics", {}).get("failed_solves", 0))
                    on_result(task_result(task, None, failed))
            if suspects:
                if batch[0].key in remaining:  # alone, it killed its worker
                    remaining.pop(batch[0].key)
                    on_result(lost(batch[0], exc))
                suspects -= 1
            elif len(remaining) == before and stalled:
                # twice with no progress: a task kills its worker, not chance (a process
                # killed for memory once): it is one of those that were in flight
                suspects = min(len(remaining), 2 * _workers(jobs))
            stalled = len(remaining) == before and not suspects
            continue
        stalled = False


def _watched() -> dict[str, Any]:
    """Parallel's initializer that has each loky worker watch this process from its start.

    A task starts the watch too (:func:`run_task`), but only once it is unpickled, which
    imports snmpc (seconds); a worker given no task would outlive a killed campaign by
    loky's idle timeout (minutes). Older joblib takes no initializer: the task's watch.
    """
    from joblib import Parallel

    takes = any(p.kind is p.VAR_KEYWORD for p in inspect.signature(Parallel).parameters.values())
    return {"initializer": exec, "initargs": (OWNER_WATCH, {"owner": os.getpid()})} if takes else {}


def _workers(jobs: int) -> int:
    from joblib import effective_n_jobs

    return max(1, int(effective_n_jobs(jobs)))


def has_dask() -> bool:
    """Whether dask.distributed, an optional dependency, can be imported."""
    return importlib.util.find_spec("distributed") is not None


#: How long a campaign waits for a Dask scheduler before it gives up, in seconds.
SCHEDULER_TIMEOUT = 10


def connect(address: str) -> Any:
    """A client of the Dask scheduler at ``address``, connected before anything is written."""
    from dask.distributed import Client

    try:
        return Client(address, timeout=SCHEDULER_TIMEOUT)
    except (OSError, TimeoutError, MemoryError, ValueError, TypeError, RuntimeError) as exc:
        if isinstance(exc, MemoryError):  # its first bytes read as an absurd message size
            why = "it answered, but not in Dask's protocol"
        else:
            why = " ".join(str(exc).split())[:120] or type(exc).__name__
        raise ValueError(
            f"cannot reach a Dask scheduler at {address} within {SCHEDULER_TIMEOUT} s: {why}"
        ) from None


class ClusterLost(ConnectionError):
    """The Dask scheduler, or the cluster, went away (or did not start): the runs in flight
    are not stored."""


def run_dask(tasks: Iterable[Task], client: Any, on_result: OnResult) -> None:
    """Run the tasks on a Dask cluster.

    A task never raises (:func:`run_task` stores a run's failure), so a future that does
    tells of the cluster, not of the run. A worker that dies is replaced and its task
    given to another (Dask's own retries); only ``KilledWorker``, a task that took down
    every worker it was given to, is the run's doing and stored as its failure. Any
    other (the scheduler lost, the futures cancelled with it) ends the campaign with
    :class:`ClusterLost` and stores nothing for the runs in flight: an infrastructure
    fault is no result of the study, and a resume on a new cluster computes them.
    """
    from dask.distributed import KilledWorker, as_completed

    token = uuid.uuid4().hex[:8]
    for chunk in _chunks(tasks):
        keys = [f"snmpc-run-{t.controller}-{t.index}-{token}" for t in chunk]
        by_key = dict(zip(keys, chunk, strict=True))
        futures = client.map(run_task, chunk, key=keys, pure=False)
        try:
            with quiet_dask():
                for fut in as_completed(futures):
                    task = by_key[fut.key]
                    try:
                        res = fut.result()
                    except KilledWorker as exc:
                        res = lost(task, exc)
                    except Exception as exc:
                        why = error_text(exc)
                        why = why if len(why) <= 120 else why[:117] + "..."
                        raise ClusterLost(
                            errno.ENOTCONN,
                            f"lost the Dask cluster ({why}); the runs in "
                            "flight are not stored: resume the campaign (--resume) on a "
                            "working cluster",
                        ) from None
                    fut.release()
                    on_result(res)
        except ClusterLost:
            raise  # nothing to cancel on a scheduler that is gone
        except BaseException:
            client.cancel(futures)  # an interrupt: nothing left running on the cluster
            raise


@contextlib.contextmanager
def _children_without_sigint() -> Iterator[None]:
    """Start processes that never receive Ctrl-C, and keep this process's own.

    SIGINT is blocked in this thread meanwhile: the threads started in the block (the
    cluster's event loop, which starts the workers) and the processes they start keep
    that mask, so a terminal's Ctrl-C, sent to every process of its group, reaches none
    of the workers (which would each print a traceback). Ignored instead (a disposition
    children keep too), a Ctrl-C pressed meanwhile would be lost; blocked, it waits, and
    the shield raises it once the block is done.
    """
    from multiprocessing import resource_tracker

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    # Started here first: the thread that starts multiprocessing's resource tracker
    # unblocks SIGINT when done, and the workers would inherit that thread's mask.
    resource_tracker.ensure_running()
    with shielded():
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            yield
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # delivered here


@contextlib.contextmanager
def quiet_dask() -> Iterator[None]:
    """Dask's own log records held back: what the campaign says of a lost scheduler or an
    interrupt is its one line, not the tracebacks of the reconnections Dask tries."""
    # Dask gives some of its loggers (distributed.client, ...) levels of their own
    names = [n for n in logging.root.manager.loggerDict if n.split(".")[0] == "distributed"]
    loggers = [logging.getLogger(n) for n in {"distributed", *names}]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def close_client(client: Any) -> None:
    """Close a client of a remote scheduler, quietly: the scheduler may be gone."""
    with quiet_dask(), contextlib.suppress(Exception):
        client.close()


def run_dask_local(tasks: Iterable[Task], n_workers: int, on_result: OnResult) -> None:
    import dask
    from dask.distributed import Client, LocalCluster

    sys.unraisablehook = quiet_closed_loop  # a client may be collected after this call

    # The workers leave Ctrl-C to this process, which closes them. Not daemonic, so
    # that a controller may start batch workers of its own (mode="async"); a task's
    # worker exits when this process is gone (watch_owner).
    cluster = client = None
    try:
        with dask.config.set({"distributed.worker.daemon": False}):
            with _children_without_sigint():  # the scheduler alone: a fraction of a second
                cluster = LocalCluster(
                    n_workers=0,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    # its HTTP server (health, metrics) on any free port: a busy 8787,
                    # another cluster's, would add a warning to the campaign's output
                    scheduler_kwargs={"dashboard_address": ":0"},
                    silence_logs=logging.CRITICAL,  # an interrupt cancels tasks and locks
                )
            _start_workers(cluster, n_workers)
        client = Client(cluster)
        run_dask(tasks, client, on_result)
    finally:
        # an interrupted cluster complains, in tracebacks, of the workers it loses
        with quiet_dask():
            _close_quietly(client, cluster)


def _start_workers(cluster: Any, n_workers: int) -> None:
    """Start the local cluster's workers and wait for them here, where Ctrl-C stops at once.

    ``LocalCluster(n_workers=n)`` waits inside Dask's event loop for as long as the
    workers take to start (seconds: each imports the campaign's modules); a Ctrl-C
    meanwhile could only wait for the end, or land in Dask's code. Closing the cluster
    also waits for every start to end: the worker processes still starting are ended
    first.
    """
    import multiprocessing

    from distributed.core import Status

    before = {p.pid for p in multiprocessing.active_children()}
    cluster.scale(n_workers)
    try:
        while True:
            nannies = list(cluster.workers.values())
            if any(w.status in (Status.failed, Status.closed) for w in nannies):
                raise ClusterLost(
                    errno.ECHILD, f"one of the {n_workers} local Dask workers failed to start"
                )
            if len(nannies) == n_workers and all(w.status == Status.running for w in nannies):
                return
            time.sleep(0.05)
    except BaseException:
        for p in multiprocessing.active_children():
            if p.pid not in before and p.name.startswith(_DASK_WORKER):
                p.terminate()
        raise


#: How Dask's nanny names the worker processes it starts.
_DASK_WORKER = "Dask Worker process"


def _close_quietly(client: Any, cluster: Any) -> None:
    """Close the client, then the cluster, leaving nothing to close later.

    A client whose close an interrupt cut short stays "closing"; collected after the
    cluster has closed the event loop, it would close again and print "RuntimeError:
    IOLoop is closed" before the campaign's own message. It is marked closed instead.
    """
    try:
        if client is not None:
            with contextlib.suppress(Exception):  # the interrupt's own message is the one
                client.close()
    finally:
        try:
            if cluster is not None:
                cluster.close()
        finally:
            if client is not None and client.status != "closed":
                client.status = "closed"
