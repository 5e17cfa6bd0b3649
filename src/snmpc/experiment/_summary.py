"""The summaries of a campaign folder: ``runs.csv`` and ``summary.json``, rebuilt from the
run records alone.

Apart from the orchestration because a summary is made of a folder, whoever wrote it
and whether or not its campaign ended: the report and ``snmpc report`` make it without
running anything. The records are read one at a time, in run order, and the table is
written as they come: memory grows by a few floats per run, never by a run's Dataset,
and a campaign completed with ``resume=True`` ends with the same results as one that
never stopped.
"""

from __future__ import annotations

import csv
import json
import math
import os
from array import array
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from ._folder import (
    FORMAT,
    Campaign,
    bare_presentation,
    legacy_experiment,
    load_campaign,
    plant_names,
    record_of_file,
    run_file_name,
    stored_plants,
)
from ._stats import mcnemar, median_interval, rate_interval, ratio_interval, wilcoxon
from ._storage import (
    RUNS_DIR,
    DamagedRun,
    atomic_write,
    atomic_write_via,
    error_path,
    read_record,
    read_run,
    record_path,
    run_path,
    stored_runs,
    verified_record,
)

SUMMARY_FILE = "summary.json"
RUNS_CSV = "runs.csv"
#: Quantiles given for every distribution metric in the summaries.
QUANTILES = (0.1, 0.9)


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

    def __init__(
        self,
        metrics: Sequence[dict[str, Any]],
        constraints: Sequence[str],
        parameters: Sequence[str] = (),
    ) -> None:
        self.metrics = list(metrics)
        self.constraints = list(constraints)
        # per run, its plant's parameters (NaN where unknown): which plants violated
        self.plants: dict[str, array] = {p: array("d") for p in parameters}
        # per setting the controller derived, its smallest and largest value over the runs
        self.derived: dict[str, tuple[np.ndarray, np.ndarray]] = {}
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

    def add(
        self,
        index: int,
        record: dict[str, Any],
        plant: Sequence[float] | None = None,
        derived: dict[str, list[float]] | None = None,
    ) -> None:
        figures = record["metrics"]
        self.index.append(int(index))
        for k, column in enumerate(self.plants.values()):
            column.append(math.nan if plant is None else float(plant[k]))
        for name, values in (derived or {}).items():
            v = np.asarray(values, dtype=float)
            low, high = self.derived.get(name, (v, v))
            if low.shape == v.shape:
                self.derived[name] = (np.fmin(low, v), np.fmax(high, v))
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

    def plant(self, parameter: str) -> np.ndarray:
        """Per run (in the order of :attr:`index`), its plant's value of ``parameter``."""
        return np.frombuffer(self.plants[parameter], dtype=float)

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
        if self.derived:  # e.g. the back-off's delta: what a reader needs to rerun it
            out["derived"] = {
                name: {"min": low.tolist(), "max": high.tolist()}
                for name, (low, high) in self.derived.items()
            }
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
            # its distribution leaves them out: a cost that overflowed must not vanish
            out[f"{spec['name']}_not_finite"] = int(np.sum(~np.isfinite(values)))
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
        a campaign stores them); may be empty.
    metrics : sequence of dict, optional
        The distribution metrics to summarize (``name`` and ``thresholds``), from
        :meth:`snmpc.Experiment.shown`.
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
        ``m_median``, ``m_p10``, ``m_p90`` and ``m_frac_below_<t>`` per threshold, over
        the runs where ``m`` is a finite number, and ``m_not_finite``, the number of the
        other runs (a ``closed_loop_cost`` that overflowed float64 on the plant's
        trajectory, a metric that returned NaN). Figures of an empty list are ``None``.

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
class Stored:
    """A campaign folder read back: its description and, per controller, the summary so
    far of its finished runs, its failed runs and its damaged ones."""

    campaign: Campaign
    accumulators: dict[str, _Accumulator]
    errors: dict[str, dict[int, str]]
    damaged: dict[str, dict[int, str]]

    def missing(self, controller: str) -> int:
        have = len(self.accumulators[controller].index) + len(self.errors[controller])
        return self.campaign.n_runs - have - len(self.damaged[controller])

    def finished(self) -> int:
        """How many finished runs the folder holds, all controllers together."""
        return sum(len(acc.index) for acc in self.accumulators.values())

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


def _stored_indices(campaign: Campaign, controller: str) -> np.ndarray:
    """The run indices below ``n_runs`` that a controller's folder holds a file of, sorted.

    One pass over the folder that keeps 8 bytes per file, not its name: a scan's work
    grows with the runs stored, whatever ``n_runs`` its ``campaign.json`` says.
    """
    folder = campaign.out / RUNS_DIR / controller
    if not folder.is_dir():
        return np.empty(0, dtype=np.int64)
    name = run_file_name(campaign.label)
    found = array("q")
    with os.scandir(folder) as entries:
        for entry in entries:
            m = name.match(entry.name)
            if m is not None and int(m.group(2)) < campaign.n_runs:
                found.append(int(m.group(2)))
    return np.unique(np.frombuffer(found, dtype=np.int64))


