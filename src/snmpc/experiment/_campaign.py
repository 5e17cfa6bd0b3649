"""Monte Carlo campaigns: many patients, several controllers, one stored file per run.

A campaign of ``n_patients`` patients and a list of controllers is the grid of independent
tasks ``(controller, patient)``. Patients are *paired*: patient ``i`` has the same true
parameters ``patient_parameters(problem, i, sigma, seed=settings.seed)`` under every
controller, and the controller's own draws in that run come from
``controller_seed(settings.seed, i)``. A run's result therefore depends only on the study
seed and the patient index, never on the worker that computes it or on the order.

Each task runs the closed loop and writes its netCDF file atomically *in the worker*, the
moment it ends (see :mod:`snmpc._storage`), so a killed campaign loses at most the runs in
flight; only small figures travel back to the parent, for the progress bar. At the end
``runs.csv`` and ``summary.json`` are rebuilt from the stored files by :func:`summarize`, so
a campaign completed with ``resume=True`` ends with the same results as one that never
stopped.

A worker builds each controller once, on its first run with those settings, and resets it
before every run (:func:`snmpc.simulate` calls ``reset(seed)``): building the CasADi
problems of a clustered controller takes about 0.3 s, a third of a 40-day run with the
fast solver. A reset controller gives the same run, bit for bit, as a new one (tested), so
this changes the speed only.

Backends: joblib (loky processes, ``jobs`` of them; ``jobs=1`` runs in-process), an
existing Dask scheduler (``scheduler=ADDRESS``; its workers must import the same snmpc and
see ``out_dir`` on a shared file system) or a local Dask cluster started and closed here
(``dask_local=N``).
"""

from __future__ import annotations

import json
import math
import os
import threading
import traceback
import uuid
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import xarray as xr

from ._controller import Controller, close_controller
from ._experiment import (
    CONTROLLERS,
    Settings,
    controller_seed,
    make_controller,
    make_problem,
    patient_parameters,
    run_closed_loop,
    run_metrics,
)
from ._storage import (
    RUNS_DIR,
    atomic_write,
    error_path,
    finished_runs,
    read_error,
    read_run,
    remove_temporaries,
    run_path,
    snmpc_version,
    tag_run,
    write_run,
)
from ._validation import check_choice, check_names, check_positive_int

__all__ = [
    "CAMPAIGN_FILE",
    "SUMMARY_FILE",
    "RUNS_CSV",
    "TUMOR_SMALL",
    "run_campaign",
    "summarize",
    "summarize_runs",
]

CAMPAIGN_FILE = "campaign.json"
SUMMARY_FILE = "summary.json"
RUNS_CSV = "runs.csv"
#: Terminal tumor size counted as "vanished" in the summaries (``frac_below_0.01``).
TUMOR_SMALL = 0.01


# --------------------------------------------------------------------------- one task


@dataclass(frozen=True)
class _Task:
    settings: Settings
    controller: str
    patient: int
    out_dir: str

    @property
    def key(self) -> tuple[str, int]:
        return (self.controller, self.patient)


def _error_text(exc: BaseException) -> str:
    msg = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__


def _record_failure(out_dir: str, controller: str, patient: int, error: str, tb: str) -> None:
    """Store the error record of a run and drop any stale run file of it."""
    record = {"controller": controller, "patient": patient, "error": error, "traceback": tb}
    atomic_write(error_path(out_dir, controller, patient), json.dumps(record, indent=2))
    run_path(out_dir, controller, patient).unlink(missing_ok=True)


def _result(task: _Task, error: str | None, failed_solves: int = 0) -> dict[str, Any]:
    return {
        "controller": task.controller,
        "patient": task.patient,
        "error": error,
        "failed_solves": int(failed_solves),
    }


# Per thread, since a Dask worker may run several tasks at once in threads and a
# controller is not reentrant.
_BUILT = threading.local()
_BUILT_MAX = 4


def _thread_cache() -> OrderedDict[tuple[str, Settings], Controller]:
    if not hasattr(_BUILT, "cache"):
        _BUILT.cache = OrderedDict()
    return _BUILT.cache


def _built_controller(settings: Settings, name: str) -> Controller:
    """This thread's controller ``name`` for ``settings``, built on first use.

    The few most recently used are kept (a campaign has one entry per controller).
    """
    cache = _thread_cache()
    key = (name, settings)
    ctrl = cache.pop(key, None)
    if ctrl is None:
        ctrl = make_controller(name, make_problem(settings), settings)
        while len(cache) >= _BUILT_MAX:
            close_controller(cache.popitem(last=False)[1])
    cache[key] = ctrl
    return ctrl


