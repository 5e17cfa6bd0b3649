"""Monte Carlo campaigns: many runs of one experiment, several controllers, a file per run.

This module is the orchestration only: it checks the arguments and the folder before
anything is written, takes the folder, hands the tasks to a backend and ends with the
summary. A task's run and its files (:mod:`._task`), the backends (:mod:`._backends`),
the folder's identity and resume state (:mod:`._folder`) and the summaries
(:mod:`._summary`) live apart, each readable on its own.

A campaign of ``n_runs`` runs and a list of controllers is the grid of independent tasks
``(controller, index)``. Runs are *paired*: run ``i`` has the same true plant (and initial
state) under every controller, and the controller's own draws in that run come from
``controller_seed(seed, i)``. A run's result therefore depends only on the study seed and
the run index, never on the worker that computes it or on the order.

Backends: joblib (loky processes, ``jobs`` of them; ``jobs=1`` runs in-process), an
existing Dask scheduler (``scheduler=ADDRESS``; its workers must import the same snmpc and
see ``out_dir`` on a shared file system) or a local Dask cluster started and closed here
(``dask_local=N``).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._interrupt import interruptible
from . import _backends as backends
from ._experiment import Experiment
from ._folder import (
    CAMPAIGN_FILE,
    FORMAT,
    MAX_RUNS,
    SOURCE_COPY,
    Campaign,
    check_out_dir,
    load_campaign,
    prepare_runs,
)
from ._storage import atomic_write, folder_lock, record_path, remove_temporaries, snmpc_version
from ._summary import RUNS_CSV, SUMMARY_FILE, summarize, summarize_records
from ._task import Task, check_picklable, folder_lease

_log = logging.getLogger("snmpc")

__all__ = [
    "CAMPAIGN_FILE",
    "SUMMARY_FILE",
    "RUNS_CSV",
    "FORMAT",
    "SOURCE_COPY",
    "run_campaign",
    "summarize",
    "summarize_records",
    "load_campaign",
    "Campaign",
]


def check_campaign(
    experiment: Any,
    controllers: Any,
    n_runs: Any,
    out_dir: Any,
    seed: Any = 0,
    jobs: Any = 1,
    scheduler: Any = None,
    dask_local: Any = None,
    resume: Any = False,
    progress: Any = True,
) -> tuple[str, ...]:
    """Refuse the arguments of :func:`run_campaign` that could not run, before any work.

    What a campaign checks of its arguments alone (not of its folder): a sweep makes the
    same checks once, before its first point. The backend's are included: one of
    ``scheduler`` and ``dask_local`` at most, Dask installed when one is given, ``jobs``
    with joblib only, and an experiment that the backend can send to its workers.

    Parameters
    ----------
    experiment, controllers, n_runs, out_dir, seed, jobs, scheduler, dask_local, resume,
    progress
        As :func:`run_campaign` takes them.

    Returns
    -------
    tuple of str
        The controller names.

    Raises
    ------
    ValueError, TypeError
        Naming the first bad argument.
    """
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
    if (scheduler is not None or dask_local is not None) and not backends.has_dask():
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
    if scheduler is not None or dask_local is not None:
        check_picklable(experiment, "Dask")
    elif jobs != 1:
        check_picklable(experiment, f"joblib (jobs={jobs})")
    return names


def _manifest(experiment: Experiment, names: Sequence[str], n_runs: int, seed: int) -> str:
    return json.dumps(
        {
            "format": FORMAT,
            "experiment": experiment.to_dict(),
            "presentation": experiment.shown(),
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
        Campaign folder (its layout: the README's "Your own study"). A folder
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
    names = check_campaign(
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
    check_out_dir(out, experiment, seed, resume)
    manifest = _manifest(experiment, names, n_runs, seed)
    client = backends.connect(scheduler) if scheduler is not None else None
    try:
        # --- from here on, files are written
        out.mkdir(parents=True, exist_ok=True)
        with folder_lock(out, "snmpc campaign"):
            check_out_dir(out, experiment, seed, resume)  # again: the folder is ours now
            remove_temporaries(out)
            atomic_write(out / CAMPAIGN_FILE, manifest)
            _copy_source(experiment, out, resume)
            for stale in (SUMMARY_FILE, RUNS_CSV):
                (out / stale).unlink(missing_ok=True)
            done = prepare_runs(out, names, int(n_runs), resume)
            where = str(out.resolve())
            owner = os.getpid() if scheduler is None else None  # remote workers: no watch
            lease = folder_lease(out)
            todo = len(names) * int(n_runs) - done
            tasks = (
                Task(experiment, c, i, seed, where, owner, lease)
                for i in range(n_runs)
                for c in names
                if not (resume and record_path(out, c, i).is_file())
            )
            with interruptible():
                _run_all(tasks, todo, done, jobs, client, dask_local, progress)
            return summarize(out)
    finally:
        if client is not None:
            backends.close_client(client)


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


def _run_all(
    tasks: Iterable[Task],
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
            backends.run_dask(tasks, client, on_result)
        elif dask_local is not None:
            backends.run_dask_local(tasks, dask_local, on_result)
        else:
            backends.run_joblib(tasks, jobs, on_result)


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
