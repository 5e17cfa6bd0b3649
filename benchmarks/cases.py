"""Test problems of the benchmarks and the plain reference implementation.

* :func:`make_cases` -- deterministic and stochastic problems as the controllers meet
  them: states from nominal closed loops of a few of the experiment's plants, ``w``
  drawn from the experiment's sampler, warm starts made as :class:`snmpc.ClusteredMPC` makes
  them (the batch from the previous stochastic plan rolled out with each sample, the
  stochastic problem from its previous solution, both shifted by ``m`` periods).
* :class:`OptiReference` -- the approach the paper used: CasADi ``Opti``, multiple
  shooting, IPOPT with its default options, no warm start.
* :func:`solve_cases` -- solve every case with a solver and time it.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

import snmpc
import snmpc.clustering as clustering
import snmpc.nmpc as nmpc
from snmpc.experiment import controller_seed

#: Study seed of every benchmark: run k is run k of the experiment's study of seed 0.
SEED = 0


def deterministic_nmpc(
    problem: snmpc.Problem, settings: snmpc.Experiment, **kw: Any
) -> nmpc.DeterministicNMPC:
    """The batch problem of ``settings`` (its rho, penalty form and slack); ``kw`` adds
    or overrides solver arguments."""
    s = settings
    return nmpc.DeterministicNMPC(
        problem, **{"rho": s.rho, "penalty": s.deterministic_penalty, "slack": s.slack, **kw}
    )


def stochastic_nmpc(
    problem: snmpc.Problem, settings: snmpc.Experiment, **kw: Any
) -> nmpc.StochasticNMPC:
    """The stochastic problem of ``settings`` (n_cl, eps, rho, penalty form, slack)."""
    s = settings
    base = {
        "n_scenarios": s.n_clusters,
        "eps_j": s.eps_j,
        "eps_g": s.eps_g,
        "rho": s.rho,
        "penalty": s.stochastic_penalty,
        "slack": s.slack,
    }
    return nmpc.StochasticNMPC(problem, **{**base, **kw})


#: IPOPT options of the accuracy reference: the same NLP, solved far tighter.
TIGHT_IPOPT = {
    "ipopt.tol": 1e-11,
    "ipopt.acceptable_iter": 0,
    "ipopt.max_iter": 3000,
    "ipopt.constr_viol_tol": 1e-12,
    "ipopt.compl_inf_tol": 1e-12,
    "ipopt.dual_inf_tol": 1e-10,
}
#: Largest relative objective difference to a tight reference that counts as "the same".
ACCURACY_TOL = 1e-6


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages of the machine."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:  # pragma: no cover - not on every platform
        return [float("nan")] * 3


@dataclass
class DetCase:
    """One deterministic problem: state, parameters and the inputs it is warm-started from."""

    x: np.ndarray
    w: np.ndarray
    u0: np.ndarray | None


@dataclass
class StoCase:
    """One stochastic problem: state, representatives and warm start."""

    x: np.ndarray
    scenarios: clustering.ScenarioSet
    guess: Any  # a solution's ``guess`` (shifted), or None


def make_cases(
    settings: snmpc.Experiment, *, plants: int, updates: int, samples: int
) -> tuple[list[DetCase], list[StoCase]]:
    """Problems met along nominal closed loops (IPOPT), from the second update on.

    Parameters
    ----------
    settings : snmpc.Experiment
        The experiment (problem, plants, sampler, weights, ``m``, clustering).
    plants : int
        Closed loops, one per run ``0 .. plants-1`` of study :data:`SEED`.
    updates : int
        Updates per loop; the first (no warm start yet) gives no case.
    samples : int
        Deterministic problems (``w`` samples) per update.

    Returns
    -------
    det, sto : list
        ``plants * (updates-1) * samples`` deterministic and
        ``plants * (updates-1)`` stochastic problems.
    """
    P = settings.problem
    s = settings
    det = deterministic_nmpc(P, s)
    sto = stochastic_nmpc(P, s)
    sampler = s.sampler
    m = s.apply_steps
    det_cases: list[DetCase] = []
    sto_cases: list[StoCase] = []
    for k in range(plants):
        plant = snmpc.Plant(P, s.plant_parameters(k, SEED))
        rng = np.random.default_rng(controller_seed(SEED, k))
        buffer = clustering.FIFOBuffer(s.buffer_batches)
        x = s.initial_state(k, SEED)
        nominal = stochastic = None
        for j in range(updates):
            W = sampler.sample(rng, samples)
            g_sto = None if stochastic is None else stochastic.guess.shifted(m)
            u0 = None if g_sto is None else g_sto.u
            sols = []
            for w in W:
                guess = None if u0 is None else det.transcription.guess_from_inputs(x, w, u0)
                sols.append(det.solve(x, w, guess=guess))
                if j >= 1:
                    det_cases.append(DetCase(x.copy(), w.copy(), u0))
            ok = np.array([sol.success for sol in sols])
            buffer.push(
                clustering.Batch(
                    t=float(j * m * P.tau),
                    x=x,
                    w=W[ok],
                    u=np.array([sol.u for sol in sols])[ok],
                    cost=np.array([sol.cost for sol in sols])[ok],
                    g=np.array([sol.g for sol in sols])[ok],
                    n_failed=int(np.sum(~ok)),
                )
            )
            scen = clustering.SupervisedClustering(s.n_clusters, random_state=0).fit(buffer.data())
            if j >= 1:
                sto_cases.append(StoCase(x.copy(), scen.scenarios_, g_sto))
            sol = sto.solve(x, scen.scenarios_, guess=g_sto)
            if sol.success:
                stochastic = sol
            g_nom = None if nominal is None else nominal.guess.shifted(m)
            nom = det.solve(x, P.w_nominal, guess=g_nom)
            if nom.success:
                nominal = nom
            x = plant.run(x, np.clip(nom.u[:m], P.u_lb, P.u_ub))[-1]
    return det_cases, sto_cases


def stochastic_arrays(
    nmpc: nmpc.StochasticNMPC, case: StoCase
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(W, weights, margins)`` of the NLP the stochastic NMPC solves (padded as it pads)."""
    sc = case.scenarios
    W, weights, M = sc.w, sc.weights, nmpc.margins(sc)
    n_s = nmpc.n_scenarios
    if sc.n < n_s:
        pad, k = n_s - sc.n, int(np.argmax(weights))
        W = np.concatenate([W, np.repeat(W[k : k + 1], pad, axis=0)])
        weights = np.concatenate([weights, np.zeros(pad)])
        M = np.concatenate([M, np.repeat(M[k : k + 1], pad, axis=0)])
    return W, weights, M


