"""Latency and throughput of the scenario controllers in sync and async mode.

Usage: python -m benchmarks.realtime [--quick] [--out FILE.json] [--model SPEC ...]

Modes: ``sync``, ``async`` and ``async+refresh`` (``async_refresh=True``: each batch
solved again at the measured state, in the background).

For each model, side by side in one process:

* **latency**, the time from a measurement to its inputs, against a plant that runs on
  its own clock (:func:`snmpc.realtime.run_realtime`, ``period_s`` wall seconds per
  sampling period, so that the background batch has the plant's time to run): median
  and 99th percentile over the steady updates (the first update of a run has no
  prefetched batch and is the synchronous one: it is given apart), and the input delay
  the plant saw;
* **throughput**, updates per second when nothing waits for a plant (:func:`snmpc.simulate`,
  whose plant is integrated between the updates): what the controller can sustain.

Every run uses the clustered controller with ``n_jobs=2`` (sync: the calling process
and one worker; async: two background workers) and the model's ``solver="fast"``.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

import snmpc
from snmpc.experiment import load_experiment
from snmpc.realtime import run_realtime

#: model spec, its parameters, the wall seconds per sampling period of its plant
MODELS = {
    "cancer": ({"preset": "paper"}, 0.01),
    "tanks": ({}, 0.05),
}


def _steady(values: np.ndarray) -> np.ndarray:
    return values[1:] if values.size > 1 else values


def measure(spec: str, params: dict, period_s: float, runs: int, duration: float | None) -> dict:
    e = load_experiment(spec, params).replace(solver="fast", certify_samples=0)
    if duration is not None:
        e = e.replace(duration=duration)
    out: dict = {"model": spec, "params": params, "period_s": period_s, "runs": runs,
                 "apply_steps": e.apply_steps, "n_steps": e.n_steps}  # fmt: skip
    for mode in ("sync", "async", "async+refresh"):
        ex = e.replace(mode=mode.split("+")[0], async_refresh=mode.endswith("refresh"))
        lat, first, delay, cost, upd_wall, n_upd = [], [], [], [], 0.0, 0
        for i in range(runs):
            plant = snmpc.Plant(e.problem, e.plant_parameters(i))
            ctrl = ex.controller("clustered", n_jobs=2)
            rt = run_realtime(ctrl, plant, e.initial_state(i), period_s=period_s,
                              n_steps=e.n_steps, seed=ex_seed(i))  # fmt: skip
            t = rt["latency_time"].values * 1e3
            lat.extend(_steady(t))
            first.append(t[0])
            delay.extend(_steady(rt["input_delay"].values))
            ctrl = ex.controller("clustered", n_jobs=2)
            try:
                t0 = time.perf_counter()
                run = snmpc.simulate(ctrl, plant, e.initial_state(i), n_steps=e.n_steps,
                                     apply_steps=e.apply_steps, seed=ex_seed(i))  # fmt: skip
                upd_wall += time.perf_counter() - t0 - run.attrs["startup_time"]
            finally:
                ctrl.close()
            n_upd += run.sizes["update"]
            cost.append(snmpc.run_summary(run)["closed_loop_cost"])
        lat_a = np.array(lat)
        out[mode] = {
            "latency_ms_median": float(np.median(lat_a)),
            "latency_ms_p99": float(np.quantile(lat_a, 0.99)),
            "first_update_ms_median": float(np.median(first)),
            "input_delay_periods_median": float(np.median(delay)),
            "input_delay_periods_max": float(np.max(delay)),
            "throughput_updates_per_s": n_upd / upd_wall,
            "steady_updates": int(lat_a.size),
            "closed_loop_cost_median_simulate": float(np.median(cost)),
        }
        print(f"{spec} {mode}: latency {out[mode]['latency_ms_median']:.2f} ms median, "
              f"{out[mode]['latency_ms_p99']:.2f} ms p99 (first update "
              f"{out[mode]['first_update_ms_median']:.1f} ms); input delay "
              f"{out[mode]['input_delay_periods_median']:.2f} periods median; throughput "
              f"{out[mode]['throughput_updates_per_s']:.0f} updates/s", flush=True)  # fmt: skip
    return out


def ex_seed(i: int) -> np.random.SeedSequence:
    return np.random.SeedSequence(7, spawn_key=(i,))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 runs per model, short runs")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--model", action="append", choices=sorted(MODELS))
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    runs = 2 if args.quick else args.runs
    results = {"machine": platform.platform(), "python": platform.python_version(),
               "cpus": __import__("os").cpu_count(), "models": []}  # fmt: skip
    for name in args.model or list(MODELS):
        params, period = MODELS[name]
        duration = {"cancer": 20.0, "tanks": 40.0}[name] if args.quick else None
        results["models"].append(measure(name, params, period, runs, duration))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
