"""The speed levers of benchmarks/README.md, each measured on and off on the same problems.

Run from the repository root::

    python -m benchmarks.levers [--quick] [--jit] [--out FILE.json] [--preset literal|paper]

Every figure is a median over the same warm-started problems (``benchmarks.cases``);
accuracy is the largest relative objective difference to a tight-tolerance IPOPT from
the same warm start (slack eliminated, see ``ScenarioTranscription.objective``), with
the number of problems above 1e-6. ``--jit`` adds the JIT-compiled variants (each
compile takes tens of seconds).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

import snmpc
import snmpc.clustering as clustering
import snmpc.nmpc as nmpc
from snmpc._batch import _init_worker, _solve_chunk
from snmpc._clustering import SupervisedClustering
from snmpc._transcription import ScenarioTranscription
from snmpc.examples import cancer

from .cases import (
    ACCURACY_TOL,
    TIGHT_IPOPT,
    DetCase,
    OptiReference,
    StoCase,
    det_objective,
    deterministic_nmpc,
    load_average,
    make_cases,
    relative_difference,
    stochastic_arrays,
    stochastic_nmpc,
)

QUIET_SQP = {"print_header": False, "print_iteration": False, "print_status": False}
QUIET_SQP["print_time"] = False


def _ms(t: list[float] | np.ndarray) -> float:
    return round(1e3 * float(np.median(t)), 4)


def _acc(f: np.ndarray, f_ref: np.ndarray, ok: np.ndarray | None = None) -> dict[str, Any]:
    rel = relative_difference(np.asarray(f), np.asarray(f_ref))
    rel = np.where(np.isfinite(rel), rel, np.inf)
    out = {
        "max_abs_rel_diff": float(np.max(np.abs(rel))),
        "n_above_1e-6": int(np.sum(np.abs(rel) > ACCURACY_TOL)),
    }
    if ok is not None:
        out["success_rate"] = round(float(np.mean(ok)), 4)
    return out


# -- problems as raw NLP arguments ---------------------------------------------------------
def _det_args(tr: ScenarioTranscription, case: DetCase) -> dict[str, Any]:
    """The NLP arguments ``ScenarioTranscription.solve`` builds for a deterministic case."""
    p = tr.problem
    g = tr.guess_from_inputs(case.x, case.w, case.u0)
    z0 = np.concatenate([(g.u / p.u_scale).reshape(-1), (g.x[:, 1:] / p.x_scale).reshape(-1)])
    form = tr.form
    z0 = np.clip(np.concatenate([z0, np.zeros(tr.n_slack)]), form.lbz, form.ubz)
    par = form.parameters(case.x, case.w[None, :], np.ones(1), np.zeros((1, p.nc)))
    return {"x0": z0, "p": par, **form.bounds}


def _u_of(tr: ScenarioTranscription, z: Any) -> np.ndarray:
    p = tr.problem
    z = np.asarray(z).reshape(-1)
    return np.clip(z[: p.nu * p.horizon].reshape(p.horizon, p.nu) * p.u_scale, p.u_lb, p.u_ub)


def _time_nlp(
    solver: ca.Function, args: list[dict[str, Any]], reps: int
) -> tuple[list[float], list[Any], list[bool], list[int]]:
    T, Z, S, it = [], [], [], []
    for a in args:
        best, out, st = np.inf, None, {}
        for _ in range(reps):
            t0 = time.perf_counter()
            try:
                out = solver(**a)
                st = solver.stats()
            except RuntimeError:
                out, st = {"x": a["x0"]}, {"success": False, "iter_count": -1}
            best = min(best, time.perf_counter() - t0)
        T.append(best)
        Z.append(out["x"])
        S.append(bool(st.get("success", False)))
        it.append(int(st.get("iter_count", -1)))
    return T, Z, S, it


# -- the levers -------------------------------------------------------------------------------
def lever_ipopt_options(
    s: snmpc.Experiment, cases: list[DetCase], f_ref: np.ndarray, reps: int
) -> dict[str, Any]:
    """IPOPT options on the multiple-shooting deterministic NLP (expand, SX)."""
    P = s.problem
    variants = {
        "default (tol 1e-8)": {},
        "mu_init 1e-3": {"ipopt.mu_init": 1e-3},
        "mu_strategy adaptive": {"ipopt.mu_strategy": "adaptive"},
        "tol 1e-6": {"ipopt.tol": 1e-6},
        "warm_start_init_point + mu_init 1e-4": {
            "ipopt.warm_start_init_point": "yes",
            "ipopt.mu_init": 1e-4,
            "ipopt.warm_start_bound_push": 1e-4,
            "ipopt.warm_start_mult_bound_push": 1e-4,
        },
        "linear_solver ma27": {"ipopt.linear_solver": "ma27"},
    }
    out: dict[str, Any] = {}
    for name, opts in variants.items():
        tr = ScenarioTranscription(
            P, n_scenarios=1, rho=s.rho, penalty=s.deterministic_penalty, solver_options=opts
        )
        args = [_det_args(tr, c) for c in cases]
        T, Z, S, it = _time_nlp(tr.solver, args, reps)
        if not any(S):
            out[name] = {"error": "no solve succeeded (solver unavailable?)"}
            continue
        F = [det_objective(tr, c, _u_of(tr, z)) for c, z in zip(cases, Z, strict=True)]
        out[name] = {
            "median_ms": _ms(T),
            "iterations_median": float(np.median(it)),
            **_acc(np.array(F), f_ref, np.array(S)),
        }
    return out


def lever_warm_start_multipliers(
    s: snmpc.Experiment, cases: list[DetCase], f_ref: np.ndarray, reps: int
) -> dict[str, Any]:
    """IPOPT warm started with the previous solve's multipliers, shifted like the plan."""
    P = s.problem
    N, nx, nu, nc, m = P.horizon, P.nx, P.nu, P.nc, s.apply_steps
    opts = {
        "ipopt.warm_start_init_point": "yes",
        "ipopt.mu_init": 1e-4,
        "ipopt.warm_start_bound_push": 1e-4,
        "ipopt.warm_start_mult_bound_push": 1e-4,
    }
    tr = ScenarioTranscription(P, n_scenarios=1, rho=s.rho, penalty=s.deterministic_penalty)
    trw = ScenarioTranscription(
        P, n_scenarios=1, rho=s.rho, penalty=s.deterministic_penalty, solver_options=opts
    )

    def shift(v: np.ndarray, head: int, blk: int) -> np.ndarray:
        B = v[head : head + N * blk].reshape(N, blk)
        B = np.concatenate([B[m:], np.repeat(B[-1:], m, axis=0)])
        return np.concatenate([v[:head], B.reshape(-1), v[head + N * blk :]])

    T0, T1, F1, S1 = [], [], [], []
    for c in cases:
        a = _det_args(tr, c)
        # The multipliers of the previous update's solve at the same sample (a proxy:
        # the same problem solved from the unshifted plan), shifted by m periods.
        prev = tr.solver(**a)
        lam_x = np.asarray(prev["lam_x"]).reshape(-1)
        lam_g = np.asarray(prev["lam_g"]).reshape(-1)
        lam_x = shift(shift(lam_x, 0, nu), nu * N, nx)
        lam_g = shift(lam_g, 0, nx + nc)
        t0 = time.perf_counter()
        tr.solver(**a)
        T0.append(time.perf_counter() - t0)
        best = np.inf
        for _ in range(reps):
            t0 = time.perf_counter()
            out = trw.solver(**a, lam_x0=lam_x, lam_g0=lam_g)
            best = min(best, time.perf_counter() - t0)
        T1.append(best)
        S1.append(bool(trw.solver.stats()["success"]))
        F1.append(det_objective(tr, c, _u_of(tr, out["x"])))
    return {
        "primal warm start only": {"median_ms": _ms(T0)},
        "primal + shifted multipliers, warm_start_init_point": {
            "median_ms": _ms(T1),
            **_acc(np.array(F1), f_ref, np.array(S1)),
        },
    }


