"""Closed-loop simulation: controller and plant, recorded step by step as an xarray Dataset."""

from __future__ import annotations

import math
import time
import warnings
from typing import Any

import numpy as np
import xarray as xr

from ._certificate import Certificate, certificate_rng, child_rng
from ._controller import TIMING_PARTS, Controller, Plan, UpdateReport, start_controller
from ._estimation import ExtendedKalmanFilter, check_estimator
from ._interrupt import check, interruptible, shielded
from ._plant import Plant
from ._validation import (
    MAX_STEPS,
    check_cost_finite,
    check_limit,
    check_positive_int,
    check_positive_real,
)

__all__ = ["simulate", "run_summary", "closed_loop_cost", "VIOLATION_TOL"]

#: A plant constraint value above this counts as a violation.
VIOLATION_TOL = 1e-4


def simulate(
    controller: Controller,
    plant: Plant,
    x0: Any,
    *,
    duration: float | None = None,
    n_steps: int | None = None,
    apply_steps: int | None = None,
    seed: int | np.random.SeedSequence | None = None,
    u_prev: Any = None,
    violation_tol: float = VIOLATION_TOL,
    certificate: Certificate | None = None,
    estimator: Any = None,
    x0_estimate: Any = None,
) -> xr.Dataset:
    """Run one closed loop.

    At every update the controller's plan is computed from the measured plant state
    and its first ``apply_steps`` inputs are applied, one sampling period each.

    Parameters
    ----------
    controller : Controller
        Reset (with ``seed``) before the run; its problem sets the sampling period
        and the horizon.
    plant : Plant
        The true system.
    x0 : array_like, shape (nx,)
        Initial plant state.
    duration : float, optional
        Simulated time; rounded up to whole sampling periods.
    n_steps : int, optional
        Number of sampling periods (instead of ``duration``).
    apply_steps : int, optional
        Inputs applied per update (the paper's ``m``, 5 in its study; at most the
        horizon ``N``); the controller's own ``apply_steps`` when omitted, else 1. A
        controller in ``mode="async"`` plans its next batch for that many periods on,
        so another value is refused.
    seed : int or SeedSequence, optional
        Seed for the controller's own random draws, passed to its ``reset``.
    u_prev : array_like, shape (nu,), optional
        The input applied before the run, which a move penalty of the first update
        (and the closed-loop cost) measures the first move from;
        :meth:`Problem.default_previous_input` when omitted.
    violation_tol : float, default 1e-4
        A plant constraint value above it counts as a violation (recorded as the attr
        ``violation_tol``, which :func:`run_summary` uses).
    certificate : Certificate, optional
        Certifies every plan on fresh samples of the model (see :class:`Certificate`),
        drawn from a generator of its own, a child of ``seed``: the controller's draws
        and the run's inputs are the same with or without it.
    estimator : Estimator, optional
        For a problem with outputs: turns the plant's measurements
        (``Plant.measure``, one per sampling period, their noise from a generator
        of its own, a child of ``seed``) into the state the controller and the
        certificate act on (``ExtendedKalmanFilter``,
        ``StateFeedback``, or one of one's own). By default an extended
        Kalman filter on the problem's own model, told the plant's measurement noise
        (at least ``1e-6`` times each output's scale), a process noise of ``1e-3``
        times each state's scale per period, and a prior spread of ``0.1`` times it.
        Without outputs the controller measures the exact state and an estimator is
        refused.
    x0_estimate : array_like, shape (nx,), optional
        The estimator's prior mean of the initial state; ``x0`` when omitted.

    Returns
    -------
    xarray.Dataset
        ``x (time, state)``, ``u (step, input)``, ``c (step, constraint)`` — the plant's
        constraint values —, ``stage_cost (step)`` and ``terminal_cost`` — the cost
        along the plant's trajectory, at its true parameters —, ``u_init (input)``
        (``u_prev``) and ``w_true (parameter)`` (the plant's parameters at the start);
        for a problem with disturbances ``d (step, disturbance)``, those the plant saw
        over each period (drawn from a child of ``seed``), and for a drifting plant
        ``w_period (step, parameter)``, its parameters over each; per update: ``t_update``,
        ``success``, ``status``, ``iterations``, ``slack_max``, ``<part>_time`` for
        each timing part, in seconds, and ``info_<key>`` for each scalar entry of the
        plans' ``info``. The attr ``stopped`` is empty for a complete run; when the
        plant's integration fails (or gives a state that is not finite), the run ends
        there, with what was computed, and ``stopped`` says why. The attr
        ``startup_time`` holds the seconds the controller's ``start()`` took (its
        worker processes and their solvers, before the first update: apart from
        ``update_time``; 0 for a controller without workers). With a
        ``certificate``: per update ``cert_eps_hat``, ``cert_eps_upper`` and
        ``cert_time`` (not part of ``update_time``), and the attrs ``cert_samples``,
        ``cert_beta`` and ``cert_eps``.

    Warns
    -----
    UserWarning
        If ``x0`` lies outside the problem's state bounds (an :class:`~snmpc.Experiment`
        refuses such a state).

    Raises
    ------
    TypeError
        If not exactly one of ``duration`` and ``n_steps`` is given, or a count is
        not an integer.
    ValueError
        If plant and controller are built on problems of different sizes, ``x0`` is
        not a finite state, the controller's cost or its derivatives are not finite at
        ``x0`` (a weight that overflows float64), ``duration``, ``n_steps`` or
        ``apply_steps`` is not positive, ``apply_steps`` exceeds the horizon, or differs
        from an asynchronous controller's.
    """
    problem = controller.problem
    if plant.problem is not problem and (
        plant.problem.nx != problem.nx or plant.problem.nu != problem.nu
    ):
        raise ValueError("plant and controller are built on problems of different sizes")
    x = problem.check_state(x0, "x0")
    outside = np.flatnonzero((x < problem.x_lb) | (x > problem.x_ub))
    if outside.size:
        j = int(outside[0])
        warnings.warn(
            f"x0[{j}]={x[j]} of {problem.states[j]!r} is outside its state bounds "
            f"[{problem.x_lb[j]}, {problem.x_ub[j]}]: the first predictions are infeasible",
            stacklevel=2,
        )
    check_cost_finite(problem, x, "x0")  # else every solve of the run fails
    n_steps, m = loop_length(controller, duration, n_steps, apply_steps)
    tol = check_positive_real("violation_tol", violation_tol)
    estimator = _estimator(problem, plant, estimator)
    x_prior = x if x0_estimate is None else problem.check_state(x0_estimate, "x0_estimate")
    if certificate is not None:
        _check_certificate(certificate, problem)

    u_init = problem.check_inputs(problem.check_previous_input(u_prev)[None, :], "u_prev")[0]
    plant = _seeded_plant(plant, seed)

    X = np.empty((n_steps + 1, problem.nx))
    U = np.empty((n_steps, problem.nu))
    X[0] = x
    Y = np.full((n_steps + 1, problem.ny), np.nan)
    XH = np.full((n_steps + 1, problem.nx), np.nan)
    plans: list[tuple[float, Plan]] = []
    certified: list[tuple[float, float, float]] = []
    k = 0
    stopped = ""
    with interruptible():
        controller.reset(seed)
        startup = start_controller(controller)
        cert_rng = None if certificate is None else certificate_rng(seed)
        if estimator is not None:
            noise_rng = child_rng(seed, 9)
            estimator.reset(x_prior, None if seed is None else child_rng(seed, 10))

        def observe(k: int) -> np.ndarray:
            """The state the controller acts on at period ``k``: measured, or estimated."""
            if estimator is None:
                return X[k]
            u_held = U[k - 1] if k else u_init
            Y[k] = plant.measure(X[k], u_held, k * problem.tau, noise_rng)
            XH[k] = estimator.estimate(Y[k], U[k - 1] if k else None, k * problem.tau)
            return XH[k]

        x_seen = observe(0)
        while k < n_steps and not stopped:
            t = k * problem.tau
            plan = controller.plan(x_seen, t, u_prev=U[k - 1] if k else u_init)
            check()  # a Ctrl-C that a solve swallowed stops the run here
            plans.append((t, plan))
            if certificate is not None:
                # the signals the controller predicted with (its problem's: a study's
                # run may give it signals of its own)
                signals = (
                    problem.signal_values(t, problem.horizon + 1) if problem.n_signals else None
                )
                verdict = certificate.check(x_seen, plan.u, cert_rng, signals=signals)
                certified.append((verdict["eps_hat"], verdict["eps_upper"], verdict["time"]))
            for j in range(min(m, n_steps - k)):
                U[k] = np.clip(plan.u[j], problem.u_lb, problem.u_ub)
                stopped = _plant_step(plant, X, U, k)
                check()
                if stopped:
                    break
                k += 1
                x_seen = observe(k)
    if stopped:  # the run ends, cleanly, with what was computed
        X, U, Y, XH = X[: k + 1], U[:k], Y[: k + 1], XH[: k + 1]
    C = plant.constraint_values(X, U)
    stage, terminal = plant.costs(X, U, u_init)
    run = run_dataset(controller, plant, X, U, C, (stage, terminal, u_init), plans, m)
    _record_plant(run, plant, U.shape[0])
    run.attrs["stopped"] = stopped
    run.attrs["violation_tol"] = tol
    run.attrs["startup_time"] = startup
    # which state the controller (and the certificate) acted on; the metrics use the true
    run.attrs["controlled_state"] = "true" if estimator is None else "estimated"
    if estimator is not None:
        run["y"] = (("time", "output"), Y)
        run["x_estimate"] = (("time", "state"), XH)
        run = run.assign_coords(output=list(problem.output_names))
        run.attrs["estimator"] = repr(estimator)
    if certificate is not None:
        cert = np.array(certified, dtype=float).reshape(-1, 3)
        for j, key in enumerate(("cert_eps_hat", "cert_eps_upper", "cert_time")):
            run[key] = (("update",), cert[:, j])
        run.attrs["cert_samples"] = certificate.n_samples
        run.attrs["cert_beta"] = certificate.beta
        run.attrs["cert_eps"] = certificate.eps
    return run


