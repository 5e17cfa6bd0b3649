"""Monte Carlo campaigns: many runs of one experiment, several controllers, a file per run.

A campaign of ``n_runs`` runs and a list of controllers is the grid of independent tasks
``(controller, index)``. Runs are *paired*: run ``i`` has the same true plant (and initial
state) under every controller, and the controller's own draws in that run come from
``controller_seed(seed, i)``. A run's result therefore depends only on the study seed and
the run index, never on the worker that computes it or on the order.

Each task runs the closed loop, computes its figures (:meth:`Experiment.metrics_of`) and
writes its netCDF file and then its record atomically *in the worker*, the moment it
ends (see :mod:`snmpc.experiment._storage`), so a killed campaign loses at most the runs
in flight; only small figures travel back to the parent, for the progress bar. At the end
``runs.csv`` and ``summary.json`` are rebuilt from the records by :func:`summarize`,
which reads no run file: memory does not grow with the number of runs, and a campaign
completed with ``resume=True`` ends with the same results as one that never stopped.

A worker builds each controller once, on its first run of an experiment, and resets it
before every run (:func:`snmpc.simulate` calls ``reset(seed)``): building the CasADi
problems of a clustered controller takes a sizeable part of a short run. A reset
controller gives the same run, bit for bit, as a new one (tested), so this changes the
speed only.

Backends: joblib (loky processes, ``jobs`` of them; ``jobs=1`` runs in-process), an
existing Dask scheduler (``scheduler=ADDRESS``; its workers must import the same snmpc and
see ``out_dir`` on a shared file system) or a local Dask cluster started and closed here
(``dask_local=N``). Tasks carry the experiment itself (pickled with cloudpickle); the
functions of a study file travel by value.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import importlib.util
import json
import logging
import math
import os
import re
import shutil
import signal
import threading
import traceback
import uuid
import warnings
from array import array
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from .._controller import Controller, close_controller
from .._interrupt import check as check_interrupt
from .._interrupt import interruptible, shielded, watch_owner
from .._simulate import VIOLATION_TOL
from ._experiment import _ADDRESS, Experiment, experiment_json
from ._stats import mcnemar, median_interval, rate_interval, ratio_interval, wilcoxon
from ._storage import (
    LOCK_FILE,
    RUNS_DIR,
    DamagedRun,
    _atomic,
    atomic_write,
    error_path,
    file_sha256,
    folder_lock,
    read_record,
    read_run,
    record_path,
    remove_temporaries,
    run_path,
    seal,
    snmpc_version,
    stored_runs,
    verified_record,
    write_run,
)

_log = logging.getLogger("snmpc")

__all__ = [
    "CAMPAIGN_FILE",
    "SUMMARY_FILE",
    "RUNS_CSV",
    "FORMAT",
    "run_campaign",
    "summarize",
    "summarize_records",
    "load_campaign",
    "Campaign",
]

CAMPAIGN_FILE = "campaign.json"
SUMMARY_FILE = "summary.json"
RUNS_CSV = "runs.csv"
SOURCE_COPY = "experiment_source.py"
#: Version of the campaign folder layout (snmpc 0.1 wrote folders without it: format 1).
FORMAT = 2
#: Quantiles given for every distribution metric in the summaries.
QUANTILES = (0.1, 0.9)


# --------------------------------------------------------------------------- one task


@dataclass(frozen=True)
class _Task:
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

    token = experiment._token  # type: ignore[attr-defined]
    if token not in _PICKLED:
        _PICKLED.clear()  # one campaign at a time: keep only the current experiment
        _PICKLED[token] = cloudpickle.dumps(experiment)
    return _PICKLED[token]


_UNPICKLED: dict[bytes, Experiment] = {}


def _task(
    blob: bytes,
    controller: str,
    index: int,
    seed: int,
    out_dir: str,
    owner: int | None,
    lease: str = "",
) -> _Task:
    """Rebuild a task; a worker unpickles each experiment once, so its controllers stay
    cached across the tasks it runs."""
    import pickle

    experiment = _UNPICKLED.get(blob)
    if experiment is None:
        _UNPICKLED.clear()
        experiment = _UNPICKLED[blob] = pickle.loads(blob)
    return _Task(experiment, controller, index, seed, out_dir, owner, lease)


def _lease(out_dir: str | os.PathLike[str]) -> str:
    """The folder's lock as it reads now ('' when there is none, or it cannot be read)."""
    try:
        return (Path(out_dir) / LOCK_FILE).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return ""


class CampaignGone(RuntimeError):
    """The campaign that handed out a task no longer holds its folder."""


def _error_text(exc: BaseException) -> str:
    msg = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__


def _record_failure(
    out_dir: str, controller: str, index: int, error: str, tb: str, lease: str = ""
) -> None:
    """Store the error record of a run and drop any stale run file of it.

    When the folder refuses the record too (a full disk), the run is left without one:
    it counts as failed in the campaign's tally and runs again on ``--resume``. With a
    ``lease`` that the folder's lock no longer reads (see :func:`store_run`), nothing is
    touched.
    """
    if lease and _lease(out_dir) != lease:
        return
    record = {"controller": controller, "run": index, "error": error, "traceback": tb}
    try:
        record_path(out_dir, controller, index).unlink(missing_ok=True)
        run_path(out_dir, controller, index).unlink(missing_ok=True)
        atomic_write(error_path(out_dir, controller, index), json.dumps(record, indent=2))
    except OSError as exc:
        _log.warning("cannot store the failure of %s run %d: %s", controller, index, exc)


def _result(task: _Task, error: str | None, failed_solves: int = 0) -> dict[str, Any]:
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
    key = (experiment._token, name)  # type: ignore[attr-defined]
    ctrl = cache.pop(key, None)
    if ctrl is None:
        ctrl = experiment.controller(name)
        while len(cache) >= _BUILT_MAX:
            close_controller(cache.popitem(last=False)[1])
    cache[key] = ctrl
    return ctrl


def _forget_controller(experiment: Experiment, name: str) -> None:
    """Drop a controller whose run raised: the next run builds a new one."""
    ctrl = _thread_cache().pop((experiment._token, name), None)  # type: ignore[attr-defined]
    if ctrl is not None:
        close_controller(ctrl)