def lever_expand(s: snmpc.Experiment, cases: list[DetCase], reps: int) -> dict[str, Any]:
    """SX with expand against the MX graph of the plain Opti formulation (cold starts)."""
    P = s.problem
    n = min(len(cases), 40)
    out: dict[str, Any] = {}
    for name, expand in (("Opti, MX (no expand)", False), ("Opti, expand=True (SX)", True)):
        ref = OptiReference(P, n_scenarios=1, rho=s.rho, penalty=s.deterministic_penalty)
        if expand:
            ref.opti.solver(
                "ipopt", {"print_time": False, "expand": True}, {"print_level": 0, "sb": "yes"}
            )
        T = []
        for c in cases[:n]:
            best = np.inf
            for _ in range(reps):
                _, _, el = ref.solve(c.x, c.w[None, :], np.ones(1), np.zeros((1, P.nc)))
                best = min(best, el)
            T.append(best)
        out[name] = {"median_ms": _ms(T), "n": n}
    return out


def _stagewise_nlp(P: snmpc.Problem, rho: float, penalty: str) -> tuple[dict, dict]:
    """The deterministic NLP ordered stage by stage, the slack carried as a state (fatrop)."""
    N, nx, nu, nw, nc = P.horizon, P.nx, P.nu, P.nw, P.nc
    nX = nx + nc
    X = [ca.SX.sym(f"X{k}", nX) for k in range(N + 1)]
    U = [ca.SX.sym(f"U{k}", nu) for k in range(N)]
    x0, w = ca.SX.sym("x0", nx), ca.SX.sym("w", nw)
    z, g, lbg, ubg, eq = [], [], [], [], []
    cost = ca.SX(0)
    g.append(X[0][:nx] - x0)
    lbg += [0.0] * nx
    ubg += [0.0] * nx
    eq += [True] * nx
    for k in range(N):
        z += [X[k], U[k]]
        xn = P.step(X[k][:nx], U[k], w)
        mu = X[k][nx:]
        g.append(X[k + 1] - ca.vertcat(xn, mu))
        lbg += [0.0] * nX
        ubg += [0.0] * nX
        eq += [True] * nX
        cost += P.stage(xn, U[k], w, U[k - 1] if k else P.default_previous_input())
        if nc:
            g.append(P.constraints(xn, U[k], w) - mu)
            lbg += [-np.inf] * nc
            ubg += [0.0] * nc
            eq += [False] * nc
    z.append(X[N])
    cost += P.terminal(X[N][:nx], w)
    mu0 = X[0][nx:]
    cost += rho * (ca.sumsqr(mu0) if penalty == "quadratic" else ca.sum1(mu0))
    nlp = {"x": ca.vertcat(*z), "p": ca.vertcat(x0, w), "f": cost, "g": ca.vertcat(*g)}
    lbX = np.concatenate([np.full(nx, -np.inf), np.zeros(nc)])
    lb, ub = [], []
    for _ in range(N):
        lb += [lbX, P.u_lb]
        ub += [np.full(nX, np.inf), P.u_ub]
    lb.append(lbX)
    ub.append(np.full(nX, np.inf))
    bounds = {
        "lbx": np.concatenate(lb),
        "ubx": np.concatenate(ub),
        "lbg": np.array(lbg),
        "ubg": np.array(ubg),
        "equality": eq,
    }
    return nlp, bounds


