"""A plant on its own clock: the loop of a real-time controller, rehearsed in wall time.

:func:`snmpc.simulate` stops the plant while the controller thinks; a real plant does not.
:class:`WallClockPlant` runs a :class:`~snmpc.Plant` in a thread of its own, one sampling
period per ``period_s`` seconds of wall time, and an input takes effect when it arrives:
an update that takes a third of a period leaves the previous input on the plant for that
third. :func:`run_realtime` drives a controller's loop API (``start()``,
``update(x, t)``, ``close()``) against it and records the run as :func:`simulate` does,
with the delay of every input.
"""

from __future__ import annotations

import bisect
import logging
import threading
import time
from typing import Any

import numpy as np
import xarray as xr

from ._controller import (
    Controller,
    Plan,
    close_controller,
    prepare_controller,
    start_controller,
)
from ._interrupt import check, interruptible
from ._plant import Plant
from ._simulate import late_inputs, loop_length, run_dataset
from ._validation import check_positive_real

__all__ = ["WallClockPlant", "run_realtime"]

_log = logging.getLogger("snmpc")


class WallClockPlant:
    """A plant that runs in wall-clock time in a thread, whatever its controller does.

    Parameters
    ----------
    plant : Plant
        The system; with an ``advance(x, u, dt)`` method (as :class:`~snmpc.Plant`
        has), an input takes effect inside a period, the moment it arrives; without
        one, at the next period's start.
    x0 : array_like, shape (nx,)
        Initial state.
    period_s : float
        Wall seconds per sampling period ``tau``.
    u0 : array_like, shape (nu,), optional
        The input held until the first one arrives; the problem's default previous
        input when omitted.

    Raises
    ------
    TypeError
        If ``plant`` has no ``problem`` and ``step``.
    ValueError
        If ``period_s`` is not positive or ``x0`` or ``u0`` is not a finite vector of
        the right size.

    Notes
    -----
    Use it as a context manager, or call :meth:`start` and :meth:`close`.
    """

    def __init__(self, plant: Plant, x0: Any, *, period_s: float, u0: Any = None) -> None:
        if not (hasattr(plant, "problem") and callable(getattr(plant, "step", None))):
            raise TypeError(f"plant must be a snmpc.Plant, got {type(plant).__name__}")
        self.plant = plant
        p = plant.problem
        if p.n_signals:
            raise ValueError(
                f"a wall-clock plant does not take known signals yet (the problem has "
                f"{list(p.signal_names)}); simulate() runs such a problem"
            )
        if p.n_disturbances or getattr(plant, "drifts", False):
            what = f"disturbances {list(p.disturbance_names)}" if p.n_disturbances else "drift"
            raise ValueError(
                f"a wall-clock plant does not take {what} yet; simulate() runs such a plant"
            )
        self.period_s = check_positive_real("period_s", period_s)
        self._X = [p.check_state(x0, "x0")]
        self._published = [0.0]  # wall seconds from the start at which each state was known
        u0 = p.check_inputs(p.check_previous_input(u0)[None, :], "u0")[0]
        self._held: list[np.ndarray] = []  # the input in effect at the end of each period
        # (plant time from which an input holds, the input), sorted by time
        self._events: list[tuple[float, np.ndarray]] = [(0.0, u0)]
        self._cond = threading.Condition()
        self._closing = False
        self.stopped = ""
        self._wall0 = 0.0
        self._thread: threading.Thread | None = None

    # -- the plant's own clock ----------------------------------------------------------
    def start(self) -> None:
        """Start the plant's clock: period ``k`` ends ``(k + 1) * period_s`` from now."""
        if self._thread is not None:
            return
        self._wall0 = time.perf_counter()
        self._thread = threading.Thread(target=self._run, name="snmpc-plant", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        tau = self.plant.problem.tau
        k = 0
        while True:
            with self._cond:
                end = self._wall0 + (k + 1) * self.period_s
                while not self._closing and time.perf_counter() < end:
                    self._cond.wait(timeout=max(0.0, end - time.perf_counter()))
                if self._closing:
                    return
                pieces = self._pieces(k * tau, (k + 1) * tau)
            try:
                x = self._integrate(self._X[k], pieces)
            except (RuntimeError, ValueError) as exc:
                reason = " ".join(str(exc).split())[-200:]
                x, stop = None, f"the plant's integration failed over period {k}: {reason}"
            else:
                stop = "" if np.all(np.isfinite(x)) else f"the plant's state is not finite: {x}"
            with self._cond:
                if stop:
                    self.stopped = stop
                else:
                    self._X.append(x)
                    self._published.append(time.perf_counter() - self._wall0)
                    self._held.append(pieces[-1][1])
                self._cond.notify_all()
                if stop:
                    return
            k += 1

    def _pieces(self, a: float, b: float) -> list[tuple[float, np.ndarray]]:
        """``(duration, input)`` of each piece of ``[a, b]`` (with the lock held)."""
        times = [e[0] for e in self._events]
        i = max(0, bisect.bisect_right(times, a) - 1)
        out, start, u = [], a, self._events[i][1]
        for t, nxt in self._events[i + 1 :]:
            if t >= b:
                break
            out.append((t - start, u))
            start, u = t, nxt
        out.append((b - start, u))
        return [piece for piece in out if piece[0] > 0] or [(b - a, u)]

    def _integrate(self, x: np.ndarray, pieces: list[tuple[float, np.ndarray]]) -> np.ndarray:
        advance = getattr(self.plant, "advance", None)
        if advance is None or len(pieces) == 1:
            # without advance(), the input of a period is the one held at its end
            return np.asarray(self.plant.step(x, pieces[-1][1]), dtype=float)
        for dt, u in pieces:
            x = advance(x, u, dt)
        return x

    # -- what the controller sees ---------------------------------------------------------
    def measure(self, k: int, timeout: float | None = None) -> np.ndarray:
        """The state at the start of period ``k``, once the plant is there.

        Parameters
        ----------
        k : int
            Period index (0: the initial state).
        timeout : float, optional
            Seconds to wait at most; forever when omitted.

        Returns
        -------
        ndarray, shape (nx,)
            The measured state.

        Raises
        ------
        RuntimeError
            If the plant stopped (its integration failed) before period ``k``, or the
            wait timed out.
        """
        deadline = None if timeout is None else time.perf_counter() + timeout
        with self._cond:
            while len(self._X) <= k and not self.stopped:
                left = None if deadline is None else deadline - time.perf_counter()
                if left is not None and left <= 0:
                    raise RuntimeError(f"the plant did not reach period {k} in {timeout} s")
                # short waits, so that a Ctrl-C reaches the waiting thread
                self._cond.wait(timeout=0.1 if left is None else min(left, 0.1))
            if len(self._X) <= k:
                raise RuntimeError(self.stopped)
            return self._X[k].copy()

    def measurement_delay(self, k: int) -> float:
        """Periods from the start of period ``k`` until its state was known.

        The plant's own integration of the period before takes that long: a real
        sensor is faster, so this part of an input's delay is the rehearsal's, not the
        controller's.

        Parameters
        ----------
        k : int
            A period the plant has reached.

        Returns
        -------
        float
            The delay, in periods.
        """
        with self._cond:
            return max(0.0, self._published[k] / self.period_s - k)

    def apply(self, U: Any, k: int) -> float:
        """Hand the plant the inputs of periods ``k, k+1, ...``, effective on arrival.

        Parameters
        ----------
        U : array_like, shape (n, nu)
            One input per period from period ``k``; each takes effect at its period's
            start or now, whichever is later, and holds until a later one does.
        k : int
            The period of ``U[0]``.

        Returns
        -------
        float
            The delay of ``U[0]``: periods between the start of period ``k`` and now
            (0 if it came before).
        """
        p = self.plant.problem
        U = p.check_inputs(np.atleast_2d(np.asarray(U, dtype=float)), "U")
        with self._cond:
            now = (time.perf_counter() - self._wall0) / self.period_s * p.tau
            first = max(k * p.tau, now)
            # what arrives now replaces, from when it takes effect, what came before
            self._events = [e for e in self._events if e[0] < first]
            for j, u in enumerate(U):
                self._events.append((max((k + j) * p.tau, first), u.copy()))
        return max(0.0, now / p.tau - k)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """The states so far and, per period, the input in effect at its end.

        Returns
        -------
        X : ndarray, shape (n+1, nx)
            States at the start of each period and the end of the last one.
        U : ndarray, shape (n, nu)
            Input held at the end of each period.
        """
        with self._cond:
            U = np.array(self._held).reshape(len(self._held), self.plant.problem.nu)
            return np.array(self._X), U

    def close(self) -> None:
        """Stop the plant's clock and its thread."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join()

    def __enter__(self) -> WallClockPlant:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_realtime(
    controller: Controller,
    plant: Plant,
    x0: Any,
    *,
    period_s: float,
    duration: float | None = None,
    n_steps: int | None = None,
    apply_steps: int | None = None,
    seed: int | np.random.SeedSequence | None = None,
    u_prev: Any = None,
) -> xr.Dataset:
    """Run one closed loop against a plant on its own clock (:class:`WallClockPlant`).

    Every ``apply_steps`` periods the state is measured, the controller's ``update``
    (its ``plan`` for a controller without one) gives the next inputs, and the plant
    applies them when they arrive: a slow update delays its first input, which a
    synchronous run of :func:`snmpc.simulate` never shows. Not deterministic: what the
    plant does depends on how long the updates take on this machine.

    Parameters
    ----------
    controller : Controller
        Reset with ``seed``, started before the plant's clock, closed at the end.
    plant : Plant
        The true system.
    x0 : array_like, shape (nx,)
        Initial state.
    period_s : float
        Wall seconds per sampling period.
    duration : float, optional
        Simulated time; rounded up to whole sampling periods.
    n_steps : int, optional
        Number of sampling periods (instead of ``duration``).
    apply_steps : int, optional
        Periods between updates; the controller's ``apply_steps``, else 1.
    seed : int or SeedSequence, optional
        Seed for the controller's own random draws.
    u_prev : array_like, shape (nu,), optional
        The input on the plant before the first update arrives.

    Returns
    -------
    xarray.Dataset
        As :func:`snmpc.simulate` returns it (``u`` is the input in effect at the end
        of each period), plus per update ``input_delay`` (periods from the start of
        the update's period to the arrival of its first input), ``measurement_delay``
        (the part of it before the state was known: the plant's own integration, see
        :meth:`WallClockPlant.measurement_delay`) and the attr ``period_s``. When
        inputs arrived after their period had ended, a warning on the ``snmpc``
        logger says how many and the worst delay (the figures ``late_inputs`` and
        ``input_delay_max`` of :func:`snmpc.run_summary`).

    Raises
    ------
    TypeError
        If not exactly one of ``duration`` and ``n_steps`` is given.
    ValueError
        If ``period_s``, ``duration``, ``n_steps`` or ``apply_steps`` is not positive,
        ``apply_steps`` exceeds the horizon, or differs from an asynchronous
        controller's.
    """
    p = controller.problem
    x = p.check_state(x0, "x0")
    period_s = check_positive_real("period_s", period_s)
    n_steps, m = loop_length(controller, duration, n_steps, apply_steps)
    u_init = p.check_inputs(p.check_previous_input(u_prev)[None, :], "u_prev")[0]
    update = getattr(controller, "update", None)
    plans: list[tuple[float, Plan]] = []
    delays: list[tuple[float, float]] = []
    with interruptible():
        controller.reset(seed)
        # on the plant's clock no update may pay for a build put off until needed
        startup = start_controller(controller) + prepare_controller(controller)
        try:
            with WallClockPlant(plant, x, period_s=period_s, u0=u_init) as live:
                last = u_init
                for k in range(0, n_steps, m):
                    try:
                        xk = live.measure(k)
                    except RuntimeError:
                        break  # the plant stopped: the run ends with what it has
                    if callable(update):
                        U = update(xk, k * p.tau, u_prev=last)
                        plan = controller.last_plan  # type: ignore[attr-defined]
                    else:
                        plan = controller.plan(xk, k * p.tau, u_prev=last)
                        U = np.clip(plan.u[:m], p.u_lb, p.u_ub)
                    delays.append((live.apply(U, k), live.measurement_delay(k)))
                    plans.append((k * p.tau, plan))
                    last = U[-1]
                    check()
                try:
                    live.measure(n_steps)
                except RuntimeError:
                    pass
                X, U_held = live.trajectory()
                stopped = live.stopped
        finally:
            close_controller(controller)
    n = min(n_steps, U_held.shape[0])
    X, U_held = X[: n + 1], U_held[:n]
    C = plant.constraint_values(X, U_held)
    stage, terminal = plant.costs(X, U_held, u_init)
    run = run_dataset(controller, plant, X, U_held, C, (stage, terminal, u_init), plans, m)
    delays_arr = np.array(delays, dtype=float).reshape(-1, 2)
    run["input_delay"] = (("update",), delays_arr[:, 0])
    run["measurement_delay"] = (("update",), delays_arr[:, 1])
    run.attrs["stopped"] = stopped
    run.attrs["startup_time"] = startup
    run.attrs["period_s"] = period_s
    late = late_inputs(run)
    if late["late_inputs"] > 0:  # the figures of the run are those of inputs that came late
        worst = late["input_delay_max"]
        _log.warning(
            "real-time run: %.0f %% of the inputs arrived after their sampling period had "
            "ended (the worst %.3g periods, %.3g s, late; period_s=%g): the plant ran on "
            "earlier inputs; lengthen period_s or speed up the controller",
            100 * late["late_inputs"],
            worst,
            worst * period_s,
            period_s,
        )
    return run
