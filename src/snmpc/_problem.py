"""Model-agnostic statement of an optimal control problem with uncertain parameters."""

from __future__ import annotations

import inspect
import math
import re
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import casadi as ca
import numpy as np

from ._validation import (
    MAX_HORIZON,
    as_finite_vector,
    check_choice,
    check_limit,
    check_names,
    check_positive_int,
    check_positive_real,
    short_repr,
)

__all__ = ["Problem"]

_Expr = Any  # a CasADi SX/MX expression; CasADi ships no type stubs


class Problem:
    """An optimal control problem whose dynamics depend on uncertain parameters ``w``.

    The user writes the continuous-time dynamics, the costs and the path constraints
    with CasADi symbols; the problem turns them into CasADi functions once, at
    construction, so that it can be pickled to worker processes and re-used by
    every transcription (deterministic, scenario, plant).

    Cost and constraints follow the paper's convention: over a horizon of ``N``
    sampling periods the predicted states ``x(1), ..., x(N)`` are each paired with the
    input ``u(i-1)`` that was held over the period leading to them, so

    ``J = terminal_cost(x(N), w) + sum_{i=1..N} stage_cost(x(i), u(i-1), w)``

    and the path constraints ``c(x(i), u(i-1), w) <= 0`` hold for ``i = 1..N``. The
    measured state ``x(0)`` is not constrained: no input can change it.

    Parameters
    ----------
    states, inputs : sequence of str
        Names of the state and input components (their order is the vector order).
    parameters : mapping of str to float
        Names of the uncertain parameters ``w`` and their nominal values ``w̄``.
    dynamics : callable
        ``dynamics(x, u, w)`` returns ``dx/dt`` as a CasADi expression of the column
        vectors ``x``, ``u`` and ``w``.
    stage_cost : callable
        ``stage_cost(x, u, w)`` returns a scalar expression. A stage cost that takes a
        fourth argument, ``stage_cost(x, u, w, u_prev)``, also sees the input of the
        period before (``u_prev`` is ``u(i-2)`` beside ``u(i-1)``; for the first period
        of a prediction, the input applied last on the plant): input-move penalties
        of any form.
    terminal_cost : callable, optional
        ``terminal_cost(x, w)`` returns a scalar expression; zero when omitted.
    path_constraints : callable, optional
        ``path_constraints(x, u, w)`` returns a vector expression ``c`` with the
        convention ``c <= 0``. Without it the problem is unconstrained but for bounds.
        A comparison is not a constraint here: ``x[0] >= 70`` is written ``70 - x[0]``.
    constraint_names : sequence of str, optional
        One name per component of ``c``; ``c0, c1, ...`` when omitted.
    move_penalty : float or sequence of float, optional
        Weights ``r`` of the input-move penalty ``sum_j r_j (u_j - u_prev_j)^2``
        added to the stage cost (do-mpc's ``rterm``); one weight for every input, or
        one per input, each finite and >= 0.
    tau : float
        Sampling period (time units of the dynamics).
    horizon : int
        Prediction horizon ``N`` in sampling periods.
    u_lb, u_ub : sequence of float
        Input bounds (finite, ``u_lb <= u_ub``).
    x_lb, x_ub : sequence of float, optional
        Hard bounds on the predicted states ``x(1..N)``; ``-inf``/``inf`` allowed.
    x_scale, u_scale : sequence of float, optional
        Positive typical magnitudes; the transcription optimizes ``x / x_scale`` and
        ``u / u_scale`` so that IPOPT sees variables of order one.
    substeps : int, default 2
        Runge-Kutta-4 steps per sampling period in the controller's predictor.
    positive_parameters : bool, default True
        Whether every parameter is physically positive; samplers use it to refuse
        or repair draws that change a parameter's sign.
    name : str, default "problem"
        Label of the problem, shown by ``repr`` and recorded as the ``problem``
        attribute of every closed-loop run.
    signals : mapping of str to float, callable or table, optional
        Signals known in advance (a setpoint, a price, a weather forecast), by name: a
        constant, a function ``fn(t)`` of time (units of ``tau``) returning a number,
        or a table of rows ``(t, value)`` held from each ``t`` to the next (the first
        value before it). A model function that takes a keyword ``p`` receives their
        column vector: ``dynamics(x, u, w, p)`` sees the values at the start of each
        period, held over it; the stage cost and the constraints at the time of the
        state they are given (``x(i)`` at ``t + i * tau``); the terminal cost at the
        end of the horizon. Every controller predicts with them and the plant moves
        with them (``signal_values``).
    disturbances : mapping of str to float, optional
        Process disturbances ``d`` that the controller does not know, by name, with
        the value a controller assumes when it is not told their distribution (zero
        for an additive load, for instance). Dynamics that take a keyword ``d``
        receive their column vector, ``dynamics(x, u, w, d=...)`` (an additive
        disturbance is ``+ d[0]`` in one rate), held over each sampling period; only
        the dynamics take them. The plant draws them (:class:`Plant`); a scenario
        controller given ``disturbance_sampler`` draws them too, one value per
        period over its horizon and per scenario.
    disturbance_sampler : Sampler or callable, optional
        Their distribution: a :class:`Sampler` of ``len(disturbances)``-vectors or a
        function ``fn(rng, n)``; required with ``disturbances``.
    disturbance_every : {"period", "run"}, default "period"
        Whether a new value is drawn at every sampling period, or once per run (and
        held over it).
    outputs : sequence of str, optional
        Names of the measured outputs ``y``; without them the closed loop measures the
        exact state. With outputs and no ``output_map``, each output must be a state
        (its name), measured directly.
    output_map : callable, optional
        ``output_map(x, u, w)`` (with a keyword ``p`` for the signals) returns ``y``,
        one component per output.

    Raises
    ------
    TypeError
        If ``parameters`` is not a mapping, a name is not a non-empty string, a value
        is not numeric, a count is not an integer, ``dynamics``, ``stage_cost``,
        ``terminal_cost`` or ``path_constraints`` is not callable, or one returns
        something else than a CasADi expression of the symbols (a float or a numpy
        array of numbers, for instance).
    ValueError
        If ``states`` or ``inputs`` is empty or names repeat; a vector has the wrong
        length; a nominal value, an input bound or a scale is not finite; ``tau``,
        ``horizon``, ``substeps`` or a scale is not positive; a lower bound is above
        its upper bound; a state bound is NaN or an infinite bound on the wrong side;
        an expression has the wrong number of components; ``constraint_names`` does
        not name every component of ``c``; ``positive_parameters`` is true while a
        nominal value is not positive; an expression holds a constant NaN or infinity
        (``math.exp`` or another non-CasADi function applied to a symbol); a component
        of the dynamics, a cost or the constraints depends on ``x``, ``u``, ``w`` only
        through comparisons or logical operations (a 0/1 value, whose derivative is zero:
        ``x[0] >= 70`` as a constraint, ``ca.if_else(x[0] > 1, 1, 0)`` as a cost; a
        comparison in ``ca.if_else(condition, a, b)`` choosing between expressions of
        the arguments is accepted); a ``move_penalty`` weight is negative or not
        finite; or ``disturbances`` come without ``disturbance_sampler`` (or the
        sampler without them), their nominal values are not finite, the sampler draws
        vectors of another width, or ``disturbance_every`` is neither choice.

    Examples
    --------
    >>> import snmpc
    >>> p = snmpc.Problem(
    ...     states=["x"], inputs=["u"], parameters={"a": 1.0},
    ...     dynamics=lambda x, u, w: -w[0] * x + u,
    ...     stage_cost=lambda x, u, w: x[0] ** 2 + u[0] ** 2,
    ...     tau=0.1, horizon=5, u_lb=[-1.0], u_ub=[1.0],
    ... )
    >>> p.nx, p.nu, p.nw
    (1, 1, 1)
    """

    def __init__(
        self,
        *,
        states: Sequence[str],
        inputs: Sequence[str],
        parameters: Mapping[str, float],
        dynamics: Callable[[_Expr, _Expr, _Expr], _Expr],
        stage_cost: Callable[[_Expr, _Expr, _Expr], _Expr],
        tau: float,
        horizon: int,
        u_lb: Sequence[float],
        u_ub: Sequence[float],
        terminal_cost: Callable[[_Expr, _Expr], _Expr] | None = None,
        path_constraints: Callable[[_Expr, _Expr, _Expr], _Expr] | None = None,
        constraint_names: Sequence[str] | None = None,
        move_penalty: float | Sequence[float] | None = None,
        x_lb: Sequence[float] | None = None,
        x_ub: Sequence[float] | None = None,
        x_scale: Sequence[float] | None = None,
        u_scale: Sequence[float] | None = None,
        substeps: int = 2,
        positive_parameters: bool = True,
        name: str = "problem",
        signals: Mapping[str, Any] | None = None,
        outputs: Sequence[str] | None = None,
        output_map: Callable[..., _Expr] | None = None,
        disturbances: Mapping[str, float] | None = None,
        disturbance_sampler: Any = None,
        disturbance_every: str = "period",
    ) -> None:
        self.states = check_names("states", states)
        self.inputs = check_names("inputs", inputs)
        if not isinstance(parameters, Mapping):
            raise TypeError(
                "parameters must be a mapping name -> nominal value, "
                f"got {type(parameters).__name__}"
            )
        self.parameters = check_names("parameters", list(parameters), allow_empty=True)
        self.w_nominal = as_finite_vector("parameters", list(parameters.values()), len(parameters))
        self.tau = check_positive_real("tau", tau)
        self.horizon = check_limit(
            "horizon", check_positive_int("horizon", horizon), MAX_HORIZON, "stages of the NLP"
        )
        self.substeps = check_positive_int("substeps", substeps)
        self.name = str(name)
        self.positive_parameters = bool(positive_parameters)
        if self.positive_parameters and np.any(self.w_nominal <= 0):
            bad = [n for n, v in zip(self.parameters, self.w_nominal, strict=True) if v <= 0]
            raise ValueError(
                f"positive_parameters=True but nominal values of {bad} are not positive; "
                "pass positive_parameters=False for signed parameters"
            )
        nx, nu = len(self.states), len(self.inputs)
        self.u_lb = as_finite_vector("u_lb", u_lb, nu)
        self.u_ub = as_finite_vector("u_ub", u_ub, nu)
        _check_order("u", self.u_lb, self.u_ub, self.inputs)
        self.x_lb = _as_bound("x_lb", x_lb, nx, -math.inf)
        self.x_ub = _as_bound("x_ub", x_ub, nx, math.inf)
        _check_order("x", self.x_lb, self.x_ub, self.states)
        self.x_scale = _as_scale("x_scale", x_scale, nx)
        self.u_scale = _as_scale("u_scale", u_scale, nu)

        for arg, fn, required in (
            ("dynamics", dynamics, True),
            ("stage_cost", stage_cost, True),
            ("terminal_cost", terminal_cost, False),
            ("path_constraints", path_constraints, False),
        ):
            if (fn is not None or required) and not callable(fn):
                raise TypeError(f"{arg} must be a callable, got {type(fn).__name__} {fn!r}")
        self._signals = _signal_sources(signals)
        self.signal_names = tuple(self._signals)
        self._set_disturbances(disturbances, disturbance_sampler, disturbance_every)
        nw, ns, nd = len(self.parameters), len(self.signal_names), self.n_disturbances
        x = ca.SX.sym("x", nx)
        u = ca.SX.sym("u", nu)
        # The model functions take one vector w = (parameters, signals, disturbances): a
        # problem without signals and disturbances keeps exactly its functions (and its
        # fingerprint).
        wv = ca.SX.sym("w", nw + ns + nd)
        w = wv if ns + nd == 0 else wv[:nw]
        sig = wv[nw : nw + ns] if ns else ca.SX(0, 1)
        dist = wv[nw + ns :] if nd else ca.SX(0, 1)
        u_prev = ca.SX.sym("u_prev", nu)

        def kw(name: str, fn: Callable[..., Any] | None) -> dict[str, Any]:
            if fn is None or not _takes_keyword(fn, "p"):
                return {}
            if ns == 0:
                raise TypeError(f"{name} takes the signals p, but the problem has no signals")
            return {"p": sig}

        dyn_kw = kw("dynamics", dynamics)
        if _takes_keyword(dynamics, "d"):
            if nd == 0:
                raise TypeError(
                    "dynamics takes the disturbances d, but the problem has no disturbances"
                )
            dyn_kw["d"] = dist
        elif nd:
            raise TypeError(
                f"the problem has disturbances {list(self.disturbance_names)}, but dynamics "
                "takes no keyword d: write dynamics(x, u, w, d) and use d in it"
            )
        rhs = _expression("dynamics", _call("dynamics", dynamics, x, u, w, **dyn_kw), nx)
        if _takes_previous_input(stage_cost):
            ell = _call(
                "stage_cost", stage_cost, x, u, w, u_prev, sig="(x, u, w, u_prev)",
                **kw("stage_cost", stage_cost),
            )  # fmt: skip
        else:
            ell = _call("stage_cost", stage_cost, x, u, w, **kw("stage_cost", stage_cost))
        ell = ell_user = _expression("stage_cost", ell, 1)
        self.move_penalty = _as_weights("move_penalty", move_penalty, nu)
        if np.any(self.move_penalty > 0):
            ell = ell + ca.sum1(ca.DM(self.move_penalty) * (u - u_prev) ** 2)
        if terminal_cost is None:
            phi = ca.SX(0)
        else:
            phi = _call(
                "terminal_cost", terminal_cost, x, w, sig="(x, w)",
                **kw("terminal_cost", terminal_cost),
            )  # fmt: skip
            phi = _expression("terminal_cost", phi, 1)
        if path_constraints is None:
            con = ca.SX(0, 1)
        else:
            con = _call(
                "path_constraints", path_constraints, x, u, w,
                **kw("path_constraints", path_constraints),
            )  # fmt: skip
            con = _expression("path_constraints", con, None)
        nc = con.numel()
        args = [x, u, wv, u_prev]
        _check_not_boolean("dynamics", rhs, args, [f" (the rate of {n})" for n in self.states])
        _check_not_boolean("stage_cost", ell_user, args, [""])
        _check_not_boolean("terminal_cost", phi, args, [""])
        if constraint_names is None:
            self.constraint_names = tuple(f"c{j}" for j in range(nc))
        else:
            self.constraint_names = check_names("constraint_names", constraint_names, True)
            if len(self.constraint_names) != nc:
                raise ValueError(
                    f"constraint_names has {len(self.constraint_names)} names but "
                    f"path_constraints returns {nc} components"
                )
        _check_not_boolean(
            "path_constraints", con, args, [f" component {n!r}" for n in self.constraint_names]
        )
        #: Whether the stage cost depends on the previous input (a move penalty).
        self.uses_previous_input = bool(ca.depends_on(ell, u_prev))
        self.f = ca.Function("f", [x, u, wv], [rhs], ["x", "u", "w"], ["xdot"])
        self.stage = ca.Function("l", [x, u, wv, u_prev], [ell], ["x", "u", "w", "u_prev"], ["l"])
        self.terminal = ca.Function("lf", [x, wv], [phi], ["x", "w"], ["lf"])
        self.constraints = ca.Function("c", [x, u, wv], [con], ["x", "u", "w"], ["c"])
        self.output_names, self.output = _outputs(
            self.states, outputs, output_map, x, u, w, wv, kw("output_map", output_map)
        )
        for arg, fn in (
            ("dynamics", self.f),
            ("stage_cost", self.stage),
            ("terminal_cost", self.terminal),
            ("path_constraints", self.constraints),
            ("output_map", self.output),
        ):
            _check_constants(arg, fn)
        self.step = _rk4(self.f, self.tau, self.substeps)

    # -- sizes -------------------------------------------------------------------------
    @property
    def nx(self) -> int:
        """Number of states."""
        return len(self.states)

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return len(self.inputs)

    @property
    def nw(self) -> int:
        """Number of uncertain parameters."""
        return len(self.parameters)

    @property
    def n_signals(self) -> int:
        """Number of known signals."""
        return len(self.signal_names)

    @property
    def n_disturbances(self) -> int:
        """Number of process disturbances the controller does not know."""
        return len(self.disturbance_names)

    @property
    def ny(self) -> int:
        """Number of measured outputs (0: the exact state is measured)."""
        return len(self.output_names)

    @property
    def has_outputs(self) -> bool:
        """Whether the problem measures outputs rather than the exact state."""
        return bool(self.output_names)

    def signal_values(self, t0: float, n: int) -> np.ndarray:
        """The known signals over ``n`` periods from ``t0``.

        Parameters
        ----------
        t0 : float
            Time of the first period's start (units of ``tau``).
        n : int
            Number of values: at ``t0 + k * tau``, ``k = 0 .. n - 1``.

        Returns
        -------
        ndarray, shape (n, n_signals)
            One row per time; no column without signals.

        Raises
        ------
        ValueError
            If a signal's value is not a finite number.
        """
        t = float(t0) + self.tau * np.arange(int(n))
        out = np.zeros((t.size, self.n_signals))
        for j, (name, source) in enumerate(self._signals.items()):
            out[:, j] = source(t, name)
        return out

    def stage_parameters(self, w: Any, p: Any, d: Any = None) -> Any:
        """The vector the model functions take: the parameters ``w``, the signals ``p``,
        then the disturbances ``d``.

        Parameters
        ----------
        w : array_like or CasADi expression, shape (nw,)
            Parameters.
        p : array_like or CasADi expression, shape (n_signals,)
            The signals' values at the stage.
        d : array_like or CasADi expression, shape (n_disturbances,), optional
            The disturbances held over the period; their nominal values when omitted.

        Returns
        -------
        ndarray or CasADi expression, shape (nw + n_signals + n_disturbances,)
            ``w`` itself without signals and disturbances.
        """
        if self.n_signals == 0 and self.n_disturbances == 0:
            return w
        parts = [w, p] if self.n_signals else [w]
        if self.n_disturbances:
            parts.append(self.d_nominal if d is None else d)
        if any(isinstance(v, ca.SX | ca.MX) for v in parts):
            return ca.vertcat(*parts)
        return np.concatenate([np.ravel(v) for v in parts])

    def disturbance_sequences(self, rng: np.random.Generator, n: int, sampler: Any = None) -> Any:
        """Draw ``n`` disturbance sequences over the horizon, one per scenario.

        A scenario controller told the disturbances' distribution appends one of them to
        each sampled parameter vector: its uncertainty is then
        ``(w, d(t_0), ..., d(t_{N-1}))``.

        Parameters
        ----------
        rng : numpy.random.Generator
            Source of the draws.
        n : int
            Number of sequences.
        sampler : Sampler, optional
            Their distribution; the problem's ``disturbance_sampler`` when omitted.

        Returns
        -------
        ndarray, shape (n, N * n_disturbances)
            Period by period; with ``disturbance_every="run"`` one draw held over the
            horizon.
        """
        sampler = self.disturbance_sampler if sampler is None else sampler
        N, nd = self.horizon, self.n_disturbances
        if self.disturbance_every == "run":
            return np.tile(sampler.sample(rng, n), (1, N))
        return sampler.sample(rng, n * N).reshape(n, N * nd)

    def check_uncertainty(self, w: Any, name: str = "w") -> np.ndarray:
        """Return ``w`` as a parameter vector, or one followed by disturbances.

        Parameters
        ----------
        w : array_like
            ``nw`` parameters, or (a problem with disturbances) ``nw`` parameters then
            a disturbance sequence over the horizon (``disturbance_sequences``).
        name : str, default "w"
            Name of the argument in error messages.

        Returns
        -------
        ndarray
            A float copy of ``w``.

        Raises
        ------
        ValueError
            If ``w`` has another number of entries or one is not finite.
        """
        n = np.size(w)
        wide = self.nw + self.n_disturbances * self.horizon
        return as_finite_vector(name, w, wide if self.n_disturbances and n == wide else self.nw)

    def _set_disturbances(self, disturbances: Any, sampler: Any, every: Any) -> None:
        from ._sampling import as_sampler

        self.disturbance_every = check_choice("disturbance_every", every, ("period", "run"))
        if disturbances is None:
            if sampler is not None:
                raise ValueError("disturbance_sampler given without disturbances={name: nominal}")
            self.disturbance_names: tuple[str, ...] = ()
            self.d_nominal = np.zeros(0)
            self.disturbance_sampler = None
            return
        if not isinstance(disturbances, Mapping):
            raise TypeError(
                "disturbances must map names to nominal values, got "
                f"{type(disturbances).__name__} {short_repr(disturbances)}"
            )
        self.disturbance_names = check_names("disturbances", list(disturbances))
        clash = sorted(set(self.disturbance_names) & {*self.parameters, *self.signal_names})
        if clash:
            raise ValueError(f"disturbance {clash[0]!r} is also a parameter or signal name")
        nd = len(self.disturbance_names)
        self.d_nominal = as_finite_vector("disturbances", list(disturbances.values()), nd)
        if sampler is None:
            raise ValueError(
                f"disturbances {list(self.disturbance_names)} need disturbance_sampler, "
                "their distribution (a sampler or fn(rng, n))"
            )
        self.disturbance_sampler = as_sampler(
            sampler, nd, "disturbance_sampler", what="disturbances",
            names=self.disturbance_names,
        )  # fmt: skip

    def with_signals(self, signals: Mapping[str, Any]) -> Problem:
        """Return a copy whose signals come from other sources (the same names).

        The copy shares every CasADi function of this problem; a study uses it to give
        each run signals of its own (a random schedule, another forecast).

        Parameters
        ----------
        signals : mapping of str to float, callable or table
            New sources, by name; a signal not named keeps its source.

        Returns
        -------
        Problem
            The copy; this problem is unchanged.

        Raises
        ------
        ValueError
            If a name is not a signal of the problem.
        """
        new = _signal_sources(signals)
        unknown = sorted(set(new) - set(self.signal_names))
        if unknown:
            raise ValueError(
                f"{unknown[0]!r} is not a signal of the problem; its signals are "
                f"{list(self.signal_names)}"
            )
        return self._replaced(_signals={**self._signals, **new})

    def with_outputs(self, outputs: Sequence[str] | None) -> Problem:
        """Return a copy that measures some of its states, or (``None``) the exact state.

        The copy shares every other CasADi function of this problem: the same model,
        costs and constraints, seen through sensors on the named states (a closed loop
        then needs an estimator; see :func:`snmpc.simulate`).

        Parameters
        ----------
        outputs : sequence of str or None
            The measured states, by name; ``None`` measures the exact state.

        Returns
        -------
        Problem
            The copy; this problem is unchanged.

        Raises
        ------
        ValueError
            If a name is no state of the problem, or names repeat.
        """
        if isinstance(outputs, str):
            outputs = [outputs]
        unknown = [n for n in outputs or () if n not in self.states]
        if unknown:
            raise ValueError(
                f"output {unknown[0]!r} is no state of problem {self.name!r}; its states are "
                f"{list(self.states)}"
            )
        x, u = ca.SX.sym("x", self.nx), ca.SX.sym("u", self.nu)
        wv = ca.SX.sym("w", self.f.size1_in(2))
        names, output = _outputs(self.states, outputs, None, x, u, wv, wv, {})
        return self._replaced(output_names=names, output=output)

    def __deepcopy__(self, memo: dict[int, Any]) -> Problem:
        # A problem is never changed in place (its with_* methods return copies), so a
        # copy of what holds one (a run's estimator) shares it, signal functions included.
        return self

    def __getstate__(self) -> dict[str, Any]:
        # A signal given as a function that pickle cannot carry (a lambda) stays with
        # the process that built the problem: workers are given the values, not it.
        state = dict(self.__dict__)
        state["_signals"] = {k: v.portable() for k, v in self._signals.items()}
        if state.get("disturbance_sampler") is not None:
            state["disturbance_sampler"] = _portable_sampler(state["disturbance_sampler"])
        return state

    @property
    def nc(self) -> int:
        """Number of path-constraint components."""
        return len(self.constraint_names)

    def default_previous_input(self) -> np.ndarray:
        """The input taken as applied before a run when none is given: zero, clipped.

        Only a stage cost that depends on the previous input (a move penalty) sees it.

        Returns
        -------
        ndarray, shape (nu,)
            Zero clipped to the input bounds.
        """
        return np.clip(np.zeros(self.nu), self.u_lb, self.u_ub)

    def check_previous_input(self, u_prev: Any) -> np.ndarray:
        """Return ``u_prev`` as a finite input vector, or the default when ``None``.

        Parameters
        ----------
        u_prev : array_like, shape (nu,), or None
            The input applied on the plant before the update.

        Returns
        -------
        ndarray, shape (nu,)
            A float copy of ``u_prev``, or :meth:`default_previous_input` (read-only).

        Raises
        ------
        TypeError
            If ``u_prev`` is not numeric.
        ValueError
            If ``u_prev`` does not have ``nu`` finite entries.
        """
        if u_prev is None:
            if not hasattr(self, "_u_prev_default"):  # made once: solves ask at every call
                self._u_prev_default = self.default_previous_input()
                self._u_prev_default.flags.writeable = False
            return self._u_prev_default
        return as_finite_vector("u_prev", u_prev, self.nu)

    def fingerprint(self) -> str:
        """A digest of everything the problem computes with, to tell two problems apart.

        Two problems built from the same model and settings have the same fingerprint;
        a change of the dynamics, a cost, a constraint, a bound, a scale, ``tau``, the
        horizon or the nominal parameters changes it.

        Returns
        -------
        str
            A hexadecimal SHA-256 digest.
        """
        import hashlib

        h = hashlib.sha256()
        for fn in (self.f, self.stage, self.terminal, self.constraints):
            h.update(fn.serialize().encode())
        for arr in (self.w_nominal, self.u_lb, self.u_ub, self.x_lb, self.x_ub):
            h.update(np.ascontiguousarray(arr, dtype=float).tobytes())
        for arr in (self.x_scale, self.u_scale):
            h.update(np.ascontiguousarray(arr, dtype=float).tobytes())
        names = (self.states, self.inputs, self.parameters, self.constraint_names)
        h.update(repr((names, self.tau, self.horizon, self.substeps)).encode())
        if self.n_signals:  # values over the first horizon tell two forecasts apart
            h.update(repr(self.signal_names).encode())
            h.update(np.ascontiguousarray(self.signal_values(0.0, self.horizon + 1)).tobytes())
        if self.has_outputs:
            h.update(repr(self.output_names).encode() + self.output.serialize().encode())
        if self.n_disturbances:
            h.update(repr((self.disturbance_names, self.disturbance_every)).encode())
            h.update(repr(self.disturbance_sampler).encode() + self.d_nominal.tobytes())
        return h.hexdigest()

    def with_horizon(self, horizon: int) -> Problem:
        """Return a copy of the problem with another prediction horizon.

        The copy shares the CasADi functions of this problem; only ``horizon`` differs.

        Parameters
        ----------
        horizon : int
            New prediction horizon ``N`` in sampling periods.

        Returns
        -------
        Problem
            The copy; this problem is unchanged.

        Raises
        ------
        TypeError
            If ``horizon`` is not an integer.
        ValueError
            If ``horizon < 1``.
        """
        return self._replaced(
            horizon=check_limit(
                "horizon", check_positive_int("horizon", horizon), MAX_HORIZON, "stages of the NLP"
            )
        )

    def _replaced(self, **attributes: Any) -> Problem:
        """A copy sharing every attribute (the CasADi functions included) but these."""
        clone = object.__new__(Problem)
        clone.__dict__.update(self.__dict__)
        clone.__dict__.update(attributes)
        return clone

    # -- checks used by every consumer -------------------------------------------------
    def check_state(self, x: Any, name: str = "x") -> np.ndarray:
        """Return ``x`` as a finite float vector of length ``nx``.

        Parameters
        ----------
        x : array_like
            A state, with ``nx`` entries (a row or column array is flattened).
        name : str, default "x"
            Name of the argument in error messages.

        Returns
        -------
        ndarray, shape (nx,)
            A float copy of ``x``.

        Raises
        ------
        TypeError
            If ``x`` is not numeric.
        ValueError
            If ``x`` does not have ``nx`` entries or one is not finite.
        """
        return as_finite_vector(name, x, self.nx)

    def check_parameters(self, w: Any, name: str = "w") -> np.ndarray:
        """Return ``w`` as a finite float vector of length ``nw``.

        Parameters
        ----------
        w : array_like
            A parameter vector, with ``nw`` entries in the order of ``parameters``.
        name : str, default "w"
            Name of the argument in error messages.

        Returns
        -------
        ndarray, shape (nw,)
            A float copy of ``w``.

        Raises
        ------
        TypeError
            If ``w`` is not numeric.
        ValueError
            If ``w`` does not have ``nw`` entries or one is not finite.
        """
        return as_finite_vector(name, w, self.nw)

    def check_inputs(self, u: Any, name: str = "u") -> np.ndarray:
        """Return ``u`` as a finite ``(n, nu)`` array inside the input bounds.

        The bounds are met up to a tolerance of ``1e-9`` times the larger of one and
        the width of each input's range.

        Parameters
        ----------
        u : array_like, shape (n, nu)
            An input schedule, one row per sampling period; a 1-D array is read as
            one column when ``nu == 1``.
        name : str, default "u"
            Name of the argument in error messages.

        Returns
        -------
        ndarray, shape (n, nu)
            ``u`` as a float array.

        Raises
        ------
        ValueError
            If ``u`` has the wrong shape, a value that is not finite, or a value
            outside its bounds.
        """
        arr = np.asarray(u, dtype=float)
        if arr.ndim == 1 and self.nu == 1:
            arr = arr[:, None]
        if arr.ndim != 2 or arr.shape[1] != self.nu:
            raise ValueError(f"{name} must have shape (n, {self.nu}), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            i = int(np.argwhere(~np.isfinite(arr))[0][0])
            raise ValueError(f"{name} contains a non-finite value at row {i}: {arr[i].tolist()}")
        tol = 1e-9 * np.maximum(1.0, np.abs(self.u_ub - self.u_lb))
        low = arr < self.u_lb - tol
        high = arr > self.u_ub + tol
        if np.any(low | high):
            i, j = (int(v) for v in np.argwhere(low | high)[0])
            raise ValueError(
                f"{name}[{i}] {self.inputs[j]}={arr[i, j]} is outside its bounds "
                f"[{self.u_lb[j]}, {self.u_ub[j]}]"
            )
        return arr

    def __repr__(self) -> str:
        return (
            f"Problem(name={self.name!r}, nx={self.nx}, nu={self.nu}, nw={self.nw}, "
            f"nc={self.nc}, tau={self.tau}, horizon={self.horizon})"
        )


def _rk4(f: ca.Function, tau: float, substeps: int) -> ca.Function:
    nx, nu, nw = (f.size1_in(i) for i in range(3))
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", nu)
    w = ca.SX.sym("w", nw)
    h = tau / substeps
    xk = x
    for _ in range(substeps):
        k1 = f(xk, u, w)
        k2 = f(xk + h / 2 * k1, u, w)
        k3 = f(xk + h / 2 * k2, u, w)
        k4 = f(xk + h * k3, u, w)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("F", [x, u, w], [xk], ["x", "u", "w"], ["xnext"])


def _takes_previous_input(fn: Callable[..., Any]) -> bool:
    """Whether ``fn`` accepts a fourth positional argument (``u_prev``), not named ``p``."""
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):  # a builtin without a signature: the 3-argument form
        return False
    positional = [
        p for p in params
        if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) and p.name != "p"
    ]  # fmt: skip
    return len(positional) >= 4 or any(p.kind == p.VAR_POSITIONAL for p in params)


