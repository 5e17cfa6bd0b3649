"""Sweeps: one campaign per point of a grid of settings, their summaries as one dataset.

A sweep runs the same study at every point of a grid of experiment settings (for
instance ``n_clusters x n_samples x buffer_batches``): each point is a campaign of its
own, in ``DIR/points/<name>=<value>,.../``, stored, resumable and run on joblib or Dask
as any campaign is. The runs are paired across points: run ``k`` of every point has the
same true plant and initial state (the study seed fixes them), so that two points are
compared plant by plant. Only the summaries are kept in memory (a few hundred floats
per point and controller); ``DIR/sweep.nc`` gathers them into one xarray dataset with a
dimension per grid parameter and one for the controllers, each summary figure a
variable, its 95 % interval as ``<figure>_ci95_low`` and ``<figure>_ci95_high``.

:func:`recommend` applies a documented selection rule to the dataset, and
:func:`plot_sweep` draws each figure against each parameter and the trade-off of
closed-loop cost, violations and update time.
"""

from __future__ import annotations

import itertools
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from .._settings import declarations
from .._settings import names as names_of
from ._campaign import check_campaign, run_campaign
from ._experiment import SETTABLE, Experiment, controller_settings
from ._folder import check_out_dir
from ._storage import atomic_write, folder_lock

__all__ = [
    "SWEEP_FILE", "Grid", "run_sweep", "load_sweep", "recommend", "plot_sweep", "runs_to_show",
    "check_rule", "settings_apart",
]  # fmt: skip

#: The dataset of a sweep, in its folder.
SWEEP_FILE = "sweep.nc"
#: The description of a sweep (grid, controllers, runs, seed), in its folder.
SWEEP_JSON = "sweep.json"
#: Settings a grid may not vary: they define the study, not a controller's tuning.
_NOT_GRIDDED = {"name", "description", "time_unit", "run_label", "typical_by", "x0"}


@dataclass(frozen=True)
class Grid:
    """The points of a sweep: every combination of the values of each setting.

    Parameters
    ----------
    axes : mapping of str to sequence
        Per experiment setting (``n_clusters``, ``n_samples``, ``buffer_batches``,
        ``eps_g``, ...), its values, distinct and at least one; the order of the
        settings is the order of the dataset's dimensions.
    """

    axes: Mapping[str, Sequence[Any]]

    def __post_init__(self) -> None:
        if not isinstance(self.axes, Mapping) or not self.axes:
            raise ValueError(f"a grid needs at least one setting, got {self.axes!r}")
        clean: dict[str, tuple[Any, ...]] = {}
        for name, values in self.axes.items():
            if name not in SETTABLE or name in _NOT_GRIDDED:
                allowed = ", ".join(s for s in SETTABLE if s not in _NOT_GRIDDED)
                raise ValueError(f"cannot sweep {name!r}: a grid varies one of {allowed}")
            if isinstance(values, np.ndarray):
                values = values.tolist()
            if isinstance(values, (str, bytes)) or not isinstance(values, Sequence):
                values = (values,)
            values = tuple(v.item() if isinstance(v, np.generic) else v for v in values)
            if not values:
                raise ValueError(f"grid setting {name!r} has no value")
            for v in values:
                if not isinstance(v, (bool, int, float, str)):
                    raise ValueError(
                        f"grid setting {name!r}: {v!r} is not a number or a string (a "
                        "sweep's coordinates are scalars)"
                    )
            if len(set(map(repr, values))) != len(values):
                raise ValueError(f"grid setting {name!r} repeats a value: {list(values)}")
            clean[name] = values
        object.__setattr__(self, "axes", clean)
        folders = [Grid.folder(p) for p in self.points()]
        if len(set(folders)) != len(folders):  # pragma: no cover - repr is injective here
            raise ValueError("two grid points would share a folder name")

    @property
    def names(self) -> list[str]:
        """The settings varied, in order."""
        return list(self.axes)

    @property
    def shape(self) -> tuple[int, ...]:
        """Values per setting."""
        return tuple(len(v) for v in self.axes.values())

    def points(self) -> list[dict[str, Any]]:
        """Every point, the last setting varying fastest."""
        return [
            dict(zip(self.axes, combo, strict=True))
            for combo in itertools.product(*self.axes.values())
        ]

    @staticmethod
    def folder(point: Mapping[str, Any]) -> str:
        """The campaign folder name of a point: ``name=value,...``."""
        return ",".join(f"{k}={_text(v)}" for k, v in point.items())