class OptiReference:
    """The paper's approach: ``casadi.Opti``, multiple shooting, IPOPT defaults, cold start.

    The same problem as :class:`snmpc.nmpc.MultipleShootingForm` (vector slack) written
    the plain way: MX symbols, states as decision variables with ``X[:, 0] == x0``, no
    scaling, no ``expand``, every solve started from mid-range inputs and their
    predicted states (nothing from the previous solve).

    Parameters
    ----------
    problem : Problem
        The optimal control problem.
    n_scenarios : int
        Predictions sharing the inputs.
    rho : float
        Slack penalty weight.
    penalty : {"quadratic", "linear"}
        Slack penalty form.
    ipopt_options : dict, optional
        IPOPT options over its defaults (only output is silenced by default).
    """

    def __init__(
        self,
        problem: snmpc.Problem,
        *,
        n_scenarios: int,
        rho: float,
        penalty: str,
        ipopt_options: dict[str, Any] | None = None,
    ) -> None:
        p = problem
        self.problem = p
        N, nx, nu, nw, nc = p.horizon, p.nx, p.nu, p.nw, p.nc
        opti = ca.Opti()
        self.U = opti.variable(nu, N)
        self.X = [opti.variable(nx, N + 1) for _ in range(n_scenarios)]
        self.mu = opti.variable(nc)
        self.x0 = opti.parameter(nx)
        self.W = opti.parameter(nw, n_scenarios)
        self.prob = opti.parameter(n_scenarios)
        self.margin = opti.parameter(nc, n_scenarios)
        cost = 0
        for s in range(n_scenarios):
            X, w = self.X[s], self.W[:, s]
            opti.subject_to(X[:, 0] == self.x0)
            J = 0
            for k in range(N):
                opti.subject_to(X[:, k + 1] == p.step(X[:, k], self.U[:, k], w))
                u_prev = self.U[:, k - 1] if k else p.default_previous_input()
                J += p.stage(X[:, k + 1], self.U[:, k], w, u_prev)
                if nc:
                    opti.subject_to(
                        p.constraints(X[:, k + 1], self.U[:, k], w) + self.margin[:, s] <= self.mu
                    )
            J += p.terminal(X[:, N], w)
            cost += self.prob[s] * J
        for k in range(N):
            opti.subject_to(opti.bounded(p.u_lb, self.U[:, k], p.u_ub))
        if nc:
            opti.subject_to(self.mu >= 0)
            cost += rho * (ca.sumsqr(self.mu) if penalty == "quadratic" else ca.sum1(self.mu))
        opti.minimize(cost)
        opti.solver(
            "ipopt",
            {"print_time": False},
            {"print_level": 0, "sb": "yes", **(ipopt_options or {})},
        )
        self.opti = opti
        self.n_scenarios = n_scenarios
        self._rollout = nmpc.MultipleShootingForm(
            p, n_scenarios=1, rho=rho, penalty=penalty
        ).rollout

    def solve(
        self, x: np.ndarray, W: np.ndarray, weights: np.ndarray, margins: np.ndarray
    ) -> tuple[np.ndarray, bool, float]:
        """Solve from a cold start; ``(u, success, wall seconds of opti.solve)``."""
        p, opti = self.problem, self.opti
        opti.set_value(self.x0, x)
        opti.set_value(self.W, np.asarray(W).T)
        opti.set_value(self.prob, weights)
        opti.set_value(self.margin, np.asarray(margins).T)
        u_mid = 0.5 * (p.u_lb + p.u_ub)
        U0 = np.tile(u_mid, (p.horizon, 1))
        opti.set_initial(self.U, U0.T)
        for s in range(self.n_scenarios):
            opti.set_initial(
                self.X[s], np.asarray(self._rollout(x, U0.T, W[s], p.default_previous_input())[0])
            )
        opti.set_initial(self.mu, np.zeros(p.nc))
        t0 = time.perf_counter()
        try:
            sol = opti.solve()
            u, ok = np.asarray(sol.value(self.U)).reshape(p.nu, p.horizon).T, True
        except RuntimeError:
            u, ok = np.asarray(opti.debug.value(self.U)).reshape(p.nu, p.horizon).T, False
        elapsed = time.perf_counter() - t0
        return np.clip(u, p.u_lb, p.u_ub), ok, elapsed


