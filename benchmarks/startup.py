"""Start-up time of every controller of every model: how long until the first update.

Run from the repository root::

    python -m benchmarks.startup [--quick] [--model SPEC ...] [--set NAME=VALUE]
                                 [--controller NAME ...] [--updates K] [--jobs J]
                                 [--jit 1|0|wait] [--baseline-src DIR] [--out FILE.json]

For every model of :data:`benchmarks.__main__.MODEL_SET` (or the ``--model`` given) and
every controller the experiment offers (``Experiment.controller_names``; ``--quick``:
``nominal``, ``clustered`` and ``full``), it measures, in a process of its own:

* ``construct_s`` -- ``experiment.controller(name)``: every solver it builds;
* ``start_s`` -- the controller's ``start()`` (its batch workers), where it has one;
* ``first_update_s`` -- the first ``plan`` of a closed loop (run 0 of study seed 0);
* ``to_first_update_s`` -- the three together: how long a user waits for the first input;
* ``update_median_s``, ``update_max_s`` -- the median and the largest of the later
  updates of the same loop (``update_times_s``: every update). A build put off until it
  is needed shows in the update that needs it: the scenario SQP's exact-Hessian twin
  (``hessian="auto"``) is built at the last trial of its calibration, the third update
  where the SQP is tried at every update.

Each pair runs twice, both times in a fresh process (so that no CasADi object built by
an earlier measurement is reused): **cold**, with an empty compile cache
(``SNMPC_CACHE_DIR`` a new folder), then **warm**, with the folder the cold run filled
(its background compiles waited for). Compiles run as a user's would, in the background
(``SNMPC_JIT=1``, snmpc's default, not the other benchmarks' ``wait``), unless ``--jit``
says otherwise. Each measurement also hashes the plans of its loop (``plans_sha256``):
the same bits cold and warm, and, with ``--baseline-src``, in both versions, when the
two solve alike. Importing snmpc and loading the experiment are timed apart
(``import_s``, ``experiment_s``): they are paid once per process whatever the controller.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

#: Controllers of ``--quick``: the nominal MPC, the paper's SNMPC and the largest
#: scenario problem.
QUICK_CONTROLLERS = ("nominal", "clustered", "full")
#: Longest wait for the background compiles of a cold run before its warm run.
COMPILE_WAIT_S = 600.0
#: Longest a single measurement may take.
CHILD_TIMEOUT_S = 1800.0
#: ``SNMPC_JIT`` of the measurements (``--jit``).
JIT = "1"


def measure(spec: str, params: dict[str, Any], controller: str, updates: int, jobs: int) -> dict:
    """Time one controller's start-up and updates in this process (the child's work)."""
    t0 = time.perf_counter()
    import numpy as np

    import snmpc
    from snmpc._controller import Clairvoyant, close_controller, start_controller
    from snmpc.experiment import controller_seed, load_experiment

    t_import = time.perf_counter() - t0
    t0 = time.perf_counter()
    e = load_experiment(spec, dict(params))
    t_exp = time.perf_counter() - t0
    P = e.problem
    run, seed = 0, 0
    t0 = time.perf_counter()
    ctrl = e.controller(controller, n_jobs=jobs)
    t_construct = time.perf_counter() - t0
    try:
        t_start = start_controller(ctrl)
        plant_w = e.plant_parameters(run, seed)
        plant = snmpc.Plant(P, plant_w)
        if isinstance(ctrl, Clairvoyant):
            ctrl.reveal(plant_w)
        ctrl.reset(controller_seed(seed, run))
        x = e.initial_state(run, seed)
        m = e.apply_steps
        times: list[float] = []
        digest = hashlib.sha256()
        for j in range(updates):
            t0 = time.perf_counter()
            plan = ctrl.plan(x, float(j * m * P.tau))
            times.append(time.perf_counter() - t0)
            digest.update(np.ascontiguousarray(plan.u, dtype=float).tobytes())
            x = plant.run(x, np.clip(plan.u[:m], P.u_lb, P.u_ub))[-1]
    finally:
        close_controller(ctrl)
    return {
        "import_s": round(t_import, 3),
        "experiment_s": round(t_exp, 3),
        "construct_s": round(t_construct, 3),
        "start_s": round(t_start, 3),
        "first_update_s": round(times[0], 3),
        "to_first_update_s": round(t_construct + t_start + times[0], 3),
        "update_median_s": round(float(np.median(times[1:])), 4) if len(times) > 1 else None,
        "update_max_s": round(max(times[1:]), 3) if len(times) > 1 else None,
        "update_times_s": [round(t, 4) for t in times],
        "updates": len(times),
        # the plans' bits: equal across versions and cache states when they solve alike
        "plans_sha256": digest.hexdigest()[:16],
    }


def _compiling(folder: Path) -> bool:
    return any(folder.glob("*.lock"))


def _child(
    spec: str,
    params: dict,
    controller: str,
    updates: int,
    jobs: int,
    cache: Path,
    source: Path | None = None,
) -> dict[str, Any]:
    """:func:`measure` in a new process with ``cache`` as its compile cache, importing
    snmpc from ``source`` (a ``src`` folder) where given."""
    env = {**os.environ, "SNMPC_CACHE_DIR": str(cache), "SNMPC_JIT": JIT}
    if source is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(source), *filter(None, [env.get("PYTHONPATH")])])
    job = json.dumps([spec, params, controller, updates, jobs])
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.startup", "--child", job],
        env=env,
        capture_output=True,
        text=True,
        timeout=CHILD_TIMEOUT_S,
    )
    wall = time.perf_counter() - t0
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        return {"error": f"exit {proc.returncode}: {tail[:300]}", "process_s": round(wall, 2)}
    out = json.loads(lines[-1])
    out["process_s"] = round(wall, 2)
    return out


def run_pair(
    spec: str,
    params: dict,
    controller: str,
    updates: int,
    jobs: int,
    source: Path | None = None,
) -> dict[str, Any]:
    """Cold (empty cache) then warm (the cache the cold run filled) for one controller."""
    folder = Path(tempfile.mkdtemp(prefix="snmpc-startup-"))
    try:
        cold = _child(spec, params, controller, updates, jobs, folder, source)
        t0 = time.perf_counter()
        while _compiling(folder) and time.perf_counter() - t0 < COMPILE_WAIT_S:
            time.sleep(0.5)
        cold["compile_wait_s"] = round(time.perf_counter() - t0, 1)
        cold["cache_entries"] = len(list(folder.glob("*.casadi")))
        warm = _child(spec, params, controller, updates, jobs, folder, source)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return {"cold": cold, "warm": warm}


def _fmt(v: Any, width: int = 7) -> str:
    if v is None:
        return " " * (width - 1) + "-"
    return f"{v:{width}.2f}"


def print_table(res: dict[str, Any]) -> None:
    """The figures as one plain-text table, seconds (median update in ms)."""
    print(
        "\nmodel            controller                 cache  construct  start  first  "
        "to-first  update(ms)  max(ms)  plans"
    )
    for label, ctrls in res["models"].items():
        for name, pairs in ctrls.items():
            for version, pair in pairs.items():
                for kind in ("cold", "warm"):
                    _line(
                        label,
                        name if version == "this" else f"{name} ({version})",
                        kind,
                        pair[kind],
                    )


def _line(label: str, name: str, kind: str, d: dict[str, Any]) -> None:
    if "error" in d:
        print(f"{label:16s} {name:26s} {kind:5s}  {d['error']}")
        return
    med = d["update_median_s"]
    print(
        f"{label:16s} {name:26s} {kind:5s}  {_fmt(d['construct_s'], 9)}"
        f" {_fmt(d['start_s'], 6)} {_fmt(d['first_update_s'], 6)}"
        f" {_fmt(d['to_first_update_s'], 9)}"
        f" {_fmt(None if med is None else 1e3 * med, 11)}"
        f" {_fmt(None if d.get('update_max_s') is None else 1e3 * d['update_max_s'], 8)}"
        f"  {d.get('plans_sha256', '-')[:8]}"
    )


def report(files: list[Path]) -> None:
    """The Markdown before/after table of stored runs made with ``--baseline-src``."""
    print(
        "| model | controller | to first update, before: cold / warm (s) "
        "| after: cold / warm (s) | after, warm: construction, first update (s) "
        "| updates 2, 3 (s, warm): before; after | plans |"
    )
    print("|---|---|---|---|---|---|---|")
    for f in files:
        for label, ctrls in json.loads(f.read_text())["models"].items():
            for name, pairs in ctrls.items():
                b, t = pairs["baseline"], pairs["this"]
                w = t["warm"]
                hashes = {d.get("plans_sha256") for pr in pairs.values() for d in pr.values()}
                later = "; ".join(
                    ", ".join(f"{x:.2f}" for x in d.get("update_times_s", [])[1:3])
                    for d in (b["warm"], w)
                )
                print(
                    f"| {label} | {name} | {b['cold']['to_first_update_s']:.2f} / "
                    f"{b['warm']['to_first_update_s']:.2f} | {t['cold']['to_first_update_s']:.2f}"
                    f" / {w['to_first_update_s']:.2f} | {w['construct_s']:.2f}, "
                    f"{w['first_update_s']:.2f} | {later} | "
                    f"{'the same bits' if len(hashes) == 1 and None not in hashes else 'differ'} |"
                )


def main(argv: list[str] | None = None) -> int:
    """Measure, print the table and write the JSON file."""
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.startup", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true", help=f"only {', '.join(QUICK_CONTROLLERS)}")
    ap.add_argument("--model", action="append", default=[], help="an experiment; repeatable")
    ap.add_argument("--set", action="append", default=[], help="NAME=VALUE of the --model given")
    ap.add_argument("--controller", action="append", default=[], help="a controller; repeatable")
    ap.add_argument("--updates", type=int, default=None, help="updates per loop (default 5, 3)")
    ap.add_argument("--jobs", type=int, default=1, help="batch workers (default 1)")
    ap.add_argument(
        "--jit",
        choices=("1", "0", "wait"),
        default="1",
        help="SNMPC_JIT of the measurements (default 1: compiled in the background)",
    )
    ap.add_argument(
        "--baseline-src",
        type=Path,
        default=None,
        help="a copy of another version's src folder: each measurement is also made with "
        "it, just before this version's (a before/after comparison in one run)",
    )
    ap.add_argument("--out", type=Path, default=None, help="JSON output file")
    ap.add_argument(
        "--report",
        type=Path,
        nargs="+",
        default=None,
        help="print the before/after table of stored JSON files (made with --baseline-src)",
    )
    args = ap.parse_args(argv)
    if args.report:
        report(args.report)
        return 0
    if args.child is not None:
        spec, params, controller, updates, jobs = json.loads(args.child)
        print(json.dumps(measure(spec, params, controller, updates, jobs)), flush=True)
        return 0
    global JIT
    JIT = args.jit
    from snmpc.experiment import load_experiment, parse_assignment

    from .__main__ import MODEL_SET

    params = dict(parse_assignment(a) for a in args.set)
    if args.model:
        specs = [(spec if not params else f"{spec} {params}", spec, params) for spec in args.model]
    else:
        specs = MODEL_SET
    updates = args.updates if args.updates is not None else (3 if args.quick else 5)
    if updates < 1:
        raise SystemExit(f"--updates must be at least 1, got {updates}")
    res: dict[str, Any] = {
        "quick": bool(args.quick),
        "updates": updates,
        "jobs": args.jobs,
        "jit": args.jit,
        "load_start": [round(v, 2) for v in os.getloadavg()],
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
        "models": {},
    }
    t_all = time.perf_counter()
    for label, spec, p in specs:
        names = load_experiment(spec, dict(p)).controller_names
        chosen = args.controller or (QUICK_CONTROLLERS if args.quick else names)
        for name in chosen:
            if name not in names:
                raise SystemExit(f"unknown controller {name!r} of {label}: {', '.join(names)}")
        res["models"][label] = {}
        for name in chosen:
            versions = {"baseline": args.baseline_src} if args.baseline_src else {}
            pairs = {}
            for version, source in {**versions, "this": None}.items():
                pair = run_pair(spec, p, name, updates, args.jobs, source)
                pairs[version] = pair
                c, w = pair["cold"], pair["warm"]
                print(
                    f"{label} {name} ({version}): to first update"
                    f" cold {c.get('to_first_update_s', c.get('error'))} s,"
                    f" warm {w.get('to_first_update_s', w.get('error'))} s",
                    flush=True,
                )
            res["models"][label][name] = pairs
            hashes = {
                f"{v} {k}": d.get("plans_sha256") for v, pr in pairs.items() for k, d in pr.items()
            }
            same = len(set(hashes.values())) == 1 and None not in hashes.values()
            print(f"  plans {'the same bits' if same else 'DIFFER'} in {', '.join(hashes)}")
            _write(args.out, res)  # after each controller: a long run stopped keeps its part
    res["load_end"] = [round(v, 2) for v in os.getloadavg()]
    res["wall_s"] = round(time.perf_counter() - t_all, 1)
    print_table(res)
    print(f"\nload average at start {res['load_start']}, end {res['load_end']}; {res['wall_s']} s")
    if args.out is not None:
        _write(args.out, res)
        print(f"wrote {args.out}")
    return 0


def _write(out: Path | None, res: dict[str, Any]) -> None:
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    sys.exit(main())