def _text(v: Any) -> str:
    text = repr(v) if isinstance(v, float) else str(v)  # repr: distinct floats, distinct names
    return "".join(c if c.isalnum() or c in "._-+" else "_" for c in text)


def run_sweep(
    experiment: Experiment,
    grid: Grid | Mapping[str, Sequence[Any]],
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
) -> xr.Dataset:
    """Run a campaign at every point of ``grid`` and gather their summaries.

    A controller runs once for all the points that differ only in settings it does not
    use (a built-in controller uses those its class takes and those of the study as a
    whole; one of the experiment's own may use any): ``full`` over a grid of
    ``n_clusters`` runs at the first point only, and its figures stand at every point.
    The dataset's attribute ``sweep`` (and ``sweep.json``) names, under ``shared``, the
    point each such controller's runs come from.

    Parameters
    ----------
    experiment : Experiment
        The study; each point is ``experiment.replace(**point)``.
    grid : Grid or mapping of str to sequence
        The settings varied and their values.
    controllers : sequence of str
        The controllers of every point (as :func:`run_campaign` takes them).
    n_runs : int
        Runs per controller and point, the same plants at every point.
    out_dir : path-like
        The sweep's folder: ``sweep.json``, ``points/<point>/`` (one campaign each)
        and, at the end, ``sweep.nc``.
    seed : int, default 0
        Study seed, the same at every point (the runs are paired across points).
    jobs, scheduler, dask_local
        Where each campaign runs (see :func:`run_campaign`).
    resume : bool, default False
        Keep the runs already stored and compute only the others; the grid may grow.
    progress : bool, default True
        Show each campaign's progress bar.

    Returns
    -------
    xarray.Dataset
        The summaries, as written to ``out_dir/sweep.nc``.

    Raises
    ------
    ValueError, TypeError
        For a bad grid, setting value or argument, or a point folder that cannot hold
        its campaign (another study, or in use); raised before anything is written,
        since every point's experiment and folder is checked first.
    """
    grid = grid if isinstance(grid, Grid) else Grid(grid)
    if not isinstance(experiment, Experiment):
        raise TypeError(f"experiment must be an Experiment, got {type(experiment).__name__}")
    # what every point's campaign would refuse of its arguments, refused once first
    names = list(
        check_campaign(
            experiment, controllers, n_runs, out_dir, seed, jobs, scheduler, dask_local,
            resume, progress,
        )
    )  # fmt: skip
    # Every point is validated (Experiment checks its settings) before any work starts.
    studies = []
    for point in grid.points():
        try:
            studies.append((point, experiment.replace(**point)))
        except (ValueError, TypeError) as exc:
            raise type(exc)(f"grid point {Grid.folder(point)}: {exc}") from None
    runs_at, shared = _plan(experiment, grid, names)
    out = Path(out_dir)
    description = {
        "experiment": experiment.name,
        "grid": {k: list(v) for k, v in grid.axes.items()},
        "controllers": names,
        "n_runs": n_runs,
        "seed": int(seed),
        "shared": shared,
    }
    _check_folder(out, description, resume)
    out.mkdir(parents=True, exist_ok=True)
    # The sweep holds its own folder, not only the point it runs: a second sweep into
    # a folder in use is refused here, before it rewrites the description of the first.
    with folder_lock(out, "snmpc sweep"):
        _check_folder(out, description, resume)  # again: the folder is ours now
        # and every point: sweep.json says what the folder holds only once each point's
        # campaign has passed the checks that would refuse it
        _check_points(out, studies, runs_at, int(seed), resume)
        atomic_write(out / SWEEP_JSON, json.dumps(description, indent=2, default=repr) + "\n")
        # until this sweep ends, no dataset: an older one would pass for its result
        (out / SWEEP_FILE).unlink(missing_ok=True)
        summaries: dict[str, dict[str, Any]] = {}
        for point, study in studies:
            here = Grid.folder(point)
            folder = out / "points" / here
            summaries[here] = {}
            if runs_at[here]:
                summary = run_campaign(
                    study, runs_at[here], n_runs, folder, seed=seed, jobs=jobs,
                    scheduler=scheduler, dask_local=dask_local,
                    resume=resume and (folder / "campaign.json").is_file(), progress=progress,
                )  # fmt: skip
                summaries[here] = summary["controllers"]
        for here in summaries:
            for name, source in shared.get(here, {}).items():
                summaries[here][name] = summaries[source][name]
        ds = _dataset(grid, names, summaries, description)
        atomic_write(out / SWEEP_FILE, ds.to_netcdf())
    return ds


