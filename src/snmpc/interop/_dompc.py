"""A do-mpc model (and its MPC's settings) turned into an :class:`snmpc.Problem`.

The conversion reads the model's and the MPC's own attributes (do-mpc has no public
accessor for the symbolic right-hand side or the bounds as given), so it runs only with
the do-mpc versions it is tested with (:data:`TESTED`, the pin of ``snmpc[interop]``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from .._problem import Problem
from .._sampling import DataSampler, UniformSampler

__all__ = ["DoMPCConversion", "from_do_mpc"]

_INSTALL = 'pip install "snmpc[interop]"'
#: The do-mpc versions the conversion is tested with (a version prefix).
TESTED = "5.1."
_SOFT = ("raise", "hard")


def _import_do_mpc() -> Any:
    try:
        import do_mpc
    except ImportError as exc:  # the core never needs it
        raise ModuleNotFoundError(
            f"snmpc.interop.from_do_mpc needs do-mpc, which is not installed: {_INSTALL}"
        ) from exc
    version = str(getattr(do_mpc, "__version__", "unknown"))
    if not version.startswith(TESTED):
        raise ImportError(
            f"snmpc.interop.from_do_mpc is tested with do-mpc {TESTED}x, found {version}: "
            f"{_INSTALL} installs a tested one"
        )
    return do_mpc


@dataclass(frozen=True)
class DoMPCConversion:
    """What :func:`from_do_mpc` returns: the problem and do-mpc's uncertainty set.

    Parameters
    ----------
    problem : Problem
        The converted optimal control problem; its parameters ``w`` are do-mpc's
        ``_p``, their nominal values its first scenario.
    scenarios : ndarray, shape (n_scenarios, nw)
        The parameter combinations of do-mpc's robust MPC (every combination of the
        values given to ``set_uncertainty_values``, the nominal one first), one row
        each; the nominal vector alone without an uncertainty set.
    sampler : DataSampler or None
        Draws rows of ``scenarios`` with equal weights, as do-mpc weighs its
        scenarios; ``None`` when the model has no parameters.
    """

    problem: Problem
    scenarios: np.ndarray
    sampler: DataSampler | None

    @property
    def box(self) -> UniformSampler | None:
        """Uniform draws over each parameter's range in ``scenarios`` (``None`` if no ``w``)."""
        if self.scenarios.shape[1] == 0:
            return None
        return UniformSampler(self.scenarios.min(axis=0), self.scenarios.max(axis=0))


