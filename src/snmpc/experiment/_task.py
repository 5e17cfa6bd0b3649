"""One task of a campaign: a closed loop run in a worker, stored there, and its
controller cache.

Kept apart from the backends and the orchestration because it is what travels to a
worker: the task (its experiment pickled with cloudpickle, so that the functions of a
study file go by value), the run, its figures and its files, written atomically *in the
worker* the moment the run ends, so that a killed campaign loses at most the runs in
flight; only small figures travel back to the parent.

A worker builds each controller once, on its first run of an experiment, and resets it
before every run (:func:`snmpc.simulate` calls ``reset(seed)``): building the CasADi
problems of a clustered controller takes a sizeable part of a short run. A reset
controller gives the same run, bit for bit, as a new one (tested), so this changes the
speed only.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import threading
import traceback
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from .._controller import Controller, close_controller, derived_settings
from .._interrupt import check as check_interrupt
from .._interrupt import interruptible, shielded, watch_owner
from .._simulate import VIOLATION_TOL
from ._experiment import Experiment, experiment_json
from ._storage import (
    LOCK_FILE,
    atomic_write,
    error_path,
    file_sha256,
    record_path,
    run_path,
    seal,
    snmpc_version,
    write_run,
)

_log = logging.getLogger("snmpc")


@dataclass(frozen=True)
class Task:
    experiment: Experiment
    controller: str
    index: int
    seed: int
    out_dir: str
    owner: int | None = None  # the campaign's process, when the workers are on this host
    lease: str = ""  # the campaign's lock on the folder, as written there

    @property
    def key(self) -> tuple[str, int]:
        return (self.controller, self.index)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        # Whatever pickler sends the task (loky's, Dask's, which tries the standard one
        # first), the experiment goes with cloudpickle: the functions of a study file,
        # which worker processes cannot import, then travel by value.
        return (_task, (_pickled(self.experiment), self.controller, self.index, self.seed,
                        self.out_dir, self.owner, self.lease))  # fmt: skip


_PICKLED: dict[str, bytes] = {}


def _pickled(experiment: Experiment) -> bytes:
    """The experiment as cloudpickle bytes, made once per experiment."""
    import cloudpickle

    token = experiment.token
    if token not in _PICKLED:
        _PICKLED.clear()  # one campaign at a time: keep only the current experiment
        _PICKLED[token] = cloudpickle.dumps(experiment)
    return _PICKLED[token]


def check_picklable(experiment: Experiment, backend: str) -> None:
    """Raise ``ValueError`` naming what of ``experiment`` cannot travel to ``backend``'s
    workers, before any work starts.

    Every backend but ``jobs=1`` sends the experiment with cloudpickle (see
    :meth:`Task.__reduce__`): pickled here once, a failure is one line that names its
    part, where each task sent would otherwise fail on its own (a "worker lost" apiece,
    or Dask's whole task graph in the message).
    """
    try:
        _pickled(experiment)
    except Exception as exc:
        raise ValueError(
            f"{_unpicklable_part(experiment)} cannot be pickled for {backend}'s workers "
            f"({error_text(exc)[:200]}); give it as a function of a study file or a "
            "module, or run with jobs=1"
        ) from None


def _unpicklable_part(experiment: Experiment) -> str:
    """The first metric, controller or setting of ``experiment`` that cloudpickle refuses."""
    import cloudpickle

    parts = [(f"metric {m.name!r}", m) for m in experiment.metrics]
    parts += [(f"controller {k!r}", f) for k, f in experiment.controllers.items()]
    parts += [(f"setting {k!r}", v) for k, v in vars(experiment).items()]
    for what, value in parts:
        try:
            cloudpickle.dumps(value)
        except Exception:
            return what
    return "the experiment"


_UNPICKLED: dict[bytes, Experiment] = {}


def _task(
    blob: bytes,
    controller: str,
    index: int,
    seed: int,
    out_dir: str,
    owner: int | None,
    lease: str = "",
) -> Task:
    """Rebuild a task; a worker unpickles each experiment once, so its controllers stay
    cached across the tasks it runs."""
    import pickle

    experiment = _UNPICKLED.get(blob)
    if experiment is None:
        _UNPICKLED.clear()
        experiment = _UNPICKLED[blob] = pickle.loads(blob)
    return Task(experiment, controller, index, seed, out_dir, owner, lease)


def folder_lease(out_dir: str | os.PathLike[str]) -> str:
    """The folder's lock as it reads now ('' when there is none, or it cannot be read)."""
    try:
        return (Path(out_dir) / LOCK_FILE).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return ""


class CampaignGone(RuntimeError):
    """The campaign that handed out a task no longer holds its folder."""


def error_text(exc: BaseException) -> str:
    msg = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__


def record_failure(
    out_dir: str, controller: str, index: int, error: str, tb: str, lease: str = ""
) -> None:
    """Store the error record of a run and drop any stale run file of it.

    When the folder refuses the record too (a full disk), the run is left without one:
    it counts as failed in the campaign's tally and runs again on ``--resume``. With a
    ``lease`` that the folder's lock no longer reads (see :func:`store_run`), nothing is
    touched.
    """
    if lease and folder_lease(out_dir) != lease:
        return
    record = {"controller": controller, "run": index, "error": error, "traceback": tb}
    try:
        record_path(out_dir, controller, index).unlink(missing_ok=True)
        run_path(out_dir, controller, index).unlink(missing_ok=True)
        atomic_write(error_path(out_dir, controller, index), json.dumps(record, indent=2))
    except OSError as exc:
        _log.warning("cannot store the failure of %s run %d: %s", controller, index, exc)


def task_result(task: Task, error: str | None, failed_solves: int = 0) -> dict[str, Any]:
    return {
        "controller": task.controller,
        "index": task.index,
        "error": error,
        "failed_solves": int(failed_solves),
    }


# Per thread, since a Dask worker may run several tasks at once in threads and a
# controller is not reentrant. A campaign's tasks cycle through its controllers, so
# a cache smaller than their number rebuilds one at every task, each build a sizeable
# part of a run (benchmarks/README.md, the study's steps under "Results").
_BUILT = threading.local()
_BUILT_MAX = 16


def _thread_cache() -> OrderedDict[tuple[str, str], Controller]:
    if not hasattr(_BUILT, "cache"):
        _BUILT.cache = OrderedDict()
    return _BUILT.cache


def _built_controller(experiment: Experiment, name: str) -> Controller:
    """This thread's controller ``name`` of ``experiment``, built on first use.

    The few most recently used are kept (a campaign has one entry per controller).
    """
    cache = _thread_cache()
    key = (experiment.token, name)
    ctrl = cache.pop(key, None)
    if ctrl is None:
        ctrl = experiment.controller(name)
        while len(cache) >= _BUILT_MAX:
            close_controller(cache.popitem(last=False)[1])
    cache[key] = ctrl
    return ctrl


def _forget_controller(experiment: Experiment, name: str) -> None:
    """Drop a controller whose run raised: the next run builds a new one."""
    ctrl = _thread_cache().pop((experiment.token, name), None)
    if ctrl is not None:
        close_controller(ctrl)


def finite_or_none(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def store_run(
    out_dir: str | os.PathLike[str],
    experiment: Experiment,
    controller: str,
    index: int,
    run: xr.Dataset,
    *,
    lease: str = "",
    derived: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write a run's file, then its record (figures and checksum); return the figures.

    The record also keeps the plant's true parameters (the run's ``w_true``) and
    ``derived``, what the run's controller derived from its problem (its ``derived()``
    as lists of floats, e.g. the back-off's ``delta``): the
    summaries put both in every row of ``runs.csv`` from the records alone, whether the
    study can be loaded again or was built in Python.

    With a ``lease`` (the campaign's lock, as it read when the campaign took the
    folder), nothing is written unless the folder's lock still reads so: a task that was
    running when its campaign stopped (Dask cannot cancel a running task) must not
    write into a folder that may be another campaign's by now.
    """
    metrics = experiment.metrics_of(run)
    if lease and folder_lease(out_dir) != lease:
        raise CampaignGone(f"{out_dir} is no longer held by the campaign that ran this")
    run.attrs["controller"] = controller
    run.attrs["experiment_json"] = experiment_json(experiment)
    run.attrs["snmpc_version"] = snmpc_version()
    path = write_run(run_path(out_dir, controller, index), run)
    record = seal(
        {
            "controller": controller,
            "run": index,
            "study_seed": int(run.attrs.get("study_seed", -1)),
            "file": path.name,
            "size": path.stat().st_size,
            "sha256": file_sha256(path),
            "metrics": {k: finite_or_none(v) for k, v in metrics.items()},
            "timing_sums": timing_sums(run),
            "violating_steps": violating_steps(run),
            "w_true": (
                np.asarray(run["w_true"].values, dtype=float).tolist() if "w_true" in run else None
            ),
            "derived": dict(derived or {}),
        }
    )
    if lease and folder_lease(out_dir) != lease:  # again: the run file took a while to write
        run_path(out_dir, controller, index).unlink(missing_ok=True)
        raise CampaignGone(f"{out_dir} is no longer held by the campaign that ran this")
    atomic_write(record_path(out_dir, controller, index), json.dumps(record, indent=1))
    error_path(out_dir, controller, index).unlink(missing_ok=True)
    return metrics


def timing_sums(run: xr.Dataset) -> dict[str, float]:
    """Per timing part: the sum and the sum of squares over the run's updates, in ms.

    The summaries of a campaign give means and standard deviations over *all* updates of
    all runs; these sums let them do so without reading the run files again.
    """
    out: dict[str, float] = {"n": float(run.sizes["update"])}
    for part in ("solve", "update", "batch", "clustering"):
        ms = np.asarray(run[f"{part}_time"].values, dtype=float) * 1e3
        out[f"{part}_sum"] = float(np.sum(ms))
        out[f"{part}_sumsq"] = float(np.sum(ms * ms))
    return out


def violating_steps(run: xr.Dataset) -> list[int]:
    """The sampling periods of a run that end with some constraint violated.

    The per-step violation frequency over the plants (the chance constraint's own
    measure) needs them; a run violates on few steps, so the list stays short.
    """
    c = np.asarray(run["c"].values, dtype=float)
    tol = float(run.attrs.get("violation_tol", VIOLATION_TOL))
    return np.flatnonzero(np.any(c > tol, axis=1)).tolist() if c.size else []


class RunStopped(RuntimeError):
    """A run that ended before its duration: the plant's integration failed."""


def quiet_closed_loop(unraisable: Any) -> None:
    """``sys.unraisablehook`` that drops a Dask client's "IOLoop is closed" at collection.

    Interrupted, a Dask worker process collects a client whose event loop is already
    closed, and its ``__del__`` prints that error as a traceback beside the campaign's
    one-line message. Every other unraisable exception goes to the hook before.
    """
    exc = unraisable.exc_value
    owner = getattr(unraisable.object, "__qualname__", "")
    if isinstance(exc, RuntimeError) and "IOLoop is closed" in str(exc) and "Client" in owner:
        return
    _PREVIOUS_HOOK(unraisable)


_PREVIOUS_HOOK = sys.unraisablehook


def run_task(task: Task) -> dict[str, Any]:
    """Run one closed loop and store it; return small figures (never raises ``Exception``).

    A signal (Ctrl-C, SIGTERM) raises out of it and nothing of the run is stored: the
    run is not finished, and ``--resume`` computes it.
    """
    if task.owner is not None and task.owner != os.getpid():
        watch_owner(task.owner)  # a worker: exit if the campaign's process is killed
        sys.unraisablehook = quiet_closed_loop
    e = task.experiment
    with interruptible():
        try:
            ctrl = _built_controller(e, task.controller)
            try:
                run = e.run(ctrl, task.index, seed=task.seed)
            except BaseException:  # an interrupt too: the controller is left mid-run
                _forget_controller(e, task.controller)
                raise
            if run.attrs.get("stopped"):
                raise RunStopped(run.attrs["stopped"])
            check_interrupt()
            with shielded():  # the run file and its record: both, or the signal first
                metrics = store_run(
                    task.out_dir,
                    e,
                    task.controller,
                    task.index,
                    run,
                    lease=task.lease,
                    derived=derived_settings(ctrl),
                )
            return task_result(task, None, metrics["failed_solves"])
        except CampaignGone as exc:
            return task_result(task, error_text(exc))
        except Exception as exc:
            err = error_text(exc)
            tb = traceback.format_exc()
            record_failure(task.out_dir, task.controller, task.index, err, tb, task.lease)
            return task_result(task, err)


def lost(task: Task, exc: BaseException) -> dict[str, Any]:
    """The result of a task whose worker died: stored as a failed run."""
    err = f"worker lost: {error_text(exc)}"
    record_failure(task.out_dir, task.controller, task.index, err, "", task.lease)
    return task_result(task, err)