def _estimator(problem: Any, plant: Plant, estimator: Any) -> Any:
    """The closed loop's estimator: the given one, the default filter, or none."""
    if not problem.has_outputs:
        if estimator is not None:
            raise ValueError(
                f"estimator given, but problem {problem.name!r} has no outputs: the "
                "controller measures the exact state (give the problem outputs=[...])"
            )
        return None
    if estimator is None:
        y_scale = np.abs(
            np.asarray(
                problem.output(
                    problem.x_scale,
                    problem.u_scale,
                    problem.stage_parameters(problem.w_nominal, np.zeros(problem.n_signals)),
                )
            )
        ).reshape(-1)
        std = np.maximum(
            getattr(plant, "measurement_std", np.zeros(problem.ny)),
            1e-6 * np.maximum(y_scale, 1e-12),
        )
        return ExtendedKalmanFilter(
            problem,
            measurement_std=std,
            process_std=1e-3 * problem.x_scale,
            initial_std=1e-1 * problem.x_scale,
        )
    return check_estimator(estimator)


def loop_length(
    controller: Controller, duration: Any, n_steps: Any, apply_steps: Any
) -> tuple[int, int]:
    """The sampling periods of a closed loop and the inputs applied per update, checked.

    ``apply_steps`` defaults to the controller's own (else 1); an asynchronous controller,
    which solves each next batch that many periods on, refuses another value.
    """
    problem = controller.problem
    if (duration is None) == (n_steps is None):
        raise TypeError("give exactly one of duration or n_steps")
    if n_steps is None:
        duration = check_positive_real("duration", duration)
        if duration / problem.tau > MAX_STEPS:  # before the rounding overflows
            raise ValueError(
                f"duration={duration} is {duration / problem.tau:.3g} sampling periods: "
                f"too long to simulate (at most {MAX_STEPS})"
            )
        n_steps = int(math.ceil(duration / problem.tau - 1e-9))
    n_steps = check_limit(
        "n_steps", check_positive_int("n_steps", n_steps), MAX_STEPS, "periods of a run"
    )
    own = getattr(controller, "apply_steps", None)
    m = check_positive_int("apply_steps", (own or 1) if apply_steps is None else apply_steps)
    if getattr(controller, "mode", "sync") == "async" and own is not None and m != own:
        raise ValueError(
            f"apply_steps={m}, but controller {controller.name!r} runs in mode='async' with "
            f"apply_steps={own}: it solves each next batch for {own} periods on"
        )
    if m > problem.horizon:
        raise ValueError(f"apply_steps={m} exceeds the prediction horizon N={problem.horizon}")
    return n_steps, m