def _forget_controller(settings: Settings, name: str) -> None:
    """Drop a controller whose run raised: the next run builds a new one."""
    ctrl = _thread_cache().pop((name, settings), None)
    if ctrl is not None:
        close_controller(ctrl)


def _run_task(task: _Task) -> dict[str, Any]:
    """Run one closed loop and store it; return small figures (never raises ``Exception``)."""
    s = task.settings
    try:
        problem = make_problem(s)
        w = patient_parameters(problem, task.patient, s.sigma, seed=s.seed)
        ctrl = _built_controller(s, task.controller)
        try:
            ds = run_closed_loop(s, ctrl, w, seed=controller_seed(s.seed, task.patient))
        except Exception:
            _forget_controller(s, task.controller)
            raise
        tag_run(
            ds,
            controller=task.controller,
            patient=task.patient,
            study_seed=s.seed,
            settings_json=json.dumps(s.to_dict()),
        )
        failed_solves = run_metrics(ds)["failed_solves"]
        write_run(run_path(task.out_dir, task.controller, task.patient), ds)
        error_path(task.out_dir, task.controller, task.patient).unlink(missing_ok=True)
        return _result(task, None, failed_solves)
    except Exception as exc:
        err = _error_text(exc)
        _record_failure(task.out_dir, task.controller, task.patient, err, traceback.format_exc())
        return _result(task, err)


def _lost(task: _Task, exc: BaseException) -> dict[str, Any]:
    """The result of a task whose worker died: stored as a failed run."""
    err = f"worker lost: {_error_text(exc)}"
    _record_failure(task.out_dir, task.controller, task.patient, err, "")
    return _result(task, err)


# --------------------------------------------------------------------------- backends

_OnResult = Callable[[dict[str, Any]], None]


def _run_joblib(tasks: list[_Task], jobs: int, on_result: _OnResult) -> None:
    """Run the tasks in ``jobs`` loky processes (in this process for ``jobs=1``).

    A task never raises; only a worker process that dies (a crash in native code) breaks
    a round. Then the tasks whose file was written are done, and the others run again:
    in parallel if the round had made progress, else one at a time until the task that
    kills its worker is found, stored as failed, and the rest goes on in parallel.
    """
    from joblib import Parallel, delayed

    remaining = {t.key: t for t in tasks}
    isolate = False
    while remaining:
        batch = list(remaining.values())[:1] if isolate else list(remaining.values())
        before = len(remaining)
        try:
            results = Parallel(n_jobs=jobs, return_as="generator_unordered")(
                delayed(_run_task)(t) for t in batch
            )
            for res in results:
                remaining.pop((res["controller"], res["patient"]))
                on_result(res)
        except Exception as exc:  # a worker process died; the pool is gone
            for key, task in list(remaining.items()):
                # its file was written before the crash reached us: the run is done
                if run_path(task.out_dir, *key).exists():
                    remaining.pop(key)
                    on_result(_result(task, None, _stored_failed_solves(task)))
            if isolate:
                if batch[0].key in remaining:  # alone, it killed its worker
                    remaining.pop(batch[0].key)
                    on_result(_lost(batch[0], exc))
                    isolate = False
            elif len(remaining) == before:
                isolate = True


def _stored_failed_solves(task: _Task) -> int:
    try:
        return int(run_metrics(read_run(run_path(task.out_dir, *task.key)))["failed_solves"])
    except Exception:  # pragma: no cover - unreadable file: counted at summary time
        return 0


def _run_dask(tasks: list[_Task], address: str, on_result: _OnResult) -> None:
    from dask.distributed import Client, as_completed

    token = uuid.uuid4().hex[:8]
    keys = [f"snmpc-run-{t.controller}-{t.patient}-{token}" for t in tasks]
    by_key = dict(zip(keys, tasks, strict=True))
    with Client(address) as client:
        futures = client.map(_run_task, tasks, key=keys, pure=False)
        for fut in as_completed(futures):
            task = by_key[fut.key]
            try:
                res = fut.result()
            except Exception as exc:  # the worker died (KilledWorker, ...)
                res = _lost(task, exc)
            fut.release()
            on_result(res)


def _run_dask_local(tasks: list[_Task], n_workers: int, on_result: _OnResult) -> None:
    from dask.distributed import LocalCluster

    cluster = LocalCluster(
        n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None
    )
    try:
        _run_dask(tasks, cluster.scheduler_address, on_result)
    finally:
        cluster.close()


