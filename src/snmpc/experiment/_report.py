"""Figures and Markdown report of a stored campaign (the paper's Section 4.3).

:func:`write_report` reads a campaign folder (see :mod:`snmpc._campaign`) and writes into
``DIR/report/``:

* ``terminal_tumor_histogram.png`` — per-controller histograms of the terminal tumor size
  ``x1(T)`` (the paper's Figure histoT);
* ``min_lymphocytes_histogram.png`` — histograms of each run's minimal lymphocyte
  population, in full and zoomed around the bound ``x2_min = 0.05`` (Figure histolympho);
* ``typical_<controller>.png`` — inputs and states of a typical run (Figures
  behaviorNominal/behaviorStochastic and TheUnominal/TheUstochastic);
* ``report.md`` — a table of computation times (Table tablecpu), violation rates and
  tumor figures, with links to the figures.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from ._campaign import RUNS_CSV, SUMMARY_FILE, TUMOR_SMALL, _collect, _Stored, _summarize_stored
from ._storage import _atomic

__all__ = ["write_report", "typical_patient", "REPORT_DIR"]

REPORT_DIR = "report"
X2_MIN = 0.05  # the cancer example's bound on x2 (examples.cancer.X2_MIN)
_ZOOM_HALF_WIDTH = 0.02  # the zoom shows x2_min +- this

_COLORS = {
    "nominal": "tab:red",
    "clustered": "black",
    "full": "tab:blue",
    "random": "tab:green",
    "unsupervised": "tab:purple",
}
_LABELS = {
    "nominal": "Nominal MPC",
    "clustered": "Stochastic MPC (clustered)",
    "full": "Stochastic MPC (all samples)",
    "random": "Stochastic MPC (random subset)",
    "unsupervised": "Stochastic MPC (unsupervised clusters)",
}
_STATE_LABELS = (
    "$x_1$ tumor cells",
    "$x_2$ circulating lymphocytes",
    "$x_3$ chemotherapy drug",
    "$x_4$ effector immune cells",
)
_INPUT_LABELS = ("$u_1$ immunotherapy rate", "$u_2$ chemotherapy rate")


def _label(name: str) -> str:
    return _LABELS.get(name, name)


def _color(name: str, k: int) -> str:
    return _COLORS.get(name, f"C{k % 10}")


def typical_patient(terminal: Mapping[str, Mapping[int, float]]) -> int:
    """The patient shown as typical: the one closest to the median under every controller.

    Parameters
    ----------
    terminal : mapping
        ``{controller: {patient: terminal tumor size}}``.

    Returns
    -------
    int
        Among the patients that have a value under every controller, the one whose rank
        (by terminal tumor) is closest to the median rank, summed over the controllers;
        ties go to the lowest index. With one controller (and an odd number of patients)
        it is the patient whose terminal tumor is the median. Controllers without any
        value are left out; if no patient is common to the others, the first controller's
        median patient.
    """
    groups = {c: dict(v) for c, v in terminal.items() if len(v)}
    if not groups:
        raise ValueError("no terminal tumor value to choose a typical patient from")
    common = set.intersection(*(set(v) for v in groups.values()))
    if not common:
        groups = dict([next(iter(groups.items()))])
        common = set(next(iter(groups.values())))
    patients = sorted(common)
    score = np.zeros(len(patients))
    for values in groups.values():
        x = np.array([values[i] for i in patients], dtype=float)
        ranks = np.empty(len(x))
        ranks[np.argsort(x, kind="stable")] = np.arange(len(x))
        score += np.abs(ranks - (len(x) - 1) / 2)
    return patients[int(np.argmin(score))]


# --------------------------------------------------------------------------- figures


def _new_figure(**kw: Any):  # noqa: ANN202
    from matplotlib.figure import Figure

    return Figure(layout="constrained", **kw)


def _save(fig: Any, path: Path) -> Path:
    return _atomic(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))


def _values(st: _Stored, what: str) -> dict[str, np.ndarray]:
    out = {}
    for c in st.controllers:
        runs = [st.runs[c][i] for i in sorted(st.runs[c])]
        if what == "terminal_tumor":
            out[c] = np.array([float(r["x"].values[-1, 0]) for r in runs])
        else:
            out[c] = np.array([float(r["x"].values[:, 1].min()) for r in runs])
    return out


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


def _tumor_histogram(st: _Stored, summary: dict[str, Any], path: Path) -> Path:
    vals = _values(st, "terminal_tumor")
    allv = np.concatenate([v for v in vals.values() if v.size] or [np.zeros(1)])
    hi = max(float(allv.max()), 2 * TUMOR_SMALL) * 1.02
    bins = np.linspace(0.0, hi, 41)
    fig = _new_figure(figsize=(7.5, 4.2 + 0.25 * math.ceil(len(vals) / 2)))
    ax = fig.add_subplot()
    for k, (c, v) in enumerate(vals.items()):
        s = summary["controllers"][c]
        frac = s.get(f"terminal_tumor_frac_below_{TUMOR_SMALL:g}")
        extra = f", {100 * frac:.0f}% below {TUMOR_SMALL:g}" if frac is not None else ""
        _share_hist(ax, v, bins, color=_color(c, k), label=f"{_label(c)} (n={v.size}{extra})")
    ax.axvline(
        TUMOR_SMALL, color="0.3", linestyle=":", linewidth=1.2, label=f"threshold {TUMOR_SMALL:g}"
    )
    ax.set_title(f"Histogram of the terminal tumor size ({st.n_patients} patients)")
    ax.set_xlabel("Normalized terminal tumor size $x_1(T)$ (-)")
    ax.set_ylabel("Share of runs")
    ax.set_xlim(0.0, hi)
    ax.grid(True, alpha=0.4)
    _legend_below(fig, ax)
    return _save(fig, path)


def _lymphocyte_histogram(st: _Stored, summary: dict[str, Any], path: Path) -> Path:
    vals = _values(st, "min_lymphocytes")
    allv = np.concatenate([v for v in vals.values() if v.size] or [np.full(1, X2_MIN)])
    lo_all, hi_all = float(min(allv.min(), X2_MIN)), float(max(allv.max(), X2_MIN))
    pad = 0.02 * max(hi_all - lo_all, 1e-3)
    bins = np.linspace(lo_all - pad, hi_all + pad, 41)
    zlo, zhi = X2_MIN - _ZOOM_HALF_WIDTH, X2_MIN + _ZOOM_HALF_WIDTH
    zbins = np.linspace(zlo, zhi, 41)

    fig = _new_figure(figsize=(7.5, 7.0 + 0.25 * math.ceil(len(vals) / 2)))
    top, bottom = fig.subplots(2, 1)
    outside = []
    for k, (c, v) in enumerate(vals.items()):
        rate = summary["controllers"][c]["violation_rate"]
        viol = f", {100 * rate:.0f}% violate" if rate is not None else ""
        color = _color(c, k)
        _share_hist(top, v, bins, color=color, label=f"{_label(c)} (n={v.size}{viol})")
        # the zoom shows the runs inside its window, as shares of all the runs
        _share_hist(bottom, v[(v >= zlo) & (v <= zhi)], zbins, total=v.size, color=color)
        left, right = int(np.sum(v < zlo)), int(np.sum(v > zhi))
        if left + right:
            outside.append(f"{_label(c)}: {left} below, {right} above")
    for ax in (top, bottom):
        ax.axvline(
            X2_MIN,
            color="0.3",
            linestyle="--",
            linewidth=1.2,
            label=f"bound $x_2^{{min}} = {X2_MIN:g}$",
        )
        ax.set_xlabel("Minimal normalized lymphocyte population $\\mathrm{min}_t\\, x_2(t)$ (-)")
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
    top.set_title("Histogram of the minimal lymphocyte population")
    bottom.set_title(f"Zoom around the bound $x_2^{{min}} = {X2_MIN:g}$")
    _legend_below(fig, top)
    return _save(fig, path)


def _typical_figure(run: xr.Dataset, controller: str, patient: int, path: Path) -> Path:
    t_x = run["time"].values
    x = run["x"].values
    u = run["u"].values
    t_u = np.append(run["step"].values, t_x[-1])  # the last input holds to the end
    fig = _new_figure(figsize=(9.0, 8.0))
    grid = fig.add_gridspec(3, 2)
    ax_u = fig.add_subplot(grid[0, :])
    for j in range(u.shape[1]):
        label = _INPUT_LABELS[j] if j < len(_INPUT_LABELS) else f"$u_{j + 1}$"
        ax_u.step(
            t_u,
            np.append(u[:, j], u[-1, j]),
            where="post",
            label=label,
            color=("tab:red", "tab:blue")[j] if j < 2 else f"C{j}",
        )
    ax_u.set_title("Drug delivery")
    ax_u.set_xlabel("Time (days)")
    ax_u.set_ylabel("Input (normalized rate)")
    ax_u.legend(loc="upper right", fontsize="small")
    ax_u.grid(True, alpha=0.4)
    for j in range(min(4, x.shape[1])):
        ax = fig.add_subplot(grid[1 + j // 2, j % 2])
        ax.plot(t_x, x[:, j], color="black", label=_STATE_LABELS[j].split(" ", 1)[0])
        if j == 1:
            ax.axhline(
                X2_MIN,
                color="tab:red",
                linestyle="--",
                linewidth=1.2,
                label=f"bound $x_2^{{min}} = {X2_MIN:g}$",
            )
        ax.set_title(_STATE_LABELS[j])
        ax.set_xlabel("Time (days)")
        ax.set_ylabel("Normalized population (-)" if j != 2 else "Normalized concentration (-)")
        ax.grid(True, alpha=0.4)
        ax.legend(loc="best", fontsize="small")
    days = float(t_x[-1])
    fig.suptitle(
        f"Typical closed loop under {_label(controller)} (patient {patient}, {days:g} days)"
    )
    return _save(fig, path)


# --------------------------------------------------------------------------- report


def _fmt(v: Any, spec: str = ".1f", percent: bool = False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{100 * v:{spec}} %" if percent else f"{v:{spec}}"


def _markdown(
    st: _Stored, summary: dict[str, Any], typical: int | None, figures: dict[str, str]
) -> str:
    s = st.settings
    lines = [
        f"# Closed-loop study: {st.n_patients} patients, {len(st.controllers)} controller(s)",
        "",
    ]
    if s:
        keys = list(s)  # every setting: a reader must be able to rerun the study
        lines += ["Settings: " + ", ".join(f"`{k}={s[k]}`" for k in keys if k in s) + ".", ""]
    lines += [
        "## Results",
        "",
        "Computation times are those of the final optimization of each control update "
        "(`solve_time`, the paper's Table tablecpu), mean and standard deviation over all "
        "updates of all runs; the update time adds the batch and clustering steps. A run "
        "violates the constraint when its plant trajectory exceeds it by more than 1e-4.",
        "",
        "| Controller | Runs | Failed runs | Failed solves | Solve mean (ms) | Solve std (ms) "
        f"| Update mean (ms) | Violation rate | Terminal tumor median "
        f"| Terminal tumor < {TUMOR_SMALL:g} | Min lymphocytes median |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for c in st.controllers:
        r = summary["controllers"][c]
        cells = [
            c,
            str(r["n_runs"]),
            str(r["failed_runs"]),
            str(r["failed_solves"]),
            _fmt(r["solve_ms_mean"]),
            _fmt(r["solve_ms_std"]),
            _fmt(r["update_ms_mean"]),
            _fmt(r["violation_rate"], ".1f", percent=True),
            _fmt(r.get("terminal_tumor_median"), ".4f"),
            _fmt(r.get(f"terminal_tumor_frac_below_{TUMOR_SMALL:g}"), ".1f", percent=True),
            _fmt(r.get("min_lymphocytes_median"), ".4f"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    missing = {c: summary["controllers"][c].get("n_missing", 0) for c in st.controllers}
    if any(missing.values()):
        lines += [
            "",
            "Runs not stored yet (interrupted campaign?): "
            + ", ".join(f"{c}: {n}" for c, n in missing.items() if n)
            + ".",
        ]
    failed = [(c, i, e) for c in st.controllers for i, e in sorted(st.errors[c].items())]
    if failed:
        lines += ["", "### Failed runs", ""]
        lines += [f"- {c}, patient {i}: `{e}`" for c, i, e in failed[:20]]
        if len(failed) > 20:
            lines.append(f"- ... and {len(failed) - 20} more (see `{RUNS_CSV}`)")
    lines += ["", "## Figures", ""]
    lines += [
        "### Terminal tumor size",
        "",
        f"![Histogram of the terminal tumor size]({figures['tumor']})",
        "",
        "### Minimal lymphocyte population",
        "",
        f"![Histogram of the minimal lymphocyte population]({figures['lympho']})",
        "",
    ]
    if typical is not None:
        lines += [
            f"### Typical closed loops (patient {typical})",
            "",
            f"Patient {typical} is the one whose terminal tumor size is closest to the "
            "median under every controller; the same patient is shown for each.",
            "",
        ]
        for c in st.controllers:
            if c in figures:
                lines += [f"- [{_label(c)}]({figures[c]})", "", f"  ![{_label(c)}]({figures[c]})"]
                lines.append("")
            else:
                lines += [f"- {_label(c)}: no stored run of patient {typical}.", ""]
    links = [f"[`{n}`](../{n})" for n in (SUMMARY_FILE, RUNS_CSV) if (st.out / n).is_file()]
    if links:
        lines += ["## Data", "", "Per-run table and summary: " + ", ".join(links) + ".", ""]
    return "\n".join(lines).rstrip() + "\n"


def write_report(out_dir: str | os.PathLike[str]) -> Path:
    """Write the figures and the Markdown report of a stored campaign.

    Parameters
    ----------
    out_dir : path-like
        Campaign folder written by :func:`snmpc._campaign.run_campaign`.

    Returns
    -------
    pathlib.Path
        ``out_dir/report/report.md``; the figures lie beside it.

    Raises
    ------
    FileNotFoundError
        When ``out_dir`` holds no campaign or no finished run at all.
    """
    import matplotlib

    matplotlib.use("Agg")

    st = _collect(out_dir)
    if not any(st.runs[c] for c in st.controllers):
        raise FileNotFoundError(f"the campaign in {out_dir} has no finished run to report")
    summary = _summarize_stored(st, write=False)
    folder = st.out / REPORT_DIR
    folder.mkdir(parents=True, exist_ok=True)

    figures = {
        "tumor": _tumor_histogram(st, summary, folder / "terminal_tumor_histogram.png").name,
        "lympho": _lymphocyte_histogram(st, summary, folder / "min_lymphocytes_histogram.png").name,
    }
    terminal = {
        c: {i: float(r["x"].values[-1, 0]) for i, r in st.runs[c].items()} for c in st.controllers
    }
    typical = typical_patient(terminal)
    for c in st.controllers:
        if typical in st.runs[c]:
            name = f"typical_{c}.png"
            figures[c] = _typical_figure(st.runs[c][typical], c, typical, folder / name).name
    path = folder / "report.md"
    _atomic(path, lambda tmp: Path(tmp).write_text(_markdown(st, summary, typical, figures)))
    return path