def lever_structure_solvers(
    s: snmpc.Experiment, cases: list[DetCase], f_ref: np.ndarray, reps: int
) -> dict[str, Any]:
    """fatrop (stage-wise NLP) and sqpmethod with qrqp on the multiple-shooting NLP."""
    P = s.problem
    N, nx, nu, nc = P.horizon, P.nx, P.nu, P.nc
    out: dict[str, Any] = {}
    tr0 = ScenarioTranscription(P, n_scenarios=1, rho=s.rho, penalty=s.deterministic_penalty)
    nlp, b = _stagewise_nlp(P, s.rho, s.deterministic_penalty)
    try:
        fat = ca.nlpsol(
            "fat",
            "fatrop",
            nlp,
            {
                "expand": True,
                "structure_detection": "auto",
                "equality": b["equality"],
                "fatrop.print_level": 0,
                "print_time": False,
            },
        )
        T, F, S = [], [], []
        for c in cases:
            g = tr0.guess_from_inputs(c.x, c.w, c.u0)
            z0 = []
            for k in range(N):
                z0 += [g.x[0, k], np.zeros(nc), g.u[k]]
            z0 += [g.x[0, N], np.zeros(nc)]
            a = {"x0": np.concatenate(z0), "p": np.concatenate([c.x, c.w])}
            a.update({k: b[k] for k in ("lbx", "ubx", "lbg", "ubg")})
            best = np.inf
            for _ in range(reps):
                t0 = time.perf_counter()
                try:
                    res = fat(**a)
                    ok = bool(fat.stats()["success"])
                except RuntimeError:
                    res, ok = {"x": a["x0"]}, False
                best = min(best, time.perf_counter() - t0)
            zz = np.asarray(res["x"]).reshape(-1)
            u = np.array(
                [zz[k * (nx + nc + nu) + nx + nc : (k + 1) * (nx + nc + nu)] for k in range(N)]
            )
            T.append(best)
            S.append(ok)
            F.append(det_objective(tr0, c, np.clip(u, P.u_lb, P.u_ub)))
        out["fatrop (stage-wise NLP)"] = {
            "median_ms": _ms(T),
            **_acc(np.array(F), f_ref, np.array(S)),
        }
    except Exception as exc:  # fatrop missing or structure not detected
        out["fatrop (stage-wise NLP)"] = {"error": str(exc).strip().splitlines()[-1][:200]}
    qrqp = {
        "qpsol": "qrqp",
        "qpsol_options": {
            "print_iter": False,
            "print_header": False,
            "print_info": False,
            "error_on_fail": False,
        },
        "max_iter": 100,
        "tol_pr": 1e-10,
        "tol_du": 1e-6,
        **QUIET_SQP,
    }
    variants = {
        "sqpmethod + qrqp, multiple shooting, exact Hessian": qrqp,
        "sqpmethod + qrqp, multiple shooting, BFGS": {
            **qrqp,
            "hessian_approximation": "limited-memory",
        },
    }
    for name, opts in variants.items():
        tr = ScenarioTranscription(
            P,
            n_scenarios=1,
            rho=s.rho,
            penalty=s.deterministic_penalty,
            solver="sqpmethod",
            solver_options=opts,
        )
        args = [_det_args(tr, c) for c in cases]
        T, Z, S, it = _time_nlp(tr.solver, args, reps)
        F = [det_objective(tr, c, _u_of(tr, z)) for c, z in zip(cases, Z, strict=True)]
        out[name] = {
            "median_ms": _ms(T),
            "iterations_median": float(np.median(it)),
            **_acc(np.array(F), f_ref, np.array(S)),
        }
    return out