def from_do_mpc(
    model: Any,
    mpc: Any = None,
    *,
    tau: float | None = None,
    horizon: int | None = None,
    parameters: Mapping[str, float] | None = None,
    u_lb: Any = None,
    u_ub: Any = None,
    stage_cost: Callable[..., Any] | None = None,
    terminal_cost: Callable[..., Any] | None = None,
    soft_constraints: str = "raise",
    substeps: int = 2,
    name: str = "do_mpc",
    signals: Mapping[str, Any] | None = None,
) -> DoMPCConversion:
    """Turn a continuous-time do-mpc model, and its MPC's settings, into a Problem.

    From the model (``do_mpc.model.Model``, set up): the states ``_x``, the inputs
    ``_u``, the parameters ``_p`` (do-mpc's uncertain parameters, snmpc's ``w``) and
    the right-hand side, with the process noise ``_w`` at zero; the time-varying
    parameters ``_tvp`` as the problem's known signals (``signals``). A variable of
    several components gives the names ``<name>_0, <name>_1, ...`` (in the order of
    do-mpc's vector ``cat``). From the MPC (``do_mpc.controller.MPC``, set up or not):
    ``t_step`` and ``n_horizon``; the cost ``lterm`` (stage) and ``mterm`` (terminal);
    ``set_rterm``'s weights, which do-mpc applies to the scaled inputs, as the move
    penalty ``r / scaling^2`` (a custom ``rterm`` expression is added to the stage
    cost, with ``u_prev`` the previous input); the bounds on ``_x`` and ``_u``; the
    scaling of ``_x`` and ``_u``; each ``set_nl_cons(name, expr, ub)`` as the path
    constraint ``expr - ub <= 0`` named ``name``; and the parameter values of
    ``set_uncertainty_values`` (or ``set_p_fun``, read at ``t = 0``) as scenarios.

    Conventions differ in one place: do-mpc pairs ``lterm`` and the nonlinear
    constraints with the state at the start of each period, ``l(x(k), u(k))`` for
    ``k = 0..N-1``, snmpc with the state at its end, ``l(x(k+1), u(k))``
    (:class:`~snmpc.Problem`); the functions are the same, the predicted state they
    see is one period later, and so are the signals they see (each at its state's
    time). do-mpc bounds ``x(N)`` only with terminal bounds, snmpc with the state
    bounds.

    Parameters
    ----------
    model : do_mpc.model.Model
        A continuous-time model on which ``setup()`` was called.
    mpc : do_mpc.controller.MPC, optional
        The MPC built on ``model``; without it, give ``tau``, ``horizon``, ``u_lb``,
        ``u_ub``, ``stage_cost`` and (when the model has parameters) ``parameters``.
    tau : float, optional
        Sampling period; the MPC's ``t_step`` when omitted.
    horizon : int, optional
        Prediction horizon in sampling periods; the MPC's ``n_horizon`` when omitted.
    parameters : mapping of str to float, optional
        Nominal value of every parameter of the model, by name; the MPC's first
        scenario when omitted.
    u_lb, u_ub : sequence of float, optional
        Input bounds, replacing the MPC's (snmpc needs them finite).
    stage_cost, terminal_cost : callable, optional
        Without an MPC: the costs in :class:`~snmpc.Problem`'s form,
        ``stage_cost(x, u, w)`` and ``terminal_cost(x, w)`` (with a keyword ``p`` for
        the signals, where the model has ``_tvp``).
    soft_constraints : {"raise", "hard"}, default "raise"
        What to do with a soft nonlinear constraint of the MPC
        (``set_nl_cons(..., soft_constraint=True)``): refuse it, or make it a path
        constraint like the others (snmpc's NMPC relaxes every path constraint with
        its own slack penalty, and the closed loop counts its violations).
    substeps : int, default 2
        Runge-Kutta-4 steps per sampling period in the controller's predictor.
    name : str, default "do_mpc"
        Name of the problem.
    signals : mapping of str to float, callable or table, optional
        The values of the model's time-varying parameters, by their names above: a
        constant, a function ``fn(t)`` of time or a table of rows ``(t, value)``, as
        :class:`~snmpc.Problem` takes its signals. do-mpc asks its user for a
        ``tvp_fun(t_now)`` on the MPC (``set_tvp_fun``, the values over the horizon)
        and another on the simulator (the values now): a tvp not named here is read
        from the MPC's, its value at ``t_now`` being that of its first stage, so that
        the plant and every prediction see the values do-mpc's MPC would at that
        time. A function defined at module level (or a table) lets a campaign send
        the problem to other processes; the MPC's ``tvp_fun`` usually cannot be sent.

    Returns
    -------
    DoMPCConversion
        The problem, the scenarios of do-mpc's uncertainty set and a sampler of them.

    Raises
    ------
    ModuleNotFoundError
        If do-mpc is not installed.
    TypeError
        If ``model`` is not a do-mpc model or ``mpc`` not a do-mpc MPC; if a cost is
        given together with an MPC, or ``stage_cost`` is missing without one.
    ValueError
        If the model is not set up, or uses a feature that a Problem cannot state
        (discrete-time dynamics, algebraic states, a soft constraint under
        ``soft_constraints="raise"``, terminal bounds other than the state bounds, a
        custom ``rterm`` with scaled inputs); if ``mpc`` is built on another model or
        has no objective; if ``tau``, ``horizon`` or the nominal parameters are
        neither given nor set in the MPC; if a time-varying parameter has no values
        (neither in ``signals`` nor from the MPC's ``tvp_fun``) or ``signals`` names
        one the model does not have; if an input bound is not finite; or if
        :class:`~snmpc.Problem` refuses the result.

    Examples
    --------
    >>> import do_mpc  # doctest: +SKIP
    >>> from snmpc.interop import from_do_mpc
    >>> converted = from_do_mpc(model, mpc)  # doctest: +SKIP
    >>> converted.problem, converted.sampler  # doctest: +SKIP
    """
    do_mpc = _import_do_mpc()
    if not isinstance(model, do_mpc.model.Model):
        raise TypeError(f"model must be a do_mpc.model.Model, got {type(model).__name__}")
    if mpc is not None and not isinstance(mpc, do_mpc.controller.MPC):
        raise TypeError(f"mpc must be a do_mpc.controller.MPC, got {type(mpc).__name__}")
    if soft_constraints not in _SOFT:
        raise ValueError(f"soft_constraints must be one of {_SOFT}, got {soft_constraints!r}")
    _check_model(model)
    if mpc is not None:
        _check_mpc(mpc, model, soft_constraints, (stage_cost, terminal_cost))
    elif stage_cost is None:
        raise TypeError("without an mpc, give stage_cost(x, u, w) (do-mpc's model has no cost)")

    states = _names(model._x)
    inputs = _names(model._u)
    p_names = _names(model._p)
    tvp_names = _names(model._tvp)
    sources = _signal_sources(tvp_names, signals, mpc)
    scenarios = _scenarios(mpc, len(p_names))
    nominal = _nominal(p_names, parameters, scenarios)
    if scenarios is None:
        scenarios = nominal[None, :]
    tau = _setting("tau", tau, mpc, "t_step")
    horizon = _setting("horizon", horizon, mpc, "n_horizon")

    nu = len(inputs)
    zero_z, zero_tvp = ca.DM.zeros(model.n_z), ca.DM.zeros(model.n_tvp)
    zero_noise = ca.DM.zeros(model.n_w)

    if tvp_names:

        def dynamics(x: Any, u: Any, w: Any, p: Any) -> Any:
            return model._rhs_fun(x, u, zero_z, p, w, zero_noise)

    else:

        def dynamics(x: Any, u: Any, w: Any) -> Any:
            return model._rhs_fun(x, u, zero_z, zero_tvp, w, zero_noise)

    kwargs: dict[str, Any] = {}
    if mpc is None:
        lb, ub = _bounds_given(u_lb, u_ub, nu)
        kwargs.update(stage_cost=stage_cost, terminal_cost=terminal_cost, u_lb=lb, u_ub=ub)
    else:
        kwargs.update(_from_mpc(mpc, model, inputs, zero_z, bool(tvp_names)))
        lb = kwargs["u_lb"] if u_lb is None else u_lb
        ub = kwargs["u_ub"] if u_ub is None else u_ub
        kwargs["u_lb"], kwargs["u_ub"] = _bounds_given(lb, ub, nu, inputs)
    return DoMPCConversion(
        problem=Problem(
            states=states,
            inputs=inputs,
            parameters=dict(zip(p_names, nominal.tolist(), strict=True)),
            dynamics=dynamics,
            tau=tau,
            horizon=horizon,
            substeps=substeps,
            positive_parameters=bool(np.all(scenarios > 0)),
            name=name,
            signals=sources or None,
            **kwargs,
        ),
        scenarios=scenarios,
        sampler=DataSampler(scenarios) if p_names else None,
    )