def _check_certificate(certificate: Any, problem: Any) -> None:
    if not isinstance(certificate, Certificate):
        raise TypeError(
            f"certificate must be a snmpc.Certificate, got {type(certificate).__name__}"
        )
    c = certificate.problem
    sizes = ("nx", "nu", "nw", "nc", "horizon", "n_signals", "n_disturbances")
    if any(getattr(c, k) != getattr(problem, k) for k in sizes):
        raise ValueError(
            f"certificate is built on problem {c.name!r} of another size than the "
            f"controller's {problem.name!r} (states, inputs, parameters, constraints, "
            "horizon, signals, disturbances)"
        )


#: Spawn key of the plant's own draws (its disturbances, a random walk) under a run's seed.
PLANT_KEY = 11


def _seeded_plant(plant: Plant, seed: Any) -> Plant:
    """The plant of the run: its draws from a child of ``seed`` (its own without a seed).

    A plant whose integration is its own (another ``step``, an FMU's) cannot apply the
    problem's disturbances, so it is refused with a problem that has them.
    """
    p = plant.problem
    if p.n_disturbances and type(plant).step is not Plant.step:
        raise ValueError(
            f"{type(plant).__name__} integrates on its own and does not apply the "
            f"disturbances {list(p.disturbance_names)} of problem {p.name!r}; use a "
            "snmpc.Plant"
        )
    if seed is None or not getattr(plant, "draws", False):
        return plant
    seq = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    return plant.reseeded(
        np.random.SeedSequence(seq.entropy, spawn_key=(*seq.spawn_key, PLANT_KEY))
    )


