"""The condensed SQP with the L-BFGS and the exact Hessian, per model, every SQP tried.

The one-off measurement of benchmarks/README.md (the table of "The exact Hessian for the
scenario problems"): quick problems, uncompiled, ratios to IPOPT's median. Run from the
repository root::

    python scripts/hessian_variants.py
"""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import os

os.environ["SNMPC_JIT"] = "0"
from benchmarks.cases import (
    TIGHT_IPOPT,
    deterministic_nmpc,
    make_cases,
    side_by_side,
    stochastic_nmpc,
)
from snmpc._solvers import FastGate
from snmpc.experiment import load_experiment

QPO = {
    "qpsol": "qpoases",
    "qpsol_options": {"printLevel": "none", "sparse": False, "error_on_fail": False},
}
EX = {
    "hessian_approximation": "exact",
    "convexify_strategy": "eigen-clip",
    "convexify_margin": 1e-6,
}
if __name__ == "__main__":
    for spec, kw in (
        ("cartpole", {}),
        ("cancer", {"preset": "paper"}),
        ("cancer", {"preset": "literal"}),
        ("tanks", {}),
        ("bioreactor", {}),
        ("cstr", {}),
    ):
        s = load_experiment(spec, kw)
        det, sto = make_cases(s, plants=2, updates=4, samples=10)
        P = s.problem
        for kind, cases, mk in (
            ("det", det[:40], deterministic_nmpc),
            ("sto", sto, stochastic_nmpc),
        ):
            solvers = {
                "ipopt": mk(P, s),
                "tight": mk(P, s, solver_options=TIGHT_IPOPT),
                "lbfgs": mk(
                    P,
                    s,
                    solver="fast",
                    solver_options={"sqp": {"hessian_approximation": "limited-memory"}},
                ),
            }
            solvers["exact-default-qp"] = mk(P, s, solver="fast", solver_options={"sqp": EX})
            if kind == "det":
                solvers["exact-qpoases"] = mk(
                    P, s, solver="fast", solver_options={"sqp": {**EX, **QPO}}
                )
            for k, v in solvers.items():
                if k not in ("ipopt", "tight"):
                    v.transcription.backend.gate = FastGate(min_acceptance=0.0)
            r = side_by_side(solvers, cases, reps=1)
            ti = np.median(r["ipopt"].time)
            out = []
            for k, v in r.items():
                if k == "tight":
                    continue
                rel = np.abs(v.objective - r["tight"].objective) / np.maximum(
                    1e-12, np.abs(r["tight"].objective)
                )
                acc = np.mean([m == "sqp" for m in v.method])
                mean = np.mean(v.time) / np.mean(r["ipopt"].time)
                out.append(
                    f"{k}: {np.median(v.time) / ti:.2f}x med, {mean:.2f}x mean,"
                    f" sqp {acc:.0%}, ok {np.mean(rel <= 1e-6):.0%}"
                )
            print(
                spec,
                kw.get("preset", ""),
                kind,
                f"ipopt {1e3 * ti:.1f} ms |",
                " | ".join(out),
                flush=True,
            )