def _takes_keyword(fn: Callable[..., Any], name: str) -> bool:
    """Whether ``fn`` has a parameter called ``name`` (the signals: ``p``)."""
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    return name in params and params[name].kind is not inspect.Parameter.POSITIONAL_ONLY


class _Source:
    """One known signal: a constant, a function of time, or a held table."""

    def __init__(self, name: str, value: Any) -> None:
        self.name = name
        self.fn: Callable[[float], Any] | None = None
        self.table: np.ndarray | None = None
        if callable(value):
            self.fn = value
            return
        arr = np.asarray(value, dtype=float) if not isinstance(value, str) else None
        if arr is None or arr.dtype.kind not in "fiu":
            raise TypeError(
                f"signal {name!r} must be a number, a function of time or a table of "
                f"(t, value) rows, got {type(value).__name__} {short_repr(value)}"
            )
        if arr.ndim == 0:
            arr = np.array([[0.0, float(arr)]])
        if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] == 0:
            raise ValueError(
                f"signal {name!r}: a table must have rows (t, value), got shape {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"signal {name!r}: the table holds a value that is not finite")
        if np.any(np.diff(arr[:, 0]) <= 0):
            raise ValueError(f"signal {name!r}: the table's times must increase")
        self.table = arr

    def __call__(self, t: np.ndarray, name: str) -> np.ndarray:
        if self.table is not None:
            i = np.searchsorted(self.table[:, 0], t, side="right") - 1
            return self.table[np.clip(i, 0, None), 1]
        if self.fn is None:
            raise RuntimeError(
                f"signal {name!r} is a function that could not be sent to this process; "
                "give it as a table, or a function defined at module level"
            )
        out = np.empty(t.size)
        for k, tk in enumerate(t):
            try:
                out[k] = float(self.fn(float(tk)))
            except (TypeError, ValueError) as exc:
                raise ValueError(f"signal {name!r} at t={tk:g} must be a number: {exc}") from None
        if not np.all(np.isfinite(out)):
            k = int(np.flatnonzero(~np.isfinite(out))[0])
            raise ValueError(f"signal {name!r} at t={t[k]:g} is {out[k]}, not a finite number")
        return out

    def portable(self) -> _Source:
        import pickle

        if self.fn is None:
            return self
        try:
            pickle.dumps(self.fn)
        except Exception:  # a lambda or a closure: pickle cannot carry it
            clone = object.__new__(_Source)
            clone.__dict__.update(self.__dict__)
            clone.fn = None
            return clone
        return self


class _Carried:
    """A sampler that pickle cannot carry (a lambda, a closure), carried as cloudpickle
    bytes: unpickled where it is first drawn from, so that a process that never draws
    (a batch worker) does not need it."""

    def __init__(self, sampler: Any) -> None:
        self.text, self.nw = repr(sampler), sampler.nw
        self.blob = _cloudpickle().dumps(sampler)
        self._inner: Any = None

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self._inner is None:
            self._inner = _cloudpickle().loads(self.blob)
        return self._inner.sample(rng, n)

    def __getstate__(self) -> dict[str, Any]:
        return {"text": self.text, "nw": self.nw, "blob": self.blob, "_inner": None}

    def __repr__(self) -> str:
        return self.text


def _cloudpickle() -> Any:
    try:
        import cloudpickle
    except ImportError:  # joblib ships one
        from joblib.externals import cloudpickle
    return cloudpickle


def _portable_sampler(sampler: Any) -> Any:
    import pickle

    if isinstance(sampler, _Carried):
        return sampler
    try:
        pickle.dumps(sampler)
    except Exception:  # a lambda or a closure
        return _Carried(sampler)
    return sampler


def _signal_sources(signals: Mapping[str, Any] | None) -> dict[str, _Source]:
    if signals is None:
        return {}
    if not isinstance(signals, Mapping):
        raise TypeError(f"signals must map names to sources, got {type(signals).__name__}")
    names = check_names("signals", list(signals), allow_empty=True)
    return {
        n: v if isinstance(v, _Source) else _Source(n, v)
        for n, v in zip(names, signals.values(), strict=True)
    }


def _outputs(
    states: tuple[str, ...],
    outputs: Sequence[str] | None,
    output_map: Callable[..., Any] | None,
    x: ca.SX,
    u: ca.SX,
    w: ca.SX,
    wv: ca.SX,
    kw: dict[str, Any],
) -> tuple[tuple[str, ...], ca.Function]:
    """The outputs' names and ``y = output(x, u, w)``; none and ``y = x`` without outputs."""
    if outputs is None:
        if output_map is not None:
            raise ValueError("output_map needs outputs=[...], the names of its components")
        return (), ca.Function("h", [x, u, wv], [x], ["x", "u", "w"], ["y"])
    names = check_names("outputs", outputs)
    if output_map is None:
        missing = [n for n in names if n not in states]
        if missing:
            raise ValueError(
                f"output {missing[0]!r} is no state; measure states by name or give "
                "output_map(x, u, w)"
            )
        y = ca.vertcat(*[x[states.index(n)] for n in names])
    else:
        if not callable(output_map):
            raise TypeError(f"output_map must be a callable, got {type(output_map).__name__}")
        y = _expression("output_map", _call("output_map", output_map, x, u, w, **kw), len(names))
    return names, ca.Function("h", [x, u, wv], [y], ["x", "u", "w"], ["y"])


def _call(
    name: str, fn: Callable[..., Any], *args: Any, sig: str = "(x, u, w)", **kwargs: Any
) -> Any:
    """``fn(*args)`` on CasADi symbols, with a failure that names ``name`` and the fix."""
    try:
        return fn(*args, **kwargs)
    except Exception as exc:
        text = " ".join(str(exc).split())
        if isinstance(exc, TypeError) and ("argument" in text or "positional" in text):
            raise TypeError(f"{name} must take {sig}: {text}") from None
        if "truth value" in text or ("symbolic" in text.lower() and "bool" in text.lower()):
            raise TypeError(
                f"{name} uses a Python comparison, if, max, min or abs on CasADi symbols; "
                "use ca.fmax, ca.fmin, ca.fabs or ca.if_else"
            ) from None
        short = text if len(text) <= 160 else text[:157] + "..."
        raise TypeError(
            f"{name} cannot be evaluated on CasADi symbols: {type(exc).__name__}: {short}"
        ) from None


def _is_symbolic(value: Any) -> bool:
    return isinstance(value, ca.SX | ca.MX)


def _expression(name: str, value: Any, size: int | None) -> ca.SX:
    """``value`` as a column SX of ``size`` entries (any size for ``None``), or raise.

    A list or tuple is stacked; at least one entry must be a CasADi expression of the
    symbols: a float or an array of numbers means the model was evaluated outside
    CasADi (``math``, numpy on numbers, ...).
    """
    parts = list(value) if isinstance(value, list | tuple) else [value]
    if not any(_is_symbolic(v) for v in parts):
        raise TypeError(
            f"{name} must return a CasADi expression of its arguments (use casadi "
            f"functions such as ca.exp, not math or numpy on numbers), got "
            f"{type(value).__name__} {short_repr(value)}"
        )
    try:
        expr = ca.vec(ca.SX(ca.vertcat(*parts)) if len(parts) > 1 else ca.SX(parts[0]))
    except Exception as exc:  # CasADi raises NotImplementedError/RuntimeError variants
        raise TypeError(
            f"{name} must return a CasADi expression, got {type(value).__name__}"
        ) from exc
    if expr.numel() == 0 and size is None:
        return ca.SX(0, 1)
    if size is not None and expr.numel() != size:
        raise ValueError(f"{name} must return {size} component(s), got {expr.numel()}")
    return expr


def _check_constants(name: str, fn: ca.Function) -> None:
    """Raise if ``fn`` computes with a constant NaN or infinity.

    ``math.exp(x)`` of a CasADi symbol returns NaN instead of raising, and the NaN then
    surfaces much later, inside the plant's integrator.
    """
    for k in range(fn.n_instructions()):
        if fn.instruction_id(k) == ca.OP_CONST and not math.isfinite(fn.instruction_constant(k)):
            raise ValueError(
                f"{name} holds the constant {fn.instruction_constant(k)}: a function of "
                "math or numpy was applied to a CasADi symbol; use the casadi one "
                "(ca.exp, ca.sqrt, ...)"
            )


#: CasADi operations whose value is 0 or 1: comparisons and logical operations.
_BOOLEAN_OPS = frozenset((ca.OP_LT, ca.OP_LE, ca.OP_EQ, ca.OP_NE, ca.OP_NOT, ca.OP_AND, ca.OP_OR))


def _check_not_boolean(name: str, expr: ca.SX, args: list[ca.SX], labels: list[str]) -> None:
    """Raise if a component of ``expr`` depends on ``args`` only through comparisons.

    Such a component is piecewise constant (a comparison is 0 or 1): its derivative is
    zero wherever it exists, so the optimizer cannot act on it, and a constraint written
    ``x[0] >= 70`` reads 1 where it holds, which ``c <= 0`` counts as violated. A
    comparison that chooses between expressions, ``ca.if_else(x[0] > 1, a, b)`` with
    ``a`` or ``b`` depending on the arguments, leaves a path around the comparison and is
    accepted; ``ca.if_else(x[0] > 1, 1, 0)`` is a 0/1 value and is not.

    The work is done on the function's algorithm, forwards: each slot of the work vector
    records whether it depends on the arguments at all, and whether through a path that
    avoids every comparison (the condition of an ``if_else`` counts as a comparison).
    """
    expr = ca.densify(expr)  # component j is then nonzero j of the output
    fn = ca.Function("check", args, [expr])
    depends: dict[int, tuple[bool, bool]] = {}  # work slot -> (at all, smoothly)
    for k in range(fn.n_instructions()):
        op, ins, outs = fn.instruction_id(k), fn.instruction_input(k), fn.instruction_output(k)
        if op == ca.OP_INPUT:
            depends[outs[0]] = (True, True)
            continue
        if op == ca.OP_CONST:
            depends[outs[0]] = (False, False)
            continue
        seen = [depends.get(i, (False, False)) for i in ins]
        at_all = any(a for a, _ in seen)
        if op == ca.OP_OUTPUT:
            j = outs[1]
            if at_all and not seen[0][1]:
                raise ValueError(_boolean_message(name, expr[j], labels[j]))
            continue
        if op in _BOOLEAN_OPS:
            smooth = False
        elif op == ca.OP_IF_ELSE_ZERO:  # cond ? value : 0, smooth through the value only
            smooth = seen[1][1]
        else:
            smooth = any(b for _, b in seen)
        for o in outs:
            depends[o] = (at_all, smooth)


def _boolean_message(name: str, e: ca.SX, label: str) -> str:
    def text(v: ca.SX) -> str:  # x_0 as the user wrote it, x[0]
        t = re.sub(r"\b(x|u|w|u_prev)_(\d+)\b", r"\1[\2]", str(v))
        return t if len(t) <= 80 else t[:77] + "..."

    compares = not e.is_symbolic() and e.op() in (ca.OP_LE, ca.OP_LT)
    if compares:
        what = f"the comparison {text(e)}, 0 or 1"
    elif not e.is_symbolic() and e.op() in _BOOLEAN_OPS:
        what = f"the logical expression {text(e)}, 0 or 1"
    else:
        what = f"{text(e)}, which depends on its arguments only through comparisons"
    where = f"{name}{label} is {what}"
    if name == "path_constraints":
        if compares:  # a <= b holds where a - b <= 0
            fix = f"write `{text(e.dep(0) - e.dep(1))}` for {text(e.dep(1))} >= {text(e.dep(0))}"
        else:
            fix = "write each condition as its own component (`70 - x[0]` for x[0] >= 70)"
        return f"{where}, which inverts the constraint: {fix} (c <= 0)"
    return (
        f"{where}: its derivative is zero, so no solver can act on it; write a smooth "
        "expression (ca.fmax, ca.fabs, a penalty) or ca.if_else(condition, a, b) between "
        "expressions of the arguments"
    )


def _as_weights(name: str, value: Any, n: int) -> np.ndarray:
    if value is None:
        return np.zeros(n)
    if np.ndim(value) == 0:
        value = [value] * n
    arr = as_finite_vector(name, value, n)
    if np.any(arr < 0):
        raise ValueError(f"{name} must be >= 0, got {arr.tolist()}")
    return arr


def _as_bound(name: str, value: Sequence[float] | None, n: int, default: float) -> np.ndarray:
    if value is None:
        return np.full(n, default)
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have length {n}, got {arr.size}")
    if np.any(np.isnan(arr)):
        raise ValueError(f"{name} contains NaN: {arr.tolist()}")
    wrong = np.isinf(arr) & (np.sign(arr) != np.sign(default))
    if np.any(wrong):
        j = int(np.flatnonzero(wrong)[0])
        raise ValueError(f"{name}[{j}]={arr[j]} is an infinite bound on the wrong side")
    return arr


def _as_scale(name: str, value: Sequence[float] | None, n: int) -> np.ndarray:
    if value is None:
        return np.ones(n)
    arr = as_finite_vector(name, value, n)
    if np.any(arr <= 0):
        raise ValueError(f"{name} must be positive, got {arr.tolist()}")
    return arr


def _check_order(kind: str, lb: np.ndarray, ub: np.ndarray, names: tuple[str, ...]) -> None:
    bad = np.flatnonzero(lb > ub)
    if bad.size:
        j = int(bad[0])
        raise ValueError(
            f"lower bound {kind}_lb[{j}]={lb[j]} of {names[j]!r} is above its upper bound "
            f"{kind}_ub[{j}]={ub[j]}"
        )