def _record_plant(run: xr.Dataset, plant: Plant, n: int) -> None:
    """The disturbances the plant saw, and its parameters where they drift, per period."""
    p = plant.problem
    drifts = getattr(plant, "drifts", False)
    if not (p.n_disturbances or drifts):
        return
    W, D = plant.history(n)
    if p.n_disturbances:
        run["d"] = (("step", "disturbance"), D)
        run.coords["disturbance"] = list(p.disturbance_names)
        run.attrs["disturbance_every"] = p.disturbance_every
    if drifts:
        run["w_period"] = (("step", "parameter"), W)


def _plant_step(plant: Plant, X: np.ndarray, U: np.ndarray, k: int) -> str:
    """Integrate period ``k`` into ``X[k + 1]``; the reason, if the integrator failed."""
    tau = plant.problem.tau
    try:
        # as a solve is: a signal raised inside CVODES' right-hand side would end the
        # step as failed (and CVODES print why); it is raised once the step is done
        with shielded():
            # the signals, disturbances and drifting parameters of the period's start
            p = plant.problem
            if p.n_signals or p.n_disturbances or getattr(plant, "drifts", False):
                X[k + 1] = plant.step(X[k], U[k], k * tau)
            else:
                X[k + 1] = plant.step(X[k], U[k])
    except RuntimeError as exc:  # CVODES gave up (a state underflowed, a stiff blow-up)
        reason = " ".join(str(exc).split())[-200:]
        return f"the plant's integration failed over [{k * tau:g}, {(k + 1) * tau:g}]: {reason}"
    if not np.all(np.isfinite(X[k + 1])):
        return f"the plant's state is not finite at t={(k + 1) * tau:g}: {X[k + 1].tolist()}"
    return ""


def _timing(plan: Plan, part: str) -> float:
    """A timing part of a plan; a controller that gives no latency waited for nothing."""
    default = plan.timings.get("update", 0.0) if part == "latency" else 0.0
    return float(plan.timings.get(part, default))