@dataclass
class Results:
    """Per-case outcome of one solver on a list of cases."""

    time: np.ndarray  # wall seconds of the solve call (best of the repetitions)
    objective: np.ndarray  # slack-eliminated objective at the returned inputs
    success: np.ndarray
    method: list[str]
    u: list[np.ndarray]
    refusal: list[str] = field(default_factory=list)  # Refusal names (fast path only)

    def summary(self) -> dict[str, Any]:
        """Median, 90th percentile and mean times (ms), success, fallback and skip rates."""
        t = self.time * 1e3
        n = len(self.method)
        skipped = self.refusal.count("SKIPPED")
        refused = self.method.count("ipopt-fallback") - skipped
        reasons = {r: self.refusal.count(r) for r in sorted(set(self.refusal)) if r != "NONE"}
        return {
            "n": n,
            "median_ms": round(float(np.median(t)), 4),
            "p90_ms": round(float(np.percentile(t, 90)), 4),
            "mean_ms": round(float(np.mean(t)), 4),
            "success_rate": round(float(np.mean(self.success)), 4),
            "fallback_rate": round(refused / max(n, 1), 4),
            "skipped_rate": round(skipped / max(n, 1), 4),
            "refusals": reasons,
        }


def det_objective(tr: Any, case: DetCase, u: np.ndarray) -> float:
    """The deterministic NLP's objective at ``u`` (slack at its best).

    ``tr`` is a deterministic problem's :class:`snmpc.nmpc.MultipleShootingForm` or its
    ``DeterministicNMPC.transcription`` (both have ``problem`` and ``objective``).
    """
    nc = tr.problem.nc
    return tr.objective(case.x, case.w[None, :], weights=np.ones(1), margins=np.zeros((1, nc)), u=u)


def _det_once(nmpc: nmpc.DeterministicNMPC, case: DetCase, reps: int) -> tuple[Any, ...]:
    tr = nmpc.transcription
    guess = None if case.u0 is None else tr.guess_from_inputs(case.x, case.w, case.u0)
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        sol = nmpc.solve(case.x, case.w, guess=guess)
        best = min(best, time.perf_counter() - t0)
    obj = det_objective(tr, case, sol.u)
    return best, obj, sol.success, sol.stats.method, sol.u, sol.stats.refusal.name


