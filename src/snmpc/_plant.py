"""The plant: the true system, integrated more accurately than the controller predicts it."""

from __future__ import annotations

import copy
from typing import Any

import casadi as ca
import numpy as np

from ._problem import Problem
from ._validation import as_finite_vector, check_positive_real

__all__ = ["Plant"]


class Plant:
    """The system of a :class:`Problem` with its own true parameter vector.

    Integrated over each sampling period, with the input held, by CVODES (variable
    order BDF with error control) at tight tolerances, while the controller predicts
    with a fixed-step RK4: the plant is the reference, the predictor an approximation.

    Parameters
    ----------
    problem : Problem
        Supplies the dynamics and the sampling period.
    w : array_like, optional
        True parameters; the nominal ones when omitted.
    rtol, atol : float
        CVODES tolerances.
    measurement_std : array_like, shape (ny,), optional
        Standard deviation of the Gaussian noise on each output of the problem
        (``measure``); no noise when omitted. Only for a problem with outputs.
    drift : callable, float or array_like, optional
        True parameters that vary over time: a function ``drift(t)`` returning the
        ``nw`` parameters of the period starting at ``t`` (``w`` is then its value at
        0), or the per-period standard deviation ``sigma`` (one, or one per
        parameter) of a random walk of their logarithms from ``w``,
        ``w_k = w_{k-1} exp(sigma xi_k)``, ``xi_k ~ N(0, 1)`` from the plant's seed
        (each parameter keeps its sign). Held over each period; constant when omitted.
    seed : int or SeedSequence, optional
        Seed of the plant's own draws: the problem's disturbances and a random-walk
        drift, each period's drawn from a child of it keyed by the period's index (the
        same whichever order the periods are asked in). :func:`~snmpc.simulate` given
        a seed replaces it by a child of that seed; fresh entropy when omitted.

    Raises
    ------
    TypeError
        If ``problem`` is not a :class:`Problem`, or ``w``, ``rtol`` or ``atol`` is
        not numeric.
    ValueError
        If ``w`` does not have ``nw`` finite entries, ``rtol`` or ``atol`` is not
        positive and finite, ``measurement_std`` is given without outputs, has
        another length than the outputs or a negative entry, or ``drift`` is a
        negative or non-finite spread or a function whose value at 0 is not ``nw``
        finite parameters.
    """

    def __init__(
        self,
        problem: Problem,
        w: Any = None,
        *,
        rtol: float = 1e-10,
        atol: float = 1e-12,
        measurement_std: Any = None,
        drift: Any = None,
        seed: int | np.random.SeedSequence | None = None,
    ) -> None:
        if not isinstance(problem, Problem):
            raise TypeError(f"problem must be a snmpc.Problem, got {type(problem).__name__}")
        self.problem = problem
        self.w = problem.w_nominal.copy() if w is None else problem.check_parameters(w, "w")
        if measurement_std is not None and not problem.has_outputs:
            raise ValueError(
                f"measurement_std needs outputs: problem {problem.name!r} measures its "
                "exact state (give it outputs=[...])"
            )
        std = np.zeros(problem.ny) if measurement_std is None else measurement_std
        self.measurement_std = as_finite_vector("measurement_std", std, problem.ny)
        if np.any(self.measurement_std < 0):
            raise ValueError(f"measurement_std must be >= 0, got {self.measurement_std.tolist()}")
        self.rtol = check_positive_real("rtol", rtol)
        self.atol = check_positive_real("atol", atol)
        self._drift_fn, self._drift_sigma = _drift(problem, drift)
        if self._drift_fn is not None and w is None:
            self.w = self._drift_fn(0.0)
        self._seed = _seed_sequence(seed)
        self._forget_draws()
        self._integrator = self._cvodes("plant", problem.tau, scaled=False)
        self._scaled: ca.Function | None = None

    # -- what varies over time: the disturbances and the drifting parameters --------------
    @property
    def drifts(self) -> bool:
        """Whether the true parameters vary over time (``drift``)."""
        return self._drift_fn is not None or self._drift_sigma is not None

    @property
    def draws(self) -> bool:
        """Whether the plant draws anything from its seed (disturbances, a random walk)."""
        return bool(self.problem.n_disturbances) or self._drift_sigma is not None

    def reseeded(self, seed: int | np.random.SeedSequence | None) -> Plant:
        """Return a copy of the plant whose draws come from another seed.

        The copy shares the integrators; this plant is unchanged.

        Parameters
        ----------
        seed : int, SeedSequence or None
            The copy's seed (see ``seed`` of :class:`Plant`).

        Returns
        -------
        Plant
            The copy.
        """
        clone = copy.copy(self)
        clone._seed = _seed_sequence(seed)
        clone._forget_draws()
        return clone

    def _forget_draws(self) -> None:
        self._d_drawn: dict[int, np.ndarray] = {}
        self._walk = np.zeros((1, self.problem.nw))  # log-steps of the walk, period by period

    def _period(self, t: float) -> int:
        """Index of the sampling period that holds time ``t`` (from 0)."""
        return max(0, int(np.floor(float(t) / self.problem.tau + 1e-9)))

    def _child(self, *key: int) -> np.random.Generator:
        s = self._seed
        return np.random.default_rng(
            np.random.SeedSequence(s.entropy, spawn_key=(*s.spawn_key, *key))
        )

    def disturbance_at(self, t: float) -> np.ndarray:
        """The disturbances the plant sees over the sampling period that holds time ``t``.

        Parameters
        ----------
        t : float
            A time of the run (units of ``tau``).

        Returns
        -------
        ndarray, shape (n_disturbances,)
            One draw of the problem's ``disturbance_sampler`` per period (per run with
            ``disturbance_every="run"``); empty without disturbances.
        """
        p = self.problem
        if not p.n_disturbances:
            return np.zeros(0)
        k = 0 if p.disturbance_every == "run" else self._period(t)
        if k not in self._d_drawn:
            self._d_drawn[k] = p.disturbance_sampler.sample(self._child(0, k), 1)[0]
        return self._d_drawn[k]

    def parameters_at(self, t: float) -> np.ndarray:
        """The true parameters over the sampling period that holds time ``t``.

        Parameters
        ----------
        t : float
            A time of the run (units of ``tau``).

        Returns
        -------
        ndarray, shape (nw,)
            ``w`` without drift; else ``drift`` at the period's start, or the random
            walk's value there.
        """
        if self._drift_fn is not None:
            tk = self._period(t) * self.problem.tau
            return self._drift_fn(tk)
        if self._drift_sigma is None:
            return self.w
        k = self._period(t)
        while self._walk.shape[0] <= k:  # extended period by period: its own order
            j = self._walk.shape[0]
            step = self._drift_sigma * self._child(1, j).standard_normal(self.problem.nw)
            self._walk = np.vstack([self._walk, self._walk[-1] + step])
        return self.w * np.exp(self._walk[k])

    def history(self, n: int, t0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """What the plant saw over ``n`` periods from ``t0``: its parameters and disturbances.

        Parameters
        ----------
        n : int
            Number of periods.
        t0 : float, default 0.0
            Start of the first.

        Returns
        -------
        w : ndarray, shape (n, nw)
            The true parameters of each period.
        d : ndarray, shape (n, n_disturbances)
            The disturbances of each period.
        """
        tau, p = self.problem.tau, self.problem
        W = np.array([self.parameters_at(t0 + k * tau) for k in range(n)]).reshape(n, p.nw)
        D = np.array([self.disturbance_at(t0 + k * tau) for k in range(n)])
        return W, D.reshape(n, p.n_disturbances)

    def _cvodes(self, name: str, t_end: float, *, scaled: bool) -> ca.Function:
        """CVODES over ``[0, t_end]``; ``scaled``: the right-hand side times a last input.

        In SX, as the problem's dynamics are written: CVODES evaluates them and their
        Jacobian at every internal step, and through MX symbols each evaluation costs
        more (benchmarks/README.md, "The plant").
        """
        p = self.problem
        # the parameters, the signals and the disturbances held over the period
        nv = p.nw + p.n_signals + p.n_disturbances
        x, u = ca.SX.sym("x", p.nx), ca.SX.sym("u", p.nu + nv + int(scaled))
        rhs = p.f(x, u[: p.nu], u[p.nu : p.nu + nv])
        return ca.integrator(
            name, "cvodes", {"x": x, "u": u, "ode": rhs * u[-1] if scaled else rhs}, 0.0, t_end,
            {"abstol": self.atol, "reltol": self.rtol, "max_num_steps": 100000},
        )  # fmt: skip

    def _held(self, t: float, d: Any = None) -> np.ndarray:
        """The parameters, the signals at ``t`` and the disturbances, held from ``t``."""
        p = self.problem
        if not (p.n_signals or p.n_disturbances or self.drifts):
            return self.w
        if p.n_disturbances:
            d = self.disturbance_at(t) if d is None else self._check_d(d)
        return p.stage_parameters(self.parameters_at(t), p.signal_values(t, 1)[0], d)

    def _check_d(self, d: Any) -> np.ndarray:
        return as_finite_vector("d", d, self.problem.n_disturbances)

    def _stage_w(self, t0: float, n: int) -> np.ndarray:
        """The model's parameter column at ``x(i)``, ``i = 1..n``: those of the period
        leading to it, the signals at its time."""
        p = self.problem
        if not (p.n_disturbances or self.drifts):
            W = np.tile(self.w[:, None], n)
            if not p.n_signals:
                return W
            return np.vstack([W, p.signal_values(t0 + p.tau, n).T])
        Wp, D = self.history(n, t0)
        parts = [Wp.T]
        if p.n_signals:
            parts.append(p.signal_values(t0 + p.tau, n).T)
        parts.append(D.T)
        return np.vstack(parts).reshape(-1, n)

    def measure(self, x: Any, u: Any, t: float, rng: np.random.Generator) -> np.ndarray:
        """What the sensors read at state ``x``: the problem's outputs, plus their noise.

        Parameters
        ----------
        x : array_like, shape (nx,)
            The plant's true state.
        u : array_like, shape (nu,)
            The input held at that time.
        t : float
            Time of the measurement (the signals' values then).
        rng : numpy.random.Generator
            Draws the noise, Gaussian with ``measurement_std``.

        Returns
        -------
        ndarray, shape (ny,)
            The measurement ``y``; the exact state for a problem without outputs.
        """
        p = self.problem
        x = p.check_state(x)
        if not p.has_outputs:
            return x
        w = p.stage_parameters(self.parameters_at(t), p.signal_values(t, 1)[0])
        y = np.asarray(p.output(x, np.asarray(u, dtype=float), w), dtype=float).reshape(-1)
        return y + self.measurement_std * rng.standard_normal(p.ny)

    def step(self, x: Any, u: Any, t: float = 0.0, *, d: Any = None) -> np.ndarray:
        """Return the state after one sampling period from ``x`` with ``u`` held.

        Parameters
        ----------
        x : array_like, shape (nx,)
            State at the start of the period.
        u : array_like, shape (nu,)
            Input held over the period; it must lie inside the input bounds.
        t : float, default 0.0
            Time of the period's start: the known signals are held at their value then,
            the disturbances and drifting parameters at the period's.
        d : array_like, shape (n_disturbances,), optional
            The disturbances held over the period instead of the plant's own draw.

        Returns
        -------
        ndarray, shape (nx,)
            State at the end of the period, under the plant's true parameters.

        Raises
        ------
        TypeError
            If ``x`` is not numeric.
        ValueError
            If ``x`` or ``u`` has the wrong size, a value that is not finite, or ``u``
            lies outside the input bounds.
        """
        p = self.problem
        x = p.check_state(x)
        u = p.check_inputs(np.atleast_2d(u))[0]
        out = self._integrator(x0=x, u=np.concatenate([u, self._held(t, d)]))
        return np.asarray(out["xf"]).reshape(-1)

    def advance(self, x: Any, u: Any, dt: float, t: float = 0.0) -> np.ndarray:
        """Return the state after ``dt`` (at most one sampling period) with ``u`` held.

        What a plant on its own clock needs when an input arrives inside a period.

        Parameters
        ----------
        x : array_like, shape (nx,)
            State at the start.
        u : array_like, shape (nu,)
            Input held, inside the input bounds.
        dt : float
            Duration, in ``[0, tau]``.
        t : float, default 0.0
            Time of the start (the signals are held at their value then).

        Returns
        -------
        ndarray, shape (nx,)
            The state after ``dt``.

        Raises
        ------
        ValueError
            If ``dt`` is outside ``[0, tau]``, or ``x`` or ``u`` is refused as by
            :meth:`step`.
        """
        p = self.problem
        dt = self._check_duration(dt)
        x = p.check_state(x)
        u = p.check_inputs(np.atleast_2d(u))[0]
        if dt == 0.0:
            return x
        if self._scaled is None:
            # the same CVODES over [0, 1], its right-hand side scaled by the duration
            self._scaled = self._cvodes("plant_dt", 1.0, scaled=True)
        out = self._scaled(x0=x, u=np.concatenate([u, self._held(t), [dt]]))
        return np.asarray(out["xf"]).reshape(-1)

    def _check_duration(self, dt: Any) -> float:
        """``dt`` as a float in ``[0, tau]`` (what :meth:`advance` integrates), or raise."""
        tau = self.problem.tau
        dt = float(dt)
        if not 0.0 <= dt <= tau * (1 + 1e-12):
            raise ValueError(f"dt={dt} is outside [0, tau={tau}]")
        return dt

    def run(self, x0: Any, u: Any, t0: float = 0.0) -> np.ndarray:
        """Return the states under a piecewise-constant input schedule.

        Parameters
        ----------
        x0 : array_like, shape (nx,)
            Initial state.
        u : array_like, shape (n, nu)
            Input of each sampling period, inside the input bounds; a 1-D array is
            read as one column when ``nu == 1``.
        t0 : float, default 0.0
            Time of ``x0`` (where the known signals start).

        Returns
        -------
        ndarray, shape (n+1, nx)
            ``x0`` followed by the state at the end of each period.

        Raises
        ------
        TypeError
            If ``x0`` is not numeric.
        ValueError
            If ``x0`` or ``u`` has the wrong shape, a value that is not finite, or
            ``u`` lies outside the input bounds.
        RuntimeError
            If the integration fails.
        """
        p = self.problem
        x = p.check_state(x0, "x0")
        U = p.check_inputs(u)
        X = np.empty((U.shape[0] + 1, p.nx))
        X[0] = x
        for k, uk in enumerate(U):  # step(): a subclass's own integration runs the schedule
            X[k + 1] = self.step(X[k], uk, t0 + k * p.tau)
        return X

    def constraint_values(self, X: np.ndarray, U: np.ndarray, t0: float = 0.0) -> np.ndarray:
        """Return the path constraints ``c(x(i), u(i-1), w_true)`` for ``i = 1..n``.

        As in the controller's problem, each state is paired with the input held over
        the period leading to it, and the initial state is not constrained.

        Parameters
        ----------
        X : ndarray, shape (n+1, nx)
            States, ``X[0]`` being the initial one (e.g. from :meth:`run`).
        U : ndarray, shape (n, nu)
            Inputs, ``U[i-1]`` held from ``X[i-1]`` to ``X[i]``.
        t0 : float, default 0.0
            Time of ``X[0]`` (the signals are taken at each state's time).

        Returns
        -------
        ndarray, shape (n, nc)
            Constraint values at the plant's true parameters (``<= 0`` means
            satisfied); ``nc`` may be 0.
        """
        p = self.problem
        if p.nc == 0 or U.shape[0] == 0:  # CasADi maps nothing over zero periods
            return np.zeros((U.shape[0], p.nc))
        C = p.constraints.map(U.shape[0])(X[1:].T, U.T, self._stage_w(t0, U.shape[0]))
        return np.asarray(C).T.reshape(U.shape[0], p.nc)

    def costs(
        self, X: np.ndarray, U: np.ndarray, u_init: np.ndarray | None = None, t0: float = 0.0
    ) -> tuple[np.ndarray, float]:
        """Return the stage costs along a trajectory and the terminal cost of its end.

        As in the controller's problem, ``stage_cost(x(i), u(i-1), w, u(i-2))`` for
        ``i = 1..n``, at the plant's true parameters, ``u(-1)`` being ``u_init``.

        Parameters
        ----------
        X : ndarray, shape (n+1, nx)
            States, ``X[0]`` being the initial one.
        U : ndarray, shape (n, nu)
            Inputs, ``U[i-1]`` held from ``X[i-1]`` to ``X[i]``.
        u_init : ndarray, shape (nu,), optional
            Input applied before ``U[0]``; :meth:`Problem.default_previous_input`
            when omitted.
        t0 : float, default 0.0
            Time of ``X[0]`` (the signals are taken at each state's time).

        Returns
        -------
        stage : ndarray, shape (n,)
            The stage cost of each period.
        terminal : float
            ``terminal_cost(x(n), w)``.
        """
        p = self.problem
        n = U.shape[0]
        u0 = p.check_previous_input(u_init)
        U_prev = np.vstack([u0[None, :], U[:-1]]) if n else np.zeros((0, p.nu))
        W = self._stage_w(t0, n)
        stage = (
            np.asarray(p.stage.map(n)(X[1:].T, U.T, W, U_prev.T)).reshape(-1) if n else np.zeros(0)
        )
        last = W[:, -1] if n and (p.n_disturbances or self.drifts) else self._held(t0 + n * p.tau)
        terminal = float(p.terminal(X[-1], last))
        return stage, terminal


def _seed_sequence(seed: Any) -> np.random.SeedSequence:
    if isinstance(seed, np.random.SeedSequence):
        return seed
    try:
        return np.random.SeedSequence(seed)
    except (TypeError, ValueError):
        raise TypeError(
            f"seed must be None, a non-negative integer or a numpy SeedSequence, got {seed!r}"
        ) from None


def _drift(problem: Problem, drift: Any) -> tuple[Any, Any]:
    """``drift`` as (a checked function of time, or None; a walk's spread, or None)."""
    if drift is None:
        return None, None
    if callable(drift):

        def at(t: float) -> np.ndarray:
            try:
                value = drift(float(t))
            except (TypeError, ValueError) as exc:
                raise ValueError(f"drift({t:g}) failed: {exc}") from None
            return problem.check_parameters(value, f"drift({t:g})")

        at(0.0)
        return at, None
    if isinstance(drift, str | bool):
        raise TypeError(
            f"drift must be a function of time or a random walk's spread, got {drift!r}"
        )
    sigma = as_finite_vector(
        "drift", [drift] * problem.nw if np.ndim(drift) == 0 else drift, problem.nw
    )
    if np.any(sigma < 0):
        raise ValueError(f"drift must be >= 0 (a standard deviation), got {sigma.tolist()}")
    return None, sigma
