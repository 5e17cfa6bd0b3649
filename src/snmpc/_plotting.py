"""Figures of single closed loops.

The figures are drawn on :class:`matplotlib.figure.Figure` objects of their own, never
through ``pyplot``: plotting a run neither switches the user's backend nor opens a window.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

__all__ = ["plot_run", "draw_run", "draw_runs", "axis_scale", "set_scale"]

#: Values whose bulk (5 % to 95 % of their magnitudes) spans this factor or more are
#: shown on a log axis: on a linear one all but the largest sit at zero.
SPAN = 100.0


def _label(labels: Mapping[str, str], units: Mapping[str, str], name: str) -> str:
    text = labels.get(name, name)
    unit = units.get(name, "")
    return f"{text} ({unit})" if unit else text


def axis_scale(values: Any) -> str:
    """How an axis should show ``values``: ``"log"`` or ``"linear"``.

    Decided from the data: a log axis when every value is positive and the bulk of
    them (5 % to 95 %) spans :data:`SPAN` or more, linear otherwise (values of both
    signs, or zeros, keep the linear axis on which zero and the bound are seen).

    Parameters
    ----------
    values : array_like
        The values the axis shows (NaN and inf left out).

    Returns
    -------
    str
        The scale's name, for ``set_xscale`` or ``set_yscale``.
    """
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if v.size < 2 or np.any(v <= 0):
        return "linear"
    low, high = np.quantile(v, [0.05, 0.95])
    return "log" if high >= SPAN * low else "linear"


def set_scale(ax: Any, values: Any, axis: str = "y") -> str:
    """Give ``ax`` the scale :func:`axis_scale` chooses for ``values``; return its name.

    A linear axis shows its values themselves, never an offset ("1e-12 + 1"): the
    reader compares the numbers with the model's.
    """
    name = axis_scale(values)
    (ax.set_yscale if axis == "y" else ax.set_xscale)(name)
    if name == "linear":
        ax.ticklabel_format(axis=axis, useOffset=False)
    return name


def draw_run(
    fig: Any,
    run: xr.Dataset,
    *,
    labels: Mapping[str, str] | None = None,
    units: Mapping[str, str] | None = None,
    time_unit: str = "",
) -> None:
    """Draw the inputs, the states and the constraint values of a run on ``fig``.

    One panel for the inputs (held over each period), one per state, and one for the
    constraint values ``c`` (``<= 0`` means satisfied) when the problem has any.
    """
    labels, units = dict(labels or {}), dict(units or {})
    states = [str(s) for s in run["state"].values]
    inputs = [str(s) for s in run["input"].values]
    constraints = [str(s) for s in run["constraint"].values]
    t = run["time"].values
    t_u = np.append(run["step"].values, t[-1])  # the last input holds to the end
    n_panels = len(states) + (1 if constraints else 0)
    n_cols = 2 if n_panels > 1 else 1
    n_rows = 1 + int(np.ceil(n_panels / n_cols))
    grid = fig.add_gridspec(n_rows, n_cols)
    xlabel = f"Time ({time_unit})" if time_unit else "Time"

    ax_u = fig.add_subplot(grid[0, :])
    U = run["u"].values
    for j, name in enumerate(inputs):
        ax_u.step(
            t_u, np.append(U[:, j], U[-1, j]), where="post", label=_label(labels, units, name)
        )
    ax_u.set_title("Inputs")
    shared = {units.get(name, "") for name in inputs}
    if len(shared) == 1 and "" not in shared:  # one unit for all: the axis says it
        ax_u.set_ylabel(f"Input ({shared.pop()})")
    ax_u.set_xlabel(xlabel)
    ax_u.legend(loc="best", fontsize="small")
    ax_u.grid(True, alpha=0.4)

    X = run["x"].values
    for i, name in enumerate(states):
        ax = fig.add_subplot(grid[1 + i // n_cols, i % n_cols])
        ax.plot(t, X[:, i], color="black")
        ax.set_title(labels.get(name, name), fontsize="medium")
        ax.set_ylabel(_label(labels, units, name))
        ax.set_xlabel(xlabel)
        set_scale(ax, X[:, i])
        ax.grid(True, alpha=0.4)
    if constraints:
        k = len(states)
        ax = fig.add_subplot(grid[1 + k // n_cols, k % n_cols])
        C = run["c"].values
        for j, name in enumerate(constraints):
            t_c = run["step"].values + float(run.attrs.get("tau", 0.0))  # c at x(i), i >= 1
            ax.plot(t_c, C[:, j], label=_label(labels, units, name))
        ax.axhline(0.0, color="tab:red", linestyle="--", linewidth=1.2, label="bound (c = 0)")
        ax.set_title("Constraints c (satisfied where c <= 0)", fontsize="medium")
        shared = {units.get(name, "") for name in constraints}
        if len(shared) == 1 and "" not in shared:
            ax.set_ylabel(f"c ({shared.pop()})")
        ax.set_xlabel(xlabel)
        ax.legend(loc="best", fontsize="small")
        ax.grid(True, alpha=0.4)


def draw_runs(
    fig: Any,
    runs: Mapping[str, xr.Dataset],
    *,
    labels: Mapping[str, str] | None = None,
    units: Mapping[str, str] | None = None,
    time_unit: str = "",
    colors: Mapping[str, str] | None = None,
    names: Mapping[str, str] | None = None,
) -> list[Any]:
    """Draw several closed loops of one plant on shared axes, one line per run.

    One axis per input, per state and per constraint (with its bound ``c = 0``); the
    runs (one per controller, say) are told apart by colour, and by width and dashes,
    so that two that coincide both stay visible: the first drawn is the widest. A run
    equal to an earlier one (its states and inputs) says so in the legend.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure to draw on.
    runs : mapping of str to xarray.Dataset
        The runs by their key (a controller's name), of one problem.
    labels, units : mapping of str to str, optional
        Display names and units of states, inputs and constraints, by name.
    time_unit : str, default ""
        Unit of the time axes.
    colors, names : mapping of str to str, optional
        Per key, its line's colour and its name in the legend.

    Returns
    -------
    list of matplotlib.axes.Axes
        The axes: the inputs, then the states, then the constraints.
    """
    labels, units = dict(labels or {}), dict(units or {})
    colors, names = dict(colors or {}), dict(names or {})
    if not runs:
        raise ValueError("no run to draw")
    first = next(iter(runs.values()))
    inputs = [str(s) for s in first["input"].values]
    states = [str(s) for s in first["state"].values]
    constraints = [str(s) for s in first["constraint"].values]
    panels = [("u", j, n) for j, n in enumerate(inputs)]
    panels += [("x", i, n) for i, n in enumerate(states)]
    panels += [("c", j, n) for j, n in enumerate(constraints)]
    n_cols = 2 if len(panels) > 1 else 1
    grid = fig.add_gridspec(int(np.ceil(len(panels) / n_cols)), n_cols)
    axes = [fig.add_subplot(grid[k // n_cols, k % n_cols]) for k in range(len(panels))]
    xlabel = f"Time ({time_unit})" if time_unit else "Time"
    n = len(runs)
    seen: list[tuple[str, xr.Dataset]] = []
    for k, (key, run) in enumerate(runs.items()):
        same = next((other for other, r in seen if _same_loop(r, run)), None)
        seen.append((key, run))
        label = names.get(key, key) + (f" (the same as {names.get(same, same)})" if same else "")
        style = {
            "color": colors.get(key, f"C{k % 10}"),
            "linewidth": 1.0 + 2.0 * (n - 1 - k) / max(n - 1, 1),
            "linestyle": ("-", "--", "-.", ":")[k % 4],
        }
        t = run["time"].values
        steps = run["step"].values
        t_u = np.append(steps, t[-1])  # the last input holds to the end
        t_c = steps + float(run.attrs.get("tau", 0.0))  # c at x(i), i >= 1
        for ax, (kind, j, _) in zip(axes, panels, strict=True):
            if kind == "u":
                u = run["u"].values[:, j]
                ax.step(t_u, np.append(u, u[-1]), where="post", label=label, **style)
            elif kind == "x":
                ax.plot(t, run["x"].values[:, j], label=label, **style)
            else:
                ax.plot(t_c, run["c"].values[:, j], label=label, **style)
    for ax, (kind, j, name) in zip(axes, panels, strict=True):
        data = np.concatenate([np.asarray(r[kind].values[:, j], float) for r in runs.values()])
        if kind == "c":
            ax.axhline(0.0, color="tab:red", linestyle="--", linewidth=1.0)
            ax.set_title(f"{labels.get(name, name)} (satisfied where c <= 0)", fontsize="medium")
        else:
            ax.set_title(labels.get(name, name), fontsize="medium")
            set_scale(ax, data)
        ax.set_ylabel(_label(labels, units, name))
        ax.set_xlabel(xlabel)
        ax.grid(True, alpha=0.4)
    handles, legend = axes[0].get_legend_handles_labels()
    fig.legend(handles, legend, loc="outside lower center", ncols=2, fontsize="small")
    return axes


def _same_loop(a: xr.Dataset, b: xr.Dataset) -> bool:
    """Whether two runs went the same way: equal states and inputs."""
    return all(
        a[v].shape == b[v].shape and np.array_equal(a[v].values, b[v].values, equal_nan=True)
        for v in ("x", "u")
    )


def plot_run(
    run: xr.Dataset,
    path: str | Path | None = None,
    *,
    title: str | None = None,
    labels: Mapping[str, str] | None = None,
    units: Mapping[str, str] | None = None,
    time_unit: str = "",
) -> Any:
    """Plot the inputs, the states and the constraint values of one run.

    Parameters
    ----------
    run : xarray.Dataset
        A run from :func:`snmpc.simulate`.
    path : str or Path, optional
        PNG file to write; the figure is only returned when omitted.
    title : str, optional
        Figure title; the controller's name by default.
    labels, units : mapping of str to str, optional
        Display names and units of states, inputs and constraints, by name.
    time_unit : str, default ""
        Unit of the time axis.

    Returns
    -------
    matplotlib.figure.Figure
        The figure (drawn without ``pyplot``: the user's backend is not touched).
    """
    from matplotlib.figure import Figure

    n_panels = run.sizes["state"] + (1 if run.sizes.get("constraint", 0) else 0)
    height = 2.6 * (1 + int(np.ceil(n_panels / (2 if n_panels > 1 else 1))))
    fig = Figure(figsize=(9.0, height), layout="constrained")
    draw_run(fig, run, labels=labels, units=units, time_unit=time_unit)
    fig.suptitle(title or f"Closed loop, {run.attrs.get('controller', '')} controller")
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
    return fig
