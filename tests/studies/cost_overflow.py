"""A study whose cost is finite for the controllers' nominal parameters and overflows
float64 on the plants above them: a shipped model (``model``) with its stage cost times
``exp(1e7 (w_0 - w_0_nominal))``. The tests load it as
``tests/studies/cost_overflow.py:experiment``.
"""

import importlib

import casadi as ca
import numpy as np

import snmpc


def overflowing(problem: snmpc.Problem) -> snmpc.Problem:
    """``problem`` with its stage cost infinite wherever ``w_0`` exceeds its nominal value
    by more than 1e-4 (a fraction of its spread in both models)."""
    w0 = float(problem.w_nominal[0])
    return snmpc.Problem(
        name=problem.name,
        states=problem.states,
        inputs=problem.inputs,
        parameters=dict(zip(problem.parameters, problem.w_nominal, strict=True)),
        dynamics=problem.f,
        stage_cost=lambda x, u, w: problem.stage(x, u, w, u) * ca.exp(1e7 * (w[0] - w0)),
        terminal_cost=problem.terminal,
        path_constraints=problem.constraints,
        constraint_names=problem.constraint_names,
        move_penalty=problem.move_penalty,
        tau=problem.tau,
        horizon=problem.horizon,
        u_lb=problem.u_lb,
        u_ub=problem.u_ub,
        x_lb=problem.x_lb,
        x_ub=problem.x_ub,
        x_scale=problem.x_scale,
        u_scale=problem.u_scale,
        substeps=problem.substeps,
        positive_parameters=problem.positive_parameters,
    )


def experiment(model: str = "tanks", duration: float = 4.0) -> snmpc.Experiment:
    """The shipped ``model``'s study on :func:`overflowing` of its problem."""
    study = importlib.import_module(f"snmpc.examples.{model}").experiment(duration=duration)
    assert np.all(np.isfinite(study.problem.w_nominal))
    return study.replace(problem=overflowing(study.problem))