def _fast_variants(jit: bool) -> dict[str, dict[str, Any]]:
    """SQP option sets merged over the kept ones (``{}``: what ``solver="fast"`` uses)."""
    qpoases = {"printLevel": "none", "sparse": False, "error_on_fail": False}
    daqp_tight = {
        "error_on_fail": False,
        "daqp": {"primal_tol": 1e-12, "dual_tol": 1e-14, "zero_tol": 1e-14},
    }
    # The earlier designs, measured with the QP solver they had (qpOASES).
    exact = {
        "qpsol": "qpoases",
        "qpsol_options": qpoases,
        "hessian_approximation": "exact",
        "convexify_strategy": "eigen-clip",
        "convexify_margin": 1e-6,
        "tol_du": 1e-10,
        "min_step_size": 1e-10,
    }
    out = {
        "condensed SQP, exact Hessian eigen-clip, tol_du 1e-10 (the first design)": exact,
        "condensed SQP, exact Hessian eigen-clip, max_iter_eig 20000": {
            **exact,
            "max_iter_eig": 20000,
        },
        "condensed SQP, BFGS, tol_du 1e-10": {
            "qpsol": "qpoases",
            "qpsol_options": qpoases,
            "tol_du": 1e-10,
            "min_step_size": 1e-10,
        },
        "condensed SQP, BFGS, tol_du 1e-6, lbfgs_memory 5 (kept)": {},
        "same, lbfgs_memory 10 (CasADi's default)": {"lbfgs_memory": 10},
        "same, qpOASES for every problem (the previous design)": {
            "qpsol": "qpoases",
            "qpsol_options": qpoases,
        },
        "same, DAQP for every problem": {"qpsol": "daqp", "qpsol_options": daqp_tight},
        "same, DAQP with its default tolerances": {
            "qpsol": "daqp",
            "qpsol_options": {"error_on_fail": False},
        },
        "same, qrqp for every problem": {
            "qpsol": "qrqp",
            "qpsol_options": {
                "print_iter": False,
                "print_header": False,
                "print_info": False,
                "error_on_fail": False,
            },
        },
        "same, qpOASES sparse for every problem": {
            "qpsol": "qpoases",
            "qpsol_options": {**qpoases, "sparse": True},
        },
    }
    # Each uncompiled, to compare the designs; the compiled one is its own row.
    out = {name: {**opts, "jit": False} for name, opts in out.items()}
    if jit:
        out["kept options, JIT -O2"] = {
            "jit": True,
            "compiler": "shell",
            "jit_options": {"flags": ["-O2"], "verbose": False},
        }
    return out


