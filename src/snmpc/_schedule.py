"""Input schedules and trajectories as CSV files.

Columns are named after the problem: ``t``, then the states (trajectories) or the inputs
(schedules). A schedule may also name its inputs ``u1, u2, ...`` in the problem's order.
Messages about a file count its lines as an editor does, the header being line 1.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pandas as pd
import xarray as xr

from ._problem import Problem

__all__ = ["read_schedule", "trajectory_csv", "run_csv"]


def _input_columns(problem: Problem, header: list[str]) -> list[str]:
    """The problem's input names if the header has them all, else ``u1, u2, ...``."""
    if all(name in header for name in problem.inputs):
        return list(problem.inputs)
    return [f"u{j + 1}" for j in range(problem.nu)]


def read_schedule(path: str | Path, problem: Problem) -> np.ndarray:
    """Read a piecewise-constant schedule ``t, <inputs>`` and return the inputs ``(n, nu)``.

    The inputs are columns named after the problem's inputs, or ``u1, u2, ...``. The
    ``k``-th data row must have ``t = k * tau`` (within 1e-6 tau): one row per sampling
    period, its input held over ``[t, t + tau)``. Every value must be finite and inside
    the input bounds. Raises ``ValueError`` naming the first bad line and column.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"schedule file not found: {path}")
    try:
        # utf-8-sig: spreadsheets save CSV with a byte-order mark, which would otherwise
        # be read as part of the first column's name; CRLF line ends are read as newlines
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise ValueError(f"malformed schedule file {path}: it is not UTF-8 text") from None
    rows = [row for row in csv.reader(io.StringIO(text))]
    if not rows or not any(cell.strip() for cell in rows[0]):
        raise ValueError(f"malformed schedule file {path}: it has no header line")
    header = [c.strip() for c in rows[0]]
    needed = ["t", *_input_columns(problem, header)]
    missing = [c for c in needed if c not in header]
    if missing:
        raise ValueError(
            f"schedule {path} lacks column(s) {missing}; expected columns {','.join(needed)}"
        )
    data = [(i + 2, row) for i, row in enumerate(rows[1:]) if any(c.strip() for c in row)]
    if not data:
        raise ValueError(f"schedule {path} has no rows")
    where = [header.index(c) for c in needed]
    arr = np.empty((len(data), len(needed)))
    for k, (line, row) in enumerate(data):
        if len(row) != len(header):
            raise ValueError(
                f"schedule {path} line {line} has {len(row)} values, the header {len(header)}"
            )
        for j, col in enumerate(where):
            cell = row[col].strip()
            try:
                arr[k, j] = float(cell)
            except ValueError:
                raise ValueError(
                    f"schedule {path} line {line} column {needed[j]}: not a number ({cell!r})"
                ) from None
            if not np.isfinite(arr[k, j]):
                raise ValueError(
                    f"schedule {path} line {line} column {needed[j]}: value {cell} is not finite"
                )
    t = arr[:, 0]
    expected = np.arange(len(t)) * problem.tau
    off = np.abs(t - expected) > 1e-6 * problem.tau
    if off.any():
        k = int(np.argmax(off))
        raise ValueError(
            f"schedule {path} line {data[k][0]}: t={t[k]:g} but rows must be one sampling "
            f"period apart from t=0 (expected t={expected[k]:g}, tau={problem.tau})"
        )
    U = arr[:, 1:]
    outside = (U < problem.u_lb) | (U > problem.u_ub)
    if outside.any():
        k, j = (int(v) for v in np.argwhere(outside)[0])
        raise ValueError(
            f"schedule {path} line {data[k][0]}: {needed[j + 1]}={U[k, j]} is outside its "
            f"bounds [{problem.u_lb[j]}, {problem.u_ub[j]}]"
        )
    return U


def trajectory_csv(X: np.ndarray, tau: float, states: list[str] | tuple[str, ...]) -> str:
    """CSV text with columns ``t, <states>`` for the states ``X`` at ``t = k tau``."""
    cols = {"t": np.arange(X.shape[0]) * tau}
    cols.update({name: X[:, i] for i, name in enumerate(states)})
    return pd.DataFrame(cols).to_csv(index=False, float_format="%.12g")


def run_csv(run: xr.Dataset) -> str:
    """CSV text of a closed loop: ``t, <states>, <inputs>`` (no input after the last state)."""
    X = run["x"].values
    U = run["u"].values
    cols = {"t": run["time"].values}
    cols.update({str(name): X[:, i] for i, name in enumerate(run["state"].values)})
    padded = np.vstack([U, np.full((1, U.shape[1]), np.nan)])
    cols.update({str(name): padded[:, j] for j, name in enumerate(run["input"].values)})
    return pd.DataFrame(cols).to_csv(index=False, float_format="%.12g")