def _files(campaign: Campaign, controller: str, index: int) -> dict[str, Path | None] | None:
    """The files of one run, by the names snmpc gives them."""
    out, label = campaign.out, campaign.label
    candidates = {
        "run": run_path(out, controller, index, label),
        "record": record_path(out, controller, index) if label == "run" else None,
        "error": error_path(out, controller, index, label),
    }
    found = {k: (p if p is not None and p.is_file() else None) for k, p in candidates.items()}
    return found if any(found.values()) else None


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


def scan(out_dir: str | os.PathLike[str], table: Any = None) -> Stored:
    """Read a campaign folder's description and the records of its runs, in run order.

    Each record is read once, added to its controller's summary and, with ``table`` (a
    ``csv.writer``), written as a row of ``runs.csv``; none is kept. A record that does
    not match its checksum is damaged: counted, named, and not summarized. A format-1
    folder has no records: each run file is read once and its figures computed with the
    experiment loaded again (:func:`snmpc.run_summary`'s only, if it cannot be).

    Beside the figures, each row carries the run's true parameters (``w_true_<name>``)
    and what its controller derived from its problem (``derived_<setting>[_<component>]``,
    e.g. the back-off's ``delta`` per constraint), from the record; a record written
    before it held the plant's parameters has them from the study, when that can be
    loaded again and still draws the same plants (:func:`stored_plants`).
    """
    campaign = load_campaign(out_dir)
    experiment = None
    if campaign.format != FORMAT:
        experiment = legacy_experiment(campaign)
        if experiment is not None:
            campaign.presentation = experiment.shown()
            campaign.experiment = {**campaign.experiment, **experiment.to_dict()}
    if not campaign.presentation.get("metrics"):
        stored = stored_runs(campaign.out)  # a folder of snmpc 0.1 without its experiment
        campaign.presentation = {**bare_presentation(stored), **campaign.presentation}
    columns = list(campaign.presentation.get("figures", []))
    metrics = list(campaign.presentation.get("metrics", []))
    constraints = list(campaign.presentation.get("constraints", []))
    parameters = plant_names(campaign)
    indices = {c: _stored_indices(campaign, c).tolist() for c in campaign.controllers}
    derived_columns = _derived_columns(campaign, indices, constraints)
    extra = [f"w_true_{p}" for p in parameters] + [name for name, _, _ in derived_columns]
    pending_rows: list[list[Any]] = []  # rows written once the columns are known
    reloaded: list[Any] = []  # the study loaded again for its plants, once, when needed

    def plant_of(index: int, record: dict[str, Any] | None) -> list[float] | None:
        w = None if record is None else record.get("w_true")
        if w is None and parameters:
            if not reloaded:
                reloaded.append(stored_plants(campaign))
            w = None if reloaded[0] is None else reloaded[0](index)
        if w is None or len(w) != len(parameters):
            return None
        return [float(v) for v in w]

    def extras(plant: list[float] | None, derived: dict[str, Any]) -> list[Any]:
        cells: list[Any] = [""] * len(parameters) if plant is None else list(plant)
        for _, name, k in derived_columns:
            values = derived.get(name)
            cells.append(values[k] if isinstance(values, list) and k < len(values) else "")
        return cells

    def row(
        controller: str,
        index: int,
        figures: dict[str, Any] | None,
        error: str,
        more: list[Any],
    ) -> None:
        if table is None:
            return
        if not columns and figures is not None:
            columns.extend(figures)
            table.writerow(["controller", "run", *columns, *extra, "error"])
            for r in pending_rows:
                table.writerow(r[:2] + [""] * len(columns) + r[2:])
            pending_rows.clear()
        if not columns:
            pending_rows.append([controller, index, *more, error])
            return
        values = ["" if figures is None or figures.get(k) is None else figures[k] for k in columns]
        table.writerow([controller, index, *values, *more, error])

    if table is not None and columns:
        table.writerow(["controller", "run", *columns, *extra, "error"])
    accumulators = {c: _Accumulator(metrics, constraints, parameters) for c in campaign.controllers}
    errors: dict[str, dict[int, str]] = {c: {} for c in campaign.controllers}
    damaged: dict[str, dict[int, str]] = {c: {} for c in campaign.controllers}
    for c in campaign.controllers:
        for i in indices[c]:
            files = _files(campaign, c, i)
            if files is None:
                continue
            record = None
            try:
                if campaign.format == FORMAT and files["record"] is not None:
                    record = verified_record(files["record"])
                    _check_size(files["run"], record)
                elif campaign.format != FORMAT and files["run"] is not None:
                    record = record_of_file(files["run"], experiment)
            except DamagedRun as exc:
                damaged[c][i] = str(exc)
                row(c, i, None, f"damaged: {exc}", extras(None, {}))
                continue
            if record is not None:
                plant, derived = plant_of(i, record), _derived(record)
                accumulators[c].add(i, record, plant, derived)
                row(c, i, record["metrics"], "", extras(plant, derived))
            elif files["error"] is not None:
                rec = read_record(files["error"]) or {}
                errors[c][i] = str(rec.get("error", "unknown error"))
                row(c, i, None, errors[c][i], extras(plant_of(i, None), {}))
    if table is not None and not columns:  # no finished run at all: the header alone
        table.writerow(["controller", "run", *extra, "error"])
        for r in pending_rows:
            table.writerow(r)
    return Stored(campaign, accumulators, errors, damaged)


