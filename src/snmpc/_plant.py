"""The plant: the true system, integrated more accurately than the controller predicts it."""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from ._problem import Problem
from ._validation import check_positive_real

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
    """

    def __init__(
        self, problem: Problem, w: Any = None, *, rtol: float = 1e-10, atol: float = 1e-12
    ) -> None:
        if not isinstance(problem, Problem):
            raise TypeError(f"problem must be a snmpc.Problem, got {type(problem).__name__}")
        self.problem = problem
        self.w = problem.w_nominal.copy() if w is None else problem.check_parameters(w, "w")
        self.rtol = check_positive_real("rtol", rtol)
        self.atol = check_positive_real("atol", atol)
        x = ca.MX.sym("x", problem.nx)
        u = ca.MX.sym("u", problem.nu)
        w_sym = ca.MX.sym("w", problem.nw)
        dae = {"x": x, "u": ca.vertcat(u, w_sym), "ode": problem.f(x, u, w_sym)}
        self._integrator = ca.integrator(
            "plant",
            "cvodes",
            dae,
            0.0,
            problem.tau,
            {"abstol": self.atol, "reltol": self.rtol, "max_num_steps": 100000},
        )

    def step(self, x: Any, u: Any) -> np.ndarray:
        """State after one sampling period from ``x`` with ``u`` held."""
        p = self.problem
        x = p.check_state(x)
        u = p.check_inputs(np.atleast_2d(u))[0]
        out = self._integrator(x0=x, u=np.concatenate([u, self.w]))
        return np.asarray(out["xf"]).reshape(-1)

    def run(self, x0: Any, u: Any) -> np.ndarray:
        """States ``(n+1, nx)`` under the piecewise-constant schedule ``u`` of shape ``(n, nu)``."""
        p = self.problem
        x = p.check_state(x0, "x0")
        U = p.check_inputs(u)
        X = np.empty((U.shape[0] + 1, p.nx))
        X[0] = x
        for k, uk in enumerate(U):
            out = self._integrator(x0=X[k], u=np.concatenate([uk, self.w]))
            X[k + 1] = np.asarray(out["xf"]).reshape(-1)
        return X

    def constraint_values(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """``c(x(i), u(i-1), w_true)`` for ``i = 1..n``, shape ``(n, nc)``."""
        p = self.problem
        if p.nc == 0:
            return np.zeros((U.shape[0], 0))
        C = p.constraints.map(U.shape[0])(X[1:].T, U.T, np.tile(self.w[:, None], U.shape[0]))
        return np.asarray(C).T.reshape(U.shape[0], p.nc)