def _finite_or_none(v: Any) -> Any:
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
) -> dict[str, Any]:
    """Write a run's file, then its record (figures and checksum); return the figures.

    With a ``lease`` (the campaign's lock, as it read when the campaign took the
    folder), nothing is written unless the folder's lock still reads so: a task that was
    running when its campaign stopped (Dask cannot cancel a running task) must not
    write into a folder that may be another campaign's by now.
    """
    metrics = experiment.metrics_of(run)
    if lease and _lease(out_dir) != lease:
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
            "metrics": {k: _finite_or_none(v) for k, v in metrics.items()},
            "timing_sums": _timing_sums(run),
            "violating_steps": _violating_steps(run),
        }
    )
    if lease and _lease(out_dir) != lease:  # again: the run file took a while to write
        run_path(out_dir, controller, index).unlink(missing_ok=True)
        raise CampaignGone(f"{out_dir} is no longer held by the campaign that ran this")
    atomic_write(record_path(out_dir, controller, index), json.dumps(record, indent=1))
    error_path(out_dir, controller, index).unlink(missing_ok=True)
    return metrics


def _timing_sums(run: xr.Dataset) -> dict[str, float]:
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


def _violating_steps(run: xr.Dataset) -> list[int]:
    """The sampling periods of a run that end with some constraint violated.

    The per-step violation frequency over the plants (the chance constraint's own
    measure) needs them; a run violates on few steps, so the list stays short.
    """
    c = np.asarray(run["c"].values, dtype=float)
    tol = float(run.attrs.get("violation_tol", VIOLATION_TOL))
    return np.flatnonzero(np.any(c > tol, axis=1)).tolist() if c.size else []


class RunStopped(RuntimeError):
    """A run that ended before its duration: the plant's integration failed."""


def _run_task(task: _Task) -> dict[str, Any]:
    """Run one closed loop and store it; return small figures (never raises ``Exception``).

    A signal (Ctrl-C, SIGTERM) raises out of it and nothing of the run is stored: the
    run is not finished, and ``--resume`` computes it.
    """
    if task.owner is not None and task.owner != os.getpid():
        watch_owner(task.owner)  # a worker: exit if the campaign's process is killed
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
                    task.out_dir, e, task.controller, task.index, run, lease=task.lease
                )
            return _result(task, None, metrics["failed_solves"])
        except CampaignGone as exc:
            return _result(task, _error_text(exc))
        except Exception as exc:
            err = _error_text(exc)
            tb = traceback.format_exc()
            _record_failure(task.out_dir, task.controller, task.index, err, tb, task.lease)
            return _result(task, err)


def _lost(task: _Task, exc: BaseException) -> dict[str, Any]:
    """The result of a task whose worker died: stored as a failed run."""
    err = f"worker lost: {_error_text(exc)}"
    _record_failure(task.out_dir, task.controller, task.index, err, "", task.lease)
    return _result(task, err)


# --------------------------------------------------------------------------- backends

_OnResult = Callable[[dict[str, Any]], None]


#: Tasks handed to a backend at a time: a campaign of a million runs never holds a
#: million tasks (nor a million futures) in memory.
CHUNK = 5000


def _chunks(tasks: Iterable[_Task]) -> Iterator[list[_Task]]:
    chunk: list[_Task] = []
    for t in tasks:
        chunk.append(t)
        if len(chunk) == CHUNK:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


def _run_joblib(tasks: Iterable[_Task], jobs: int, on_result: _OnResult) -> None:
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


def _run_joblib_chunk(tasks: list[_Task], jobs: int, on_result: _OnResult) -> None:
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
                results = Parallel(n_jobs=jobs, return_as="generator_unordered")(
                    delayed(_run_task)(t) for t in batch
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
                    on_result(_result(task, None, failed))
            if suspects:
                if batch[0].key in remaining:  # alone, it killed its worker
                    remaining.pop(batch[0].key)
                    on_result(_lost(batch[0], exc))
                suspects -= 1
            elif len(remaining) == before and stalled:
                # twice with no progress: a task kills its worker, not chance (a process
                # killed for memory once): it is one of those that were in flight
                suspects = min(len(remaining), 2 * _workers(jobs))
            stalled = len(remaining) == before and not suspects
            continue
        stalled = False


def _workers(jobs: int) -> int:
    from joblib import effective_n_jobs

    return max(1, int(effective_n_jobs(jobs)))


def _has_dask() -> bool:
    """Whether dask.distributed, an optional dependency, can be imported."""
    return importlib.util.find_spec("distributed") is not None


#: How long a campaign waits for a Dask scheduler before it gives up, in seconds.
SCHEDULER_TIMEOUT = 10


def _connect(address: str) -> Any:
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


def _run_dask(tasks: Iterable[_Task], client: Any, on_result: _OnResult) -> None:
    from dask.distributed import as_completed

    token = uuid.uuid4().hex[:8]
    for chunk in _chunks(tasks):
        keys = [f"snmpc-run-{t.controller}-{t.index}-{token}" for t in chunk]
        by_key = dict(zip(keys, chunk, strict=True))
        futures = client.map(_run_task, chunk, key=keys, pure=False)
        try:
            for fut in as_completed(futures):
                task = by_key[fut.key]
                try:
                    res = fut.result()
                except Exception as exc:  # the worker died (KilledWorker, ...)
                    res = _lost(task, exc)
                fut.release()
                on_result(res)
        except BaseException:
            client.cancel(futures)  # an interrupt: nothing left running on the cluster
            raise


@contextlib.contextmanager
def _ignoring_sigint() -> Iterator[None]:
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _run_dask_local(tasks: Iterable[_Task], n_workers: int, on_result: _OnResult) -> None:
    import logging

    import dask
    from dask.distributed import Client, LocalCluster

    # The workers leave Ctrl-C to this process, which closes them: started with SIGINT
    # ignored (a disposition a child keeps), they do not print a traceback each. Not
    # daemonic, so that a controller may start batch workers of its own (mode="async");
    # a task's worker exits when this process is gone (watch_owner).
    with _ignoring_sigint(), dask.config.set({"distributed.worker.daemon": False}):
        cluster = LocalCluster(
            n_workers=n_workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.CRITICAL,  # an interrupt cancels tasks and locks: not errors
        )
    try:
        with Client(cluster) as client:
            _run_dask(tasks, client, on_result)
    finally:
        # an interrupted cluster complains, in tracebacks, of the workers it loses
        logger = logging.getLogger("distributed")
        level = logger.level
        logger.setLevel(logging.CRITICAL)
        try:
            cluster.close()
        finally:
            logger.setLevel(level)


# --------------------------------------------------------------------------- the folder


@dataclass
class Campaign:
    """What a campaign folder says about itself (its ``campaign.json``, read back).

    Parameters
    ----------
    out : pathlib.Path
        The folder.
    format : int
        Layout version: 2 for this snmpc, 1 for folders of snmpc 0.1.
    experiment : dict
        The experiment's settings (:meth:`Experiment.to_dict`; for format 1, the old
        settings).
    presentation : dict
        Names, labels, units and metrics for the report (:meth:`Experiment.presentation`).
    source : dict or None
        How to load the experiment again (spec and parameters), when known.
    controllers : list of str
        The controllers, in order.
    n_runs : int
        Runs per controller.
    seed : int
        Study seed.
    label : str
        Prefix of the run files (``run``; another for format 1).
    """

    out: Path
    format: int
    experiment: dict[str, Any]
    presentation: dict[str, Any]
    source: dict[str, Any] | None
    controllers: list[str]
    n_runs: int
    seed: int
    label: str = "run"


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read the {what} {path}: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path} is not a {what}")
    return data


