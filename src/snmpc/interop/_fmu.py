"""An FMU as the true plant of a closed loop (FMI 2 or 3 model exchange, read with fmpy)."""

from __future__ import annotations

import os
import shutil
from collections.abc import Mapping
from ctypes import POINTER, c_double
from typing import Any

import numpy as np

from .._plant import Plant
from .._problem import Problem
from .._validation import check_positive_real

__all__ = ["FMUPlant"]

_INSTALL = 'pip install "snmpc[interop]"'
_METHODS = ("LSODA", "BDF", "Radau", "RK45", "DOP853")


def _import_fmpy() -> Any:
    try:
        import fmpy
    except ImportError as exc:  # the core never needs it
        raise ModuleNotFoundError(
            f"snmpc.interop.FMUPlant needs fmpy, which is not installed: {_INSTALL}"
        ) from exc
    return fmpy


class FMUPlant(Plant):
    """An FMU as the true system of a closed loop, wherever a :class:`~snmpc.Plant` goes.

    The FMU's model-exchange interface (FMI 2.0 or 3.0, loaded with fmpy) gives the
    state derivatives; each sampling period of the problem, with the input held, is
    integrated by SciPy's ``solve_ivp`` at tight tolerances from the state given to
    :meth:`step`, which is written into the FMU's continuous states first (so that
    the FMU follows the states :func:`~snmpc.simulate` measures). The problem's
    parameters ``w`` are set as the FMU's parameters before its initialization; its
    constraints and costs are evaluated along the trajectory by
    :meth:`~snmpc.Plant.constraint_values` and :meth:`~snmpc.Plant.costs`, as for a
    CasADi plant. A failing FMU call or integration raises ``RuntimeError``, which
    :func:`~snmpc.simulate` records as a stopped run.

    Parameters
    ----------
    problem : Problem
        Supplies the names, the sampling period, the input bounds, the constraints
        and the costs.
    fmu : str or os.PathLike
        Path of the ``.fmu`` archive.
    w : array_like, optional
        True parameters, set in the FMU; the nominal ones when omitted.
    names : mapping of str to str or None, optional
        FMU variable of a state, input or parameter of the problem, by the problem's
        name; a name not in the mapping is the FMU variable's name. A parameter
        mapped to ``None`` is not set (the FMU keeps its own value).
    rtol, atol : float
        Tolerances of the integration.
    method : str, default "LSODA"
        ``solve_ivp`` method: ``"LSODA"``, ``"BDF"``, ``"Radau"``, ``"RK45"`` or
        ``"DOP853"``.
    start_time : float, default 0.0
        FMU time of the first period; each :meth:`step` advances it by ``tau``.

    Raises
    ------
    ModuleNotFoundError
        If fmpy is not installed.
    TypeError
        If ``problem`` is not a :class:`~snmpc.Problem`, ``names`` not a mapping,
        or ``w`` not numeric.
    ValueError
        If the file does not exist or is not an FMU of FMI 2.0 or 3.0 with a
        model-exchange interface for this platform; if it has event indicators
        (events are not handled); if a state, input or parameter has no FMU
        variable, or the FMU's continuous states are not the problem's; if ``w``
        does not have ``nw`` finite entries; or if ``rtol``, ``atol`` or ``method``
        is not valid.
    RuntimeError
        If the FMU cannot be instantiated or initialized.

    Examples
    --------
    >>> from snmpc.interop import FMUPlant
    >>> plant = FMUPlant(problem, "tanks.fmu", w=[0.021, 0.019, 1.05])  # doctest: +SKIP
    >>> snmpc.simulate(controller, plant, x0, n_steps=20)  # doctest: +SKIP
    """

    def __init__(
        self,
        problem: Problem,
        fmu: str | os.PathLike[str],
        w: Any = None,
        *,
        names: Mapping[str, str | None] | None = None,
        rtol: float = 1e-10,
        atol: float = 1e-12,
        method: str = "LSODA",
        start_time: float = 0.0,
    ) -> None:
        fmpy = _import_fmpy()
        if not isinstance(problem, Problem):
            raise TypeError(f"problem must be a snmpc.Problem, got {type(problem).__name__}")
        if problem.n_signals:
            raise ValueError(
                f"an FMU plant does not take the problem's known signals (it has "
                f"{list(problem.signal_names)}): the FMU computes its own inputs over time"
            )
        if problem.n_disturbances:
            raise ValueError(
                f"an FMU plant does not take the problem's disturbances (it has "
                f"{problem.n_disturbances}): the FMU computes its own inputs over time"
            )
        if names is not None and not isinstance(names, Mapping):
            raise TypeError(f"names must be a mapping problem name -> FMU name, got {names!r}")
        if method not in _METHODS:
            raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
        self.problem = problem
        self.w = problem.w_nominal.copy() if w is None else problem.check_parameters(w, "w")
        self.rtol = check_positive_real("rtol", rtol)
        self.atol = check_positive_real("atol", atol)
        self.method = method
        self.path = os.fspath(fmu)
        if not os.path.isfile(self.path):
            raise ValueError(f"fmu {self.path!r} is not a file")
        names = dict(names or {})
        unknown = sorted(set(names) - {*problem.states, *problem.inputs, *problem.parameters})
        if unknown:
            raise ValueError(f"names maps {unknown}, which the problem does not have")
        md = self._read(fmpy)
        by_name = {v.name: v for v in md.modelVariables}

        def vref(kind: str, name: str) -> int:
            target = names.get(name, name)
            if target not in by_name:
                raise ValueError(f"{kind} {name!r}: the FMU has no variable {target!r}")
            return int(by_name[target].valueReference)

        order = [d.variable.derivative.name for d in md.derivatives]  # the FMU's state vector
        mine = [names.get(s, s) for s in problem.states]
        if sorted(order) != sorted(mine):
            raise ValueError(
                f"the FMU's continuous states {order} are not the problem's states {mine}"
            )
        for s in problem.states:
            vref("state", s)
        self._perm = np.array([order.index(n) for n in mine])  # problem j -> FMU position
        self._vr_u = [vref("input", n) for n in problem.inputs]
        self._p_set = [j for j, n in enumerate(problem.parameters) if names.get(n, n) is not None]
        self._vr_w = [vref("parameter", problem.parameters[j]) for j in self._p_set]
        self.start_time = float(start_time)
        self.time = self.start_time
        self._x = np.zeros(problem.nx)
        self._dx = np.zeros(problem.nx)
        self._px = self._x.ctypes.data_as(POINTER(c_double))
        self._pdx = self._dx.ctypes.data_as(POINTER(c_double))
        self._start(fmpy, md)

    # -- constant parameters: set once in the FMU, before its initialization ------------
    @property
    def drifts(self) -> bool:
        """``False``: the FMU's parameters are set once, before its initialization."""
        return False

    @property
    def draws(self) -> bool:
        """``False``: an FMU plant draws nothing (no disturbances, no random walk)."""
        return False

    def parameters_at(self, t: float) -> np.ndarray:
        """The true parameters, the same over every period.

        Parameters
        ----------
        t : float
            A time of the run (units of ``tau``).

        Returns
        -------
        ndarray, shape (nw,)
            ``w``.
        """
        return self.w

    # -- FMU life cycle ----------------------------------------------------------------
    def _read(self, fmpy: Any) -> Any:
        try:
            md = fmpy.read_model_description(self.path)
        except Exception as exc:
            raise ValueError(f"fmu {self.path!r} is not a readable FMU: {exc}") from None
        self._version = str(md.fmiVersion)[:1]
        if self._version not in ("2", "3"):
            raise ValueError(f"fmu {self.path!r} is FMI {md.fmiVersion}: FMI 2.0 or 3.0 needed")
        if md.modelExchange is None:
            raise ValueError(
                f"fmu {self.path!r} has no model-exchange interface (co-simulation only): "
                "not supported"
            )
        if md.numberOfEventIndicators:
            raise ValueError(
                f"fmu {self.path!r} has {md.numberOfEventIndicators} event indicator(s): "
                "events are not supported"
            )
        platforms = fmpy.supported_platforms(self.path)
        here = fmpy.platform if self._version == "2" else fmpy.platform_tuple
        if here not in platforms and not (self._version == "3" and fmpy.platform in platforms):
            raise ValueError(
                f"fmu {self.path!r} has no binary for this platform ({here}): it has {platforms}"
            )
        return md

    def _start(self, fmpy: Any, md: Any) -> None:
        self._unzipdir = fmpy.extract(self.path)
        try:
            self._fmu = fmpy.instantiate_fmu(self._unzipdir, md, fmi_type="ModelExchange")
        except Exception as exc:
            shutil.rmtree(self._unzipdir, ignore_errors=True)
            raise RuntimeError(f"fmu {self.path!r} cannot be instantiated: {exc}") from None
        fmu = self._fmu
        try:
            if self._version == "2":
                fmu.setupExperiment(startTime=self.start_time)
                self._set_real(self._vr_w, self.w[self._p_set])
                fmu.enterInitializationMode()
                fmu.exitInitializationMode()
                while fmu.newDiscreteStates()[0]:
                    pass
            else:
                self._set_real(self._vr_w, self.w[self._p_set])
                fmu.enterInitializationMode(startTime=self.start_time)
                fmu.exitInitializationMode()
                while fmu.updateDiscreteStates()[0]:
                    pass
            fmu.enterContinuousTimeMode()
        except Exception as exc:
            self.close()
            raise RuntimeError(f"fmu {self.path!r} cannot be initialized: {exc}") from None

    def _set_real(self, refs: list[int], values: np.ndarray) -> None:
        if not refs:
            return
        if self._version == "2":
            self._fmu.setReal(refs, [float(v) for v in values])
        else:
            self._fmu.setFloat64(refs, [float(v) for v in values])

    def _derivatives(self, t: float, x_fmu: np.ndarray) -> np.ndarray:
        self._x[:] = x_fmu
        fmu = self._fmu
        fmu.setTime(t)
        fmu.setContinuousStates(self._px, self._x.size)
        if self._version == "2":
            fmu.getDerivatives(self._pdx, self._dx.size)
        else:
            fmu.getContinuousStateDerivatives(self._pdx, self._dx.size)
        return self._dx.copy()

    def close(self) -> None:
        """Free the FMU instance and remove its extracted files; the plant is then unusable."""
        fmu = getattr(self, "_fmu", None)
        self._fmu = None
        if fmu is not None:
            for call in (fmu.terminate, fmu.freeInstance):
                try:
                    call()
                except Exception:  # noqa: S110  (a failing FMU is being discarded)
                    pass
        unzipdir = getattr(self, "_unzipdir", None)
        if unzipdir:
            shutil.rmtree(unzipdir, ignore_errors=True)
            self._unzipdir = None

    def __del__(self) -> None:
        self.close()

    def __enter__(self) -> FMUPlant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the plant ---------------------------------------------------------------------
    def step(self, x: Any, u: Any, t: float = 0.0) -> np.ndarray:
        """Return the state after one sampling period from ``x`` with ``u`` held.

        Parameters
        ----------
        x : array_like, shape (nx,)
            State at the start of the period, written into the FMU's states.
        u : array_like, shape (nu,)
            Input held over the period; it must lie inside the input bounds.
        t : float, default 0.0
            Time of the period's start, as :meth:`snmpc.Plant.step` takes it; unused,
            since the problem of an FMU plant has no known signals.

        Returns
        -------
        ndarray, shape (nx,)
            State at the end of the period, in the problem's order.

        Raises
        ------
        TypeError
            If ``x`` is not numeric.
        ValueError
            If ``x`` or ``u`` has the wrong size, a value that is not finite, or ``u``
            lies outside the input bounds.
        RuntimeError
            If an FMU call or the integration fails, or the plant was closed.
        """
        return self.advance(x, u, self.problem.tau)

    def advance(self, x: Any, u: Any, dt: float, t: float = 0.0) -> np.ndarray:
        """Return the state after ``dt`` (at most one sampling period) with ``u`` held.

        What :class:`~snmpc.realtime.WallClockPlant` calls when an input arrives inside
        a period; the FMU's time advances by ``dt``.

        Parameters
        ----------
        x : array_like, shape (nx,)
            State at the start, written into the FMU's states.
        u : array_like, shape (nu,)
            Input held, inside the input bounds.
        dt : float
            Duration, in ``[0, tau]``.
        t : float, default 0.0
            Time of the start, as :meth:`snmpc.Plant.advance` takes it; unused.

        Returns
        -------
        ndarray, shape (nx,)
            The state after ``dt``, in the problem's order.

        Raises
        ------
        ValueError
            If ``dt`` is outside ``[0, tau]``, or ``x`` or ``u`` is refused as by
            :meth:`step`.
        RuntimeError
            If an FMU call or the integration fails, or the plant was closed.
        """
        from scipy.integrate import solve_ivp

        p = self.problem
        dt = self._check_duration(dt)
        x = p.check_state(x)
        u = p.check_inputs(np.atleast_2d(u))[0]
        if self._fmu is None:
            raise RuntimeError("the FMU plant is closed")
        t0 = self.time
        x_fmu = np.empty(p.nx)
        x_fmu[self._perm] = x
        try:
            self._set_real(self._vr_u, u)
            sol = solve_ivp(
                self._derivatives,
                (t0, t0 + dt),
                x_fmu,
                method=self.method,
                rtol=self.rtol,
                atol=self.atol,
            )
        except Exception as exc:  # fmpy raises its FMICallException, a plain Exception
            raise RuntimeError(f"the FMU failed at t={t0:g}: {exc}") from None
        if not sol.success:
            raise RuntimeError(f"the integration of the FMU failed at t={t0:g}: {sol.message}")
        self.time = t0 + dt
        return sol.y[:, -1][self._perm].copy()

    def __repr__(self) -> str:
        return f"FMUPlant({os.path.basename(self.path)!r}, problem={self.problem.name!r})"
