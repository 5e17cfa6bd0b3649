"""Speed benchmark of the solvers on a set of models.

Run from the repository root::

    python -m benchmarks [--quick] [--out FILE.json] [--model SPEC ...] [--set NAME=VALUE]
                         [--solves-only] [--detail]

For every model of :data:`MODEL_SET` (or the ``--model`` given: a registered experiment,
``file.py:NAME`` or ``module:NAME``, with its ``--set`` parameters) it prints a table
and writes the figures as JSON: the machine's load average; per-solve medians, 90th
percentiles and means of the plain reference (CasADi Opti, IPOPT defaults, cold start),
of ``solver="ipopt"`` and of ``solver="fast"`` on the same deterministic and stochastic
(``n_cl``) problems, with the speed-ups against the reference, the fast path's fallback
and skip rates and the reasons of its refusals; the accuracy check (objective of every
solver against a tight-tolerance IPOPT from the same warm start, flagged above 1e-6
relative); and the whole clustered update with ``fast`` and with IPOPT. ``--detail``
adds the update with 1 worker, against ``N_n`` and ``n_cl``, and the ``full``
controller (every buffer sample a scenario) against ``clustered``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

import snmpc
from snmpc._controller import close_controller
from snmpc.experiment import controller_seed, load_experiment, parse_assignment

from .cases import (
    ACCURACY_TOL,
    SEED,
    TIGHT_IPOPT,
    OptiReference,
    accuracy,
    det_objective,
    deterministic_nmpc,
    load_average,
    make_cases,
    relative_difference,
    side_by_side,
    solve_reference,
    sto_objective,
    stochastic_arrays,
    stochastic_nmpc,
)

#: The benchmark model set: (label, experiment, parameters), each model from another
#: field; every module cites the source of its equations.
MODEL_SET: list[tuple[str, str, dict[str, Any]]] = [
    ("cancer-literal", "cancer", {"preset": "literal"}),
    ("cancer-paper", "cancer", {"preset": "paper"}),
    ("tanks", "tanks", {}),
    ("cstr", "cstr", {}),
    ("cartpole", "cartpole", {}),
    ("bioreactor", "bioreactor", {}),
]
#: Largest ratio of ``fast``'s mean solve time to IPOPT's: "fast" must never cost more.
FAST_OVER_IPOPT_MAX = 1.10


def _solvers(settings: snmpc.Experiment) -> dict[str, Any]:
    P = settings.problem
    s = settings
    variants = {"ipopt": {}, "fast": {"solver": "fast"}, "tight": {"solver_options": TIGHT_IPOPT}}
    det = {name: deterministic_nmpc(P, s, **kw) for name, kw in variants.items()}
    sto = {name: stochastic_nmpc(P, s, **kw) for name, kw in variants.items()}
    # As in a controller: the scenario problem's fast path follows the batch's gate.
    sto["fast"].follow_gate(det["fast"].transcription.gate)
    # fatrop on the stage-wise form, where the problem is one it takes
    try:
        det["fatrop"] = deterministic_nmpc(P, s, solver="fatrop")
        sto["fatrop"] = stochastic_nmpc(P, s, solver="fatrop")
        unsupported = ""
    except (ValueError, NotImplementedError) as exc:
        unsupported = " ".join(str(exc).split())
    return {"problem": P, "det": det, "sto": sto, "fatrop_unsupported": unsupported}


def bench_solves(settings: snmpc.Experiment, quick: bool) -> dict[str, Any]:
    """Per-solve times and accuracy on the same problems for every solver."""
    t0 = time.perf_counter()
    plants, updates, samples = (2, 4, 10) if quick else (4, 9, 25)
    det_cases, sto_cases = make_cases(settings, plants=plants, updates=updates, samples=samples)
    S = _solvers(settings)
    P = S["problem"]
    s = settings
    reps = 1 if quick else 2
    out: dict[str, Any] = {
        "cases": {
            "plants": plants,
            "updates": updates,
            "samples_per_update": samples,
            "deterministic": len(det_cases),
            "stochastic": len(sto_cases),
            "generation_s": round(time.perf_counter() - t0, 1),
        }
    }
    ref_det = OptiReference(P, n_scenarios=1, rho=s.rho, penalty=s.deterministic_penalty)
    ref_sto = OptiReference(P, n_scenarios=s.n_clusters, rho=s.rho, penalty=s.stochastic_penalty)
    tr_det = S["det"]["tight"].transcription

    def det_arrays(case):
        return case.w[None, :], np.ones(1), np.zeros((1, P.nc))

    def det_obj(case, u):
        return det_objective(tr_det, case, u)

    sto_tight = S["sto"]["tight"]

    def sto_arrays(case):
        return stochastic_arrays(sto_tight, case)

    def sto_obj(case, u):
        return sto_objective(sto_tight, case, u)

    kinds = {
        "deterministic": (det_cases, S["det"], ref_det, det_obj, det_arrays),
        "stochastic": (sto_cases, S["sto"], ref_sto, sto_obj, sto_arrays),
    }
    for kind, (cases, solvers, ref, obj, arrays) in kinds.items():
        res = side_by_side(solvers, cases, reps=reps)
        res["reference"] = solve_reference(ref, cases, obj, arrays)
        ref_med = float(np.median(res["reference"].time))
        block: dict[str, Any] = {}
        names = ("reference", "ipopt", "fast", *(("fatrop",) if "fatrop" in solvers else ()))
        for name in names:
            summ = res[name].summary()
            summ["speedup_vs_reference"] = round(ref_med / max(np.median(res[name].time), 1e-12), 2)
            summ["accuracy_vs_tight"] = accuracy(res[name], res["tight"])
            block[name] = summ
        # Same local optimum as IPOPT from the same warm start?
        rel_fi = relative_difference(res["fast"].objective, res["ipopt"].objective)
        block["fast_vs_ipopt"] = {
            "max_abs_rel_diff": float(np.max(np.abs(rel_fi))),
            "n_above_tol": int(np.sum(np.abs(rel_fi) > ACCURACY_TOL)),
            "n_fast_better": int(np.sum(rel_fi < -ACCURACY_TOL)),
            "n_fast_worse": int(np.sum(rel_fi > ACCURACY_TOL)),
        }
        usable = np.asarray(res["tight"].success, dtype=bool) & np.isfinite(res["tight"].objective)
        within = np.abs(relative_difference(res["fast"].objective, res["tight"].objective))
        block["fast_share_within_tol"] = round(float(np.mean(within[usable] <= ACCURACY_TOL)), 4)
        block["tight_failed"] = int(np.sum(~usable))
        ipopt = block["ipopt"]
        block["fast_over_ipopt_median"] = round(block["fast"]["median_ms"] / ipopt["median_ms"], 3)
        block["fast_over_ipopt_mean"] = round(block["fast"]["mean_ms"] / ipopt["mean_ms"], 3)
        block["fast_never_slower"] = bool(block["fast_over_ipopt_mean"] <= FAST_OVER_IPOPT_MAX)
        if "fatrop" in block:
            block["fatrop_over_ipopt_median"] = round(
                block["fatrop"]["median_ms"] / ipopt["median_ms"], 3
            )
        else:
            block["fatrop_unsupported"] = S["fatrop_unsupported"]
        out[kind] = block
    return out


def _update_times(
    settings: snmpc.Experiment,
    controller: str,
    *,
    jobs: int,
    updates: int,
    skip: int,
    run: int = 0,
) -> dict[str, Any]:
    """Closed loop of one plant: median whole update and its parts, after ``skip``."""
    P = settings.problem
    ctrl = settings.controller(controller, n_jobs=jobs)
    plant = snmpc.Plant(P, settings.plant_parameters(run, SEED))
    ctrl.reset(controller_seed(SEED, run))
    x = settings.initial_state(run, SEED)
    m = settings.apply_steps
    rows: list[dict[str, float]] = []
    fallbacks = batch_fallbacks = skipped = batch_skipped = 0.0
    t_build = time.perf_counter()
    try:
        for j in range(updates):
            plan = ctrl.plan(x, float(j * m * P.tau))
            if j >= skip:
                rows.append(plan.timings)
                r = plan.report
                fallbacks += r.fallback or 0.0
                batch_fallbacks += r.batch_fallbacks or 0.0
                skipped += r.sqp_skipped or 0.0
                batch_skipped += r.batch_sqp_skipped or 0.0
            x = plant.run(x, np.clip(plan.u[:m], P.u_lb, P.u_ub))[-1]
    finally:
        close_controller(ctrl)
    n = len(rows)
    out = {
        part: round(1e3 * float(np.median([r[part] for r in rows])), 3)
        for part in ("update", "batch", "clustering", "solve")
    }
    out["update_p90"] = round(1e3 * float(np.percentile([r["update"] for r in rows], 90)), 3)
    out["n_updates"] = n
    out["wall_s"] = round(time.perf_counter() - t_build, 1)
    if settings.solver == "fast":
        out["stochastic_fallback_rate"] = round(fallbacks / max(n, 1), 4)
        out["batch_fallback_rate"] = round(batch_fallbacks / max(n * settings.n_samples, 1), 4)
        out["stochastic_skipped_rate"] = round(skipped / max(n, 1), 4)
        out["batch_skipped_rate"] = round(batch_skipped / max(n * settings.n_samples, 1), 4)
    return out


def bench_updates(settings: snmpc.Experiment, quick: bool, detail: bool) -> dict[str, Any]:
    """Whole updates of the controllers in closed loop, in milliseconds."""
    updates, skip = (6, 2) if quick else (20, 2)
    fast = settings.replace(solver="fast")
    ipopt = settings.replace(solver="ipopt")
    out: dict[str, Any] = {"updates_per_run": updates - skip, "skipped_first": skip}
    out["clustered"] = {
        "fast_2_workers": _update_times(fast, "clustered", jobs=2, updates=updates, skip=skip),
        "ipopt_2_workers": _update_times(ipopt, "clustered", jobs=2, updates=updates, skip=skip),
    }
    c = out["clustered"]
    c["speedup_fast_vs_ipopt_2_workers"] = round(
        c["ipopt_2_workers"]["update"] / c["fast_2_workers"]["update"], 2
    )
    if not detail:
        return out
    c["fast_1_worker"] = _update_times(fast, "clustered", jobs=1, updates=updates, skip=skip)
    out["vs_n_samples"] = {
        str(n): _update_times(
            fast.replace(n_samples=n), "clustered", jobs=2, updates=updates, skip=skip
        )
        for n in (5, 25, 100)
    }
    out["vs_n_clusters"] = {
        str(k): _update_times(
            fast.replace(n_clusters=k), "clustered", jobs=2, updates=updates, skip=skip
        )
        for k in (1, 3, 10)
    }
    full_updates = max(skip + 2, updates // 2) if quick else updates
    out["full_vs_clustered"] = {
        "full_fast_2_workers": _update_times(fast, "full", jobs=2, updates=full_updates, skip=skip),
        "clustered_fast_2_workers": c["fast_2_workers"],
        "n_scenarios_full": settings.n_samples * settings.buffer_batches,
    }
    return out


def _row(name: str, d: dict[str, Any]) -> str:
    acc = d["accuracy_vs_tight"]
    fb = "-"
    if name == "fast":
        fb = f"{100 * d['fallback_rate']:.0f}/{100 * d['skipped_rate']:.0f} %"
    return (
        f"  {name:10s} {d['median_ms']:9.3f} {d['p90_ms']:9.3f} {d['mean_ms']:9.3f}"
        f" {d['speedup_vs_reference']:8.1f}x {fb:>10s} {acc['max_abs_rel_diff']:12.1e}"
        f" {acc['n_above_tol']:5d}{'  FLAG' if acc['flag'] else ''}"
    )


def print_table(label: str, res: dict[str, Any], quick: bool) -> None:
    """The figures of one model as a plain-text table."""
    print(f"\n=== {label}{' (quick)' if quick else ''} ===")
    sol = res["solves"]
    print(f"problems: {sol['cases']}")
    for kind in ("deterministic", "stochastic"):
        b = sol[kind]
        print(
            f"{kind} solve (ms)    median       p90      mean  speed-up  refused/skipped"
            "  max|rel diff|  >1e-6"
        )
        for name in ("reference", "ipopt", "fast", "fatrop"):
            if name in b:
                print(_row(name, b[name]))
        if "fatrop_unsupported" in b:
            print(f"  fatrop: not run ({b['fatrop_unsupported']})")
        fi = b["fast_vs_ipopt"]
        print(
            f"  fast: {b['fast_over_ipopt_median']:.2f}x ipopt's median,"
            f" {b['fast_over_ipopt_mean']:.2f}x its mean"
            f" ({'within' if b['fast_never_slower'] else 'ABOVE'} {FAST_OVER_IPOPT_MAX:.2f}x);"
            f" {100 * b['fast_share_within_tol']:.1f} % within 1e-6 of tight IPOPT"
            + (f" (which failed on {b['tight_failed']}, left out)" if b.get("tight_failed") else "")
            + ";"
            f" vs ipopt: {fi['n_fast_better']} better / {fi['n_fast_worse']} worse by > 1e-6;"
            f" refusals {b['fast']['refusals'] or 'none'}"
        )
    if "updates" not in res:
        return
    up = res["updates"]
    print(f"whole update (ms, median of {up['updates_per_run']} updates of one plant)")
    print(
        "  controller / setting           update     p90   batch  cluster  solve  refused/skipped"
    )

    def line(text: str, d: dict[str, Any]) -> None:
        fb = ""
        if "batch_fallback_rate" in d:
            fb = (
                f"batch {100 * d['batch_fallback_rate']:.0f}/{100 * d['batch_skipped_rate']:.0f}%,"
                f" stochastic {100 * d['stochastic_fallback_rate']:.0f}/"
                f"{100 * d['stochastic_skipped_rate']:.0f}%"
            )
        print(
            f"  {text:30s} {d['update']:7.2f} {d['update_p90']:7.2f} {d['batch']:7.2f}"
            f" {d['clustering']:8.2f} {d['solve']:6.2f}  {fb}"
        )

    c = up["clustered"]
    line("clustered fast, 2 workers", c["fast_2_workers"])
    line("clustered ipopt, 2 workers", c["ipopt_2_workers"])
    if "fast_1_worker" in c:
        line("clustered fast, 1 worker", c["fast_1_worker"])
    for n, d in up.get("vs_n_samples", {}).items():
        line(f"N_n = {n} (fast, 2 workers)", d)
    for k, d in up.get("vs_n_clusters", {}).items():
        line(f"n_cl = {k} (fast, 2 workers)", d)
    if "full_vs_clustered" in up:
        f = up["full_vs_clustered"]
        line(f"full, {f['n_scenarios_full']} scenarios (fast, 2 w.)", f["full_fast_2_workers"])


def _models(args: argparse.Namespace) -> list[tuple[str, snmpc.Experiment]]:
    """The experiments to benchmark: ``--model`` (with ``--set``), else the model set."""
    params = dict(parse_assignment(a) for a in args.set)
    if args.preset is not None:
        args.model, params = args.model or ["cancer"], {**params, "preset": args.preset}
    if args.model:
        specs = [(spec if not params else f"{spec} {params}", spec, params) for spec in args.model]
    else:
        specs = MODEL_SET
    return [(label, load_experiment(spec, dict(p))) for label, spec, p in specs]


def main(argv: list[str] | None = None) -> int:
    """Run the benchmarks, print the tables and write the JSON file."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer problems and updates")
    ap.add_argument("--out", type=Path, default=None, help="JSON output file")
    ap.add_argument(
        "--model",
        action="append",
        default=[],
        help="an experiment (registered name, file.py:NAME or module:NAME); repeat for "
        "several; default: the whole model set",
    )
    ap.add_argument(
        "--set", action="append", default=[], help="NAME=VALUE parameter of the --model given"
    )
    ap.add_argument(
        "--preset", default=None, help="shorthand for --model cancer --set preset=PRESET"
    )
    ap.add_argument("--solves-only", action="store_true", help="skip the closed-loop updates")
    ap.add_argument(
        "--detail", action="store_true", help="updates with 1 worker, against N_n, n_cl, full"
    )
    args = ap.parse_args(argv)
    models = _models(args)
    t0 = time.perf_counter()
    res: dict[str, Any] = {
        "quick": bool(args.quick),
        "load_start": load_average(),
        "machine": {
            "python": platform.python_version(),
            "casadi": ca.__version__,
            "snmpc": snmpc.__version__,
            "cpus": __import__("os").cpu_count(),
        },
        "models": {},
    }
    for label, settings in models:
        t_model = time.perf_counter()
        one: dict[str, Any] = {"settings": settings.to_dict()}
        one["solves"] = bench_solves(settings, args.quick)
        if not args.solves_only:
            one["updates"] = bench_updates(settings, args.quick, args.detail)
        one["wall_s"] = round(time.perf_counter() - t_model, 1)
        res["models"][label] = one
        print_table(label, one, args.quick)
    res["load_end"] = load_average()
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    print(f"\nload average (1, 5, 15 min) at start {res['load_start']}, end {res['load_end']}")
    print(f"total {res['wall_s']} s")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