def sto_objective(nmpc: nmpc.StochasticNMPC, case: StoCase, u: np.ndarray) -> float:
    """The stochastic NLP's objective at ``u`` (slack at its best, padded scenarios)."""
    W, weights, M = stochastic_arrays(nmpc, case)
    return nmpc.transcription.form.objective(case.x, W, weights=weights, margins=M, u=u)


def _sto_once(nmpc: nmpc.StochasticNMPC, case: StoCase, reps: int) -> tuple[Any, ...]:
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        sol = nmpc.solve(case.x, case.scenarios, guess=case.guess)
        best = min(best, time.perf_counter() - t0)
    obj = sto_objective(nmpc, case, sol.u)
    return best, obj, sol.success, sol.stats.method, sol.u, sol.stats.refusal.name


def _results(rows: list[tuple[Any, ...]]) -> Results:
    T, F, S, M, U, R = zip(*rows, strict=True) if rows else ([],) * 6
    return Results(np.array(T), np.array(F), np.array(S), list(M), list(U), list(R))


def side_by_side(solvers: dict[str, Any], cases: list[Any], *, reps: int = 1) -> dict[str, Results]:
    """Every solver on every case, interleaved case by case.

    Each solver sees the cases in their order (its fast path's gate the same sequence
    as alone), and a drift of the machine's load during the run falls on all of them
    alike instead of on whichever solver ran last.
    """
    once = _det_once if cases and isinstance(cases[0], DetCase) else _sto_once
    rows: dict[str, list[tuple[Any, ...]]] = {name: [] for name in solvers}
    for case in cases:
        for name, solver in solvers.items():
            rows[name].append(once(solver, case, reps))
    return {name: _results(r) for name, r in rows.items()}


def solve_det(nmpc: nmpc.DeterministicNMPC, cases: list[DetCase], *, reps: int = 1) -> Results:
    """Warm-started deterministic solves, as :class:`snmpc.nmpc.BatchSolver` makes them."""
    return _results([_det_once(nmpc, case, reps) for case in cases])


def solve_sto(nmpc: nmpc.StochasticNMPC, cases: list[StoCase], *, reps: int = 1) -> Results:
    """Warm-started stochastic solves, as :class:`snmpc.ClusteredMPC` makes them."""
    return _results([_sto_once(nmpc, case, reps) for case in cases])


def solve_reference(
    ref: OptiReference,
    cases: list[DetCase] | list[StoCase],
    objective: Any,
    arrays: Any,
) -> Results:
    """Cold-started Opti solves of the same cases."""
    T, F, S, U = [], [], [], []
    for case in cases:
        W, weights, M = arrays(case)
        u, ok, elapsed = ref.solve(case.x, W, weights, M)
        T.append(elapsed)
        F.append(objective(case, u))
        S.append(ok)
        U.append(u)
    return Results(np.array(T), np.array(F), np.array(S), ["opti"] * len(T), U)


def relative_difference(a: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``(a - ref) / max(|ref|, 1e-12)``: positive when ``a`` is worse (higher)."""
    return (a - ref) / np.maximum(np.abs(ref), 1e-12)


def accuracy(results: Results, tight: Results) -> dict[str, Any]:
    """How far a solver's objectives are from the tight reference's, on the same cases.

    Cases where the reference itself did not converge to a finite objective are left out
    and counted (``n_reference_failed``): there is nothing to measure against.
    """
    usable = np.asarray(tight.success, dtype=bool) & np.isfinite(tight.objective)
    rel = relative_difference(results.objective[usable], tight.objective[usable])
    absrel = np.abs(rel)
    absrel[~np.isfinite(absrel)] = np.inf  # a solver's own non-finite objective
    return {
        "max_abs_rel_diff": float(np.max(absrel)) if absrel.size else float("nan"),
        "max_rel_worse": float(max(0.0, np.max(rel))) if rel.size else float("nan"),
        "n_above_tol": int(np.sum(absrel > ACCURACY_TOL)),
        "n_worse_above_tol": int(np.sum(rel > ACCURACY_TOL)),
        "n_reference_failed": int(np.sum(~usable)),
        "flag": bool(np.any(absrel > ACCURACY_TOL)),
    }