def _check_points(
    out: Path,
    studies: list[tuple[dict[str, Any], Experiment]],
    runs_at: Mapping[str, Sequence[str]],
    seed: int,
    resume: bool,
) -> None:
    """Refuse the sweep when a point's folder cannot hold its campaign: it holds another
    study, or another process is using it (a campaign run into it directly)."""
    for point, study in studies:
        here = Grid.folder(point)
        folder = out / "points" / here
        if not runs_at[here] or not folder.exists():
            continue
        try:
            check_out_dir(folder, study, seed, resume and (folder / "campaign.json").is_file())
            with folder_lock(folder, "snmpc sweep"):  # in use by a campaign: refused
                pass
        except ValueError as exc:
            raise ValueError(f"grid point {here}: {exc}") from None


#: The settings every run depends on whatever its controller: what the study itself
#: reads (the sampling periods a plan is applied, the evaluation and its certificate,
#: whose level ``eps_g`` the back-off is also calibrated for).
_STUDY_WIDE = ("apply_steps", "eps_g", *names_of("evaluation"))


def settings_apart(experiment: Experiment, controller: str) -> frozenset[str]:
    """The settings that change nothing of a controller's runs in ``experiment``.

    A built-in controller's runs depend on the settings its class takes (its
    signature's keywords) and on those the study reads for every controller (the
    application of a plan, the evaluation, the risk level ``eps_g``); every other
    declared setting leaves its runs as they are. A controller of the experiment's own,
    or a built-in one built otherwise than as its class, may read any setting: none is
    apart.

    Parameters
    ----------
    experiment : Experiment
        The study.
    controller : str
        One of ``experiment.controller_names``.

    Returns
    -------
    frozenset of str
        Declared settings a grid may vary without changing that controller's runs.
    """
    takes = controller_settings(controller)  # None for one of the experiment's own
    if takes is None:
        return frozenset()
    return frozenset(s for s in declarations() if s not in takes and s not in _STUDY_WIDE)


def _plan(
    experiment: Experiment, grid: Grid, names: Sequence[str]
) -> tuple[dict[str, list[str]], dict[str, dict[str, str]]]:
    """Which controllers run at each point, and for the others the point they share.

    A controller runs at the first point (in the grid's order) of each combination of
    the grid settings it depends on; at the other points of that combination its runs
    would be the same plants under the same controller, bit for bit.
    """
    runs_at: dict[str, list[str]] = {}
    shared: dict[str, dict[str, str]] = {}
    first: dict[tuple[str, tuple[Any, ...]], str] = {}
    apart = {name: settings_apart(experiment, name) for name in names}
    for point in grid.points():
        here = Grid.folder(point)
        runs_at[here] = []
        for name in names:
            key = (name, tuple((k, repr(v)) for k, v in point.items() if k not in apart[name]))
            if key in first:
                shared.setdefault(here, {})[name] = first[key]
            else:
                first[key] = here
                runs_at[here].append(name)
    return runs_at, shared


def _check_folder(out: Path, description: dict[str, Any], resume: bool) -> None:
    stored = out / SWEEP_JSON
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir {str(out)!r} is a file, not a folder")
    if not stored.is_file():
        return
    old = json.loads(stored.read_text())
    same = {k: old.get(k) == description[k] for k in ("experiment", "seed")}
    if not all(same.values()):
        what = ", ".join(k for k, ok in same.items() if not ok)
        raise ValueError(f"{str(out)!r} holds a sweep of another {what}: give another out_dir")
    # what the user asked for; which points share a controller's runs follows from it
    asked = ("grid", "controllers", "n_runs")
    if not resume and any(old.get(k) != description[k] for k in asked):
        raise ValueError(
            f"{str(out)!r} holds another sweep (grid, controllers or runs differ): give "
            "resume=True to extend it, or another out_dir"
        )


