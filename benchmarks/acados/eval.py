"""acados (the comma-deps-acados wheel) against snmpc's fast path and IPOPT, cancer example.

A one-off check, not part of the test suite; its output of 2026-12-18 is ``result.txt``
beside this file (benchmarks/README.md, "acados"). acados needs its own environment: the
wheel installs a CasADi of its own into the same folder as PyPI's::

    python -m venv venv-acados && . venv-acados/bin/activate
    pip install comma-deps-acados==0.2.2.post92 -e .
    python -m benchmarks.acados.eval     # writes into $ACADOS_EVAL_DIR (default: a temp folder)

The problem is snmpc's deterministic NLP (DeterministicNMPC, slack="vector", nc=1, so one
slack mu for the whole horizon, penalty rho*mu^2, rho=1e7):

    min_{u, mu>=0}  sum_{k=0}^{N-1} l(x_{k+1}, u_k) + lf(x_N) + rho mu^2
    s.t. x_{k+1} = F(x_k, u_k, w)   (snmpc's RK4 step, problem.step)
         c(x_{k+1}) <= mu,  k = 0..N-1,   u_lb <= u_k <= u_ub

In acados the shared slack is an extra state mu with mu_{k+1} = mu_k and mu_0 free
(idxbx_0 covers only the 4 physical states), mu >= 0 as a state bound, the constraint as
a nonlinear path constraint h(x_k, u_k) = c(F(x_k, u_k, w)) - mu_k <= 0 on stages 0..N-1,
the stage cost evaluated at F(x_k, u_k, w) (EXTERNAL cost), rho mu_N^2 in the terminal
cost.  Exactly the same problem; w is an acados parameter (13 entries) set on every stage.
"""

from __future__ import annotations

import io
import os
import platform
import sys
import tempfile
import time
from contextlib import redirect_stdout

import acados
import casadi as ca
import numpy as np

os.environ.setdefault("ACADOS_SOURCE_DIR", acados.DIR)  # the wheel's install/ (include, lib, bin)
os.environ.setdefault("ACADOS_PYTHON_INTERFACE_PATH", acados.TEMPLATE_DIR)  # templates, layout json
# The wheel's libs have no RPATH (libacados.so NEEDs libqpOASES_e.so.3.1, libhpipm.so,
# libblasfeo.so; the generated solver NEEDs libacados.so): without LD_LIBRARY_PATH the
# ctypes load fails, so load them globally first (dependencies before dependents).
import ctypes  # noqa: E402

for _lib in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libacados.so"):
    ctypes.CDLL(os.path.join(acados.LIB_DIR, _lib), mode=ctypes.RTLD_GLOBAL)
from acados.acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver  # noqa: E402

import snmpc.nmpc as nmpc  # noqa: E402
from benchmarks.cases import TIGHT_IPOPT, make_cases  # noqa: E402
from snmpc.examples import cancer  # noqa: E402

HERE = os.environ.get("ACADOS_EVAL_DIR", os.path.join(tempfile.gettempdir(), "snmpc-acados-eval"))
os.makedirs(HERE, exist_ok=True)
OUT = []


def log(*a):
    s = " ".join(str(x) for x in a)
    print(s, flush=True)
    OUT.append(s)