def run_dataset(
    controller: Controller,
    plant: Plant,
    X: np.ndarray,
    U: np.ndarray,
    C: np.ndarray,
    costs: tuple[np.ndarray, float, np.ndarray],
    plans: list[tuple[float, Plan]],
    m: int,
) -> xr.Dataset:
    p = controller.problem
    n = U.shape[0]
    stage, terminal, u_init = costs
    data: dict[str, Any] = {
        "x": (("time", "state"), X),
        "u": (("step", "input"), U),
        "c": (("step", "constraint"), C),
        "stage_cost": (("step",), stage),
        "terminal_cost": ((), terminal),
        "u_init": (("input",), u_init),
        "w_true": (("parameter",), plant.w),
        "t_update": (("update",), np.array([t for t, _ in plans])),
        "success": (("update",), np.array([pl.success for _, pl in plans])),
        "status": (("update",), np.array([pl.status for _, pl in plans], dtype=str)),
        "iterations": (("update",), np.array([pl.iterations for _, pl in plans])),
        "slack_max": (
            ("update",),
            np.array([float(np.max(pl.slack)) if pl.slack.size else 0.0 for _, pl in plans]),
        ),
    }
    for part in TIMING_PARTS:
        data[f"{part}_time"] = (("update",), np.array([_timing(pl, part) for _, pl in plans]))
    figures = [_figures(pl) for _, pl in plans]
    extra_keys = sorted({k for f in figures for k in f})
    for key in extra_keys:
        data[f"info_{key}"] = (
            ("update",),
            np.array([f.get(key, np.nan) for f in figures], dtype=float),
        )
    coords = {
        "time": np.arange(n + 1) * p.tau,
        "step": np.arange(n) * p.tau,
        "state": list(p.states),
        "input": list(p.inputs),
        "constraint": list(p.constraint_names),
        "parameter": list(p.parameters),
    }
    return xr.Dataset(
        data,
        coords=coords,
        attrs={
            "problem": p.name,
            "controller": controller.name,
            "tau": p.tau,
            "horizon": p.horizon,
            "apply_steps": m,
            "created_unix": time.time(),
        },
    )


