"""Figures and Markdown report of a stored campaign, for any experiment.

:func:`write_report` reads a campaign folder (see :mod:`snmpc.experiment._folder`),
rebuilds its ``runs.csv`` and ``summary.json`` from the run records, and writes into
``DIR/report/``:

* ``metric_<name>.png`` -- per metric (the closed-loop cost and the experiment's own),
  its values over the runs side by side, one row per controller (each run a dot, its
  quartiles a box, the thresholds drawn), on a log axis when they span decades: two
  controllers with the same values stay visible. A metric that takes one value in
  (almost) every run gets no figure: the report says it in words;
* ``margin_<constraint>.png`` -- per constraint, each run's smallest margin ``-max c``
  (negative: violated) the same way, and a zoom around the bound when some runs come
  near it and others do not;
* ``run_typical.png`` -- every controller on the plant of one typical run (the run
  closest to the median of the experiment's ``typical_by`` metric under every
  controller): one axis per input, state and constraint, one line per controller;
* ``run_worst.png`` -- the same for the run that violates a constraint the most under
  any controller (when one does; the costliest under ``typical_by`` for a problem
  without constraints);
* ``report.md`` -- tables of times, violations, metrics and the settings the
  controllers derived (the back-off's ``delta``), the runs that violate sorted by how
  much with their plants' parameters, and links to the figures.

Names, labels and units come from the experiment's presentation stored in the folder, so
the report needs neither the study file nor the model.
"""

from __future__ import annotations

import inspect
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .._plotting import draw_runs, set_scale
from ._folder import FORMAT, load_campaign, plant_names
from ._storage import DamagedRun, atomic_write_via, folder_lock
from ._summary import RUNS_CSV, SUMMARY_FILE, Stored, summarize_to_disk

__all__ = ["write_report", "typical_run", "worst_run", "REPORT_DIR"]

REPORT_DIR = "report"
_ZOOM_SHARE = 0.1  # the zoom of a margin figure spans this share of the full range
#: A metric with another value than its usual one in at most this share of a
#: controller's runs (or in one run) is told in words, not drawn.
_RARE = 0.05
#: Rows of the table of violating runs (all of them are in runs.csv).
_MAX_ROWS = 20

_COLORS = {
    "nominal": "tab:red",
    "nominal_linear": "tab:orange",
    "backoff": "tab:brown",
    "clustered": "black",
    "full": "tab:blue",
    "random": "tab:green",
    "unsupervised": "tab:purple",
}
_LABELS = {
    "nominal": "Nominal MPC",
    "nominal_linear": "Nominal MPC (linear slack penalty)",
    "backoff": "Nominal MPC with back-off",
    "clustered": "Stochastic MPC (clustered)",
    "full": "Stochastic MPC (all samples)",
    "random": "Stochastic MPC (random subset)",
    "unsupervised": "Stochastic MPC (unsupervised clusters)",
}


def _label(name: str) -> str:
    return _LABELS.get(name, name)


def _color(name: str, k: int) -> str:
    return _COLORS.get(name, f"C{k % 10}")


def typical_run(values: Mapping[str, Mapping[int, float]]) -> int:
    """The run shown as typical: the one closest to the median under every controller.

    Parameters
    ----------
    values : mapping
        ``{controller: {run index: value of the typical_by metric}}``.

    Returns
    -------
    int
        Among the runs that have a value under every controller, the one whose rank is
        closest to the median rank, summed over the controllers; ties go to the lowest
        index. With one controller (and an odd number of runs) it is the median run.
        Controllers without any value are left out; if no run is common to the others,
        the first controller's median run.

    Raises
    ------
    ValueError
        If no controller has a value.
    """
    groups = {c: dict(v) for c, v in values.items() if len(v)}
    if not groups:
        raise ValueError("no value to choose a typical run from")
    common = set.intersection(*(set(v) for v in groups.values()))
    if not common:
        groups = dict([next(iter(groups.items()))])
        common = set(next(iter(groups.values())))
    runs = sorted(common)
    score = np.zeros(len(runs))
    for vals in groups.values():
        x = np.array([vals[i] for i in runs], dtype=float)
        x = np.where(np.isfinite(x), x, np.inf)
        ranks = np.empty(len(x))
        ranks[np.argsort(x, kind="stable")] = np.arange(len(x))
        score += np.abs(ranks - (len(x) - 1) / 2)
    return runs[int(np.argmin(score))]


def worst_run(values: Mapping[str, Mapping[int, float]]) -> int | None:
    """The run shown as the worst: the largest value under any controller.

    Parameters
    ----------
    values : mapping
        ``{controller: {run index: how bad the run is}}`` (its largest violation, say);
        NaN counts as nothing.

    Returns
    -------
    int or None
        The run with the largest positive value under some controller (ties: the lowest
        index); ``None`` when no value is positive.
    """
    best: tuple[float, int] | None = None
    for vals in values.values():
        for i, v in vals.items():
            v = float(v)
            if math.isfinite(v) and v > 0 and (best is None or (-v, i) < (-best[0], best[1])):
                best = (v, int(i))
    return None if best is None else best[1]


