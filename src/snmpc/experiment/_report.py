"""Figures and Markdown report of a stored campaign, for any experiment.

:func:`write_report` reads a campaign folder (see :mod:`snmpc.experiment._folder`),
rebuilds its ``runs.csv`` and ``summary.json`` from the run records, and writes into
``DIR/report/``:

* ``metric_<name>.png`` -- per controller, the distribution over the runs of the
  closed-loop cost and of each metric of the experiment (with its thresholds);
* ``margin_<constraint>.png`` -- per constraint, the histogram of each run's smallest
  margin ``-max c`` (negative: violated), in full and zoomed around the bound;
* ``typical_<controller>.png`` -- inputs, states and constraints of a typical run: the
  run closest to the median of the experiment's ``typical_by`` metric under every
  controller, the same run for each;
* ``report.md`` -- tables of times, violations and metrics, with links to the figures.

Names, labels and units come from the experiment's presentation stored in the folder, so
the report needs neither the study file nor the model.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .._plotting import draw_run
from ._folder import FORMAT, load_campaign
from ._storage import DamagedRun, atomic_write_via, folder_lock
from ._summary import RUNS_CSV, SUMMARY_FILE, Stored, summarize_to_disk

__all__ = ["write_report", "typical_run", "REPORT_DIR"]

REPORT_DIR = "report"
_ZOOM_SHARE = 0.1  # the zoom of a margin histogram spans this share of the full range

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


# --------------------------------------------------------------------------- figures


def new_figure(**kw: Any):  # noqa: ANN202
    from matplotlib.figure import Figure

    return Figure(layout="constrained", **kw)


def save_figure(fig: Any, path: Path) -> Path:
    return atomic_write_via(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))


def _values(st: Stored, key: str) -> dict[str, np.ndarray]:
    return {c: st.accumulators[c].column(key) for c in st.campaign.controllers}


def _share_hist(
    ax: Any, values: np.ndarray, bins: np.ndarray, total: int | None = None, **kw: Any
) -> None:
    """Step histogram whose bar heights are shares of ``total`` runs (default: all values)."""
    total = values.size if total is None else total
    if values.size:
        ax.hist(
            values,
            bins=bins,
            weights=np.full(values.size, 1 / total),
            histtype="step",
            linewidth=1.6,
            **kw,
        )


def _legend_below(fig: Any, ax: Any) -> None:
    """One legend for the whole figure, under the axes, so that it hides no bar."""
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=2, fontsize="small")


def _bins(values: dict[str, np.ndarray], extra: list[float]) -> np.ndarray:
    allv = np.concatenate([v[np.isfinite(v)] for v in values.values()] + [np.array(extra)])
    lo, hi = (float(allv.min()), float(allv.max())) if allv.size else (0.0, 1.0)
    pad = 0.02 * max(hi - lo, 1e-12 + 1e-3 * abs(hi))
    return np.linspace(lo - pad, hi + pad, 41)


def _axis_label(spec: Mapping[str, Any]) -> str:
    unit = spec.get("unit", "")
    return f"{spec.get('label') or spec['name']}" + (f" ({unit})" if unit else "")


def _metric_figure(st: Stored, spec: Mapping[str, Any], n_label: str, path: Path) -> Path:
    vals = _values(st, spec["name"])
    thresholds = [float(t) for t in spec.get("thresholds", [])]
    bins = _bins(vals, thresholds)
    fig = new_figure(figsize=(7.5, 4.2 + 0.25 * math.ceil(len(vals) / 2)))
    ax = fig.add_subplot()
    for k, (c, v) in enumerate(vals.items()):
        v = v[np.isfinite(v)]
        extra = "".join(f", {100 * np.mean(v < t):.0f}% below {t:g}" for t in thresholds if v.size)
        _share_hist(ax, v, bins, color=_color(c, k), label=f"{_label(c)} (n={v.size}{extra})")
    for t in thresholds:
        ax.axvline(t, color="0.3", linestyle=":", linewidth=1.2, label=f"threshold {t:g}")
    ax.set_title(f"{spec.get('label') or spec['name']} ({st.campaign.n_runs} {n_label})")
    ax.set_xlabel(_axis_label(spec))
    ax.set_ylabel("Share of runs")
    ax.grid(True, alpha=0.4)
    _legend_below(fig, ax)
    return save_figure(fig, path)


def _margin_figure(st: Stored, constraint: str, summary: dict[str, Any], path: Path) -> Path:
    pres = st.campaign.presentation
    label = pres.get("labels", {}).get(constraint, constraint)
    unit = pres.get("units", {}).get(constraint, "")
    in_unit = f" ({unit})" if unit else ""
    vals = _values(st, f"min_margin_{constraint}")
    bins = _bins(vals, [0.0])
    half = _ZOOM_SHARE * (bins[-1] - bins[0]) / 2
    zlo, zhi = -half, half
    zbins = np.linspace(zlo, zhi, 41)
    fig = new_figure(figsize=(7.5, 7.0 + 0.25 * math.ceil(len(vals) / 2)))
    top, bottom = fig.subplots(2, 1)
    outside = []
    for k, (c, v) in enumerate(vals.items()):
        v = v[np.isfinite(v)]
        rate = summary["controllers"][c].get(f"violation_rate_{constraint}")
        viol = f", {100 * rate:.0f}% violate" if rate is not None else ""
        color = _color(c, k)
        _share_hist(top, v, bins, color=color, label=f"{_label(c)} (n={v.size}{viol})")
        # the zoom shows the runs inside its window, as shares of all the runs
        _share_hist(bottom, v[(v >= zlo) & (v <= zhi)], zbins, total=max(v.size, 1), color=color)
        left, right = int(np.sum(v < zlo)), int(np.sum(v > zhi))
        if left + right:
            outside.append(f"{_label(c)}: {left} below, {right} above")
    for ax in (top, bottom):
        ax.axvline(0.0, color="0.3", linestyle="--", linewidth=1.2, label="bound (margin 0)")
        ax.set_xlabel(
            f"Smallest margin of {label} over the run{in_unit}, -max c (negative: violated)"
        )
        ax.set_ylabel("Share of runs")
        ax.grid(True, alpha=0.4)
    bottom.set_xlim(zlo, zhi)
    if outside:
        bottom.text(
            0.01,
            0.97,
            "Runs outside the window:\n" + "\n".join(outside),
            transform=bottom.transAxes,
            va="top",
            fontsize="x-small",
            bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "0.8"},
        )
    top.set_title(f"Histogram of the smallest margin of {label}")
    bottom.set_title(f"Zoom around the bound (+- {half:.3g}{' ' + unit if unit else ''})")
    _legend_below(fig, top)
    return save_figure(fig, path)


def _typical_figure(st: Stored, controller: str, index: int, path: Path) -> Path:
    pres = st.campaign.presentation
    run = st.read(controller, index)
    n = run.sizes["state"] + (1 if run.sizes.get("constraint", 0) else 0)
    fig = new_figure(figsize=(9.0, 2.6 * (1 + math.ceil(n / (2 if n > 1 else 1)))))
    draw_run(
        fig,
        run,
        labels=pres.get("labels", {}),
        units=pres.get("units", {}),
        time_unit=pres.get("time_unit", ""),
    )
    duration = f"{float(run['time'].values[-1]):g} {pres.get('time_unit', '')}".rstrip()
    fig.suptitle(
        f"Typical closed loop under {_label(controller)} "
        f"({pres.get('run_label', 'run')} {index}, duration {duration})"
    )
    return save_figure(fig, path)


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
    typical: int | None,
    figures: dict[str, str],
    unreadable: dict[str, str],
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
        if key in figures:
            lines += [f"### {m['label']}", "", f"![{m['label']}]({figures[key]})", ""]
    for con in constraints:
        key = f"margin_{con}"
        label = pres.get("labels", {}).get(con, con)
        lines += [
            f"### Smallest margin of {label}",
            "",
            f"![margin of {label}]({figures[key]})",
            "",
        ]
    if typical is not None:
        by = pres.get("typical_by", "closed_loop_cost")
        lines += [
            f"### Typical closed loops ({run_label} {typical})",
            "",
            f"{run_label.capitalize()} {typical} is the one whose `{by}` is closest to the "
            "median under every controller; the same run is shown for each.",
            "",
        ]
        for ctrl in c.controllers:
            if ctrl in figures:
                lines += [
                    f"- [{_label(ctrl)}]({figures[ctrl]})",
                    "",
                    f"  ![{_label(ctrl)}]({figures[ctrl]})",
                ]
                lines.append("")
            elif ctrl in unreadable:
                lines += [f"- {_label(ctrl)}: {unreadable[ctrl]}.", ""]
            else:
                lines += [f"- {_label(ctrl)}: no stored run of {run_label} {typical}.", ""]
    lines += _checked_lines(st, typical, figures, unreadable)
    links = [f"[`{n}`](../{n})" for n in (SUMMARY_FILE, RUNS_CSV)]
    lines += ["## Data", "", "Per-run table and summary: " + ", ".join(links) + ".", ""]
    return "\n".join(lines).rstrip() + "\n"


def _checked_lines(
    st: Stored, typical: int | None, figures: dict[str, str], unreadable: dict[str, str]
) -> list[str]:
    """What the report checked of the run files: those it draws by their SHA-256 (a
    folder of snmpc 0.1 has none to check against), every other by its size only."""
    c = st.campaign
    label = c.presentation.get("run_label", "run")
    drawn = [ctrl for ctrl in c.controllers if ctrl in figures or ctrl in unreadable]
    lines = ["## Checks", ""]
    names = ", ".join(f"`{st.run_file(ctrl, typical).name}` of {ctrl}" for ctrl in drawn)
    others = st.finished() - len(drawn)
    if c.format == FORMAT:
        if drawn:
            lines.append(f"Run files drawn here and verified by their SHA-256: {names}.")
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
    they agree with the report.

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
        n_label = f"{pres.get('run_label', 'run')}s"

        figures: dict[str, str] = {}
        for m in shown_metrics(pres):
            name = f"metric_{m['name']}"
            figures[name] = _metric_figure(st, m, n_label, folder / f"{name}.png").name
        for con in pres.get("constraints", []):
            name = f"margin_{con}"
            figures[name] = _margin_figure(st, con, summary, folder / f"{name}.png").name
        by = pres.get("typical_by", "closed_loop_cost")
        values = {
            ctrl: dict(zip(acc.index, acc.column(by).tolist(), strict=True))
            for ctrl, acc in st.accumulators.items()
        }
        typical = typical_run(values)
        unreadable: dict[str, str] = {}
        for ctrl in c.controllers:
            if typical in values[ctrl] and st.run_file(ctrl, typical).is_file():
                name = f"typical_{ctrl}.png"
                try:
                    figures[ctrl] = _typical_figure(st, ctrl, typical, folder / name).name
                except DamagedRun as exc:
                    unreadable[ctrl] = str(exc)
        path = folder / "report.md"
        text = _markdown(st, summary, typical, figures, unreadable)
        atomic_write_via(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
    return path