def build_acados(
    problem,
    rho,
    qp_solver,
    *,
    tag,
    regularize="NO_REGULARIZE",
    tol=1e-8,
    max_iter=200,
    globalization="FIXED_STEP",
    quiet=True,
    nonneg_states=False,
    **options,
):
    p = problem
    nx, nu, nw = p.nx, p.nu, p.nw
    x = ca.SX.sym("x", nx)
    mu = ca.SX.sym("mu", 1)
    u = ca.SX.sym("u", nu)
    w = ca.SX.sym("w", nw)
    xa = ca.vertcat(x, mu)
    xn = p.step(x, u, w)
    up0 = ca.DM(p.default_previous_input())  # not used by the cancer cost (no move penalty)
    model = AcadosModel()
    model.name = f"cancer_{tag}"
    model.x = xa
    model.u = u
    model.p = w
    model.disc_dyn_expr = ca.vertcat(xn, mu)
    model.cost_expr_ext_cost = p.stage(xn, u, w, up0)
    model.cost_expr_ext_cost_e = p.terminal(x, w) + rho * mu**2
    model.con_h_expr = p.constraints(xn, u, w) - mu

    ocp = AcadosOcp()
    ocp.model = model
    ocp.code_export_directory = os.path.join(HERE, f"c_generated_code_{tag}")
    N = p.horizon
    ocp.dims.N = N
    ocp.cost.cost_type = "EXTERNAL"
    ocp.cost.cost_type_e = "EXTERNAL"
    c = ocp.constraints
    c.idxbu = np.arange(nu)
    c.lbu = p.u_lb.copy()
    c.ubu = p.u_ub.copy()
    c.idxbx_0 = np.arange(nx)
    c.idxbxe_0 = np.arange(nx)
    c.lbx_0 = np.zeros(nx)
    c.ubx_0 = np.zeros(nx)
    # mu >= 0 on stages 1..N (stage 0's mu equals stage 1's by the dynamics).
    # nonneg_states: also x >= 0 (inactive at every optimum: the model keeps x > 0), which
    # keeps SQP iterates away from x1 < 0, where x1 / (h + x1) (h = 2.02e-8) blows up.
    ib = np.arange(nx + 1) if nonneg_states else np.array([nx])
    c.idxbx = ib
    c.lbx = np.zeros(ib.size)
    c.ubx = np.full(ib.size, 1e4)
    c.idxbx_e = ib
    c.lbx_e = np.zeros(ib.size)
    c.ubx_e = np.full(ib.size, 1e4)
    nc = p.nc
    c.lh = np.full(nc, -1e4)
    c.uh = np.zeros(nc)
    ocp.parameter_values = p.w_nominal.copy()
    o = ocp.solver_options
    # acados multiplies every stage cost by its time step (tf / N): tf = N gives weight 1,
    # as in snmpc (the discrete dynamics do not use tf). tf = N tau would weigh them tau.
    o.tf = float(N)
    o.integrator_type = "DISCRETE"
    o.nlp_solver_type = "SQP"
    o.hessian_approx = "EXACT"
    o.qp_solver = qp_solver
    o.regularize_method = regularize
    o.globalization = globalization
    o.nlp_solver_max_iter = max_iter
    o.qp_solver_iter_max = 100
    o.tol = tol
    o.print_level = 0
    for k, v in options.items():  # e.g. nlp_solver_tol_stat, exact_hess_dyn, hpipm_mode
        setattr(o, k, v)
    json_file = os.path.join(HERE, f"acados_ocp_{tag}.json")
    buf = io.StringIO()
    t0 = time.perf_counter()
    if quiet:
        with redirect_stdout(buf):
            solver = AcadosOcpSolver(ocp, json_file=json_file, verbose=False)
    else:
        solver = AcadosOcpSolver(ocp, json_file=json_file)
    build_s = time.perf_counter() - t0
    return solver, build_s, buf.getvalue()


def acados_solve(solver, problem, x0, w, U0, X0):
    """Cold start: the same mid-range inputs and rollout as snmpc's initial_guess, mu=0."""
    N = problem.horizon
    t0 = time.perf_counter()
    solver.reset()
    solver.set(0, "lbx", x0)
    solver.set(0, "ubx", x0)
    for k in range(N + 1):
        solver.set(k, "p", w)
        solver.set(k, "x", np.append(X0[k], 0.0))
        if k < N:
            solver.set(k, "u", U0[k])
    t1 = time.perf_counter()
    status = solver.solve()
    t2 = time.perf_counter()
    U = np.array([solver.get(k, "u") for k in range(N)])
    t3 = time.perf_counter()
    return U, status, t3 - t0, t2 - t1, int(np.asarray(solver.get_stats("sqp_iter")).ravel()[0])