# --------------------------------------------------------------------------- figures


def new_figure(**kw: Any):  # noqa: ANN202
    from matplotlib.figure import Figure

    return Figure(layout="constrained", **kw)


def save_figure(fig: Any, path: Path) -> Path:
    return atomic_write_via(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))


def _runs_of(st: Stored, key: str) -> dict[str, dict[int, float]]:
    """Per controller, ``{run index: value of key}`` over its finished runs."""
    out = {}
    for c in st.campaign.controllers:
        acc = st.accumulators[c]
        out[c] = dict(zip(acc.index.tolist(), acc.column(key).tolist(), strict=False))
    return out


def _values(st: Stored, key: str) -> dict[str, np.ndarray]:
    """Per controller, the finite values of ``key`` over its finished runs."""
    out = {}
    for c in st.campaign.controllers:
        v = st.accumulators[c].column(key)
        out[c] = v[np.isfinite(v)]
    return out


def _axis_label(spec: Mapping[str, Any]) -> str:
    unit = spec.get("unit", "")
    return f"{spec.get('label') or spec['name']}" + (f" ({unit})" if unit else "")


def _horizontal(ax: Any) -> dict[str, Any]:
    """A horizontal box plot, in the words of the matplotlib at hand (``vert`` goes in 3.13)."""
    takes = inspect.signature(ax.boxplot).parameters
    return {"orientation": "horizontal"} if "orientation" in takes else {"vert": False}


def _side_by_side(ax: Any, values: Mapping[str, np.ndarray], row_labels: Mapping[str, str]) -> str:
    """One row per controller, top to bottom: each run a dot, the quartiles a box.

    Two controllers with the same values keep a row each (an overlaid histogram hides
    one under the other). Returns the scale chosen for the values.
    """
    rng = np.random.default_rng(0)  # the same jitter at every report
    names = list(values)
    for k, c in enumerate(names):
        v = values[c]
        y = len(names) - 1 - k
        if v.size:
            jitter = rng.uniform(-0.18, 0.18, v.size)
            ax.scatter(v, y + jitter, s=9, alpha=0.6, color=_color(c, k), linewidths=0, zorder=3)
            ax.boxplot(
                v, positions=[y], widths=0.55, showfliers=False, manage_ticks=False,
                medianprops={"color": _color(c, k), "linewidth": 2}, **_horizontal(ax),
            )  # fmt: skip
    ax.set_yticks(range(len(names)), [row_labels[c] for c in reversed(names)], fontsize="small")
    ax.set_ylim(-0.6, len(names) - 0.4)
    pooled = np.concatenate([values[c] for c in names]) if names else np.empty(0)
    scale = set_scale(ax, pooled, axis="x")
    ax.grid(True, axis="x", alpha=0.4)
    return scale


def _metric_figure(st: Stored, spec: Mapping[str, Any], n_label: str, path: Path) -> Path:
    vals = _values(st, spec["name"])
    thresholds = [float(t) for t in spec.get("thresholds", [])]
    rows = {}
    for c, v in vals.items():
        below = "".join(f", {100 * np.mean(v < t):.0f}% below {t:g}" for t in thresholds if v.size)
        rows[c] = f"{_label(c)}\n(n={v.size}{below})"
    fig = new_figure(figsize=(8.0, 1.6 + 0.75 * len(vals)))
    ax = fig.add_subplot()
    _side_by_side(ax, vals, rows)
    for t in thresholds:
        ax.axvline(t, color="0.3", linestyle=":", linewidth=1.2, label=f"threshold {t:g}")
    if thresholds:
        ax.legend(loc="best", fontsize="small")
    ax.set_title(f"{spec.get('label') or spec['name']} ({st.campaign.n_runs} {n_label})")
    ax.set_xlabel(_axis_label(spec))
    return save_figure(fig, path)