def run_summary(run: xr.Dataset) -> dict[str, float]:
    """Return the figures of one closed loop: cost, violations, times (ms) and counts.

    Parameters
    ----------
    run : xarray.Dataset
        A closed-loop run, as returned by :func:`simulate`.

    Returns
    -------
    dict of str to float
        ``violated`` (1.0 when a plant constraint value exceeds the run's
        ``violation_tol``, 1e-4 by default, else 0.0),
        ``max_violation`` (largest positive constraint value, 0 if none),
        ``solve_ms_mean``, ``solve_ms_std``, ``solve_ms_median`` and ``solve_ms_p95``
        (final solve), ``update_ms_mean``, ``update_ms_median``, ``update_ms_p95``,
        ``latency_ms_median`` and ``latency_ms_p99`` (from the measurement to the
        inputs: the whole update of a synchronous controller, the clustering and the
        stochastic solve -- and any wait for the batch -- of an asynchronous one),
        ``batch_ms_mean`` and ``clustering_ms_mean`` (per update, in milliseconds),
        ``startup_s`` (seconds spent starting the controller's workers before the
        first update, apart from the updates; NaN for a run stored without it),
        ``update_ms_first`` (the first update alone: what a build put off until it is
        needed, or a compile, costs shows there), ``update_ms_max`` (the longest
        update: a build put off to a later update shows there), the
        counts ``failed_solves`` and ``n_updates``;
        ``failed_samples`` (batch solves that failed), ``batch_missed`` (samples not
        solved by a controller's ``deadline_ms``, 0 without one), ``fallbacks`` (solves the
        IPOPT fallback of ``solver="fast"`` made after a refused SQP) and
        ``sqp_skipped`` (solves where its :class:`~snmpc.nmpc.FastGate` left the SQP
        out), 0 for controllers without them;
        ``slack_updates`` (updates whose plan relaxed a constraint, i.e. used a slack
        above ``violation_tol``) and ``slack_max`` (the largest slack of the run);
        ``closed_loop_cost``, the stage costs along the plant's trajectory plus the
        terminal cost of its final state (NaN for a run stored without them);
        ``n_steps`` (sampling periods) and ``violation_steps`` (those that end with
        some constraint violated); ``certificate_checks`` (updates certified, 0 for a
        run without a certificate), ``certified_updates`` (those whose bound met the
        certificate's ``eps``), ``cert_eps_hat_mean`` and ``cert_eps_upper_mean``
        (NaN without a certificate); for a real-time run (:func:`snmpc.realtime.run_realtime`,
        which records ``input_delay``), ``late_inputs`` (the share of its inputs that
        arrived after their sampling period had ended, so that the plant ran that
        period on an earlier input) and ``input_delay_max`` (the largest delay of an
        update's first input, in sampling periods); and per
        constraint ``<name>``: ``violation_steps_<name>`` (sampling periods that end
        in a violation), ``violation_time_<name>`` (their duration, in the time unit
        of the problem), ``violation_max_<name>`` (largest value above zero, 0 if
        none) and ``min_margin_<name>`` (smallest distance to the bound, ``-max c``:
        negative when violated).
    """
    c = run["c"].values
    tol = float(run.attrs.get("violation_tol", VIOLATION_TOL))
    max_c = float(c.max()) if c.size else -math.inf
    solve_ms = run["solve_time"].values * 1e3
    # a run stored before the latency was recorded: its updates were synchronous
    latency_ms = run["latency_time" if "latency_time" in run else "update_time"].values * 1e3
    out = {
        "violated": float(max_c > tol),
        "max_violation": max(0.0, max_c) if c.size else 0.0,
        "solve_ms_mean": float(np.mean(solve_ms)),
        "solve_ms_std": float(np.std(solve_ms)),
        "solve_ms_median": _quantile(solve_ms, 0.5),
        "solve_ms_p95": _quantile(solve_ms, 0.95),
        "update_ms_mean": float(np.mean(run["update_time"].values * 1e3)),
        "update_ms_median": _quantile(run["update_time"].values * 1e3, 0.5),
        "update_ms_p95": _quantile(run["update_time"].values * 1e3, 0.95),
        "latency_ms_median": _quantile(latency_ms, 0.5),
        "latency_ms_p99": _quantile(latency_ms, 0.99),
        "startup_s": float(run.attrs.get("startup_time", np.nan)),
        "update_ms_max": _quantile(run["update_time"].values * 1e3, 1.0),
        "update_ms_first": (
            float(run["update_time"].values[0] * 1e3) if run.sizes["update"] else math.nan
        ),
        "batch_ms_mean": float(np.mean(run["batch_time"].values * 1e3)),
        "clustering_ms_mean": float(np.mean(run["clustering_time"].values * 1e3)),
        "failed_solves": int(np.sum(~run["success"].values.astype(bool))),
        "n_updates": int(run.sizes["update"]),
        "failed_samples": _report_sum(run, "failed_samples"),
        "batch_missed": _report_sum(run, "batch_missed"),
        "fallbacks": _report_sum(run, "batch_fallbacks") + _report_sum(run, "fallback"),
        "sqp_skipped": _report_sum(run, "batch_sqp_skipped") + _report_sum(run, "sqp_skipped"),
        "slack_updates": int(np.sum(run["slack_max"].values > tol)),
        "slack_max": float(np.max(run["slack_max"].values)) if run.sizes["update"] else 0.0,
        "closed_loop_cost": closed_loop_cost(run),
        "n_steps": int(c.shape[0]),
        "violation_steps": int(np.sum(np.any(c > tol, axis=1))) if c.size else 0,
        **_certificate_figures(run),
    }
    if "input_delay" in run:  # real time: the cost above is that of inputs that came late
        out.update(late_inputs(run))
    tau = float(run.attrs.get("tau", np.nan))
    for j, name in enumerate(str(v) for v in run["constraint"].values):
        cj = c[:, j]
        steps = int(np.sum(cj > tol))
        out[f"violation_steps_{name}"] = steps
        out[f"violation_time_{name}"] = steps * tau
        out[f"violation_max_{name}"] = max(0.0, float(cj.max())) if cj.size else 0.0
        out[f"min_margin_{name}"] = -float(cj.max()) if cj.size else math.inf
    return out