def lever_fast_variants(
    s: snmpc.Experiment,
    det_cases: list[DetCase],
    sto_cases: list[StoCase],
    f_det: np.ndarray,
    f_sto: np.ndarray,
    reps: int,
    jit: bool,
) -> dict[str, Any]:
    """Variants of the condensed SQP behind ``solver="fast"`` (with the IPOPT fallback)."""
    P = s.problem
    out: dict[str, Any] = {}
    if jit and shutil.which("gcc") is None and shutil.which("cc") is None:
        out["jit"] = {"error": "no C compiler: JIT variants skipped"}
        jit = False
    for name, sqp in _fast_variants(jit).items():
        row: dict[str, Any] = {}
        t0 = time.perf_counter()
        det = deterministic_nmpc(P, s, solver="fast", solver_options={"sqp": sqp})
        row["build_s"] = round(time.perf_counter() - t0, 2)
        T, F, M = [], [], []
        tr = det.transcription
        for c in det_cases:
            g = tr.guess_from_inputs(c.x, c.w, c.u0)
            best = np.inf
            for _ in range(reps):
                t1 = time.perf_counter()
                sol = det.solve(c.x, c.w, guess=g)
                best = min(best, time.perf_counter() - t1)
            T.append(best)
            M.append(sol.stats.method)
            F.append(det_objective(tr, c, sol.u))
        # Solved again in reverse order by a new solver: a QP solver that carries its
        # working set from one call to the next gives other last digits.
        again = deterministic_nmpc(P, s, solver="fast", solver_options={"sqp": sqp})
        U_fwd = [
            det.solve(c.x, c.w, guess=tr.guess_from_inputs(c.x, c.w, c.u0)).u for c in det_cases
        ]
        U_rev = [
            again.solve(c.x, c.w, guess=tr.guess_from_inputs(c.x, c.w, c.u0)).u
            for c in det_cases[::-1]
        ][::-1]
        row["deterministic"] = {
            "median_ms": _ms(T),
            "p90_ms": round(1e3 * float(np.percentile(T, 90)), 4),
            "fallback_rate": round(M.count("ipopt-fallback") / len(M), 4),
            "order_dependent": int(
                sum(not np.array_equal(a, b) for a, b in zip(U_fwd, U_rev, strict=True))
            ),
            **_acc(np.array(F), f_det),
        }
        if not sqp.get("jit"):
            sto = stochastic_nmpc(P, s, solver="fast", solver_options={"sqp": sqp})
            T, F, M = [], [], []
            for c in sto_cases:
                best = np.inf
                for _ in range(reps):
                    t1 = time.perf_counter()
                    sol = sto.solve(c.x, c.scenarios, guess=c.guess)
                    best = min(best, time.perf_counter() - t1)
                T.append(best)
                M.append(sol.stats.method)
                W, wts, Mg = stochastic_arrays(sto, c)
                F.append(sto.transcription.objective(c.x, W, weights=wts, margins=Mg, u=sol.u))
            row["stochastic"] = {
                "median_ms": _ms(T),
                "p90_ms": round(1e3 * float(np.percentile(T, 90)), 4),
                "fallback_rate": round(M.count("ipopt-fallback") / len(M), 4),
                **_acc(np.array(F), f_sto),
            }
        out[name] = row
    return out


def lever_vertex_check(
    s: snmpc.Experiment, cases: list[DetCase], f_ref: np.ndarray
) -> dict[str, Any]:
    """Accuracy of the condensed SQP with and without the neighbouring-vertex check."""
    P = s.problem
    det = deterministic_nmpc(P, s, solver="fast")
    tr = det.transcription
    F0, F1, T0, T1 = [], [], [], []
    for c in cases:
        par = tr.form.parameters(c.x, c.w[None, :], np.ones(1), np.zeros((1, P.nc)))
        cf = tr.form.condensed
        z0 = np.clip(
            np.append((c.u0 / P.u_scale).reshape(-1), np.zeros(tr.n_slack)), cf.lbz, cf.ubz
        )
        t0 = time.perf_counter()
        once = tr.sqp.once(z0, par)
        T0.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        full = tr.sqp.attempt(z0, par)
        T1.append(time.perf_counter() - t0)
        nU = P.nu * P.horizon
        F0.append(np.inf if once is None else det_objective(tr, c, _u_of(tr, once[0][:nU])))
        F1.append(np.inf if full is None else det_objective(tr, c, _u_of(tr, full[0][:nU])))
    ok0, ok1 = np.isfinite(F0), np.isfinite(F1)
    return {
        "SQP alone": {
            "median_ms": _ms(T0),
            **_acc(np.array(F0)[ok0], f_ref[ok0]),
            "accepted": int(ok0.sum()),
        },
        "SQP + vertex check (kept)": {
            "median_ms": _ms(T1),
            **_acc(np.array(F1)[ok1], f_ref[ok1]),
            "accepted": int(ok1.sum()),
        },
    }