def _margin_figure(
    st: Stored, constraint: str, summary: dict[str, Any], path: Path
) -> tuple[Path, str]:
    """The smallest margins of one constraint; the zoom only where it shows something.

    Returns the file and a sentence on the zoom (why it is left out, when it is).
    """
    pres = st.campaign.presentation
    label = pres.get("labels", {}).get(constraint, constraint)
    unit = pres.get("units", {}).get(constraint, "")
    in_unit = f" ({unit})" if unit else ""
    vals = _values(st, f"min_margin_{constraint}")
    pooled = np.concatenate(list(vals.values())) if vals else np.empty(0)
    span = float(np.ptp(np.append(pooled, 0.0))) if pooled.size else 0.0
    half = _ZOOM_SHARE * span / 2
    near = int(np.sum(np.abs(pooled) <= half)) if half > 0 else 0
    zoom = 0 < near < pooled.size  # a zoom holding every run, or none, adds nothing
    rows = {}
    for c, v in vals.items():
        rate = summary["controllers"][c].get(f"violation_rate_{constraint}")
        viol = f", {100 * rate:.0f}% violate" if rate is not None else ""
        rows[c] = f"{_label(c)}\n(n={v.size}{viol})"
    height = 1.6 + 0.75 * len(vals)
    fig = new_figure(figsize=(8.0, height * (2 if zoom else 1)))
    axes = fig.subplots(2, 1) if zoom else [fig.add_subplot()]
    _side_by_side(axes[0], vals, rows)
    axes[0].set_title(f"Smallest margin of {label} over each run")
    if zoom:
        inside = {c: v[np.abs(v) <= half] for c, v in vals.items()}
        outside = {c: (int(np.sum(v < -half)), int(np.sum(v > half))) for c, v in vals.items()}
        zoom_rows = {c: f"{_label(c)}\n({lo} below, {hi} above)" for c, (lo, hi) in outside.items()}
        _side_by_side(axes[1], inside, zoom_rows)
        axes[1].set_xscale("linear")
        axes[1].set_xlim(-half, half)
        axes[1].set_title(f"Zoom around the bound (+- {half:.3g}{' ' + unit if unit else ''})")
    for ax in axes:
        ax.axvline(0.0, color="0.3", linestyle="--", linewidth=1.2)
        ax.set_xlabel(f"Smallest margin of {label}{in_unit}, -max c (negative: violated)")
    if zoom:
        note = ""
    elif near == 0:
        note = (
            f"No run comes within +- {half:.3g}{' ' + unit if unit else ''} of the bound: "
            "no zoom around it."
        )
    else:
        note = "Every run lies near the bound: the figure is its own zoom."
    return save_figure(fig, path), note


def _runs_figure(
    st: Stored, index: int, title: str, path: Path
) -> tuple[Path | None, dict[str, str], list[str], str]:
    """Every controller on the plant of run ``index``, overlaid.

    Returns the file (``None`` when no run could be read), the controllers whose run
    file could not be read (with why), those that have no finished run there, and the
    plant's parameters in words (from the runs read).
    """
    pres = st.campaign.presentation
    runs, unreadable, absent = {}, {}, []
    for c in st.campaign.controllers:
        finished = index in set(st.accumulators[c].index.tolist())
        if not finished or not st.run_file(c, index).is_file():
            absent.append(c)
            continue
        try:
            runs[c] = st.read(c, index)
        except DamagedRun as exc:
            unreadable[c] = str(exc)
    if not runs:
        return None, unreadable, absent, ""
    first = next(iter(runs.values()))
    plant = ""
    if "w_true" in first:
        w = zip(first["parameter"].values.tolist(), first["w_true"].values.tolist(), strict=True)
        plant = ", ".join(f"{p} = {v:.4g}" for p, v in w)
    n_panels = first.sizes["input"] + first.sizes["state"] + first.sizes.get("constraint", 0)
    fig = new_figure(figsize=(10.0, 1.0 + 2.7 * math.ceil(n_panels / 2)))
    colors = {c: _color(c, k) for k, c in enumerate(st.campaign.controllers)}
    draw_runs(
        fig,
        runs,
        labels=pres.get("labels", {}),
        units=pres.get("units", {}),
        time_unit=pres.get("time_unit", ""),
        colors=colors,
        names={c: _label(c) for c in runs},
    )
    fig.suptitle(title)
    return save_figure(fig, path), unreadable, absent, plant


def _in_words(st: Stored, spec: Mapping[str, Any], run_label: str) -> str | None:
    """A metric told in a sentence instead of a figure: one that takes the same value
    in every run of every controller but a few (``_RARE``), or that has no value."""
    name, label = spec["name"], spec.get("label") or spec["name"]
    runs = _runs_of(st, name)
    finite = {c: {i: v for i, v in r.items() if math.isfinite(v)} for c, r in runs.items()}
    pooled = np.array([v for r in finite.values() for v in r.values()], dtype=float)
    if not pooled.size:
        return f"{label}: no run has a value."
    values, counts = np.unique(pooled, return_counts=True)
    usual = float(values[np.argmax(counts)])
    others = {c: {i: v for i, v in r.items() if v != usual} for c, r in finite.items()}
    if any(len(o) > max(1, int(_RARE * len(finite[c]))) for c, o in others.items()):
        return None
    unit = f" {spec['unit']}" if spec.get("unit") else ""
    if not any(others.values()):
        return f"{label} is {usual:.4g}{unit} in every {run_label} of every controller: no figure."
    shown = [f"{c} {run_label} {i} ({v:.4g})" for c, o in others.items() for i, v in o.items()]
    more = f" and {len(shown) - 10} more" if len(shown) > 10 else ""
    return (
        f"{label} is {usual:.4g}{unit} in every {run_label} but {', '.join(shown[:10])}{more}: "
        "no figure."
    )