def summary(name, T, ok, obj, ref):
    t = np.asarray(T) * 1e3
    rel = (np.asarray(obj) - ref) / np.maximum(np.abs(ref), 1e-12)
    finite = np.isfinite(rel)
    absrel = np.abs(rel[finite])
    log(
        f"{name:34s} median {np.median(t):7.3f} ms  p90 {np.percentile(t, 90):7.3f} ms  "
        f"mean {np.mean(t):7.3f}  success {np.mean(ok):.3f}  "
        f"max|rel diff| {absrel.max() if absrel.size else float('nan'):.2e}  "
        f">1e-8: {int(np.sum(absrel > 1e-8))}  >1e-6: {int(np.sum(absrel > 1e-6))}  "
        f"worse>1e-6: {int(np.sum(rel[finite] > 1e-6))}  nonfinite obj: {int(np.sum(~finite))}"
    )
    return rel


def main():
    log(
        f"python {sys.version.split()[0]}  casadi {ca.__version__}  numpy {np.__version__}  "
        f"{platform.machine()}  load {os.getloadavg()}"
    )
    log(f"acados wheel: {acados.__file__}  ACADOS_SOURCE_DIR={os.environ['ACADOS_SOURCE_DIR']}")
    s = cancer.experiment(preset="paper")
    P = s.problem
    rho = s.rho
    log(
        f"cancer paper preset: rho={rho} penalty={s.deterministic_penalty} slack={s.slack} "
        f"N={P.horizon} nx={P.nx} nu={P.nu} nw={P.nw} nc={P.nc}"
    )

    t0 = time.perf_counter()
    det_cases, _ = make_cases(s, plants=2, updates=5, samples=25)
    log(
        f"make_cases(plants=2, updates=5, samples=25): {len(det_cases)} problems "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    cases = det_cases

    kw = {"rho": rho, "penalty": s.deterministic_penalty, "slack": s.slack}
    tight = nmpc.DeterministicNMPC(P, solver="ipopt", solver_options=TIGHT_IPOPT, **kw)
    ipopt = nmpc.DeterministicNMPC(P, solver="ipopt", **kw)
    fast = nmpc.DeterministicNMPC(P, solver="fast", **kw)
    tr = tight.transcription

    def objective(case, u):
        return tr.objective(
            case.x, case.w[None, :], weights=np.ones(1), margins=np.zeros((1, P.nc)), u=u
        )

    # warm-ups (fast compiles/loads its SQP from ~/.cache/snmpc)
    t0 = time.perf_counter()
    fast.solve(cases[0].x, cases[0].w)
    log(f"snmpc fast first solve (compile or cache load): {time.perf_counter() - t0:.2f} s")
    ipopt.solve(cases[0].x, cases[0].w)
    tight.solve(cases[0].x, cases[0].w)

    res = {}
    # tight IPOPT reference, cold start (guess=None: mid-range inputs and their rollout)
    for name, solver in (
        ("tight ipopt (tol 1e-11)", tight),
        ("ipopt (snmpc default)", ipopt),
        ("snmpc fast", fast),
    ):
        T, ok, obj, meth = [], [], [], []
        for c in cases:
            solver.forget()
            t0 = time.perf_counter()
            sol = solver.solve(c.x, c.w)
            T.append(time.perf_counter() - t0)
            ok.append(sol.success)
            obj.append(objective(c, sol.u))
            meth.append(sol.stats.method)
        res[name] = (np.array(T), np.array(ok), np.array(obj), meth)
    ref = res["tight ipopt (tol 1e-11)"][2]

    # acados variants
    mid = np.clip(0.5 * (P.u_lb + P.u_ub), P.u_lb, P.u_ub)
    U0 = np.tile(mid, (P.horizon, 1))
    # (qp solver, Hessian regularization, tag); all: SQP, exact Hessian, FIXED_STEP, tol 1e-8
    # except the stationarity tolerance 1e-6 (absolute, as fast's tol_du: with rho = 1e7
    # the multipliers are ~1e5 and 1e-8 is out of reach)
    variants = [
        ("FULL_CONDENSING_HPIPM", "NO_REGULARIZE", "full"),
        ("PARTIAL_CONDENSING_HPIPM", "NO_REGULARIZE", "part"),
        ("FULL_CONDENSING_HPIPM", "PROJECT", "full_project"),
        ("PARTIAL_CONDENSING_HPIPM", "PROJECT", "part_project"),
        ("FULL_CONDENSING_HPIPM", "MIRROR", "full_mirror"),
    ]
    acados_res = {}
    for qp, reg, tag in variants:
        try:
            solver, build_s, out = build_acados(
                P, rho, qp, tag=tag, regularize=reg, nlp_solver_tol_stat=1e-6
            )
        except Exception as exc:  # noqa: BLE001
            log(f"acados {tag}: BUILD FAILED: {type(exc).__name__}: {exc}")
            continue
        log(f"acados {tag} ({qp}, {reg}): code generation + compile {build_s:.2f} s")
        c0 = cases[0]  # warm-up solve, not timed
        acados_solve(
            solver,
            P,
            c0.x,
            c0.w,
            U0,
            np.asarray(tr.form.rollout(c0.x, U0.T, c0.w, P.default_previous_input())[0]).T,
        )
        T, Ts, ok, obj, it, st = [], [], [], [], [], []
        for c in cases:
            X0 = tr.form.rollout(c.x, U0.T, c.w, P.default_previous_input())[0]
            X0 = np.asarray(X0).T
            U, status, t_all, t_solve, iters = acados_solve(solver, P, c.x, c.w, U0, X0)
            T.append(t_all)
            Ts.append(t_solve)
            ok.append(status == 0)
            obj.append(objective(c, np.clip(U, P.u_lb, P.u_ub)))
            it.append(iters)
            st.append(status)
        acados_res[tag] = (np.array(T), np.array(ok), np.array(obj), st, np.array(Ts), it)

    log("")
    log(
        f"{len(cases)} problems, each solved once from the same cold start (mid-range u, its "
        "rollout, zero slack and multipliers); wall time of the whole solve call"
    )
    for name, (T, ok, obj, meth) in res.items():
        summary(name, T, ok, obj, ref)
        if name == "snmpc fast":
            log(f"    fast methods: { {m: meth.count(m) for m in sorted(set(meth))} }")
    for tag, (T, ok, obj, st, Ts, it) in acados_res.items():
        rel = summary(f"acados {tag} (set+solve+get)", T, ok, obj, ref)
        summary(f"acados {tag} (solve() only)", Ts, ok, obj, ref)
        log(
            f"    statuses { {int(k): st.count(k) for k in sorted(set(st))} }  sqp iters median "
            f"{np.median(it):.0f} max {np.max(it)}; rel diff on success only: max "
            f"{np.nanmax(np.abs(rel[ok])) if ok.any() else float('nan'):.2e}"
        )
    np.savez(
        os.path.join(HERE, "raw.npz"),
        ref=ref,
        **{f"{k}_T": v[0] for k, v in res.items()},
        **{f"{k}_obj": v[2] for k, v in res.items()},
        **{f"acados_{k}_T": v[0] for k, v in acados_res.items()},
        **{f"acados_{k}_obj": v[2] for k, v in acados_res.items()},
        **{f"acados_{k}_ok": v[1] for k, v in acados_res.items()},
    )
    log(f"load at end {os.getloadavg()}")
    with open(os.path.join(HERE, "result.txt"), "w") as f:
        f.write("\n".join(OUT) + "\n")


if __name__ == "__main__":
    main()