def lever_python_overhead(
    s: snmpc.Experiment, det_cases: list[DetCase], sto_cases: list[StoCase]
) -> dict[str, Any]:
    """Python work around the solver call, and what was moved out of the per-solve path."""
    P = s.problem
    det = deterministic_nmpc(P, s, solver="fast")
    tr = det.transcription
    inner: list[float] = []
    sqp = tr.sqp
    buffered = sqp._sqp  # the buffered call, timed from inside (a lever measurement)
    real = tr.fast_solver

    class Timed:
        def __call__(self, *args: Any) -> Any:
            t0 = time.perf_counter()
            r = buffered(*args)
            inner.append(time.perf_counter() - t0)
            return r

        def stats(self) -> dict[str, Any]:
            return buffered.stats()

    guesses = [tr.guess_from_inputs(c.x, c.w, c.u0) for c in det_cases]
    T = []
    sqp._sqp = Timed()
    try:
        for c, g in zip(det_cases, guesses, strict=True):
            n0 = len(inner)
            t0 = time.perf_counter()
            det.solve(c.x, c.w, guess=g)
            T.append((time.perf_counter() - t0, sum(inner[n0:])))
    finally:
        sqp._sqp = buffered
    total = np.array([t for t, _ in T])
    in_sqp = np.array([i for _, i in T])
    # Bounds converted from numpy at every call, or once as DM.
    c = det_cases[0]
    par = tr.form.parameters(c.x, c.w[None, :], np.ones(1), np.zeros((1, P.nc)))
    cf = tr.form.condensed
    z0 = np.clip(np.append((c.u0 / P.u_scale).reshape(-1), 0.0), cf.lbz, cf.ubz)
    np_bounds = cf.bounds
    dm_bounds = {k: ca.DM(v) for k, v in np_bounds.items()}

    def rate(f: Any, n: int = 300) -> float:
        f()
        t0 = time.perf_counter()
        for _ in range(n):
            f()
        return 1e6 * (time.perf_counter() - t0) / n

    ev = nmpc.StochasticNMPC(P, n_scenarios=s.n_clusters, rho=s.rho).transcription
    sc = sto_cases[0]
    W, _, _ = stochastic_arrays(nmpc.StochasticNMPC(P, n_scenarios=s.n_clusters), sc)
    U = sc.guess.u if sc.guess is not None else np.tile(P.u_ub, (P.horizon, 1))
    return {
        "deterministic fast solve, whole call (ms)": _ms(total),
        "of which in sqpmethod (ms)": _ms(in_sqp),
        "Python and other CasADi calls around it (ms)": _ms(total - in_sqp),
        "bounds as numpy, converted per call (us per SQP call)": round(
            rate(lambda: real(x0=z0, p=par, **np_bounds)), 1
        ),
        "bounds as DM, converted once (us per SQP call)": round(
            rate(lambda: real(x0=z0, p=par, **dm_bounds)), 1
        ),
        "SQP through Function.buffer, bounds set once (us per SQP call)": round(
            rate(lambda: buffered(z0, par)), 1
        ),
        f"J*, g* of {s.n_clusters} scenarios: one evaluate() per scenario (us)": round(
            rate(lambda: [ev.evaluate(sc.x, U, w) for w in W]), 1
        ),
        f"J*, g* of {s.n_clusters} scenarios: one call of all rollouts (us)": round(
            rate(lambda: ev.form.rollout_all(sc.x, U.T, W.T, P.default_previous_input())), 1
        ),
        f"J*, g* of {s.n_clusters} scenarios: the same through Function.buffer (us)": round(
            rate(lambda: ev.form.predict(sc.x, U, W)), 1
        ),
        "warm-start rollout per batch sample, guess_from_inputs (us)": round(
            rate(lambda: tr.guess_from_inputs(c.x, c.w, c.u0)), 1
        ),
    }