def _alike(st: Stored, key: str) -> list[list[str]]:
    """Groups of controllers whose values of ``key`` are equal run by run (on the same
    runs, at least two): their rows in a figure look the same because they are."""
    groups: list[list[str]] = []
    runs = _runs_of(st, key)
    for c in st.campaign.controllers:
        if len(runs[c]) < 2:
            continue
        for g in groups:
            other = runs[g[0]]
            if set(other) == set(runs[c]) and all(
                other[i] == runs[c][i] or (math.isnan(other[i]) and math.isnan(runs[c][i]))
                for i in other
            ):
                g.append(c)
                break
        else:
            groups.append([c])
    return [g for g in groups if len(g) > 1]


# --------------------------------------------------------------------------- report


def _fmt(v: Any, spec: str = ".1f", percent: bool = False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{100 * v:{spec}} %" if percent else f"{v:{spec}}"


def shown_metrics(pres: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The closed-loop cost and the experiment's own metrics (not the per-constraint ones)."""
    constraints = set(pres.get("constraints", []))
    per_constraint = {
        f"{kind}_{c}"
        for c in constraints
        for kind in ("min_margin", "violation_steps", "violation_time", "violation_max")
    }
    return [m for m in pres.get("metrics", []) if m["name"] not in per_constraint]


def _markdown(
    st: Stored,
    summary: dict[str, Any],
    figures: dict[str, str],
    notes: dict[str, str],
    shown_runs: dict[str, dict[str, Any]],
    found: list[dict[str, Any]],
    read: dict[tuple[str, int], str],
) -> str:
    c = st.campaign
    pres = c.presentation
    run_label = pres.get("run_label", "run")
    name = pres.get("name") or c.experiment.get("name") or "experiment"
    lines = [
        f"# Closed-loop study of {name}: {c.n_runs} {run_label}s, "
        f"{len(c.controllers)} controller(s)",
        "",
    ]
    if pres.get("description"):
        lines += [pres["description"], ""]
    if pres.get("problem"):
        lines += [f"Problem {pres['problem']}.", ""]
    if c.source:
        params = ", ".join(f"`{k}={v}`" for k, v in c.source.get("parameters", {}).items())
        with_params = f" with {params}" if params else ""
        lines += [f"Experiment `{c.source.get('spec')}`{with_params}, study seed {c.seed}.", ""]
    settings = {
        k: v
        for k, v in c.experiment.items()
        if not isinstance(v, dict) and v not in (None, [], "") and k != "name"
    }
    if settings:  # every setting: a reader must be able to rerun the study
        shown = ", ".join(f"`{k}={_setting(v)}`" for k, v in settings.items())
        lines += [f"Settings: {shown}.", ""]
    shown = shown_metrics(pres)
    head = [
        "Controller",
        "Runs",
        "Failed runs",
        "Failed solves",
        "Solve mean (ms)",
        "Solve std (ms)",
        "Update mean (ms)",
        "Violation rate",
    ]
    for m in shown:
        unit = f" ({m['unit']})" if m.get("unit") else ""
        head.append(f"{m['label']} median{unit}")
        head += [f"{m['label']} < {t:g}{unit}" for t in m.get("thresholds", [])]
    head.append("Updates relaxed")
    lines += [
        "## Results",
        "",
        "Computation times are those of the final optimization of each control update "
        "(`solve_time`), mean and standard deviation over all updates of all runs; the "
        "update time adds the batch and clustering steps. A run violates a constraint "
        "when its plant trajectory exceeds it by more than the experiment's "
        f"`violation_tol` ({c.experiment.get('violation_tol', 1e-4):g}). *Updates relaxed* "
        "counts the updates whose plan used a slack above it: the constraint was "
        "relaxed in the prediction.",
        "",
        "| " + " | ".join(head) + " |",
        "|---|" + "---:|" * (len(head) - 1),
    ]
    for ctrl in c.controllers:
        r = summary["controllers"][ctrl]
        cells = [
            ctrl,
            str(r["n_runs"]),
            str(r["failed_runs"]),
            str(r["failed_solves"]),
            _fmt(r["solve_ms_mean"]),
            _fmt(r["solve_ms_std"]),
            _fmt(r["update_ms_mean"]),
            _with_interval(r["violation_rate"], r.get("violation_rate_ci95"), percent=True),
        ]
        for m in shown:
            cells.append(
                _with_interval(r.get(f"{m['name']}_median"), r.get(f"{m['name']}_median_ci95"))
            )
            cells += [
                _fmt(r.get(f"{m['name']}_frac_below_{t:g}"), ".1f", percent=True)
                for t in m.get("thresholds", [])
            ]
        cells.append(str(r.get("slack_updates", "—")))
        lines.append("| " + " | ".join(cells) + " |")
    constraints = pres.get("constraints", [])
    if constraints:
        tunit = pres.get("time_unit", "")
        lines += [
            "",
            "### Constraints",
            "",
            "Largest violation and smallest margin are in the constraint's unit; the margin "
            "is `-max c` over the run, negative when violated.",
            "",
            "| Controller | Constraint | Unit | Violation rate | Violating periods (mean) "
            f"| Time violating (mean{', in ' + tunit if tunit else ''}) | Largest violation "
            "(median) | Smallest margin (median) |",
            "|---|---|---|---:|---:|---:|---:|---:|",
        ]
        for ctrl in c.controllers:
            r = summary["controllers"][ctrl]
            for con in constraints:
                lines.append(
                    "| "
                    + " | ".join(
                        [
                            ctrl,
                            pres.get("labels", {}).get(con, con),
                            pres.get("units", {}).get(con, "") or "—",
                            _fmt(r.get(f"violation_rate_{con}"), ".1f", percent=True),
                            _fmt(r.get(f"violation_steps_{con}_mean"), ".2f"),
                            _fmt(r.get(f"violation_time_{con}_mean"), ".3g"),
                            _fmt(r.get(f"violation_max_{con}_median"), ".3g"),
                            _fmt(r.get(f"min_margin_{con}_median"), ".4g"),
                        ]
                    )
                    + " |"
                )
    lines += _derived_lines(st, summary)
    lines += _violating_lines(st, found, read)
    lines += _paired_lines(summary.get("paired", {}), shown)
    missing = {ctrl: summary["controllers"][ctrl].get("n_missing", 0) for ctrl in c.controllers}
    if any(missing.values()):
        lines += [
            "",
            "Runs not stored yet (interrupted campaign?): "
            + ", ".join(f"{ctrl}: {n}" for ctrl, n in missing.items() if n)
            + ".",
        ]
    damaged = [(ctrl, i, e) for ctrl in c.controllers for i, e in sorted(st.damaged[ctrl].items())]
    if damaged:
        lines += [
            "",
            "### Damaged runs",
            "",
            "Their record or file is not what was written; they are left out of every "
            "figure above, and `snmpc campaign ... --resume` computes them again.",
            "",
        ]
        lines += [f"- {ctrl}, {run_label} {i}: {e}" for ctrl, i, e in damaged[:20]]
        if len(damaged) > 20:
            lines.append(f"- ... and {len(damaged) - 20} more (see `{RUNS_CSV}`)")
    failed = [(ctrl, i, e) for ctrl in c.controllers for i, e in sorted(st.errors[ctrl].items())]
    if failed:
        lines += ["", "### Failed runs", ""]
        lines += [f"- {ctrl}, {run_label} {i}: `{e}`" for ctrl, i, e in failed[:20]]
        if len(failed) > 20:
            lines.append(f"- ... and {len(failed) - 20} more (see `{RUNS_CSV}`)")
    lines += ["", "## Figures", ""]
    for m in shown:
        key = f"metric_{m['name']}"
        lines += [f"### {m['label']}", ""]
        if key in figures:
            lines += [f"![{m['label']}]({figures[key]})", ""]
        if notes.get(key):
            lines += [notes[key], ""]
    for con in constraints:
        key = f"margin_{con}"
        label = pres.get("labels", {}).get(con, con)
        lines += [
            f"### Smallest margin of {label}",
            "",
            f"![margin of {label}]({figures[key]})",
            "",
        ]
        if notes.get(key):
            lines += [notes[key], ""]
    for which, shown_run in shown_runs.items():
        lines += _run_lines(st, which, shown_run, run_label)
    lines += _checked_lines(st, shown_runs, read)
    links = [f"[`{n}`](../{n})" for n in (SUMMARY_FILE, RUNS_CSV)]
    lines += ["## Data", "", "Per-run table and summary: " + ", ".join(links) + ".", ""]
    return "\n".join(lines).rstrip() + "\n"


def _checked_lines(
    st: Stored, shown_runs: dict[str, dict[str, Any]], read: dict[tuple[str, int], str]
) -> list[str]:
    """What the report checked of the run files: those it draws or reads by their SHA-256
    (a folder of snmpc 0.1 has none to check against), every other by its size only."""
    c = st.campaign
    label = c.presentation.get("run_label", "run")
    drawn = sorted(
        {(ctrl, r["index"]) for r in shown_runs.values() for ctrl in r["drawn"]} | set(read),
        key=lambda k: (k[1], c.controllers.index(k[0])),
    )
    lines = ["## Checks", ""]
    names = ", ".join(f"`{st.run_file(ctrl, i).name}` of {ctrl}" for ctrl, i in drawn)
    others = st.finished() - len(drawn)
    if c.format == FORMAT:
        if drawn:
            lines.append(f"Run files drawn or read here and verified by their SHA-256: {names}.")
        if others > 0:
            lines.append(
                f"Not verified: the other {others} run files ({label}s whose figures come "
                "from their records, which are checked), looked at by their size only; "
                "`snmpc campaign ... --resume` verifies them all."
            )
    else:
        lines.append(
            "Not verified: any run file (this folder of an older snmpc holds no checksums)."
        )
    return [*lines, ""]


def _plant_text(st: Stored, index: int) -> str:
    """The true parameters of run ``index``'s plant, as the report writes them."""
    for acc in st.accumulators.values():
        where = np.flatnonzero(np.frombuffer(acc.index, dtype=np.int64) == index)
        if where.size:
            w = {p: float(acc.plant(p)[where[0]]) for p in acc.plants}
            if w and all(math.isfinite(v) for v in w.values()):
                return ", ".join(f"{p} = {v:.4g}" for p, v in w.items())
    return ""


def _run_lines(st: Stored, which: str, shown: dict[str, Any], run_label: str) -> list[str]:
    """The section of one run drawn under every controller (typical, worst)."""
    index, figure = shown["index"], shown.get("figure")
    heading = "Typical closed loops" if which == "typical" else "Worst closed loops"
    lines = [f"### {heading} ({run_label} {index})", "", shown["why"]]
    plant = shown.get("plant") or _plant_text(st, index)
    if plant:
        lines[-1] += f" Its plant: {plant}."
    lines.append("")
    if figure is not None:
        lines += [f"![{heading.lower()}]({figure})", ""]
    for ctrl, error in shown["unreadable"].items():
        lines += [f"- {_label(ctrl)}: {error}.", ""]
    for ctrl in shown["absent"]:
        lines += [f"- {_label(ctrl)}: no stored run of {run_label} {index}.", ""]
    return lines


def _derived_lines(st: Stored, summary: dict[str, Any]) -> list[str]:
    """The settings the controllers derived from their problem (the back-off's delta)."""
    rows = []
    constraints = st.campaign.presentation.get("constraints", [])
    for ctrl in st.campaign.controllers:
        for name, span in summary["controllers"][ctrl].get("derived", {}).items():
            low, high = span["min"], span["max"]
            parts = [
                f"{a:.4g}" if a == b else f"{a:.4g} to {b:.4g}"
                for a, b in zip(low, high, strict=True)
            ]
            if len(parts) == len(constraints) > 1:
                parts = [f"{con}: {p}" for con, p in zip(constraints, parts, strict=True)]
            rows.append(f"| {ctrl} | `{name}` | {', '.join(parts)} |")
    if not rows:
        return []
    return [
        "",
        "### Settings the controllers derived",
        "",
        "What a controller computed from its problem before its runs (a range when it "
        "differs between runs); per run in `runs.csv` (`derived_<name>`).",
        "",
        "| Controller | Setting | Value |",
        "|---|---|---|",
        *rows,
    ]


def _violations(st: Stored) -> list[dict[str, Any]]:
    """Every finished run that violates a constraint, the largest violation first."""
    constraints = st.campaign.presentation.get("constraints", [])
    found = []
    for ctrl in st.campaign.controllers:
        acc = st.accumulators[ctrl]
        violated = acc.column("violated")
        amounts = {
            con: np.maximum(0.0, -acc.column(f"min_margin_{con}"))
            if f"min_margin_{con}" in acc.values
            else np.full(len(acc.index), np.nan)
            for con in constraints
        }
        steps = acc.column("violation_steps")
        for k in np.flatnonzero(violated > 0):
            by = {con: float(a[k]) for con, a in amounts.items()}
            largest = max((v for v in by.values() if math.isfinite(v)), default=math.nan)
            found.append(
                {
                    "controller": ctrl,
                    "run": int(acc.index[k]),
                    "amounts": by,
                    "largest": largest,
                    "steps": float(steps[k]) if steps.size else math.nan,
                    "plant": {p: float(acc.plant(p)[k]) for p in acc.plants},
                }
            )
    found.sort(key=lambda r: (-(r["largest"] if math.isfinite(r["largest"]) else -1), r["run"]))
    return found


def _complete_plants(st: Stored, rows: list[dict[str, Any]]) -> dict[tuple[str, int], str]:
    """The plants of the rows whose records lack them, read from their run files.

    A few files (the rows shown), each verified by its SHA-256 as it is read; returns,
    per file read, ``""`` or why it could not be used.
    """
    read: dict[tuple[str, int], str] = {}
    for r in rows:
        if not r["plant"] or all(math.isfinite(v) for v in r["plant"].values()):
            continue
        key = (r["controller"], r["run"])
        try:
            run = st.read(*key)
            names = run["parameter"].values.tolist()
            w = dict(zip(names, run["w_true"].values.tolist(), strict=True))
            r["plant"] = {p: float(w.get(p, math.nan)) for p in r["plant"]}
            read[key] = ""
        except (DamagedRun, KeyError, FileNotFoundError) as exc:
            read[key] = str(exc)
    return read


def _violating_lines(
    st: Stored, found: list[dict[str, Any]], read: dict[tuple[str, int], str]
) -> list[str]:
    """Which plants violated and by how much: the runs, sorted, with their parameters."""
    pres = st.campaign.presentation
    constraints = pres.get("constraints", [])
    if not constraints:
        return []
    run_label = pres.get("run_label", "run")
    lines = ["", "### Runs that violate a constraint", ""]
    if not found:
        tol = st.campaign.experiment.get("violation_tol", 1e-4)
        return [*lines, f"No finished run violates a constraint (by more than {tol:g})."]
    names = plant_names(st.campaign)
    known = any(math.isfinite(v) for r in found for v in r["plant"].values())
    head = ["Controller", run_label.capitalize()]
    for con in constraints:
        unit = pres.get("units", {}).get(con, "")
        label = pres.get("labels", {}).get(con, con)
        head.append(f"Largest violation of {label}" + (f" ({unit})" if unit else ""))
    head.append("Periods violating")
    head += [f"`{p}`" for p in names] if known else []
    in_table = any(
        np.isfinite(acc.plant(p)).any() for acc in st.accumulators.values() for p in acc.plants
    )
    table = (
        "`runs.csv` holds every run with the same columns (`violation_max_<constraint>`, "
        "`w_true_<parameter>`), to sort as one needs."
        if in_table
        else "`runs.csv` holds every run's violations (`violation_max_<constraint>`); this "
        "folder's records do not hold the plants' parameters, read here from the run "
        "files of the runs shown."
    )
    lines += [
        f"{len(found)} finished run(s) violate, the largest violation first"
        + (f" (the first {_MAX_ROWS} here)" if len(found) > _MAX_ROWS else "")
        + f"; each with its plant's true parameters. {table}",
        "",
        "| " + " | ".join(head) + " |",
        "|---|---:|" + "---:|" * (len(head) - 2),
    ]
    for r in found[:_MAX_ROWS]:
        cells = [r["controller"], str(r["run"])]
        cells += [_fmt(r["amounts"][con], ".4g") for con in constraints]
        cells.append(_fmt(r["steps"], ".0f"))
        if known:
            cells += [_fmt(r["plant"].get(p), ".4g") for p in names]
        lines.append("| " + " | ".join(cells) + " |")
    failed = {k: e for k, e in read.items() if e}
    if failed:
        lines += ["", "Plants not read (their run file is not the one recorded):"]
        lines += [f"- {ctrl}, {run_label} {i}: {e}" for (ctrl, i), e in failed.items()]
    return lines


def _with_interval(value: Any, ci: Any, percent: bool = False) -> str:
    """A figure with its 95 % interval: ``73.0 % [63.2, 81.4]`` or ``0.0127 [0.0091, 0.021]``."""
    if percent:
        text = _fmt(value, ".1f", percent=True)
        return text if not ci else f"{text} [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"
    text = _fmt(value, ".4g")
    return text if not ci else f"{text} [{ci[0]:.3g}, {ci[1]:.3g}]"


def _paired_lines(paired: dict[str, Any], shown: list[dict[str, Any]]) -> list[str]:
    """The paired comparisons of each controller with the reference, as a table."""
    ref = paired.get("reference")
    others = [k for k in paired if k != "reference"]
    if ref is None or not others:
        return []
    head = ["Controller", "Paired runs", f"Violates, not {ref} / {ref} only", "McNemar p"]
    for m in shown:
        head += [f"{m['label']}: median difference", "Wilcoxon p"]
    lines = [
        "",
        f"### Paired comparisons with {ref}",
        "",
        f"On the runs both finished (the same true plants): McNemar's exact test on "
        f"whether a run violates a constraint, Wilcoxon's signed-rank test on each "
        f"metric (difference: the controller's value minus {ref}'s).",
        "",
        "| " + " | ".join(head) + " |",
        "|---|" + "---:|" * (len(head) - 1),
    ]
    for name in others:
        t = paired[name]
        v = t["violated"]
        cells = [name, str(t["n"]), f"{v['a_only']} / {v['b_only']}", _fmt(v["p"], ".3g")]
        for m in shown:
            w = t.get(m["name"], {})
            cells += [_fmt(w.get("median_difference"), ".4g"), _fmt(w.get("p"), ".3g")]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _setting(value: Any) -> str:
    """A setting as the report shows it: floats to 6 significant digits."""
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list) and all(isinstance(v, float | int) for v in value):
        return "[" + ", ".join(f"{v:.6g}" for v in value) + "]"
    return str(value)


def write_report(out_dir: str | os.PathLike[str]) -> Path:
    """Write the figures and the Markdown report of a stored campaign.

    ``runs.csv`` and ``summary.json`` are rebuilt from the run records first, so that
    they agree with the report; the figures of an earlier report in ``out_dir/report``
    are replaced (one that is left out now, an empty panel say, goes).

    Parameters
    ----------
    out_dir : path-like
        Campaign folder written by :func:`~snmpc.experiment.run_campaign`.

    Returns
    -------
    pathlib.Path
        ``out_dir/report/report.md``; the figures lie beside it.

    Raises
    ------
    FileNotFoundError
        When ``out_dir`` holds no campaign or no finished run at all.
    """
    out = load_campaign(out_dir).out  # a folder that is no campaign fails here
    with folder_lock(out, "snmpc report"):
        st, summary = summarize_to_disk(out, need_finished=True)
        c = st.campaign
        pres = c.presentation
        folder = c.out / REPORT_DIR
        folder.mkdir(parents=True, exist_ok=True)
        for old in folder.glob("*.png"):  # figures of an earlier report that are left out now
            old.unlink()
        run_label = pres.get("run_label", "run")
        n_label = f"{run_label}s"

        figures: dict[str, str] = {}
        notes: dict[str, str] = {}
        for m in shown_metrics(pres):
            name = f"metric_{m['name']}"
            words = _in_words(st, m, run_label)
            if words is None:
                figures[name] = _metric_figure(st, m, n_label, folder / f"{name}.png").name
                alike = _alike(st, m["name"])
                notes[name] = " ".join(
                    f"{' and '.join(g)} have the same {m['label']} in every {run_label}."
                    for g in alike
                )
            else:
                notes[name] = words
        for con in pres.get("constraints", []):
            name = f"margin_{con}"
            path, notes[name] = _margin_figure(st, con, summary, folder / f"{name}.png")
            figures[name] = path.name
        found = _violations(st)
        read = _complete_plants(st, found[:_MAX_ROWS])
        path = folder / "report.md"
        shown = _shown_runs(st, folder, found)
        text = _markdown(st, summary, figures, notes, shown, found, read)
        atomic_write_via(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
    return path


def _shown_runs(st: Stored, folder: Path, found: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The runs drawn under every controller: the typical one and the worst one."""
    pres = st.campaign.presentation
    run_label = pres.get("run_label", "run")
    by = pres.get("typical_by", "closed_loop_cost")
    chosen: dict[str, dict[str, Any]] = {}
    typical = typical_run(_runs_of(st, by))
    chosen["typical"] = {
        "index": typical,
        "why": f"{run_label.capitalize()} {typical} is the one whose `{by}` is closest to "
        "the median under every controller; every controller is drawn on its plant.",
    }
    constraints = pres.get("constraints", [])
    if constraints:
        bad = {ctrl: {} for ctrl in st.campaign.controllers}
        for r in found:
            bad[r["controller"]][r["run"]] = r["largest"] if math.isfinite(r["largest"]) else 1.0
        worst = worst_run(bad)
        why = (
            f"{run_label.capitalize()} {worst} violates a constraint the most, under "
            f"{found[0]['controller'] if found else ''}; every controller is drawn on its plant."
        )
    else:  # nothing to violate: the worst is the costliest
        costs = _runs_of(st, by)
        worst = worst_run({k: {i: v for i, v in r.items()} for k, r in costs.items()})
        why = (
            f"{run_label.capitalize()} {worst} has the largest `{by}` under some "
            "controller; every controller is drawn on its plant."
        )
    if worst is not None and worst != typical:
        chosen["worst"] = {"index": worst, "why": why}
    elif worst is not None:
        chosen["typical"]["why"] += " It is also the worst: " + why.split(" ", 2)[2]
    for which, shown in chosen.items():
        title = (
            f"{'Typical' if which == 'typical' else 'Worst'} {run_label} "
            f"({run_label} {shown['index']}) under every controller"
        )
        path, unreadable, absent, shown["plant"] = _runs_figure(
            st, shown["index"], title, folder / f"run_{which}.png"
        )
        shown["figure"] = None if path is None else path.name
        shown["unreadable"], shown["absent"] = unreadable, absent
        shown["drawn"] = [ctrl for ctrl in st.campaign.controllers if ctrl not in absent]
    return chosen
