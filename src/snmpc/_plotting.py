"""Figures of single closed loops (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import xarray as xr

__all__ = ["plot_run"]


def plot_run(run: xr.Dataset, path: str | Path, *, title: str | None = None) -> Path:
    """Plot the states and the applied inputs of one run and save a PNG.

    Parameters
    ----------
    run : xarray.Dataset
        A run from :func:`snmpc.simulate`.
    path : str or Path
        Output PNG file.
    title : str, optional
        Figure title; the controller's name by default.

    Returns
    -------
    Path
        The written file.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    states = [str(s) for s in run["state"].values]
    inputs = [str(s) for s in run["input"].values]
    n_rows = len(states) + 1
    fig, axes = plt.subplots(n_rows, 1, figsize=(7, 1.6 * n_rows + 0.6), sharex=True)
    t = run["time"].values
    for i, name in enumerate(states):
        ax = axes[i]
        ax.plot(t, run["x"].values[:, i], color="C0")
        ax.set_ylabel(f"x{i + 1}\n{name}", fontsize=8)
        ax.grid(alpha=0.3)
    if run.attrs.get("problem") == "cancer":
        axes[1].axhline(0.05, color="red", ls="--", lw=1, label="x2 min = 0.05")
        axes[1].legend(fontsize=7, loc="best")
    ax = axes[-1]
    steps = run["step"].values
    U = run["u"].values
    for j, name in enumerate(inputs):
        ax.step(
            np.append(steps, t[-1]),
            np.append(U[:, j], U[-1, j]),
            where="post",
            label=f"u{j + 1} {name}",
        )
    ax.set_ylabel("inputs", fontsize=8)
    ax.set_xlabel("time (days)" if run.attrs.get("problem") == "cancer" else "time")
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    fig.suptitle(title or f"closed loop, {run.attrs.get('controller', '')} controller")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