def load_campaign(out_dir: str | os.PathLike[str]) -> Campaign:
    """Read a campaign folder's ``campaign.json`` (of this version or of snmpc 0.1).

    Parameters
    ----------
    out_dir : path-like
        The campaign folder.

    Returns
    -------
    Campaign
        Its description.

    Raises
    ------
    FileNotFoundError
        If the folder or its ``campaign.json`` does not exist.
    ValueError
        If ``campaign.json`` cannot be read or is not a campaign file.
    """
    out = Path(out_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"no campaign folder {out}")
    path = out / CAMPAIGN_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{out} holds no {CAMPAIGN_FILE}: it is not a campaign folder")
    m = _read_json(path, "campaign file")
    if isinstance(m.get("format"), int) and m["format"] > FORMAT:
        raise ValueError(
            f"{path} is a campaign of a newer snmpc (format {m['format']}; this one reads "
            f"up to {FORMAT}): upgrade snmpc to read it"
        )
    try:
        if m.get("format") == FORMAT:
            return Campaign(
                out=out,
                format=FORMAT,
                experiment=dict(m["experiment"]),
                presentation=dict(m["presentation"]),
                source=m.get("source"),
                controllers=[str(c) for c in m["controllers"]],
                n_runs=int(m["n_runs"]),
                seed=int(m["seed"]),
            )
        if isinstance(m.get("settings"), dict):  # snmpc 0.1: settings, n_<label>s
            counts = [k for k in m if k.startswith("n_") and isinstance(m[k], int)]
            label = counts[0][2:-1] if counts else "run"
            settings = dict(m["settings"])
            return Campaign(
                out=out,
                format=1,
                experiment=settings,
                presentation={},
                source=_legacy_source(settings),
                controllers=[str(c) for c in m["controllers"]],
                n_runs=int(m[counts[0]]) if counts else 0,
                seed=int(settings.get("seed", 0)),
                label=label,
            )
    except KeyError as exc:
        raise ValueError(f"{path} is not a campaign file: it has no {exc}") from None
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path} is not a campaign file: {exc}") from None
    raise ValueError(f"{path} is not a campaign file (no 'experiment' and no 'settings')")


#: Settings of snmpc 0.1 that the experiments of this version call otherwise.
_LEGACY_NAMES = {"days": "duration", "nominal_penalty": "deterministic_penalty"}


def _legacy_source(settings: dict[str, Any]) -> dict[str, Any] | None:
    """How to load the experiment of an snmpc 0.1 folder: its ``example``, registered."""
    spec = settings.get("example")
    if not isinstance(spec, str):
        return None
    params = {
        _LEGACY_NAMES.get(k, k): (tuple(v) if isinstance(v, list) else v)
        for k, v in settings.items()
        if k not in ("example", "seed")
    }
    return {"spec": spec, "parameters": params}


def _holds_files(out: Path) -> bool:
    """Whether ``out`` holds anything but temporaries and a lock."""
    return out.is_dir() and any(
        not p.name.endswith(".tmp") and p.name != LOCK_FILE for p in out.iterdir()
    )


def _differences(stored: dict[str, Any], given: dict[str, Any]) -> list[str]:
    """The entries of the stored experiment that the given one changes.

    A folder written by an older snmpc lacks the entries of newer settings: such an
    entry differs only when the given value is not that setting's default (which is
    what the older version ran), and an identity entry it lacks (a digest) is not
    compared. The certificate's settings are never compared: they change no run.
    """
    given = json.loads(json.dumps(given))
    defaults = _setting_defaults()
    out = []
    for k in set(stored) | set(given):
        if k in _NOT_COMPARED:
            continue
        if k not in stored:
            if k in defaults and given.get(k) == defaults[k]:
                continue
            if k not in defaults and k.endswith(("_draws", "_code")):
                continue
        if _without_addresses(stored.get(k)) != _without_addresses(given.get(k)):
            out.append(k)
    return sorted(out)


#: Settings that change no run: the certificate is drawn on its own stream, beside the
#: runs (a resumed campaign may certify its new runs differently; ``certificate_checks``
#: counts what was certified).
_NOT_COMPARED = ("certify_samples", "certify_beta")


def _without_addresses(value: Any) -> Any:
    """A stored repr without memory addresses (folders written before they were left out)."""
    return _ADDRESS.sub("", value) if isinstance(value, str) else value


def _setting_defaults() -> dict[str, Any]:
    return json.loads(
        json.dumps(
            {
                f.name: f.default
                for f in dataclasses.fields(Experiment)
                if f.default is not dataclasses.MISSING
            },
            default=repr,
        )
    )


