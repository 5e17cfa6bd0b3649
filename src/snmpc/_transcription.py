"""Multiple-shooting transcription shared by the deterministic and the scenario NMPC.

One NLP with ``n_s`` scenario predictions that share a single input sequence. The
deterministic problem of the paper (eq. nominalPb) is the case ``n_s = 1`` with a
quadratic slack penalty; the stochastic one (eqs. defdeEaJ-defdeEag) is ``n_s = n_cl``
with a linear penalty and per-scenario constraint margins. The NLP is built once;
the state, the scenarios' parameters, weights and margins are NLP parameters, so a
new problem instance is a re-solve, never a rebuild.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np

from ._problem import Problem
from ._validation import check_choice, check_nonnegative_real, check_positive_int

SlackMode = Literal["scalar", "vector"]
PenaltyForm = Literal["quadratic", "linear"]

_IPOPT_DEFAULTS: dict[str, Any] = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "ipopt.tol": 1e-8,
    "ipopt.max_iter": 500,
    "print_time": False,
}


@dataclass(frozen=True, kw_only=True)
class SolverStats:
    """How one NLP solve went."""

    success: bool
    status: str
    iterations: int
    solve_time: float  # wall seconds spent in the solver call


@dataclass(frozen=True, kw_only=True)
class Guess:
    """A primal initial guess in physical units: inputs ``(N, nu)``, states ``(n_s, N+1, nx)``."""

    u: np.ndarray
    x: np.ndarray
    slack: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def shifted(self, steps: int) -> Guess:
        """Drop the first ``steps`` periods and repeat the last input and state."""
        if steps <= 0:
            return self
        n = self.u.shape[0]
        k = min(steps, n)
        u = np.concatenate([self.u[k:], np.repeat(self.u[-1:], k, axis=0)], axis=0)
        x = np.concatenate([self.x[:, k:], np.repeat(self.x[:, -1:], k, axis=1)], axis=1)
        return Guess(u=u, x=x, slack=self.slack)


class ScenarioTranscription:
    """Multiple-shooting NLP over ``n_scenarios`` predictions sharing one input sequence.

    Parameters
    ----------
    problem : Problem
        The optimal control problem.
    n_scenarios : int
        Number of parallel predictions (1 for the deterministic problem).
    rho : float
        Slack penalty weight (>= 0).
    penalty : {"quadratic", "linear"}
        ``rho * sum(mu**2)`` or ``rho * sum(mu)``.
    slack : {"scalar", "vector"}
        One slack shared by every constraint component (the paper's notation) or one
        per component (its vectorized implementation).
    solver : str
        Any CasADi ``nlpsol`` plugin; ``"ipopt"`` by default.
    solver_options : dict, optional
        Options passed to ``nlpsol``; IPOPT's are merged over quiet defaults.
    """

    def __init__(
        self,
        problem: Problem,
        *,
        n_scenarios: int,
        rho: float,
        penalty: PenaltyForm,
        slack: SlackMode = "vector",
        solver: str = "ipopt",
        solver_options: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(problem, Problem):
            raise TypeError(f"problem must be a snmpc.Problem, got {type(problem).__name__}")
        self.problem = problem
        self.n_scenarios = check_positive_int("n_scenarios", n_scenarios)
        self.rho = check_nonnegative_real("rho", rho)
        self.penalty = check_choice("penalty", penalty, ("quadratic", "linear"))
        self.slack_mode = check_choice("slack", slack, ("scalar", "vector"))
        if not isinstance(solver, str):
            raise TypeError(f"solver must be a CasADi nlpsol plugin name, got {solver!r}")
        if solver_options is not None and not isinstance(solver_options, dict):
            raise TypeError(f"solver_options must be a dict, got {type(solver_options).__name__}")
        self.solver_name = solver
        opts: dict[str, Any] = {"expand": True}
        if solver == "ipopt":
            opts.update(_IPOPT_DEFAULTS)
        opts.update(solver_options or {})
        self.solver_options = opts
        self._build()

    # -- construction ------------------------------------------------------------------
    def _build(self) -> None:
        p = self.problem
        N, ns, nx, nu, nw, nc = p.horizon, self.n_scenarios, p.nx, p.nu, p.nw, p.nc
        self.n_slack = 0 if nc == 0 else (1 if self.slack_mode == "scalar" else nc)
        xs, us = p.x_scale, p.u_scale

        U = ca.SX.sym("U", nu, N)
        X = [ca.SX.sym(f"X{s}", nx, N) for s in range(ns)]  # x(1..N), scaled
        mu = ca.SX.sym("mu", self.n_slack)
        x0 = ca.SX.sym("x0", nx)
        W = ca.SX.sym("W", nw, ns)
        prob = ca.SX.sym("p", ns)
        margin = ca.SX.sym("m", nc, ns)

        mu_c = ca.repmat(mu, nc, 1) if self.n_slack == 1 else mu
        g_parts: list[ca.SX] = []
        lbg: list[np.ndarray] = []
        ubg: list[np.ndarray] = []
        cost = ca.SX(0)
        for s in range(ns):
            w = W[:, s]
            xk = x0
            J = ca.SX(0)
            for k in range(N):
                uk = U[:, k] * us
                xn = X[s][:, k] * xs
                g_parts.append((p.step(xk, uk, w) - xn) / xs)
                lbg.append(np.zeros(nx))
                ubg.append(np.zeros(nx))
                J += p.stage(xn, uk, w)
                if nc:
                    g_parts.append(p.constraints(xn, uk, w) + margin[:, s] - mu_c)
                    lbg.append(np.full(nc, -np.inf))
                    ubg.append(np.zeros(nc))
                xk = xn
            J += p.terminal(xk, w)
            cost += prob[s] * J
        if self.n_slack:
            cost += self.rho * (ca.sumsqr(mu) if self.penalty == "quadratic" else ca.sum1(mu))

        z = ca.vertcat(ca.vec(U), *[ca.vec(Xs) for Xs in X], mu)
        par = ca.vertcat(x0, ca.vec(W), prob, ca.vec(margin))
        nlp = {"x": z, "p": par, "f": cost, "g": ca.vertcat(*g_parts)}
        self.solver = ca.nlpsol("snmpc_nlp", self.solver_name, nlp, self.solver_options)
        self._lbg = np.concatenate(lbg) if lbg else np.zeros(0)
        self._ubg = np.concatenate(ubg) if ubg else np.zeros(0)

        x_lb = np.where(np.isfinite(p.x_lb), p.x_lb / xs, -np.inf)
        x_ub = np.where(np.isfinite(p.x_ub), p.x_ub / xs, np.inf)
        self._lbz = np.concatenate(
            [np.tile(p.u_lb / us, N), np.tile(x_lb, N * ns), np.zeros(self.n_slack)]
        )
        self._ubz = np.concatenate(
            [np.tile(p.u_ub / us, N), np.tile(x_ub, N * ns), np.full(self.n_slack, np.inf)]
        )
        self._nz = z.numel()

        # Single-shooting rollout of the predictor: J* and g* are *defined* as J(u*, w)
        # and g(u*, w), so they are evaluated on the prediction from x, not on the
        # shooting variables, which differ from it when a solve stops early.
        x0r = ca.SX.sym("x0", nx)
        Ur = ca.SX.sym("U", nu, N)
        wr = ca.SX.sym("w", nw)
        xk = x0r
        Jr = ca.SX(0)
        traj = [x0r]
        cons = []
        for k in range(N):
            xk = p.step(xk, Ur[:, k], wr)
            traj.append(xk)
            Jr += p.stage(xk, Ur[:, k], wr)
            cons.append(p.constraints(xk, Ur[:, k], wr))
        Jr += p.terminal(xk, wr)
        C = ca.horzcat(*cons) if nc else ca.SX(0, N)
        self.rollout = ca.Function(
            "rollout", [x0r, Ur, wr], [ca.horzcat(*traj), Jr, C], ["x0", "U", "w"], ["X", "J", "C"]
        )

    # -- helpers -----------------------------------------------------------------------
    def initial_guess(self, x: np.ndarray, w: np.ndarray) -> Guess:
        """Inputs at mid-range, states from the rollout of that input at each scenario."""
        p = self.problem
        u_mid = np.clip(0.5 * (p.u_lb + p.u_ub), p.u_lb, p.u_ub)
        U = np.tile(u_mid, (p.horizon, 1))
        return self.guess_from_inputs(x, w, U)

    def guess_from_inputs(self, x: np.ndarray, w: np.ndarray, U: np.ndarray) -> Guess:
        """A guess that follows the predictor's rollout of ``U`` in every scenario."""
        w2 = np.atleast_2d(w)
        xs = np.stack([np.asarray(self.rollout(x, U.T, wi)[0]).T for wi in w2])
        return Guess(u=U, x=xs)

    def solve(
        self,
        x: np.ndarray,
        w: np.ndarray,
        *,
        weights: np.ndarray,
        margins: np.ndarray,
        guess: Guess,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, SolverStats, dict[str, np.ndarray]]:
        """Solve at state ``x`` for scenarios ``w`` of shape ``(n_s, nw)``.

        Returns the optimal inputs ``(N, nu)``, the predicted states ``(n_s, N+1, nx)``,
        the slack, the solver statistics and the raw solver output (for multipliers).
        """
        p = self.problem
        N, ns, nx = p.horizon, self.n_scenarios, p.nx
        gx = guess.x
        if gx.shape[0] != ns:  # a deterministic guess reused for several scenarios
            gx = np.repeat(gx[:1], ns, axis=0)
        z0 = np.concatenate(
            [
                (guess.u / p.u_scale).reshape(-1),
                (gx[:, 1:, :] / p.x_scale).reshape(-1),
                guess.slack
                if guess.slack is not None and guess.slack.size == self.n_slack
                else np.zeros(self.n_slack),
            ]
        )
        z0 = np.clip(z0, self._lbz, self._ubz)
        # vec() of the (nw, n_s) and (nc, n_s) symbols stacks columns, i.e. scenarios,
        # which is the row-major flattening of the (n_s, nw) and (n_s, nc) arrays.
        par = np.concatenate(
            [x, np.asarray(w, float).reshape(-1), weights, np.asarray(margins, float).reshape(-1)]
        )
        args: dict[str, Any] = {
            "x0": z0,
            "p": par,
            "lbx": self._lbz,
            "ubx": self._ubz,
            "lbg": self._lbg,
            "ubg": self._ubg,
        }
        for key in ("lam_x0", "lam_g0"):
            if key in guess.extra:
                args[key] = guess.extra[key]
        t0 = time.perf_counter()
        try:
            out = self.solver(**args)
            stats = self.solver.stats()
            success = bool(stats.get("success", False))
            status = str(stats.get("return_status", "unknown"))
            iters = int(stats.get("iter_count", -1))
        except RuntimeError as exc:  # e.g. NaN in a function evaluation
            out = {
                "x": ca.DM(z0),
                "lam_x": ca.DM.zeros(self._nz),
                "lam_g": ca.DM.zeros(self._lbg.size),
            }
            success, status, iters = False, f"error: {exc}".splitlines()[0][:200], -1
        elapsed = time.perf_counter() - t0
        zopt = np.asarray(out["x"]).reshape(-1)
        nu = p.nu
        # IPOPT relaxes bounds by ~1e-8 (bound_relax_factor): clip so a plan is always
        # inside the input bounds it promises.
        U = np.clip(zopt[: nu * N].reshape(N, nu) * p.u_scale, p.u_lb, p.u_ub)
        Xs = zopt[nu * N : nu * N + nx * N * ns].reshape(ns, N, nx) * p.x_scale
        X = np.concatenate([np.broadcast_to(x, (ns, 1, nx)), Xs], axis=1)
        slack = zopt[nu * N + nx * N * ns :].copy()
        raw = {
            "lam_x0": np.asarray(out["lam_x"]).reshape(-1),
            "lam_g0": np.asarray(out["lam_g"]).reshape(-1),
        }
        if not np.all(np.isfinite(U)):
            success, status = False, "non-finite solution"
        return (
            U,
            X,
            slack,
            SolverStats(success=success, status=status, iterations=iters, solve_time=elapsed),
            raw,
        )

    def evaluate(self, x: np.ndarray, U: np.ndarray, w: np.ndarray) -> tuple[float, np.ndarray]:
        """``J(u, w)`` and ``g(u, w)`` (one entry per constraint component) from state ``x``."""
        _, J, C = self.rollout(x, U.T, w)
        C = np.asarray(C)
        g = C.max(axis=1) if C.size else np.zeros(0)
        return float(J), g