# --------------------------------------------------------------------------- campaign


def _settings_diff(stored: dict[str, Any], given: dict[str, Any]) -> list[str]:
    given = json.loads(json.dumps(given))
    return sorted(k for k in set(stored) | set(given) if stored.get(k, None) != given.get(k, None))


def _read_manifest(out: Path) -> dict[str, Any]:
    path = out / CAMPAIGN_FILE
    try:
        with open(path, encoding="utf-8") as fh:
            manifest = json.load(fh)
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read the campaign file {path}: {exc}") from exc
    if not isinstance(manifest, dict) or not isinstance(manifest.get("settings"), dict):
        raise ValueError(f"{path} is not a campaign file (no 'settings')")
    return manifest


def _holds_files(out: Path) -> bool:
    return out.is_dir() and any(not p.name.endswith(".tmp") for p in out.iterdir())


def _check_out_dir(out: Path, settings: Settings, resume: bool) -> None:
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
    diff = _settings_diff(_read_manifest(out)["settings"], settings.to_dict())
    if diff:
        if resume:
            raise ValueError(
                f"cannot resume the campaign in {out}: its stored settings differ from the "
                f"given ones in {', '.join(diff)}"
            )
        raise ValueError(
            f"out_dir {out} holds a campaign with different settings ({', '.join(diff)}); "
            "choose another folder"
        )


def _validate(
    settings: Any,
    controllers: Any,
    n_patients: Any,
    out_dir: Any,
    jobs: Any,
    scheduler: Any,
    dask_local: Any,
    resume: Any,
    progress: Any,
) -> tuple[str, ...]:
    if not isinstance(settings, Settings):
        raise TypeError(f"settings must be a Settings, got {type(settings).__name__}")
    names = check_names("controllers", controllers)
    for name in names:
        check_choice("controller", name, CONTROLLERS)
    check_positive_int("n_patients", n_patients)
    check_positive_int("jobs", jobs)
    if not isinstance(out_dir, str | os.PathLike) or not str(out_dir):
        raise TypeError(f"out_dir must be a path, got {out_dir!r}")
    if scheduler is not None and dask_local is not None:
        raise ValueError("give at most one of scheduler and dask_local")
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
        raise ValueError(f"scheduler must be a Dask scheduler address, got {scheduler!r}")
    if dask_local is not None:
        check_positive_int("dask_local", dask_local)
    if (scheduler is not None or dask_local is not None) and jobs != 1:
        raise ValueError("jobs applies to the joblib backend only; with Dask leave jobs=1")
    for name, flag in (("resume", resume), ("progress", progress)):
        if not isinstance(flag, bool):
            raise TypeError(f"{name} must be True or False, got {flag!r}")
    return names