def _check_out_dir(out: Path, experiment: Experiment, seed: int, resume: bool) -> None:
    """Raise ``ValueError`` when ``out`` cannot hold this campaign (nothing is written)."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir {out} exists and is not a folder")
    if not _holds_files(out):
        return
    if not (out / CAMPAIGN_FILE).is_file():
        raise ValueError(
            f"out_dir {out} is not empty and holds no {CAMPAIGN_FILE}: "
            "it is not a campaign folder; choose an empty or new folder"
        )
    stored = load_campaign(out)
    if stored.format != FORMAT:
        raise ValueError(
            f"out_dir {out} holds a campaign of an older snmpc (format {stored.format}); "
            "report it, or run the new campaign into another folder"
        )
    diff = _differences(stored.experiment, experiment.to_dict())
    if stored.seed != seed:
        diff.append("seed")
    if diff:
        what = "cannot resume the campaign in" if resume else "out_dir"
        tail = "" if resume else "; choose another folder"
        raise ValueError(
            f"{what} {out}: its stored experiment differs from the given one in "
            f"{', '.join(diff)}{tail}"
        )


def _validate(
    experiment: Any,
    controllers: Any,
    n_runs: Any,
    out_dir: Any,
    seed: Any,
    jobs: Any,
    scheduler: Any,
    dask_local: Any,
    resume: Any,
    progress: Any,
) -> tuple[str, ...]:
    from .._validation import check_choice, check_names, check_positive_int

    if not isinstance(experiment, Experiment):
        raise TypeError(f"experiment must be a snmpc.Experiment, got {type(experiment).__name__}")
    names = check_names("controllers", controllers)
    for name in names:
        check_choice("controller", name, experiment.controller_names)
    check_positive_int("n_runs", n_runs)
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    check_positive_int("jobs", jobs)
    if not isinstance(out_dir, str | os.PathLike) or not str(out_dir):
        raise TypeError(f"out_dir must be a path, got {out_dir!r}")
    if scheduler is not None and dask_local is not None:
        raise ValueError("give at most one of scheduler and dask_local")
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
        raise ValueError(f"scheduler must be a Dask scheduler address, got {scheduler!r}")
    if dask_local is not None:
        check_positive_int("dask_local", dask_local)
    if (scheduler is not None or dask_local is not None) and not _has_dask():
        flag = "scheduler" if scheduler is not None else "dask_local"
        raise ValueError(
            f"{flag} needs dask.distributed, which is not installed: "
            "pip install 'snmpc[dask]' (or run with jobs instead)"
        )
    if (scheduler is not None or dask_local is not None) and jobs != 1:
        raise ValueError("jobs applies to the joblib backend only; with Dask leave jobs=1")
    for name, flag in (("resume", resume), ("progress", progress)):
        if not isinstance(flag, bool):
            raise TypeError(f"{name} must be True or False, got {flag!r}")
    return names


def _manifest(experiment: Experiment, names: Sequence[str], n_runs: int, seed: int) -> str:
    return json.dumps(
        {
            "format": FORMAT,
            "experiment": experiment.to_dict(),
            "presentation": experiment.presentation(),
            "source": None if experiment.source is None else dict(experiment.source),
            "controllers": list(names),
            "n_runs": int(n_runs),
            "seed": int(seed),
            "snmpc_version": snmpc_version(),
        },
        indent=2,
        default=repr,
    )


def run_campaign(
    experiment: Experiment,
    controllers: Sequence[str],
    n_runs: int,
    out_dir: str | os.PathLike[str],
    *,
    seed: int = 0,
    jobs: int = 1,
    scheduler: str | None = None,
    dask_local: int | None = None,
    resume: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Run every controller on runs ``0`` to ``n_runs - 1`` of an experiment, storing each run.

    Parameters
    ----------
    experiment : Experiment
        The study: model, plants, controllers' settings, metrics.
    controllers : sequence of str
        Names from ``experiment.controller_names``, distinct.
    n_runs : int
        Number of (paired) runs, >= 1.
    out_dir : path-like
        Campaign folder (see :mod:`snmpc.experiment._storage` for its layout). A folder
        that already holds files must hold a campaign of the same experiment and seed;
        with ``resume=False`` its runs are computed again and replaced.
    seed : int, default 0
        Study seed: with the run index it fixes the true plant, the initial state and
        the controller's own draws of every run.
    jobs : int, default 1
        joblib (loky) worker processes; 1 runs in this process.
    scheduler : str, optional
        Address of a running Dask scheduler (instead of joblib).
    dask_local : int, optional
        Start a local Dask cluster of that many single-threaded worker processes, closed
        at the end (instead of joblib).
    resume : bool, default False
        Keep the runs already stored (their record exists) and compute only the others;
        runs stored as failed are tried again. The experiment and the seed must equal
        the stored ones; ``controllers`` and ``n_runs`` may differ (to extend a campaign).
    progress : bool, default True
        Show a tqdm bar: runs done / total, ETA, failed runs and failed solves.

    Returns
    -------
    dict
        The summary, as written to ``out_dir/summary.json`` (see :func:`summarize`).

    Raises
    ------
    ValueError, TypeError
        For a bad argument, or an ``out_dir`` that cannot hold this campaign; raised
        before anything is written.

    Notes
    -----
    A run whose controller or plant raises is stored as failed (its error text is in
    ``runs.csv``) and the campaign goes on; a solver that does not converge is handled by
    the controller and counted in the run's ``success`` variable. When the experiment
    was loaded from a study file, a copy of the file is kept in the folder
    (``experiment_source.py``).
    """
    names = _validate(
        experiment,
        controllers,
        n_runs,
        out_dir,
        seed,
        jobs,
        scheduler,
        dask_local,
        resume,
        progress,
    )
    seed = int(seed)
    out = Path(out_dir)
    _check_scale(experiment, len(names) * int(n_runs), out)
    _check_out_dir(out, experiment, seed, resume)
    manifest = _manifest(experiment, names, n_runs, seed)
    client = _connect(scheduler) if scheduler is not None else None
    try:
        # --- from here on, files are written
        out.mkdir(parents=True, exist_ok=True)
        with folder_lock(out, "snmpc campaign"):
            _check_out_dir(out, experiment, seed, resume)  # again: the folder is ours now
            remove_temporaries(out)
            atomic_write(out / CAMPAIGN_FILE, manifest)
            _copy_source(experiment, out, resume)
            for stale in (SUMMARY_FILE, RUNS_CSV):
                (out / stale).unlink(missing_ok=True)
            done = _prepare_runs(out, names, int(n_runs), resume)
            where = str(out.resolve())
            owner = os.getpid() if scheduler is None else None  # remote workers: no watch
            lease = _lease(out)
            todo = len(names) * int(n_runs) - done
            tasks = (
                _Task(experiment, c, i, seed, where, owner, lease)
                for i in range(n_runs)
                for c in names
                if not (resume and record_path(out, c, i).is_file())
            )
            with interruptible():
                _run_all(tasks, todo, done, jobs, client, dask_local, progress)
            return summarize(out)
    finally:
        if client is not None:
            client.close()