def _derived(record: dict[str, Any]) -> dict[str, list[float]]:
    """What the run's controller derived (its record's ``derived``), as lists of floats."""
    derived = record.get("derived")
    if not isinstance(derived, dict):
        return {}
    out = {}
    for name, values in derived.items():
        v = values if isinstance(values, list) else [values]
        if all(isinstance(x, int | float) and not isinstance(x, bool) for x in v):
            out[str(name)] = [float(x) for x in v]
    return out


def _derived_columns(
    campaign: Campaign, indices: dict[str, list[int]], constraints: Sequence[str]
) -> list[tuple[str, str, int]]:
    """The ``runs.csv`` columns of the settings the controllers derived: (column, setting,
    component), from each controller's first record (a controller derives the same
    settings at every run). A component is named by its constraint when there is one
    per constraint, else by its position."""
    found: dict[str, int] = {}
    if campaign.format != FORMAT:
        return []
    for c, runs in indices.items():
        for i in runs[:1]:
            try:
                record = verified_record(record_path(campaign.out, c, i)) or {}
            except DamagedRun:
                continue
            for name, values in _derived(record).items():
                found[name] = max(found.get(name, 0), len(values))
    columns = []
    for name, n in found.items():
        for k in range(n):
            if n == 1:
                column = f"derived_{name}"
            elif n == len(constraints):
                column = f"derived_{name}_{constraints[k]}"
            else:
                column = f"derived_{name}_{k}"
            columns.append((column, name, k))
    return columns


def _paired(st: Stored) -> dict[str, Any]:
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


def _oracle_gap(st: Stored, name: str) -> dict[str, Any]:
    """The closed-loop cost minus the oracle's on the same plants: its median and
    interval over the runs both finished (nothing without an ``oracle`` row)."""
    if "oracle" not in st.accumulators:
        return {}
    acc, ref = st.accumulators[name], st.accumulators["oracle"]
    _, ia, ib = np.intersect1d(
        np.frombuffer(acc.index, dtype=np.int64),
        np.frombuffer(ref.index, dtype=np.int64),
        return_indices=True,
    )
    gap = acc.column("closed_loop_cost")[ia] - ref.column("closed_loop_cost")[ib]
    gap = gap[np.isfinite(gap)]
    return {
        "oracle_gap_n": int(gap.size),
        "oracle_gap_median": _finite(np.median(gap)) if gap.size else None,
        "oracle_gap_median_ci95": median_interval(gap) if gap.size else None,
    }


def _summary(st: Stored) -> dict[str, Any]:
    c = st.campaign
    per_controller: dict[str, Any] = {}
    for name in c.controllers:
        summary = st.accumulators[name].summary(len(st.errors[name]))
        summary.update(_oracle_gap(st, name))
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


def summarize_to_disk(
    out_dir: str | os.PathLike[str], *, need_finished: bool = False
) -> tuple[Stored, dict[str, Any]]:
    """Scan the folder once, writing ``runs.csv`` as it goes, then ``summary.json``.

    With ``need_finished``, a folder without a finished run raises ``FileNotFoundError``
    before either file is replaced: a report that has nothing to show changes nothing.
    """
    out = Path(out_dir)
    holder: list[Stored] = []

    def write(tmp: str) -> None:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            holder.append(scan(out, csv.writer(fh)))
        if need_finished and not holder[0].finished():
            raise FileNotFoundError(f"the campaign in {out_dir} has no finished run to report")

    load_campaign(out)  # a folder that is no campaign fails here, before anything is written
    atomic_write_via(out / RUNS_CSV, write)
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
        of :meth:`Experiment.metrics_of`, the plant's true parameters ``w_true_<name>``,
        the settings its controller derived ``derived_<setting>[_<component>]``, error
        -- empty for a finished run) and ``out_dir/summary.json``, both atomically.

    Returns
    -------
    dict
        ``{"experiment", "source", "seed", "n_runs", "controllers": {name: summary}}``,
        each summary from :func:`summarize_records` plus ``n_missing`` (runs neither
        finished nor failed, e.g. of an interrupted campaign), ``n_damaged`` (runs whose
        record or file is not what was written: ``--resume`` computes them again),
        ``derived`` when the controller derived settings from its problem (per setting
        its ``min`` and ``max`` over the runs: the back-off's ``delta``) and, when runs
        failed, ``first_error`` (the error of the first of them).

    Raises
    ------
    FileNotFoundError
        If ``out_dir`` is not a campaign folder.
    ValueError
        If its ``campaign.json`` cannot be read.
    """
    if write:
        return summarize_to_disk(out_dir)[1]
    return _summary(scan(out_dir))
