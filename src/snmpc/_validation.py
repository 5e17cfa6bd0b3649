"""Argument checks shared by every public constructor: each names the bad value."""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable
from typing import Any

import numpy as np


def short_repr(value: Any, width: int = 60) -> str:
    """``repr(value)`` on one line, cut to ``width`` characters: a bad value in a message."""
    text = " ".join(repr(value).split())
    return text if len(text) <= width else text[: width - 3] + "..."


def check_positive_int(name: str, value: Any) -> int:
    """Return ``value`` as an int >= 1 or raise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if value < 1:
        raise ValueError(f"{name} must be >= 1, got {value}")
    return int(value)


def check_nonnegative_int(name: str, value: Any) -> int:
    """Return ``value`` as an int >= 0 or raise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if value < 0:
        raise ValueError(f"{name} must be >= 0, got {value}")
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


def check_cost_finite(problem: Any, x: Any, what: str = "x0") -> None:
    """Raise if the cost, its gradient or its Hessian is not finite at state ``x``.

    Evaluated with the inputs (and the previous input) at the middle of their bounds and
    the nominal parameters: a weight or a constant whose products overflow float64 gives
    an infinite or NaN cost there, which the solver and the closed loop's cost meet from
    the first update on. ``problem`` is a ``snmpc.Problem``.
    """
    import casadi as ca

    x = as_finite_vector(what, x, len(problem.states))
    u_mid = (np.asarray(problem.u_lb, dtype=float) + np.asarray(problem.u_ub, dtype=float)) / 2
    # the model's vector: the nominal parameters, the signals at 0, the disturbances
    w = np.asarray(
        problem.stage_parameters(problem.w_nominal, problem.signal_values(0.0, 1)[0]),
        dtype=float,
    ).reshape(-1)
    # all symbolic, evaluated at the point: numbers put into the expressions would be
    # folded first (a parameter's 0 times an overflow, NaN, simplified to 0)
    xs, us = ca.SX.sym("x", x.size), ca.SX.sym("u", u_mid.size)
    ws, ups = ca.SX.sym("w", w.size), ca.SX.sym("u_prev", u_mid.size)
    z = ca.vertcat(xs, us)
    for name, value in (
        ("stage_cost", problem.stage(xs, us, ws, ups)),
        ("terminal_cost", problem.terminal(xs, ws)),
    ):
        parts = {
            "": value,
            "the gradient of ": ca.gradient(value, z),
            "the Hessian of ": ca.hessian(value, z)[0],
        }
        fn = ca.Function("check", [xs, us, ws, ups], list(parts.values()))
        for prefix, out in zip(parts, fn(x, u_mid, w, u_mid), strict=True):
            arr = np.asarray(ca.DM(out), dtype=float)
            if not np.all(np.isfinite(arr)):
                bad = arr[~np.isfinite(arr)].flat[0]
                raise ValueError(
                    f"{prefix}{name} is {bad} at {what}={x.tolist()} (inputs at the middle "
                    "of their bounds, nominal parameters): a weight or a constant of it "
                    "overflows float64"
                )


def check_penalty_finite(name: str, rho: float, penalty: str) -> None:
    """Raise if the slack penalty ``rho mu^2`` (``penalty="quadratic"``) has a Hessian,
    ``2 rho``, that overflows float64: every solve with that penalty would fail.

    A linear penalty ``rho mu`` has the derivative ``rho`` itself, finite for any finite
    ``rho``. ``name`` is the setting's name in the message.
    """
    if penalty == "quadratic" and not math.isfinite(2.0 * float(rho)):
        raise ValueError(
            f"{name}={float(rho):g} overflows float64 in the Hessian 2*{name} of the slack "
            f"penalty {name}*mu^2 (at most {np.finfo(float).max / 2:.3g})"
        )


#: Limits past which a setting could not run on any machine: refused with the reason.
MAX_HORIZON = 10_000  # stages of an NLP built symbolically
MAX_STEPS = 10_000_000  # sampling periods of one closed loop (its arrays)
MAX_SAMPLES = 100_000  # deterministic problems per update
MAX_BUFFER = 1_000_000  # samples in the buffer


def check_limit(name: str, value: int, limit: int, why: str) -> int:
    """Return ``value`` if it is at most ``limit``, or raise saying ``why``."""
    if value > limit:
        raise ValueError(f"{name}={value} is too large: at most {limit} ({why})")
    return value


def check_buffer_size(n_clusters: int, n_samples: int, buffer_batches: int) -> int:
    """Return the buffer size ``n_b = buffer_batches * n_samples``, or raise if
    ``n_clusters`` exceeds it (there could not be that many clusters) or it is too large."""
    check_limit("n_samples", n_samples, MAX_SAMPLES, "problems solved at every update")
    n_b = n_samples * buffer_batches
    check_limit("n_b = buffer_batches * n_samples", n_b, MAX_BUFFER, "samples clustered")
    if n_clusters > n_b:
        raise ValueError(
            f"n_clusters={n_clusters} exceeds the buffer size "
            f"n_b = buffer_batches * n_samples = {n_b}"
        )
    return n_b


_SOLVERS: dict[str, str] = {}  # plugin -> "" when it solves here, else why not