def _dataset(
    grid: Grid,
    controllers: list[str],
    summaries: dict[str, dict[str, dict[str, Any]]],
    description: dict[str, Any],
) -> xr.Dataset:
    """One variable per numeric summary figure, over the grid and the controllers."""
    shape = (*grid.shape, len(controllers))
    data: dict[str, np.ndarray] = {}
    for index in itertools.product(*(range(n) for n in grid.shape)):
        point = {k: grid.axes[k][i] for k, i in zip(grid.names, index, strict=True)}
        per_controller = summaries[Grid.folder(point)]
        for j, name in enumerate(controllers):
            for key, value in per_controller.get(name, {}).items():
                for var, v in _numbers(key, value):
                    if var not in data:
                        data[var] = np.full(shape, np.nan)
                    data[var][(*index, j)] = v
    dims = (*grid.names, "controller")
    coords: dict[str, Any] = {k: list(v) for k, v in grid.axes.items()}
    coords["controller"] = controllers
    ds = xr.Dataset({k: (dims, v) for k, v in sorted(data.items())}, coords=coords)
    ds.attrs["sweep"] = json.dumps(description, default=repr)
    return ds


def _numbers(key: str, value: Any) -> list[tuple[str, float]]:
    if isinstance(value, (int, float)):  # bool too
        return [(key, float(value))]
    if value is None and not key.endswith("_ci95"):
        return [(key, math.nan)]
    if key.endswith("_ci95"):
        low, high = (math.nan, math.nan) if value is None else value
        return [(f"{key}_low", float(low)), (f"{key}_high", float(high))]
    return []


def load_sweep(out_dir: str | os.PathLike[str]) -> xr.Dataset:
    """The dataset of a finished sweep (``out_dir/sweep.nc``), loaded in memory.

    Parameters
    ----------
    out_dir : path-like
        The sweep's folder.

    Returns
    -------
    xarray.Dataset
        Its summaries, over the grid and the controllers.

    Raises
    ------
    FileNotFoundError
        If the folder holds no finished sweep.
    """
    path = Path(out_dir) / SWEEP_FILE
    if not path.is_file():
        raise FileNotFoundError(f"no {SWEEP_FILE} in {str(out_dir)!r}: run the sweep first")
    with xr.open_dataset(path) as ds:
        return ds.load()


def _grid_names(ds: xr.Dataset) -> list[str]:
    return [str(d) for d in ds.dims if d != "controller"]


