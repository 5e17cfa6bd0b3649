"""Input schedules and trajectories as CSV files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import xarray as xr

from ._problem import Problem

__all__ = ["read_schedule", "trajectory_csv", "run_csv"]


def _input_columns(problem: Problem) -> list[str]:
    return [f"u{j + 1}" for j in range(problem.nu)]


def read_schedule(path: str | Path, problem: Problem) -> np.ndarray:
    """Read a piecewise-constant schedule ``t,u1,...`` and return the inputs ``(n, nu)``.

    Row ``k`` must have ``t = k * tau`` (within 1e-6 tau): one row per sampling period,
    its input held over ``[t, t + tau)``. Every value must be finite and inside the
    input bounds. Raises ``ValueError`` naming the first bad row or column.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"schedule file not found: {path}")
    try:
        df = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise ValueError(f"malformed schedule file {path}: {str(exc).splitlines()[0]}") from None
    df.columns = [str(c).strip() for c in df.columns]
    needed = ["t", *_input_columns(problem)]
    missing = [c for c in needed if c not in df.columns]
    if missing:
        raise ValueError(
            f"schedule {path} lacks column(s) {missing}; expected columns {','.join(needed)}"
        )
    if len(df) == 0:
        raise ValueError(f"schedule {path} has no rows")
    values = df[needed].apply(pd.to_numeric, errors="coerce")
    bad = values.isna() & df[needed].notna()
    if bad.to_numpy().any():
        i, j = np.argwhere(bad.to_numpy())[0]
        raise ValueError(
            f"schedule {path} row {i + 1} column {needed[j]}: "
            f"not a number ({df[needed].iat[i, j]!r})"
        )
    arr = values.to_numpy(dtype=float)
    nonfinite = ~np.isfinite(arr)
    if nonfinite.any():
        i, j = np.argwhere(nonfinite)[0]
        raise ValueError(
            f"schedule {path} row {i + 1} column {needed[j]}: value {arr[i, j]} is not finite"
        )
    t = arr[:, 0]
    expected = np.arange(len(t)) * problem.tau
    off = np.abs(t - expected) > 1e-6 * problem.tau
    if off.any():
        i = int(np.argmax(off))
        raise ValueError(
            f"schedule {path} row {i + 1}: t={t[i]} but rows must be one sampling period apart "
            f"from t=0 (expected t={expected[i]:g}, tau={problem.tau})"
        )
    U = arr[:, 1:]
    outside = (U < problem.u_lb) | (U > problem.u_ub)
    if outside.any():
        i, j = (int(v) for v in np.argwhere(outside)[0])
        raise ValueError(
            f"schedule {path} row {i + 1}: u{j + 1}={U[i, j]} is outside its bounds "
            f"[{problem.u_lb[j]}, {problem.u_ub[j]}]"
        )
    return U


def trajectory_csv(X: np.ndarray, tau: float) -> str:
    """CSV text with columns ``t,x1,...`` for the states ``X`` at ``t = k tau``."""
    cols = {"t": np.arange(X.shape[0]) * tau}
    cols.update({f"x{i + 1}": X[:, i] for i in range(X.shape[1])})
    return pd.DataFrame(cols).to_csv(index=False, float_format="%.12g")


def run_csv(run: xr.Dataset) -> str:
    """CSV text of a closed loop: ``t, x1.., u1..`` (no input after the last state)."""
    X = run["x"].values
    U = run["u"].values
    cols = {"t": run["time"].values}
    cols.update({f"x{i + 1}": X[:, i] for i in range(X.shape[1])})
    padded = np.vstack([U, np.full((1, U.shape[1]), np.nan)])
    cols.update({f"u{j + 1}": padded[:, j] for j in range(U.shape[1])})
    return pd.DataFrame(cols).to_csv(index=False, float_format="%.12g")