def lever_batching(s: snmpc.Experiment, det_cases: list[DetCase]) -> dict[str, Any]:
    """25 deterministic problems at one state: a Python loop against ``Function.map``."""
    P = s.problem
    x = det_cases[0].x
    group = [c for c in det_cases if np.array_equal(c.x, x)][:25]
    tr = ScenarioTranscription(P, n_scenarios=1, rho=s.rho, penalty=s.deterministic_penalty)
    args = [_det_args(tr, c) for c in group]
    n = len(args)

    def best(f: Any, reps: int = 3) -> float:
        b = np.inf
        for _ in range(reps):
            t0 = time.perf_counter()
            f()
            b = min(b, time.perf_counter() - t0)
        return b

    out: dict[str, Any] = {"n_problems": n}
    out["IPOPT, Python loop (ms)"] = round(1e3 * best(lambda: [tr.solver(**a) for a in args]), 2)
    X0 = np.column_stack([a["x0"] for a in args])
    Pp = np.column_stack([a["p"] for a in args])
    bounds = {k: args[0][k] for k in ("lbx", "ubx", "lbg", "ubg")}
    for mode, extra in (("serial", ()), ("thread", (2,))):
        try:
            F = tr.solver.map(n, mode, *extra)
            out[f"IPOPT, map {mode} (ms)"] = round(
                1e3 * best(lambda F=F: F(x0=X0, p=Pp, **bounds)), 2
            )
        except RuntimeError as exc:
            out[f"IPOPT, map {mode} (ms)"] = str(exc).strip().splitlines()[-1][:160]
    fast = deterministic_nmpc(P, s, solver="fast")
    gs = [fast.transcription.guess_from_inputs(c.x, c.w, c.u0) for c in group]
    out["fast, Python loop of DeterministicNMPC.solve (ms)"] = round(
        1e3 * best(lambda: [fast.solve(c.x, c.w, guess=g) for c, g in zip(group, gs, strict=True)]),
        2,
    )
    return out


def lever_workers(s: snmpc.Experiment, det_cases: list[DetCase], updates: int) -> dict[str, Any]:
    """The batch of N_n problems: in-process, 2 workers, the calling process + 1 worker."""
    P = s.problem
    options = {"rho": s.rho, "penalty": s.deterministic_penalty, "slack": s.slack, "solver": "fast"}
    x = det_cases[0].x
    group = [c for c in det_cases if np.array_equal(c.x, x)][: s.n_samples]
    W = np.array([c.w for c in group])
    u0 = group[0].u0
    out: dict[str, Any] = {"n_samples": len(W)}
    local = nmpc.DeterministicNMPC(P, **options)

    def run(f: Any) -> float:
        f()  # warm-up
        T = []
        for _ in range(updates):
            t0 = time.perf_counter()
            f()
            T.append(time.perf_counter() - t0)
        return _ms(T)

    out["in the calling process (ms)"] = run(lambda: _solve_chunk(local, x, W, u0))
    ctx = multiprocessing.get_context("spawn")
    t0 = time.perf_counter()
    with ProcessPoolExecutor(
        2, mp_context=ctx, initializer=_init_worker, initargs=(P, options)
    ) as pool:
        list(pool.map(abs, [1, 2]))
        out["starting 2 spawned workers (ms, paid once per pool)"] = round(
            1e3 * (time.perf_counter() - t0), 1
        )

        def two_workers() -> None:
            idx = np.array_split(np.arange(len(W)), 2)
            fs = [pool.submit(_solve_chunk, None, x, W[i], u0) for i in idx]
            [f.result() for f in fs]

        out["2 persistent workers (ms)"] = run(two_workers)
    with nmpc.BatchSolver(P, n_jobs=2, **options) as bs:
        out["calling process + 1 persistent worker, BatchSolver(n_jobs=2) (ms)"] = run(
            lambda: bs.solve(x, W, u_guess=u0)
        )
    return out