def _check_model(model: Any) -> None:
    if not model.flags.get("setup", False):
        raise ValueError("the do-mpc model is not set up: call model.setup() first")
    if model.model_type != "continuous":
        raise ValueError(
            f"do-mpc model_type={model.model_type!r} is not supported: snmpc.Problem takes "
            "continuous-time dynamics"
        )
    if model.n_z:
        raise ValueError(
            f"the do-mpc model has {model.n_z} algebraic state(s) (a DAE): not supported"
        )


def _check_mpc(mpc: Any, model: Any, soft: str, costs: tuple[Any, Any]) -> None:
    if mpc.model is not model:
        raise ValueError("mpc is built on another do-mpc model than model")
    if any(c is not None for c in costs):
        raise TypeError("stage_cost and terminal_cost come from the mpc: give them without it")
    if not mpc.flags.get("set_objective", False):
        raise ValueError("the do-mpc MPC has no objective: call mpc.set_objective first")
    slacks = [s["slack_name"] for s in mpc.slack_vars_list if _size(s["shape"])]
    if slacks and soft == "raise":
        raise ValueError(
            f"the do-mpc MPC has soft constraints {slacks} (soft_constraint=True): not "
            'supported; pass soft_constraints="hard" to make them path constraints'
        )
    if mpc.flags.get("rterm_fun", False) and np.any(_cat(mpc._u_scaling) != 1.0):
        raise ValueError(
            "a custom do-mpc rterm with scaled inputs is not supported (do-mpc gives it "
            "u_prev scaled and u unscaled); use set_rterm(name=weight) or scaling 1"
        )
    xlb, xub = _cat(mpc._x_lb), _cat(mpc._x_ub)
    tlb, tub = _cat(mpc._x_terminal_lb), _cat(mpc._x_terminal_ub)
    if np.any(np.isfinite(tlb) & (tlb != xlb)) or np.any(np.isfinite(tub) & (tub != xub)):
        raise ValueError(
            "do-mpc terminal bounds other than the state bounds are not supported "
            "(snmpc bounds x(N) with the state bounds)"
        )