def recommend(
    ds: xr.Dataset,
    *,
    eps: float,
    controller: str = "clustered",
    reference: str = "full",
    cost_within: float = 0.05,
    budget_ms: float | None = None,
    criterion: str = "step",
) -> dict[str, Any]:
    """The smallest grid point that meets the chance constraint at a near-best cost.

    The rule, point by point, for ``controller``:

    1. **violations**: the upper end of the 95 % interval of the violation figure is at
       most ``eps`` -- with ``criterion="step"`` the worst sampling period's share of
       violating plants (``step_violation_rate_max``, the closed-loop estimate of the
       chance constraint), with ``"run"`` the share of runs that ever violate;
    2. **cost**: the median closed-loop cost is at most ``(1 + cost_within)`` times
       the ``reference`` controller's at the same point when the sweep has it, else
       times the smallest median cost of the points that pass rule 1 (the cost is
       taken as positive: lower is better);
    3. **time**: the mean update time is at most ``budget_ms`` (when given).

    Among the points that pass, the smallest one is recommended, comparing the values
    of the grid's settings in their order (the first setting first: with
    ``n_clusters`` then ``n_samples``, the fewest clusters, then the fewest samples).

    Parameters
    ----------
    ds : xarray.Dataset
        A sweep's dataset (:func:`run_sweep`, :func:`load_sweep`).
    eps : float
        The violation level asked for, in ``(0, 1)``: usually the controllers' ``eps_g``.
    controller : str, default "clustered"
        The controller being tuned.
    reference : str, default "full"
        The controller whose cost is the yardstick (every buffer sample a scenario).
    cost_within : float, default 0.05
        Relative cost margin allowed over the yardstick, >= 0.
    budget_ms : float, optional
        Largest mean update time, in ms.
    criterion : {"step", "run"}, default "step"
        Which violation figure rule 1 bounds.

    Returns
    -------
    dict
        ``point`` (the recommended settings, ``None`` when no point passes), ``rule``
        (the rule in words), ``evidence``: per point (its folder name) the figures,
        which rules it passes and ``text``, the verdict in words (a point without a
        cost to compare with says so instead of showing a NaN), and ``runs_needed``
        (the fewest runs without a violation whose 95 % Clopper-Pearson upper bound is
        at most ``eps``: fewer cannot pass rule 1).

    Raises
    ------
    ValueError
        If ``eps``, ``cost_within``, ``budget_ms``, ``criterion`` or ``controller``
        is bad.
    """
    names = [str(c) for c in ds["controller"].values]
    figure = check_rule(eps, cost_within, budget_ms, criterion, controller, names)
    grid = _grid_names(ds)
    sel = ds.sel(controller=controller)
    ref = ds.sel(controller=reference) if reference in names else None
    rows = []
    for index in itertools.product(*(range(ds.sizes[g]) for g in grid)):
        at = dict(zip(grid, index, strict=True))
        point = {g: ds[g].values[i].item() for g, i in at.items()}
        here = sel.isel(at)
        row = {
            "point": point,
            "violation_upper": float(here[figure]),
            "cost": float(here["closed_loop_cost_median"]),
            "update_ms": float(here["update_ms_mean"]),
            "reference_cost": float(ref.isel(at)["closed_loop_cost_median"]) if ref else math.nan,
        }
        rows.append(row)
    passes_violation = [r["violation_upper"] <= eps for r in rows]
    finite = [r["cost"] for r, ok in zip(rows, passes_violation, strict=True)
              if ok and math.isfinite(r["cost"])]  # fmt: skip
    best = min(finite, default=math.nan)
    for r, ok in zip(rows, passes_violation, strict=True):
        yardstick = r["reference_cost"] if math.isfinite(r["reference_cost"]) else best
        r["yardstick"] = yardstick
        r["violations_ok"] = bool(ok)
        r["cost_ok"] = bool(
            math.isfinite(yardstick) and r["cost"] <= yardstick + cost_within * abs(yardstick)
        )
        r["time_ok"] = bool(budget_ms is None or r["update_ms"] <= budget_ms)
        r["passes"] = r["violations_ok"] and r["cost_ok"] and r["time_ok"]
        r["text"] = _evidence_text(r, reference, ref is not None, budget_ms is not None)
    chosen = next((r["point"] for r in _smallest_first(rows, grid) if r["passes"]), None)
    rule = (
        f"{controller}: upper 95 % bound of {figure[:-10]} <= {eps:g}; median "
        f"closed-loop cost <= (1 + {cost_within:g}) x "
        + (f"{reference}'s at the same point" if ref is not None else "the best passing point's")
        + (f"; mean update <= {budget_ms:g} ms" if budget_ms is not None else "")
        + f"; the smallest passing point by {', '.join(grid)}"
    )
    return {
        "point": chosen,
        "rule": rule,
        "evidence": {Grid.folder(r["point"]): r for r in rows},
        "runs_needed": runs_to_show(eps),
    }


def _evidence_text(r: Mapping[str, Any], reference: str, has_reference: bool, budget: bool) -> str:
    """One point's verdict in words: what it measured and which rule stops it.

    A point without a yardstick says why in words rather than comparing with NaN.
    """
    verdict = "ok" if r["violations_ok"] else "too high"
    parts = [f"violation upper {r['violation_upper']:.3f} ({verdict})"]
    cost, yardstick = r["cost"], r["yardstick"]
    what = "full-scenario" if reference == "full" else repr(reference)
    no_reference = "" if math.isfinite(r["reference_cost"]) else (
        f"no {what} reference at this point" if has_reference else
        f"no {what} reference in the sweep"
    )  # fmt: skip
    if not math.isfinite(cost):
        parts.append("no closed-loop cost (no finished run)")
    elif math.isfinite(yardstick):
        if not no_reference:
            whose = f"{reference}'s"
        elif has_reference:  # missing here only: the reader should know why
            whose = f"the best passing point's; {no_reference}"
        else:  # the rule says so once
            whose = "the best passing point's"
        parts.append(f"cost {cost:.4g} vs {yardstick:.4g} ({whose}: "
                     f"{'ok' if r['cost_ok'] else 'too high'})")  # fmt: skip
    else:
        parts.append(f"cost {cost:.4g}: {no_reference}, and no point meets the violation "
                     "bound to compare it with")  # fmt: skip
    time_verdict = "" if not budget else f" ({'ok' if r['time_ok'] else 'over budget'})"
    parts.append(f"update {r['update_ms']:.1f} ms{time_verdict}")
    return ", ".join(parts)


_RULE_FIGURES = {"step": "step_violation_rate_max_ci95_high", "run": "violation_rate_ci95_high"}