def check_clock(
    name: str, budget_ms: Any, iteration_ms: Any, clock: Any
) -> tuple[float | None, float | None, str]:
    """A time budget ``name`` of a batch and the clock that measures it, checked together.

    On the simulated clock a budget needs ``iteration_ms``, the modelled cost of an
    iteration; on the wall clock it is measured.
    """
    clock = check_choice("clock", clock, ("simulated", "wall"))
    if budget_ms is not None:
        budget_ms = check_positive_real(name, budget_ms)
    if iteration_ms is not None:
        iteration_ms = check_positive_real("iteration_ms", iteration_ms)
    if budget_ms is not None and clock == "simulated" and iteration_ms is None:
        raise ValueError(
            f"{name}={budget_ms} on the simulated clock needs iteration_ms, the "
            "modelled milliseconds per solver iteration of the batch (or clock='wall')"
        )
    return budget_ms, iteration_ms, clock


def check_timing(
    mode: Any, deadline_ms: Any, iteration_ms: Any, clock: Any
) -> tuple[str, float | None, float | None, str]:
    """The real-time settings of a scenario controller, checked together.

    ``deadline_ms`` on the simulated clock needs ``iteration_ms`` (the modelled cost of an
    iteration), which means nothing on the wall clock.
    """
    mode = check_choice("mode", mode, ("sync", "async"))
    deadline_ms, iteration_ms, clock = check_clock("deadline_ms", deadline_ms, iteration_ms, clock)
    if clock == "wall" and iteration_ms is not None:
        raise ValueError(
            f"iteration_ms={iteration_ms} models the simulated clock; clock='wall' measures"
        )
    return mode, deadline_ms, iteration_ms, clock


def check_solver(name: object) -> str:
    """Return ``name`` if it is ``"fast"`` or an NLP solver plugin that solves here, or raise.

    A plugin is tried once per process on a one-variable problem: CasADi lists plugins
    (``ampl``) that load but cannot solve without software of their own.
    """
    if not isinstance(name, str):
        raise TypeError(f"solver must be a string, got {type(name).__name__}")
    # "fatrop" solves the stage-wise form only (snmpc._solvers.StructuredSolver)
    if name in ("fast", "fatrop"):
        return name
    if name not in _SOLVERS:
        _SOLVERS[name] = _try_solver(name)
    if _SOLVERS[name]:
        raise ValueError(
            f"unknown solver {name!r}: give 'fast' or a CasADi nlpsol plugin that works "
            f"here (e.g. 'ipopt'); {name!r} {_SOLVERS[name]}"
        )
    return name


def _try_solver(name: str) -> str:
    import casadi as ca

    try:
        if not ca.has_nlpsol(name):
            return "is not a plugin of this CasADi"
    except Exception:  # an unknown name can raise instead of returning False
        return "is not a plugin of this CasADi"
    if name in _WRITES_FILES:
        return _try_solver_elsewhere(name)
    x = ca.SX.sym("x")
    try:
        with _quiet():
            solver = ca.nlpsol("probe", name, {"x": x, "f": (x - 1) ** 2})
            solver(x0=0.0)
    except Exception as exc:
        text = " ".join(str(exc).split())
        return f"does not solve here ({text[-120:]})"
    return ""


#: Plugins that write their files into the current folder: tried in a process of their
#: own, in a temporary folder, so that checking a setting leaves nothing behind.
_WRITES_FILES = ("ampl",)


def _try_solver_elsewhere(name: str) -> str:
    import subprocess
    import sys
    import tempfile

    code = (
        "import casadi as ca; x = ca.SX.sym('x'); "
        f"s = ca.nlpsol('probe', {name!r}, {{'x': x, 'f': (x - 1) ** 2}}); s(x0=0.0)"
    )
    with tempfile.TemporaryDirectory(prefix="snmpc-probe-") as folder:
        try:
            done = subprocess.run(
                [sys.executable, "-c", code],
                cwd=folder,
                capture_output=True,
                text=True,
                timeout=60,
                check=False,
            )
        except (OSError, subprocess.TimeoutExpired) as exc:
            return f"could not be tried ({exc})"
    if done.returncode:
        text = " ".join(done.stderr.split())
        return f"does not solve here ({text[-120:]})"
    return ""


def _quiet():  # noqa: ANN202 - a context manager
    """Silence what a solver's C code (and the programs it starts) print while it is tried."""
    import contextlib
    import io
    import os
    import sys

    @contextlib.contextmanager
    def silenced():  # noqa: ANN202
        saved: list[tuple[int, int]] = []
        try:
            for stream in (sys.__stdout__, sys.__stderr__):
                if stream is not None:
                    stream.flush()
                    saved.append((stream.fileno(), os.dup(stream.fileno())))
        except (OSError, ValueError, AttributeError):
            pass
        devnull = os.open(os.devnull, os.O_WRONLY)
        sink = io.StringIO()  # CasADi prints through Python's sys.stdout too
        try:
            for fd, _ in saved:
                os.dup2(devnull, fd)
            with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
                yield
        finally:
            for fd, copy in saved:
                os.dup2(copy, fd)
                os.close(copy)
            os.close(devnull)

    return silenced()