def _copy_source(experiment: Experiment, out: Path, resume: bool) -> None:
    """Keep a copy of the study file the experiment came from, to run it again.

    A resume keeps the copy it finds: it is the file the finished runs came from.
    """
    source_path = (experiment.source or {}).get("path")
    copy = out / SOURCE_COPY
    if source_path and Path(source_path).is_file():
        if copy.exists() and (resume or Path(source_path).samefile(copy)):
            return
        atomic_write(copy, Path(source_path).read_bytes())


def _prepare_runs(out: Path, names: Sequence[str], n_runs: int, resume: bool) -> int:
    """Clear the grid's stored files (but, with ``resume``, its finished runs); return how
    many runs are finished.

    One pass over each controller's folder, without holding its listing: the start of a
    campaign of a million runs neither keeps a million names nor reads a folder twice. A
    finished run whose record or file is damaged (its record's checksum, its file's
    SHA-256) is removed and run again.
    """
    done = 0
    damaged: list[str] = []
    for c in names:
        folder = out / RUNS_DIR / c
        if not folder.is_dir():
            continue
        with os.scandir(folder) as entries:
            for entry in entries:
                m = _FILE.match(entry.name)
                if m is None or int(m.group(2)) >= n_runs:
                    continue
                i, kind = int(m.group(2)), m.group(3)
                if not resume:
                    os.unlink(entry.path)
                elif kind == ".json":  # a record: is the run whole?
                    try:
                        record = verified_record(entry.path)
                        nc = run_path(out, c, i)
                        if not nc.is_file() or file_sha256(nc) != record["sha256"]:
                            raise DamagedRun("its run file is missing or not the one recorded")
                        done += 1
                    except DamagedRun:
                        damaged.append(f"{c} {i}")
                        run_path(out, c, i).unlink(missing_ok=True)
                        os.unlink(entry.path)
    if damaged:
        _log.warning(
            "%d damaged run(s) in %s are computed again: %s%s",
            len(damaged),
            out,
            ", ".join(damaged[:10]),
            " ..." if len(damaged) > 10 else "",
        )
    return done


#: The files of a run in a controller's folder: ``run_<i>.nc``, ``.json``, ``.error.json``.
_FILE = re.compile(r"^(run)_(\d+)(\.nc|\.json|\.error\.json)$")


def _run_all(
    tasks: Iterable[_Task],
    todo: int,
    stored: int,
    jobs: int,
    client: Any,
    dask_local: int | None,
    progress: bool,
) -> None:
    # tqdm.auto warns in a notebook without ipywidgets even when the bar is off
    if progress:
        from tqdm.auto import tqdm
    else:
        from tqdm import tqdm

    counts = {"failed_runs": 0, "failed_solves": 0}
    with tqdm(
        total=todo + stored,
        initial=stored,
        desc="campaign",
        unit="run",
        disable=not progress,
        dynamic_ncols=True,
    ) as bar:
        bar.set_postfix(counts)

        def on_result(res: dict[str, Any]) -> None:
            counts["failed_runs"] += res["error"] is not None
            counts["failed_solves"] += res["failed_solves"]
            bar.set_postfix(counts, refresh=False)
            bar.update(1)

        if not todo:
            return
        if client is not None:
            _run_dask(tasks, client, on_result)
        elif dask_local is not None:
            _run_dask_local(tasks, dask_local, on_result)
        else:
            _run_joblib(tasks, jobs, on_result)


#: The largest campaign (runs of all controllers) one call runs.
MAX_RUNS = 10_000_000
#: Campaigns of at least this many runs print their estimate first.
LARGE = 10_000


