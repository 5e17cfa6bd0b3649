"""Rollouts of a certificate (and of a calibration), uncompiled against compiled.

Usage: python -m benchmarks.rollouts [--samples 1000] [--repeats 30] [--model NAME ...]
                                     [--out FILE.json]

For each model, side by side in one process: one :class:`snmpc.Certificate` rolling out
on CasADi's SX virtual machine (``compile=False``) and one on its compiled copy
(``snmpc._jit``, waited for here, from the cache when it is there), both on the same
plan, state and ``--samples`` draws of the belief. The calls alternate, so that a change
of the machine's load falls on both; printed are the medians of ``--repeats`` calls of
:meth:`snmpc.Certificate.peaks`, their ratio, the seconds the compiled copy took to get
(a compile, or a load from the cache) and whether the two gave the same bits.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

import snmpc
from snmpc import _jit
from snmpc.experiment import load_experiment

from .cases import load_average

#: The shipped models (spec and parameters), each from another field.
MODELS: dict[str, dict[str, Any]] = {
    "cancer": {"preset": "paper"},
    "tanks": {},
    "cstr": {},
    "cartpole": {},
    "bioreactor": {},
}
SEED = 0


def _plan(problem: snmpc.Problem, rng: np.random.Generator) -> np.ndarray:
    """A plan inside the input box (the rollouts cost the same wherever it is)."""
    lo, hi = np.asarray(problem.u_lb, float), np.asarray(problem.u_ub, float)
    return lo + (hi - lo) * rng.uniform(size=(problem.horizon, problem.nu))


def measure(name: str, params: dict[str, Any], samples: int, repeats: int) -> dict[str, Any]:
    """The median seconds of one rollout of ``samples`` draws, uncompiled and compiled."""
    e = load_experiment(name, params)
    p = e.problem
    rng = np.random.default_rng(SEED)
    x, u, W = np.asarray(e.x0, float), _plan(p, rng), e.sampler.sample(rng, samples)
    plain = snmpc.Certificate(p, e.sampler, n_samples=samples, compile=False)
    entries = _jit.contents()["functions"]
    t0 = time.perf_counter()  # with SNMPC_JIT=wait (the benchmarks' default) it compiles here
    fast = snmpc.Certificate(p, e.sampler, n_samples=samples)
    compiled = fast.wait_compiled(timeout=1800)
    obtain = time.perf_counter() - t0
    cached = _jit.contents()["functions"] == entries
    if not compiled:
        raise RuntimeError(f"{name}: the rollouts were not compiled (no gcc, or SNMPC_JIT=0)")
    times: dict[str, list[float]] = {"uncompiled": [], "compiled": []}
    out: dict[str, np.ndarray] = {}
    for _ in range(repeats):
        for label, cert in (("uncompiled", plain), ("compiled", fast)):
            t = time.perf_counter()
            out[label] = cert.peaks(x, u, W)
            times[label].append(time.perf_counter() - t)
    a, b = out["uncompiled"], out["compiled"]
    finite = np.isfinite(a) & np.isfinite(b)
    res = {
        "model": name,
        "params": params,
        "samples": samples,
        "repeats": repeats,
        "uncompiled_ms_median": 1e3 * float(np.median(times["uncompiled"])),
        "compiled_ms_median": 1e3 * float(np.median(times["compiled"])),
        "compiled_from_cache": bool(cached),
        "obtain_s": obtain,
        "same_bits": bool(np.array_equal(a, b, equal_nan=True)),
        "max_abs_diff": float(np.max(np.abs(a[finite] - b[finite]), initial=0.0)),
    }
    res["ratio"] = res["uncompiled_ms_median"] / res["compiled_ms_median"]
    return res


def _line(r: dict[str, Any]) -> str:
    got = "loaded" if r["compiled_from_cache"] else "compiled"
    return (
        f"{r['model']:<11} {r['uncompiled_ms_median']:>11.2f} "
        f"{r['compiled_ms_median']:>10.2f} {r['ratio']:>6.1f}x   {got} in "
        f"{r['obtain_s']:5.1f} s   same bits: {r['same_bits']} "
        f"(max abs diff {r['max_abs_diff']:.1e})"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.rollouts", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--samples", type=int, default=1000, help="draws per rollout call")
    ap.add_argument("--repeats", type=int, default=30, help="calls per model and variant")
    ap.add_argument("--model", action="append", choices=sorted(MODELS))
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    if args.samples < 1 or args.repeats < 1:
        ap.error(f"--samples and --repeats must be >= 1, got {args.samples}, {args.repeats}")
    load = load_average()
    results: dict[str, Any] = {
        "machine": platform.platform(),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "cache": str(_jit.cache_dir()),
        "load_average_start": load,
        "models": [],
    }
    print(f"load average {load}; {args.samples} draws a call, median of {args.repeats} calls")
    print(f"{'model':<11} {'VM [ms]':>11} {'jit [ms]':>10} {'ratio':>7}")
    for name in args.model or list(MODELS):
        r = measure(name, MODELS[name], args.samples, args.repeats)
        results["models"].append(r)
        print(_line(r), flush=True)
    results["load_average_end"] = load_average()
    print(f"load average {results['load_average_end']}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