def run_campaign(
    settings: Settings,
    controllers: Sequence[str],
    n_patients: int,
    out_dir: str | os.PathLike[str],
    *,
    jobs: int = 1,
    scheduler: str | None = None,
    dask_local: int | None = None,
    resume: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Run every controller on patients ``0 .. n_patients-1`` and store each run.

    Parameters
    ----------
    settings : Settings
        Settings of every run; ``settings.seed`` is the study seed.
    controllers : sequence of str
        Names from :data:`snmpc._experiment.CONTROLLERS`, distinct.
    n_patients : int
        Number of (paired) patients, >= 1.
    out_dir : path-like
        Campaign folder (see :mod:`snmpc._storage` for its layout). A folder that already
        holds files must hold a campaign with the same settings; with ``resume=False`` its
        runs are computed again and replaced.
    jobs : int, default 1
        joblib (loky) worker processes; 1 runs in this process.
    scheduler : str, optional
        Address of a running Dask scheduler (instead of joblib).
    dask_local : int, optional
        Start a local Dask cluster of that many single-threaded worker processes, closed
        at the end (instead of joblib).
    resume : bool, default False
        Keep the runs already stored (their file exists) and compute only the others;
        runs stored as failed are tried again. The settings must equal the stored ones;
        ``controllers`` and ``n_patients`` may differ (to extend a campaign).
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
    the controller and counted in the run's ``success`` variable.
    """
    names = _validate(
        settings, controllers, n_patients, out_dir, jobs, scheduler, dask_local, resume, progress
    )
    out = Path(out_dir)
    _check_out_dir(out, settings, resume)

    # --- from here on, files are written
    out.mkdir(parents=True, exist_ok=True)
    remove_temporaries(out)
    manifest = {
        "settings": settings.to_dict(),
        "controllers": list(names),
        "n_patients": int(n_patients),
        "snmpc_version": snmpc_version(),
    }
    atomic_write(out / CAMPAIGN_FILE, json.dumps(manifest, indent=2))
    for stale in (SUMMARY_FILE, RUNS_CSV):
        (out / stale).unlink(missing_ok=True)
    grid = [(c, i) for i in range(n_patients) for c in names]
    if resume:
        done = finished_runs(out)
    else:
        done = set()
        for c, i in grid:  # start over: no stale file may be taken for this campaign's
            run_path(out, c, i).unlink(missing_ok=True)
            error_path(out, c, i).unlink(missing_ok=True)
    tasks = [_Task(settings, c, i, str(out.resolve())) for c, i in grid if (c, i) not in done]

    from tqdm.auto import tqdm

    counts = {"failed_runs": 0, "failed_solves": 0}
    with tqdm(
        total=len(grid),
        initial=len(grid) - len(tasks),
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

        if tasks:
            if scheduler is not None:
                _run_dask(tasks, scheduler, on_result)
            elif dask_local is not None:
                _run_dask_local(tasks, dask_local, on_result)
            else:
                _run_joblib(tasks, jobs, on_result)
    return summarize(out)


# --------------------------------------------------------------------------- summaries


def _finite(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _mean(a: np.ndarray) -> float | None:
    return _finite(np.mean(a)) if a.size else None


def summarize_runs(runs: Sequence[xr.Dataset], *, failed_runs: int = 0) -> dict[str, Any]:
    """Summary of one controller's runs (the figures of the paper's Section 4.3).

    Parameters
    ----------
    runs : sequence of xarray.Dataset
        Run Datasets (from :func:`snmpc.simulate` or read back); may be empty.
    failed_runs : int, default 0
        Runs of this controller that raised (they have no Dataset).

    Returns
    -------
    dict
        ``n_runs``; ``violation_rate`` — share of runs whose plant trajectory violates a
        constraint by more than ``VIOLATION_TOL`` (1e-4); ``solve_ms_mean`` and
        ``solve_ms_std`` — mean and (population) standard deviation, in ms, of the final
        optimization's time over *all* updates of all runs (``solve_time``);
        ``update_ms_mean``, ``batch_ms_mean``, ``clustering_ms_mean`` — means over all
        updates; ``failed_solves`` (total); ``failed_runs``; ``n_updates`` (total); and for
        the cancer example ``terminal_tumor_median``, ``terminal_tumor_frac_below_0.01``
        and ``min_lymphocytes_median``. Figures of an empty list are ``None``.
    """
    runs = list(runs)
    for r in runs:
        if not isinstance(r, xr.Dataset):
            raise TypeError(f"runs must be xarray Datasets, got {type(r).__name__}")
    failed_runs = int(failed_runs)
    if failed_runs < 0:
        raise ValueError(f"failed_runs must be >= 0, got {failed_runs}")
    metrics = [run_metrics(r) for r in runs]

    def cat(var: str) -> np.ndarray:
        if not runs:
            return np.empty(0)
        return np.concatenate([np.asarray(r[var].values, dtype=float).ravel() for r in runs])

    solve_ms = cat("solve_time") * 1e3
    out: dict[str, Any] = {
        "n_runs": len(runs),
        "violation_rate": _mean(np.array([m["violated"] for m in metrics])),
        "solve_ms_mean": _mean(solve_ms),
        "solve_ms_std": _finite(np.std(solve_ms)) if solve_ms.size else None,
        "update_ms_mean": _mean(cat("update_time") * 1e3),
        "batch_ms_mean": _mean(cat("batch_time") * 1e3),
        "clustering_ms_mean": _mean(cat("clustering_time") * 1e3),
        "failed_solves": int(sum(m["failed_solves"] for m in metrics)),
        "failed_runs": failed_runs,
        "n_updates": int(sum(m["n_updates"] for m in metrics)),
    }
    if runs and all("terminal_tumor" in m for m in metrics):
        tumor = np.array([m["terminal_tumor"] for m in metrics])
        lympho = np.array([m["min_lymphocytes"] for m in metrics])
        out["terminal_tumor_median"] = _finite(np.median(tumor))
        out[f"terminal_tumor_frac_below_{TUMOR_SMALL:g}"] = _finite(np.mean(tumor < TUMOR_SMALL))
        out["min_lymphocytes_median"] = _finite(np.median(lympho))
    return out


@dataclass
class _Stored:
    """What a campaign folder holds, read back."""

    out: Path
    settings: dict[str, Any]
    controllers: list[str]
    n_patients: int
    runs: dict[str, dict[int, xr.Dataset]]
    errors: dict[str, dict[int, str]]

    def missing(self, controller: str) -> int:
        have = set(self.runs[controller]) | set(self.errors[controller])
        return sum(i not in have for i in range(self.n_patients))


def _collect(out_dir: str | os.PathLike[str]) -> _Stored:
    out = Path(out_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"no campaign folder {out}")
    if (out / CAMPAIGN_FILE).is_file():
        manifest = _read_manifest(out)
        controllers = list(manifest["controllers"])
        n_patients = int(manifest["n_patients"])
        settings = manifest["settings"]
    else:  # a bare runs/ folder: take what is there
        pairs = finished_runs(out)
        for f in (out / RUNS_DIR).glob("*/patient_*.error.json"):
            rec = read_error(f)
            if rec is not None:
                pairs.add((f.parent.name, int(rec["patient"])))
        if not pairs:
            raise FileNotFoundError(f"{out} holds no {CAMPAIGN_FILE} and no stored run")
        controllers = [c for c in CONTROLLERS if any(p[0] == c for p in pairs)]
        controllers += sorted({p[0] for p in pairs} - set(controllers))
        n_patients = max(p[1] for p in pairs) + 1
        settings = {}
    runs: dict[str, dict[int, xr.Dataset]] = {c: {} for c in controllers}
    errors: dict[str, dict[int, str]] = {c: {} for c in controllers}
    for c in controllers:
        for i in range(n_patients):
            path = run_path(out, c, i)
            if path.is_file():
                runs[c][i] = read_run(path)
                continue
            rec = read_error(error_path(out, c, i))
            if rec is not None:
                errors[c][i] = str(rec.get("error", "unknown error"))
    if not settings:
        some = next((r for rr in runs.values() for r in rr.values()), None)
        if some is not None and "settings_json" in some.attrs:
            settings = json.loads(some.attrs["settings_json"])
    return _Stored(out, settings, controllers, n_patients, runs, errors)


def _summarize_stored(st: _Stored, write: bool) -> dict[str, Any]:
    rows: list[dict[str, Any]] = []
    per_controller: dict[str, Any] = {}
    for c in st.controllers:
        for i in range(st.n_patients):
            if i in st.runs[c]:
                rows.append({"controller": c, "patient": i, **run_metrics(st.runs[c][i])})
                rows[-1]["error"] = ""
            elif i in st.errors[c]:
                rows.append({"controller": c, "patient": i, "error": st.errors[c][i]})
        patients = sorted(st.runs[c])
        summary = summarize_runs([st.runs[c][i] for i in patients], failed_runs=len(st.errors[c]))
        summary["n_missing"] = st.missing(c)
        per_controller[c] = summary
    result = {
        "settings": st.settings,
        "n_patients": st.n_patients,
        "controllers": per_controller,
    }
    if write:
        columns = ["controller", "patient"]
        for row in rows:
            columns += [k for k in row if k not in columns and k != "error"]
        table = pd.DataFrame(rows, columns=[*columns, "error"])
        atomic_write(st.out / RUNS_CSV, table.to_csv(index=False))
        atomic_write(st.out / SUMMARY_FILE, json.dumps(result, indent=2, allow_nan=False) + "\n")
    return result


def summarize(out_dir: str | os.PathLike[str], *, write: bool = True) -> dict[str, Any]:
    """Rebuild a campaign's per-run table and summary from its stored runs.

    Parameters
    ----------
    out_dir : path-like
        Campaign folder. Its ``campaign.json`` names the controllers and the number of
        patients; without it, whatever runs are stored are taken.
    write : bool, default True
        Write ``out_dir/runs.csv`` (one row per stored run: controller, patient, every
        key of :func:`snmpc._experiment.run_metrics`, error — empty for a finished run)
        and ``out_dir/summary.json``, both atomically.

    Returns
    -------
    dict
        ``{"settings": ..., "n_patients": ..., "controllers": {name: summary}}``, each
        summary from :func:`summarize_runs` plus ``n_missing`` (runs neither finished nor
        failed, e.g. of an interrupted campaign).
    """
    return _summarize_stored(_collect(out_dir), write)
