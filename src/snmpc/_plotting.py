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

__all__ = ["plot_run", "draw_run"]


def _label(labels: Mapping[str, str], units: Mapping[str, str], name: str) -> str:
    text = labels.get(name, name)
    unit = units.get(name, "")
    return f"{text} ({unit})" if unit else text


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
    ax_u.set_xlabel(xlabel)
    ax_u.legend(loc="best", fontsize="small")
    ax_u.grid(True, alpha=0.4)

    X = run["x"].values
    for i, name in enumerate(states):
        ax = fig.add_subplot(grid[1 + i // n_cols, i % n_cols])
        ax.plot(t, X[:, i], color="black")
        ax.set_title(_label(labels, units, name), fontsize="medium")
        ax.set_xlabel(xlabel)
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
        ax.set_xlabel(xlabel)
        ax.legend(loc="best", fontsize="small")
        ax.grid(True, alpha=0.4)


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