def lever_clustering_threads(s: snmpc.Experiment, det_cases: list[DetCase]) -> dict[str, Any]:
    """KMeans of a full buffer (n_b = 100) with its default threads and with one."""
    from threadpoolctl import threadpool_limits

    P = s.problem
    det = deterministic_nmpc(P, s, solver="fast")
    buffer = clustering.FIFOBuffer(s.buffer_batches)
    by_state: dict[bytes, list[DetCase]] = {}
    for c in det_cases:
        by_state.setdefault(c.x.tobytes(), []).append(c)
    for cs in list(by_state.values())[: s.buffer_batches]:
        sols = [det.solve(c.x, c.w) for c in cs]
        buffer.push(
            clustering.Batch(
                t=0.0,
                x=cs[0].x,
                w=np.array([c.w for c in cs]),
                u=np.array([q.u for q in sols]),
                cost=np.array([q.cost for q in sols]),
                g=np.array([q.g for q in sols]),
                n_failed=0,
            )
        )
    data = buffer.data()

    def run() -> tuple[float, np.ndarray]:
        T, labels = [], None
        for _ in range(30):
            t0 = time.perf_counter()
            labels = SupervisedClustering(s.n_clusters, random_state=0).fit(data).labels_
            T.append(time.perf_counter() - t0)
        return _ms(T), labels

    t_default, lab_default = run()
    with threadpool_limits(1):
        t_one, lab_one = run()
    return {
        "n_b": len(data),
        "default threads (ms)": t_default,
        "one thread (ms)": t_one,
        "same labels": bool(np.array_equal(lab_default, lab_one)),
    }


def main(argv: list[str] | None = None) -> int:
    """Measure every lever and print/write the figures."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks.levers")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--jit", action="store_true", help="also the JIT variants (slow compiles)")
    ap.add_argument("--preset", default="literal")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--only", default=None, help="comma-separated lever names")
    args = ap.parse_args(argv)
    s = cancer.experiment(preset=args.preset)
    P = s.problem
    t_start = time.perf_counter()
    patients, updates, samples = (2, 4, 10) if args.quick else (4, 6, 10)
    det_cases, sto_cases = make_cases(s, patients=patients, updates=updates, samples=samples)
    reps = 1 if args.quick else 2
    tight_det = deterministic_nmpc(P, s, solver_options=TIGHT_IPOPT)
    f_det = []
    for c in det_cases:
        g = tight_det.transcription.guess_from_inputs(c.x, c.w, c.u0)
        f_det.append(
            det_objective(tight_det.transcription, c, tight_det.solve(c.x, c.w, guess=g).u)
        )
    f_det = np.array(f_det)
    tight_sto = stochastic_nmpc(P, s, solver_options=TIGHT_IPOPT)
    f_sto = []
    for c in sto_cases:
        W, wts, M = stochastic_arrays(tight_sto, c)
        u = tight_sto.solve(c.x, c.scenarios, guess=c.guess).u
        f_sto.append(tight_sto.transcription.objective(c.x, W, weights=wts, margins=M, u=u))
    f_sto = np.array(f_sto)
    levers = {
        "ipopt_options": lambda: lever_ipopt_options(s, det_cases, f_det, reps),
        "warm_start_multipliers": lambda: lever_warm_start_multipliers(s, det_cases, f_det, reps),
        "sx_expand": lambda: lever_expand(s, det_cases, 1),
        "structure_solvers": lambda: lever_structure_solvers(s, det_cases, f_det, reps),
        "fast_variants": lambda: lever_fast_variants(
            s, det_cases, sto_cases, f_det, f_sto, reps, args.jit
        ),
        "vertex_check": lambda: lever_vertex_check(s, det_cases, f_det),
        "python_overhead": lambda: lever_python_overhead(s, det_cases, sto_cases),
        "batching": lambda: lever_batching(s, det_cases),
        "workers": lambda: lever_workers(s, det_cases, 10 if args.quick else 30),
        "clustering_threads": lambda: lever_clustering_threads(s, det_cases),
    }
    chosen = args.only.split(",") if args.only else list(levers)
    res: dict[str, Any] = {
        "preset": args.preset,
        "load_start": load_average(),
        "cases": {"deterministic": len(det_cases), "stochastic": len(sto_cases)},
    }
    for name in chosen:
        t0 = time.perf_counter()
        res[name] = levers[name]()
        print(f"== {name} ({time.perf_counter() - t0:.1f} s)")
        print(json.dumps(res[name], indent=2), flush=True)
    res["load_end"] = load_average()
    res["wall_s"] = round(time.perf_counter() - t_start, 1)
    print(f"load average start {res['load_start']}, end {res['load_end']}; {res['wall_s']} s")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