def check_rule(
    eps: Any,
    cost_within: Any,
    budget_ms: Any,
    criterion: Any,
    controller: str,
    controllers: Sequence[str],
) -> str:
    """Check the arguments of :func:`recommend`; the violation figure rule 1 bounds.

    Parameters
    ----------
    eps, cost_within, budget_ms, criterion, controller
        As :func:`recommend` takes them.
    controllers : sequence of str
        The controllers of the sweep.

    Returns
    -------
    str
        The dataset variable of the criterion's upper bound.

    Raises
    ------
    ValueError
        If an argument is bad, or ``controller`` is not among ``controllers``.
    """
    if not (isinstance(eps, (int, float)) and 0.0 < float(eps) < 1.0):
        raise ValueError(f"eps must be in (0, 1), got {eps!r}")
    if not (isinstance(cost_within, (int, float)) and cost_within >= 0):
        raise ValueError(f"cost_within must be >= 0, got {cost_within!r}")
    if budget_ms is not None and not (isinstance(budget_ms, (int, float)) and budget_ms > 0):
        raise ValueError(f"budget_ms must be > 0, got {budget_ms!r}")
    if criterion not in _RULE_FIGURES:
        raise ValueError(f"criterion must be 'step' or 'run', got {criterion!r}")
    if controller not in controllers:
        raise ValueError(
            f"the sweep has no controller {controller!r}: it has {', '.join(controllers)}"
        )
    return _RULE_FIGURES[criterion]


def _smallest_first(rows: list[dict[str, Any]], grid: list[str]) -> list[dict[str, Any]]:
    """The points by their values, the first setting first (listed order if not comparable)."""
    try:
        return sorted(rows, key=lambda r: tuple(r["point"][g] for g in grid))
    except TypeError:
        return rows


def runs_to_show(eps: float) -> int:
    """Runs without a violation needed before the 95 % interval's upper end is <= ``eps``.

    Parameters
    ----------
    eps : float
        The violation level, in ``(0, 1)``.

    Returns
    -------
    int
        The smallest ``n`` with the Clopper-Pearson upper bound of ``0 / n`` at most
        ``eps``: fewer runs cannot pass rule 1 of :func:`recommend`, whatever happens.
    """
    # The upper end of the two-sided 95 % interval of 0 / n is 1 - 0.025^(1/n).
    return math.ceil(math.log(0.025) / math.log(1.0 - eps) - 1e-9)


