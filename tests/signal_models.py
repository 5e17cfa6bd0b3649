"""Test models: a shipped problem with its last parameter a known signal, and optionally
an additive disturbance and sensors (the tests of signals, disturbances and sensing)."""

from __future__ import annotations

from typing import Any

import casadi as ca

import snmpc


def last_parameter_as_signal(
    pr: snmpc.Problem,
    source: Any,
    *,
    horizon: int,
    disturbed: int | None = None,
    every: str = "period",
    outputs: list[str] | None = None,
) -> snmpc.Problem:
    """``pr`` with its last parameter the known signal ``source``; with ``disturbed = j``,
    an additive disturbance ``x_scale[j] * d`` on the rate of state ``j``, drawn uniformly
    in ``±0.05 / tau`` every ``every``; ``outputs`` the measured states."""
    last = pr.nw - 1

    def full(w, p):
        return ca.vertcat(w, p[0])

    if disturbed is None:
        extra: dict[str, Any] = {"dynamics": lambda x, u, w, p: pr.f(x, u, full(w, p))}
    else:
        B = ca.DM.zeros(pr.nx, 1)
        B[disturbed] = pr.x_scale[disturbed]
        extra = {
            "dynamics": lambda x, u, w, p, d: pr.f(x, u, full(w, p)) + B * d[0],
            "disturbances": {"load": 0.0},
            "disturbance_sampler": snmpc.UniformSampler([-0.05 / pr.tau], [0.05 / pr.tau]),
            "disturbance_every": every,
        }
    return snmpc.Problem(
        states=pr.states, inputs=pr.inputs,
        parameters={pr.parameters[i]: float(pr.w_nominal[i]) for i in range(last)},
        stage_cost=lambda x, u, w, u_prev, p: pr.stage(x, u, full(w, p), u_prev),
        terminal_cost=lambda x, w, p: pr.terminal(x, full(w, p)),
        path_constraints=lambda x, u, w, p: pr.constraints(x, u, full(w, p)),
        constraint_names=pr.constraint_names, tau=pr.tau, horizon=horizon, u_lb=pr.u_lb,
        u_ub=pr.u_ub, x_lb=pr.x_lb.tolist(), x_ub=pr.x_ub.tolist(),
        x_scale=pr.x_scale.tolist(), u_scale=pr.u_scale.tolist(), substeps=pr.substeps,
        name=pr.name, signals={pr.parameters[last]: source}, outputs=outputs, **extra,
    )  # fmt: skip