def late_inputs(run: xr.Dataset) -> dict[str, float]:
    """``late_inputs`` and ``input_delay_max`` of a real-time run (see :func:`run_summary`).

    An update at period ``k`` hands the plant the inputs of periods ``k, k+1, ...``; its
    first input arrives ``d = input_delay`` periods after period ``k`` started, so the
    inputs of the periods that ended by then, ``min(floor(d), inputs of the update)``,
    never took effect.
    """
    delay = np.asarray(run["input_delay"].values, dtype=float)
    if delay.size == 0:
        return {"late_inputs": 0.0, "input_delay_max": 0.0}
    tau, m = float(run.attrs["tau"]), int(run.attrs.get("apply_steps", 1))
    first = np.rint(np.asarray(run["t_update"].values, dtype=float) / tau).astype(int)
    given = np.clip(run.sizes["step"] - first, 0, m)  # the last update may be cut short
    missed = np.minimum(np.floor(delay), given)
    share = float(missed.sum() / given.sum()) if given.sum() else 0.0
    return {"late_inputs": share, "input_delay_max": float(delay.max())}


def _quantile(values: np.ndarray, q: float) -> float:
    return float(np.quantile(values, q)) if values.size else float("nan")


#: The figures of :func:`run_summary` that do not depend on the constraints, in order.
SUMMARY_KEYS = (
    "violated",
    "max_violation",
    "solve_ms_mean",
    "solve_ms_std",
    "solve_ms_median",
    "solve_ms_p95",
    "update_ms_mean",
    "update_ms_median",
    "update_ms_p95",
    "latency_ms_median",
    "latency_ms_p99",
    "startup_s",
    "update_ms_max",
    "update_ms_first",
    "batch_ms_mean",
    "clustering_ms_mean",
    "failed_solves",
    "n_updates",
    "failed_samples",
    "batch_missed",
    "fallbacks",
    "sqp_skipped",
    "slack_updates",
    "slack_max",
    "closed_loop_cost",
    "n_steps",
    "violation_steps",
    "certificate_checks",
    "certified_updates",
    "cert_eps_hat_mean",
    "cert_eps_upper_mean",
)
CONSTRAINT_KEYS = ("violation_steps", "violation_time", "violation_max", "min_margin")


def run_summary_keys(constraints: tuple[str, ...] | list[str]) -> list[str]:
    """The keys of :func:`run_summary` for a problem with these constraints, in order."""
    return [*SUMMARY_KEYS, *(f"{k}_{c}" for c in constraints for k in CONSTRAINT_KEYS)]


def _certificate_figures(run: xr.Dataset) -> dict[str, float]:
    if "cert_eps_upper" not in run:
        return {
            "certificate_checks": 0,
            "certified_updates": 0,
            "cert_eps_hat_mean": math.nan,
            "cert_eps_upper_mean": math.nan,
        }
    upper = np.asarray(run["cert_eps_upper"].values, dtype=float)
    eps = float(run.attrs["cert_eps"])
    return {
        "certificate_checks": int(upper.size),
        "certified_updates": int(np.sum(upper <= eps)),
        "cert_eps_hat_mean": float(np.mean(run["cert_eps_hat"].values)) if upper.size else math.nan,
        "cert_eps_upper_mean": float(np.mean(upper)) if upper.size else math.nan,
    }


def _report_sum(run: xr.Dataset, field: str) -> int:
    """The sum over a run's updates of a field of :class:`UpdateReport` (0 when absent)."""
    var = UpdateReport.variable(field)
    if var not in run:
        return 0
    values = np.asarray(run[var].values, dtype=float)
    return int(np.nansum(values))


def _figures(plan: Plan) -> dict[str, float]:
    """The figures of an update: the typed report's, and the scalar ones of ``info``."""
    own = {k: float(v) for k, v in plan.info.items() if np.isscalar(v)}
    return {**own, **plan.report.figures()}


def closed_loop_cost(run: xr.Dataset) -> float:
    """The cost of a run along the plant's trajectory: stage costs plus the terminal cost.

    ``sum_i stage_cost(x(i), u(i-1), w_true, u(i-2)) + terminal_cost(x(n), w_true)``
    over the ``n`` sampling periods of the run, with the problem's own cost functions
    at the plant's true parameters (the first move measured from ``u_init``).

    Parameters
    ----------
    run : xarray.Dataset
        A run from :func:`simulate`.

    Returns
    -------
    float
        The closed-loop cost; NaN for a run stored without its cost variables.
    """
    if "stage_cost" not in run or "terminal_cost" not in run:
        return math.nan
    return float(np.sum(run["stage_cost"].values) + float(run["terminal_cost"].values))