def _from_mpc(
    mpc: Any, model: Any, inputs: tuple[str, ...], zero_z: Any, tvp: bool
) -> dict[str, Any]:
    """The MPC's costs, bounds, scaling and constraints; with ``tvp``, functions of ``p``."""
    zero_tvp = ca.DM.zeros(model.n_tvp)
    u_scale = _cat(mpc._u_scaling)
    out: dict[str, Any] = {
        "u_lb": _cat(mpc._u_lb),
        "u_ub": _cat(mpc._u_ub),
        "x_lb": _cat(mpc._x_lb),
        "x_ub": _cat(mpc._x_ub),
        "x_scale": _cat(mpc._x_scaling),
        "u_scale": u_scale,
    }
    lterm, mterm = mpc.lterm_fun, mpc.mterm_fun
    rterm = mpc.rterm_fun if mpc.flags.get("rterm_fun", False) else None
    exprs, names = [], []
    for cons in mpc.nl_cons_list:
        expr = ca.vec(cons["expr"])
        n = expr.numel()
        if n == 0:  # do-mpc's placeholder 'default'
            continue
        ub = np.broadcast_to(np.asarray(ca.DM(cons["ub"]), dtype=float).reshape(-1), (n,))
        for j in range(n):
            if math.isinf(ub[j]) and ub[j] > 0:
                continue  # no bound
            exprs.append(expr[j] - float(ub[j]))
            names.append(cons["expr_name"] if n == 1 else f"{cons['expr_name']}_{j}")
    con = None
    if exprs:
        args = [model._x, model._u, model._z, model._tvp, model._p]
        con = ca.Function("nl_cons", args, [ca.vertcat(*exprs)])
        out["constraint_names"] = names
    if tvp:
        out["terminal_cost"] = lambda x, w, p: mterm(x, p, w)
        if rterm is not None:
            out["stage_cost"] = lambda x, u, w, u_prev, p: (
                lterm(x, u, zero_z, p, w) + rterm(x, u, u_prev, zero_z, p, w)
            )
        else:
            out["stage_cost"] = lambda x, u, w, p: lterm(x, u, zero_z, p, w)
        if con is not None:
            out["path_constraints"] = lambda x, u, w, p: con(x, u, zero_z, p, w)
    else:
        out["terminal_cost"] = lambda x, w: mterm(x, zero_tvp, w)
        if rterm is not None:
            out["stage_cost"] = lambda x, u, w, u_prev: (
                lterm(x, u, zero_z, zero_tvp, w) + rterm(x, u, u_prev, zero_z, zero_tvp, w)
            )
        else:
            out["stage_cost"] = lambda x, u, w: lterm(x, u, zero_z, zero_tvp, w)
        if con is not None:
            out["path_constraints"] = lambda x, u, w: con(x, u, zero_z, zero_tvp, w)
    if rterm is None:
        out["move_penalty"] = _cat(mpc.rterm_factor) / u_scale**2
    return out


