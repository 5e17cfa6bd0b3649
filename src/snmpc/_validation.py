"""Argument checks shared by every public constructor: each names the bad value."""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable
from typing import Any

import numpy as np


def check_positive_int(name: str, value: Any) -> int:
    """Return ``value`` as an int >= 1 or raise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if value < 1:
        raise ValueError(f"{name} must be >= 1, got {value}")
    return int(value)


def check_positive_real(name: str, value: Any) -> float:
    """Return ``value`` as a finite float > 0 or raise."""
    val = check_real(name, value)
    if val <= 0:
        raise ValueError(f"{name} must be > 0, got {value}")
    return val


def check_nonnegative_real(name: str, value: Any) -> float:
    """Return ``value`` as a finite float >= 0 or raise."""
    val = check_real(name, value)
    if val < 0:
        raise ValueError(f"{name} must be >= 0, got {value}")
    return val


def check_real(name: str, value: Any) -> float:
    """Return ``value`` as a finite float or raise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    val = float(value)
    if not math.isfinite(val):
        raise ValueError(f"{name} must be finite, got {value}")
    return val


def check_open_unit(name: str, value: Any) -> float:
    """Return ``value`` as a float in the open interval (0, 1) or raise."""
    val = check_real(name, value)
    if not 0.0 < val < 1.0:
        raise ValueError(f"{name} must lie in (0, 1), got {value}")
    return val


def check_choice(name: str, value: Any, choices: Iterable[str]) -> str:
    """Return ``value`` if it is one of ``choices`` or raise."""
    options = tuple(choices)
    if value not in options:
        raise ValueError(f"unknown {name} {value!r}; choose one of {', '.join(options)}")
    return str(value)


def check_names(name: str, values: Any, allow_empty: bool = False) -> tuple[str, ...]:
    """Return a tuple of distinct non-empty strings or raise."""
    if isinstance(values, str) or not isinstance(values, Iterable):
        raise TypeError(f"{name} must be a sequence of strings, got {values!r}")
    out = tuple(values)
    if not out and not allow_empty:
        raise ValueError(f"{name} must not be empty")
    for v in out:
        if not isinstance(v, str) or not v:
            raise TypeError(f"{name} must contain non-empty strings, got {v!r}")
    dup = sorted({v for v in out if out.count(v) > 1})
    if dup:
        raise ValueError(f"{name} contains duplicate names {dup}")
    return out


def as_finite_vector(name: str, value: Any, n: int) -> np.ndarray:
    """Return ``value`` as a finite float vector of length ``n`` or raise."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be numeric, got {value!r}") from exc
    arr = arr.reshape(-1) if arr.ndim <= 1 or 1 in arr.shape else arr
    if arr.ndim != 1 or arr.size != n:
        raise ValueError(f"{name} must have length {n}, got shape {np.shape(value)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr.copy()


def check_buffer_size(n_clusters: int, n_samples: int, buffer_batches: int) -> int:
    """Return the buffer size ``n_b = buffer_batches * n_samples``, or raise if
    ``n_clusters`` exceeds it (there could not be that many clusters)."""
    n_b = n_samples * buffer_batches
    if n_clusters > n_b:
        raise ValueError(
            f"n_clusters={n_clusters} exceeds the buffer size "
            f"n_b = buffer_batches * n_samples = {n_b}"
        )
    return n_b


def check_solver(name: object) -> str:
    """Return ``name`` if it is ``"fast"`` or an NLP solver plugin CasADi can load, or raise."""
    if not isinstance(name, str):
        raise TypeError(f"solver must be a string, got {type(name).__name__}")
    if name == "fast":
        return name
    import casadi as ca

    try:
        available = ca.has_nlpsol(name)
    except Exception:  # an unknown name can raise instead of returning False
        available = False
    if not available:
        raise ValueError(
            f"unknown solver {name!r}: give 'fast' or a CasADi nlpsol plugin (e.g. 'ipopt')"
        )
    return name