def plot_sweep(ds: xr.Dataset, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Figures of a sweep: each figure against each parameter, and the trade-offs.

    Parameters
    ----------
    ds : xarray.Dataset
        A sweep's dataset.
    out_dir : path-like
        Folder of the PNG files (created when missing).

    Returns
    -------
    list of pathlib.Path
        The files written: ``sweep_<figure>_vs_<parameter>.png`` (one line per
        controller and combination of the other parameters, with the 95 % interval
        where the figure has one) and ``sweep_tradeoff.png`` (median closed-loop cost
        against violations, the mean update time as colour, the points no other point
        beats in all three circled, each labelled with its controller and swept values).
    """
    from ._report import new_figure, save_figure

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    grid = _grid_names(ds)
    shown = [v for v in ("violation_rate", "step_violation_rate_max", "closed_loop_cost_median",
                         "update_ms_mean", "certified_share") if v in ds]  # fmt: skip
    files = []
    for figure in shown:
        for param in grid:
            fig = new_figure(figsize=(6, 4))
            ax = fig.add_subplot()
            others = [g for g in grid if g != param]
            for name in ds["controller"].values:
                sub = ds.sel(controller=name)
                for combo in itertools.product(*(range(ds.sizes[g]) for g in others)):
                    line = sub.isel(dict(zip(others, combo, strict=True)))
                    label = ", ".join([str(name), *(f"{g}={line[g].item()}" for g in others)])
                    x, y = line[param].values, line[figure].values
                    ax.plot(x, y, marker="o", label=label)
                    if f"{figure}_ci95_low" in line:
                        ax.fill_between(x, line[f"{figure}_ci95_low"].values,
                                        line[f"{figure}_ci95_high"].values, alpha=0.15)  # fmt: skip
            ax.set_xlabel(param)
            ax.set_ylabel(figure)
            ax.legend(fontsize=6)
            files.append(save_figure(fig, out / f"sweep_{figure}_vs_{param}.png"))
    files.append(_tradeoff_figure(ds, grid, out / "sweep_tradeoff.png"))
    return files


def _point_labels(ds: xr.Dataset, grid: list[str]) -> list[str]:
    """Per entry of a flattened figure (grid dimensions, then the controller), its label:
    the swept values, and the controller when the sweep has several."""
    names = [str(n) for n in ds["controller"].values]
    labels = []
    for index in itertools.product(*(range(ds.sizes[g]) for g in grid)):
        point = ", ".join(f"{g}={ds[g].values[i].item()}" for g, i in zip(grid, index, strict=True))
        labels += [f"{name}, {point}" if len(names) > 1 else point for name in names]
    return labels


#: Height of a point's label in the trade-off figure, in points (font size 6, and air).
_LABEL_PT = 8.0


def _tradeoff_figure(ds: xr.Dataset, grid: list[str], path: Path) -> Path:
    """Median cost against violations, coloured by update time, every point labelled."""
    from ._report import new_figure, save_figure

    order = [*grid, "controller"]
    cost = ds["closed_loop_cost_median"].transpose(*order).values.reshape(-1)
    viol = ds["violation_rate"].transpose(*order).values.reshape(-1)
    ms = ds["update_ms_mean"].transpose(*order).values.reshape(-1)
    labels = _point_labels(ds, grid)
    fig = new_figure(figsize=(8.5, 5.5))
    ax = fig.add_subplot()
    art = ax.scatter(viol, cost, c=ms, cmap="viridis")
    front = _pareto(np.stack([viol, cost, ms], axis=1))
    ax.scatter(viol[front], cost[front], s=120, facecolors="none", edgecolors="red",
               label="not beaten in cost, violations and time")  # fmt: skip
    fig.colorbar(art, ax=ax, label="update ms (mean)")
    finite = viol[np.isfinite(viol)]
    top = float(finite.max()) if finite.size else 0.0
    ax.set_xlim(-0.02, max(0.1, 1.25 * top))  # room for the labels; 0 not at an edge
    if finite.size and top == 0.0:
        ax.set_title("No point violates: the points differ in cost and time only",
                     fontsize="small")  # fmt: skip
    ax.set_xlabel("violation rate (share of runs)")
    ax.set_ylabel("closed-loop cost (median)")
    ax.legend(fontsize=7)
    _label_points(fig, ax, viol, cost, labels)
    return save_figure(fig, path)


def _label_points(fig: Any, ax: Any, x: np.ndarray, y: np.ndarray, labels: list[str]) -> None:
    """Label every point, the labels of nearby points stacked so that none hides another.

    Points at one place (a controller the grid does not touch) share one label; a label
    moved away from its point is joined to it by a thin line.
    """
    spots: dict[tuple[float, float], list[str]] = {}
    for a, b, text in zip(x, y, labels, strict=True):
        if math.isfinite(a) and math.isfinite(b):
            spots.setdefault((float(a), float(b)), []).append(text)
    ax.autoscale_view()
    to_points = 72.0 / fig.dpi
    placed: list[tuple[float, float, float]] = []  # x, bottom, top of each label, in points
    for (a, b), texts in sorted(spots.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        shown = texts[:4] + ([f"... {len(texts) - 4} more"] if len(texts) > 4 else [])
        px, py = (v * to_points for v in ax.transData.transform((a, b)))
        height = _LABEL_PT * len(shown)
        bottom = py
        for lx, lo, hi in placed:  # lift it above the labels it would overlap
            if abs(lx - px) < 120 and bottom < hi and bottom + height > lo:
                bottom = hi
        placed.append((px, bottom, bottom + height))
        ax.annotate(
            "\n".join(shown), (a, b), xytext=(5, bottom - py + 2), textcoords="offset points",
            fontsize=6, va="bottom",
            arrowprops={"arrowstyle": "-", "color": "0.6", "linewidth": 0.5}
            if bottom > py + 1 else None,
        )  # fmt: skip


def _pareto(values: np.ndarray) -> np.ndarray:
    """Rows that no other row beats in every column (lower is better), NaN rows out."""
    ok = np.all(np.isfinite(values), axis=1)
    keep = np.zeros(len(values), dtype=bool)
    for i in np.flatnonzero(ok):
        others = values[ok]
        beaten = np.any(np.all(others <= values[i], axis=1) & np.any(others < values[i], axis=1))
        keep[i] = not beaten
    return keep