def _signal_sources(
    names: tuple[str, ...], signals: Mapping[str, Any] | None, mpc: Any
) -> dict[str, Any]:
    """A source for every time-varying parameter: the given one, else the MPC's ``tvp_fun``."""
    if signals is not None and not isinstance(signals, Mapping):
        raise TypeError(f"signals must map tvp names to values, got {type(signals).__name__}")
    given = dict(signals or {})
    unknown = sorted(str(k) for k in given if k not in names)
    if unknown:
        have = f"its tvp are {list(names)}" if names else "it has none"
        raise ValueError(
            f"signals names {unknown[0]!r}, not a time-varying parameter of the do-mpc "
            f"model ({have})"
        )
    missing = [n for n in names if n not in given]
    if missing and mpc is not None and mpc.flags.get("set_tvp_fun", False):
        tvp_fun = mpc.tvp_fun
        for j, n in enumerate(names):
            if n in given:
                continue

            def now(t: float, j: int = j) -> float:
                return float(_row(tvp_fun(t)["_tvp", 0])[j])

            given[n] = now
        missing = []
    if missing:
        raise ValueError(
            f"the do-mpc model's time-varying parameters {missing} have no values: give "
            "signals={name: constant, fn(t) or table of (t, value)}, or an mpc with "
            "set_tvp_fun"
        )
    return {n: given[n] for n in names}


def _size(shape: Any) -> int:
    return int(np.prod(shape)) if np.ndim(shape) else int(shape)


def _cat(struct: Any) -> np.ndarray:
    return np.asarray(struct.cat, dtype=float).reshape(-1)


def _names(struct: Any) -> tuple[str, ...]:
    """The scalar names of a do-mpc variable struct, without its empty ``default``."""
    out: list[str] = []
    for key in struct.keys():
        n = struct[key].numel() if hasattr(struct[key], "numel") else _size(struct[key].shape)
        if n == 1:
            out.append(key)
        else:
            out.extend(f"{key}_{j}" for j in range(n))
    return tuple(out)


def _scenarios(mpc: Any, nw: int) -> np.ndarray | None:
    if mpc is None or nw == 0 or "p_fun" not in mpc.__dict__:
        return None
    template = mpc.p_fun(0.0)
    rows = [_row(template["_p", i]) for i in range(mpc.n_combinations)]
    return np.array(rows, dtype=float).reshape(len(rows), nw)


def _row(value: Any) -> np.ndarray:
    return np.asarray(ca.DM(value), dtype=float).reshape(-1)


def _nominal(
    names: tuple[str, ...], parameters: Mapping[str, float] | None, scenarios: np.ndarray | None
) -> np.ndarray:
    if parameters is not None:
        if not isinstance(parameters, Mapping):
            raise TypeError(f"parameters must be a mapping name -> value, got {parameters!r}")
        unknown = sorted(set(parameters) - set(names))
        missing = [n for n in names if n not in parameters]
        if unknown or missing:
            raise ValueError(
                f"parameters must name every parameter of the model {list(names)}: "
                f"unknown {unknown}, missing {missing}"
            )
        return np.array([float(parameters[n]) for n in names])
    if not names:
        return np.zeros(0)
    if scenarios is None:
        raise ValueError(
            f"the nominal values of the parameters {list(names)} are unknown: give "
            "parameters={...}, or an mpc with set_uncertainty_values"
        )
    return scenarios[0].copy()


def _setting(name: str, value: Any, mpc: Any, key: str) -> Any:
    if value is None and mpc is not None:
        value = getattr(mpc.settings, key)
    if value is None:
        source = f"the mpc's settings.{key} is not set" if mpc is not None else "no mpc"
        raise ValueError(f"{name} is needed ({source})")
    return value


def _bounds_given(
    lb: Any, ub: Any, nu: int, inputs: tuple[str, ...] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    if lb is None or ub is None:
        raise ValueError("u_lb and u_ub are needed (no mpc to take the input bounds from)")
    out = []
    for label, value in (("u_lb", lb), ("u_ub", ub)):
        arr = np.asarray(value, dtype=float).reshape(-1)
        if arr.size == nu and not np.all(np.isfinite(arr)):
            j = int(np.flatnonzero(~np.isfinite(arr))[0])
            who = f" of {inputs[j]!r}" if inputs else ""
            raise ValueError(
                f"{label}[{j}]={arr[j]}{who} is not finite: snmpc needs finite input "
                f"bounds (set mpc.bounds or pass {label})"
            )
        out.append(arr)
    return out[0], out[1]