def _run_file_bytes(experiment: Experiment) -> int:
    """An estimate of one run file's size: the values it holds, and netCDF's overhead."""
    p = experiment.problem
    n, n_up = experiment.n_steps, -(-experiment.n_steps // experiment.apply_steps)
    values = (n + 1) * p.nx + n * (p.nu + p.nc + 1) + p.nw + p.nu
    return 32_000 + 8 * values + 24 * 16 * n_up  # ~16 variables per update, with a status


def _check_scale(experiment: Experiment, n_total: int, out: Path) -> None:
    """Refuse a campaign that cannot run here; say what a large one will take."""
    if n_total > MAX_RUNS:
        raise ValueError(
            f"a campaign of {n_total} runs is too large: at most {MAX_RUNS} in one call "
            "(split it over seeds)"
        )
    per_run = _run_file_bytes(experiment)
    need = per_run * n_total
    where = out
    while not where.exists() and where != where.parent:
        where = where.parent
    try:
        free = shutil.disk_usage(where).free
    except OSError:  # pragma: no cover - nowhere to ask
        free = None
    if free is not None and need > free:
        raise ValueError(
            f"a campaign of {n_total} runs needs about {need / 1e9:.3g} GB (about "
            f"{per_run / 1e3:.0f} kB per run) and {where} has {free / 1e9:.3g} GB free"
        )
    if n_total >= LARGE:
        _log.warning(
            "a campaign of %d runs: about %.3g GB on disk (%.0f kB per run) and %.0f MB of "
            "memory for its summary; the progress bar's ETA tells the time after the "
            "first runs",
            n_total,
            need / 1e9,
            per_run / 1e3,
            n_total * 8 * (len(experiment.metric_names()) + 4) / 1e6,
        )


# --------------------------------------------------------------------------- summaries


def _finite(v: Any) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _distribution(name: str, values: np.ndarray, thresholds: Iterable[float]) -> dict[str, Any]:
    """Mean, median, 10 % and 90 % quantiles and shares below thresholds of one metric."""
    v = values[np.isfinite(values)]
    out: dict[str, Any] = {
        f"{name}_mean": _finite(np.mean(v)) if v.size else None,
        f"{name}_median": _finite(np.median(v)) if v.size else None,
    }
    for q in QUANTILES:
        out[f"{name}_p{round(100 * q):02d}"] = _finite(np.quantile(v, q)) if v.size else None
    for t in thresholds:
        out[f"{name}_frac_below_{t:g}"] = _finite(np.mean(v < t)) if v.size else None
    return out


_TOTALS = (
    "failed_solves",
    "n_updates",
    "failed_samples",
    "fallbacks",
    "sqp_skipped",
    "startup_s",
    "slack_updates",
    "n_steps",
    "violation_steps",
    "certificate_checks",
    "certified_updates",
)
_TIMING = ("solve", "update", "batch", "clustering")


class _Accumulator:
    """One controller's summary, built run by run: memory grows by a few floats per run.

    It keeps, per run, the value of each distribution metric (the medians and quantiles
    need them all, and the report's histograms) and nothing else of a run; the totals
    and the timing sums of all updates are added up.
    """

    def __init__(self, metrics: Sequence[dict[str, Any]], constraints: Sequence[str]) -> None:
        self.metrics = list(metrics)
        self.constraints = list(constraints)
        keys = ["violated", *(f"violation_steps_{c}" for c in constraints)]
        keys += ["n_steps", "violation_steps", "certificate_checks", "certified_updates"]
        keys += [m["name"] for m in self.metrics if m["name"] not in keys]
        self.values: dict[str, array] = {k: array("d") for k in keys}
        self.index = array("q")
        self.totals = dict.fromkeys(_TOTALS, 0.0)
        self.timing: dict[str, float] = {"n": 0.0}
        # the runs by length, and per sampling period those violating at its end
        self.lengths: dict[int, int] = {}
        self.violating: array = array("q")

    def add(self, index: int, record: dict[str, Any]) -> None:
        figures = record["metrics"]
        self.index.append(int(index))
        for k, column in self.values.items():
            v = figures.get(k)
            column.append(math.nan if v is None else float(v))
        for k in _TOTALS:
            v = figures.get(k)
            self.totals[k] += 0.0 if v is None or not math.isfinite(float(v)) else float(v)
        for k, v in record["timing_sums"].items():
            self.timing[k] = self.timing.get(k, 0.0) + float(v)
        n_steps, steps = figures.get("n_steps"), record.get("violating_steps")
        if n_steps is not None and steps is not None:
            n_steps = int(n_steps)
            self.lengths[n_steps] = self.lengths.get(n_steps, 0) + 1
            if len(self.violating) < n_steps:
                self.violating.extend([0] * (n_steps - len(self.violating)))
            for i in steps:
                self.violating[int(i)] += 1

    def column(self, key: str) -> np.ndarray:
        return np.frombuffer(self.values[key], dtype=float) if key in self.values else np.empty(0)

    def summary(self, failed_runs: int) -> dict[str, Any]:
        n_runs, n = len(self.index), self.timing["n"]

        def mean_ms(part: str) -> float | None:
            return _finite(self.timing.get(f"{part}_sum", 0.0) / n) if n else None

        violated = self.column("violated")
        out: dict[str, Any] = {
            "n_runs": n_runs,
            "violation_rate": _finite(np.mean(violated)) if n_runs else None,
            "violation_rate_ci95": rate_interval(int(np.nansum(violated > 0)), n_runs),
            "solve_ms_mean": mean_ms("solve"),
            "solve_ms_std": None,
            "update_ms_mean": mean_ms("update"),
            "batch_ms_mean": mean_ms("batch"),
            "clustering_ms_mean": mean_ms("clustering"),
            "failed_solves": int(self.totals["failed_solves"]),
            "failed_runs": int(failed_runs),
            "n_updates": int(self.totals["n_updates"]),
            "failed_samples": int(self.totals["failed_samples"]),
            "fallbacks": int(self.totals["fallbacks"]),
            "sqp_skipped": int(self.totals["sqp_skipped"]),
            "startup_s_total": round(self.totals["startup_s"], 3),
            "slack_updates": int(self.totals["slack_updates"]),
        }
        if n:
            m = self.timing["solve_sum"] / n
            var = max(0.0, self.timing["solve_sumsq"] / n - m * m)
            out["solve_ms_std"] = _finite(math.sqrt(var))
        out.update(self._step_rates())
        checks = int(self.totals["certificate_checks"])
        passed = int(self.totals["certified_updates"])
        out["certificate_checks"] = checks
        out["certified_share"] = passed / checks if checks else None
        out["certified_share_ci95"] = ratio_interval(
            self.column("certified_updates"), self.column("certificate_checks")
        )
        for c in self.constraints:
            steps = self.column(f"violation_steps_{c}")
            out[f"violation_rate_{c}"] = _finite(np.mean(steps > 0)) if n_runs else None
            out[f"violation_rate_{c}_ci95"] = rate_interval(int(np.sum(steps > 0)), n_runs)
        for spec in self.metrics:
            values = self.column(spec["name"])
            out.update(_distribution(spec["name"], values, spec.get("thresholds", ())))
            out[f"{spec['name']}_median_ci95"] = median_interval(values)
            for t in spec.get("thresholds", ()):
                v = values[np.isfinite(values)]
                out[f"{spec['name']}_frac_below_{t:g}_ci95"] = rate_interval(
                    int(np.sum(v < t)), int(v.size)
                )
        return out

    def _step_rates(self) -> dict[str, Any]:
        """The violation frequency per sampling period over the plants, pooled and worst.

        The chance constraint bounds the probability of a violation at each step; its
        estimate at step ``i`` is the share of the plants violating there, from
        independent runs (an exact interval). The pooled rate's steps share their runs'
        plants: its interval resamples runs. The worst step's interval is that step's
        own: taking the largest of many estimates biases it upwards, which makes the
        comparison with ``eps_g`` conservative.
        """
        steps, bad = int(self.totals["n_steps"]), int(self.totals["violation_steps"])
        out: dict[str, Any] = {
            "step_violation_rate": bad / steps if steps else None,
            "step_violation_rate_ci95": ratio_interval(
                self.column("violation_steps"), self.column("n_steps")
            ),
            "step_violation_rate_max": None,
            "step_violation_rate_max_ci95": None,
            "step_violation_rate_max_step": None,
        }
        if self.lengths:
            ended = np.zeros(max(self.lengths) + 1, dtype=np.int64)
            for n_steps, count in self.lengths.items():
                ended[n_steps] += count
            reached = np.cumsum(ended[::-1])[::-1][1:]  # runs lasting at least i + 1 steps
            violating = np.frombuffer(self.violating, dtype=np.int64)[: reached.size]
            rates = violating / np.maximum(reached, 1)
            i = int(np.argmax(rates))
            out["step_violation_rate_max"] = float(rates[i])
            out["step_violation_rate_max_ci95"] = rate_interval(int(violating[i]), int(reached[i]))
            out["step_violation_rate_max_step"] = i + 1
        return out


def summarize_records(
    records: Sequence[dict[str, Any]],
    *,
    metrics: Sequence[dict[str, Any]] = (),
    constraints: Sequence[str] = (),
    failed_runs: int = 0,
) -> dict[str, Any]:
    """Summary of one controller's runs, from their records.

    Parameters
    ----------
    records : sequence of dict
        One record per finished run (``metrics`` and ``timing_sums``, as
        :func:`store_run` writes them); may be empty.
    metrics : sequence of dict, optional
        The distribution metrics to summarize (``name`` and ``thresholds``), from
        :meth:`Experiment.presentation`.
    constraints : sequence of str, optional
        Constraint names: each gets its own violation rate.
    failed_runs : int, default 0
        Runs of this controller that raised (they have no record).

    Returns
    -------
    dict
        ``n_runs``, ``failed_runs``; ``violation_rate`` -- share of runs whose plant
        trajectory violates a constraint by more than the experiment's ``violation_tol``
        -- and ``violation_rate_<c>`` per constraint; ``solve_ms_mean`` and
        ``solve_ms_std`` -- mean and (population) standard deviation, in ms, of the final
        optimization's time over *all* updates of all runs --, ``update_ms_mean``,
        ``batch_ms_mean``, ``clustering_ms_mean`` (means over all updates); the totals
        ``failed_solves``, ``failed_samples``, ``fallbacks``, ``sqp_skipped``,
        ``slack_updates`` (updates that relaxed a constraint) and ``n_updates``;
        ``startup_s_total``, the seconds the controllers spent starting their workers
        before the first updates (apart from every update time); and per metric ``m``: ``m_mean``,
        ``m_median``, ``m_p10``, ``m_p90`` and ``m_frac_below_<t>`` per threshold.
        Figures of an empty list are ``None``.

    Raises
    ------
    ValueError
        If ``failed_runs`` is negative.
    """
    failed_runs = int(failed_runs)
    if failed_runs < 0:
        raise ValueError(f"failed_runs must be >= 0, got {failed_runs}")
    acc = _Accumulator(metrics, constraints)
    for i, record in enumerate(records):
        acc.add(i, record)
    return acc.summary(failed_runs)


@dataclass
class _Stored:
    """A campaign folder read back: its description and, per controller, the summary so
    far of its finished runs, its failed runs and its damaged ones."""

    campaign: Campaign
    accumulators: dict[str, _Accumulator]
    errors: dict[str, dict[int, str]]
    damaged: dict[str, dict[int, str]]

    def missing(self, controller: str) -> int:
        have = len(self.accumulators[controller].index) + len(self.errors[controller])
        return self.campaign.n_runs - have - len(self.damaged[controller])

    def run_file(self, controller: str, index: int) -> Path:
        c = self.campaign
        return run_path(c.out, controller, index, c.label)

    def read(self, controller: str, index: int) -> xr.Dataset:
        """A finished run's Dataset, checked against its record (raises DamagedRun)."""
        c = self.campaign
        if c.format != FORMAT:
            return read_run(self.run_file(controller, index))
        record = verified_record(record_path(c.out, controller, index))
        sha = None if record is None else record["sha256"]
        return read_run(self.run_file(controller, index), sha256=sha)


def _legacy_experiment(campaign: Campaign) -> Experiment | None:
    """The experiment of a format-1 folder, loaded again from its registered example."""
    from ._loader import load_experiment

    if campaign.source is None:
        return None
    try:
        return load_experiment(campaign.source["spec"], campaign.source["parameters"])
    except (ValueError, TypeError):
        return None


def _record_of_file(path: Path, experiment: Experiment | None) -> dict[str, Any]:
    from .._simulate import run_summary

    run = read_run(path)
    metrics = experiment.metrics_of(run) if experiment is not None else run_summary(run)
    return {
        "metrics": {k: _finite_or_none(v) for k, v in metrics.items()},
        "timing_sums": _timing_sums(run),
        "violating_steps": _violating_steps(run),
    }


def _files(campaign: Campaign, controller: str, index: int) -> dict[str, Path | None] | None:
    """The files of one run, looked up one by one (a listing of a million would not fit)."""
    out, label = campaign.out, campaign.label
    candidates = {
        "run": run_path(out, controller, index, label),
        "record": record_path(out, controller, index) if label == "run" else None,
        "error": error_path(out, controller, index, label),
    }
    found = {k: (p if p is not None and p.is_file() else None) for k, p in candidates.items()}
    return found if any(found.values()) else None


def _bare_presentation(stored: dict[tuple[str, int], dict[str, Any]]) -> dict[str, Any]:
    """What can be shown of runs whose experiment is unknown: the built-in figures."""
    from .._simulate import run_summary

    first = next((f["run"] for f in stored.values() if f["run"] is not None), None)
    constraints: list[str] = []
    if first is not None:
        try:
            run = read_run(first)
            constraints = [str(c) for c in run["constraint"].values]
            keys = list(run_summary(run))
        except (DamagedRun, KeyError, ValueError):
            keys = []
    metrics = [{"name": "closed_loop_cost", "label": "Closed-loop cost", "unit": ""}]
    metrics += [
        {"name": f"min_margin_{c}", "label": f"Smallest margin of {c}", "unit": ""}
        for c in constraints
    ]
    out: dict[str, Any] = {"constraints": constraints, "metrics": metrics}
    if first is not None and keys:
        out["figures"] = keys
    return out


def _check_size(path: Path | None, record: dict[str, Any] | None) -> None:
    """A cheap look at a finished run's file: there, and of the size its record says.

    The full check (its SHA-256) is made where a file is read, and by ``--resume``.
    """
    if record is None or "size" not in record:
        return
    if path is None or path.stat().st_size != record["size"]:
        raise DamagedRun(
            f"run file of {record['controller']} {record['run']} is missing or truncated"
        )


def _scan(out_dir: str | os.PathLike[str], table: Any = None) -> _Stored:
    """Read a campaign folder's description and the records of its runs, in run order.

    Each record is read once, added to its controller's summary and, with ``table`` (a
    ``csv.writer``), written as a row of ``runs.csv``; none is kept. A record that does
    not match its checksum is damaged: counted, named, and not summarized. A format-1
    folder has no records: each run file is read once and its figures computed with the
    experiment loaded again (:func:`snmpc.run_summary`'s only, if it cannot be).
    """
    campaign = load_campaign(out_dir)
    experiment = None
    if campaign.format != FORMAT:
        experiment = _legacy_experiment(campaign)
        if experiment is not None:
            campaign.presentation = experiment.presentation()
            campaign.experiment = {**campaign.experiment, **experiment.to_dict()}
    if not campaign.presentation.get("metrics"):
        stored = stored_runs(campaign.out)  # a folder of snmpc 0.1 without its experiment
        campaign.presentation = {**_bare_presentation(stored), **campaign.presentation}
    columns = list(campaign.presentation.get("figures", []))
    pending_rows: list[list[Any]] = []  # rows written once the columns are known

    def row(controller: str, index: int, figures: dict[str, Any] | None, error: str) -> None:
        if table is None:
            return
        if not columns and figures is not None:
            columns.extend(figures)
            table.writerow(["controller", "run", *columns, "error"])
            for r in pending_rows:
                table.writerow(r[:2] + [""] * len(columns) + r[2:])
            pending_rows.clear()
        if not columns:
            pending_rows.append([controller, index, error])
            return
        values = ["" if figures is None or figures.get(k) is None else figures[k] for k in columns]
        table.writerow([controller, index, *values, error])

    if table is not None and columns:
        table.writerow(["controller", "run", *columns, "error"])
    metrics = list(campaign.presentation.get("metrics", []))
    constraints = list(campaign.presentation.get("constraints", []))
    accumulators = {c: _Accumulator(metrics, constraints) for c in campaign.controllers}
    errors: dict[str, dict[int, str]] = {c: {} for c in campaign.controllers}
    damaged: dict[str, dict[int, str]] = {c: {} for c in campaign.controllers}
    for c in campaign.controllers:
        for i in range(campaign.n_runs):
            files = _files(campaign, c, i)
            if files is None:
                continue
            record = None
            try:
                if campaign.format == FORMAT and files["record"] is not None:
                    record = verified_record(files["record"])
                    _check_size(files["run"], record)
                elif campaign.format != FORMAT and files["run"] is not None:
                    record = _record_of_file(files["run"], experiment)
            except DamagedRun as exc:
                damaged[c][i] = str(exc)
                row(c, i, None, f"damaged: {exc}")
                continue
            if record is not None:
                accumulators[c].add(i, record)
                row(c, i, record["metrics"], "")
            elif files["error"] is not None:
                rec = read_record(files["error"]) or {}
                errors[c][i] = str(rec.get("error", "unknown error"))
                row(c, i, None, errors[c][i])
    if table is not None and not columns:  # no finished run at all: the header alone
        table.writerow(["controller", "run", "error"])
        for r in pending_rows:
            table.writerow(r)
    return _Stored(campaign, accumulators, errors, damaged)


def _paired(st: _Stored) -> dict[str, Any]:
    """Each controller against the reference (``clustered``, else the first) on the runs
    both finished: McNemar on ``violated``, Wilcoxon on every distribution metric."""
    names = st.campaign.controllers
    if len(names) < 2:
        return {}
    ref = "clustered" if "clustered" in names else names[0]
    base = st.accumulators[ref]
    out: dict[str, Any] = {"reference": ref}
    for name in names:
        if name == ref:
            continue
        acc = st.accumulators[name]
        common, ia, ib = np.intersect1d(
            np.frombuffer(acc.index, dtype=np.int64),
            np.frombuffer(base.index, dtype=np.int64),
            return_indices=True,
        )
        tests: dict[str, Any] = {"n": int(common.size)}
        tests["violated"] = mcnemar(acc.column("violated")[ia] > 0, base.column("violated")[ib] > 0)
        for spec in acc.metrics:
            k = spec["name"]
            tests[k] = wilcoxon(acc.column(k)[ia], base.column(k)[ib])
        out[name] = tests
    return out


def _summary(st: _Stored) -> dict[str, Any]:
    c = st.campaign
    per_controller: dict[str, Any] = {}
    for name in c.controllers:
        summary = st.accumulators[name].summary(len(st.errors[name]))
        summary["n_missing"] = st.missing(name)
        summary["n_damaged"] = len(st.damaged[name])
        if st.errors[name]:
            i = min(st.errors[name])
            summary["first_error"] = f"run {i}: {st.errors[name][i]}"
        per_controller[name] = summary
    return {
        "experiment": c.experiment,
        "source": c.source,
        "seed": c.seed,
        "n_runs": c.n_runs,
        "controllers": per_controller,
        "paired": _paired(st),
    }


def _summarize_to_disk(out_dir: str | os.PathLike[str]) -> tuple[_Stored, dict[str, Any]]:
    """Scan the folder once, writing ``runs.csv`` as it goes, then ``summary.json``."""
    out = Path(out_dir)
    holder: list[_Stored] = []

    def write(tmp: str) -> None:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            holder.append(_scan(out, csv.writer(fh)))

    load_campaign(out)  # a folder that is no campaign fails here, before anything is written
    _atomic(out / RUNS_CSV, write)
    st = holder[0]
    result = _summary(st)
    atomic_write(out / SUMMARY_FILE, json.dumps(result, indent=2, allow_nan=False) + "\n")
    return st, result


def summarize(out_dir: str | os.PathLike[str], *, write: bool = True) -> dict[str, Any]:
    """Rebuild a campaign's per-run table and summary from its stored records.

    The records are read one at a time, in run order, and the table is written as they
    come: memory grows by a few floats per run, never by a run's Dataset, and no run file
    is read (but those of a folder of snmpc 0.1, which has no records).

    Parameters
    ----------
    out_dir : path-like
        Campaign folder; its ``campaign.json`` names the controllers and the number of
        runs.
    write : bool, default True
        Write ``out_dir/runs.csv`` (one row per stored run: controller, run, every figure
        of :meth:`Experiment.metrics_of`, error -- empty for a finished run) and
        ``out_dir/summary.json``, both atomically.

    Returns
    -------
    dict
        ``{"experiment", "source", "seed", "n_runs", "controllers": {name: summary}}``,
        each summary from :func:`summarize_records` plus ``n_missing`` (runs neither
        finished nor failed, e.g. of an interrupted campaign), ``n_damaged`` (runs whose
        record or file is not what was written: ``--resume`` computes them again) and,
        when runs failed, ``first_error`` (the error of the first of them).

    Raises
    ------
    FileNotFoundError
        If ``out_dir`` is not a campaign folder.
    ValueError
        If its ``campaign.json`` cannot be read.
    """
    if write:
        return _summarize_to_disk(out_dir)[1]
    return _summary(_scan(out_dir))
