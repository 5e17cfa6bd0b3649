"""The tanks study with a noisy sensor on the lower tank only, and the EKF in the loop.

The shipped tanks problem measures its exact state. Here the same problem measures only
the lower level ``h2`` (``Problem(outputs=["h2"])``), with a sensor noise of 1 cm; the
upper level ``h1``, whose overflow bound is the constraint, is the extended Kalman
filter's estimate (the default estimator of :func:`snmpc.simulate`). The nominal, the
back-off and the clustered controllers run on the same true plants (the study's
``plant_parameters``) from the study's seeds, the clustered one with ``N_n = 10``
samples per update; each run's figures go to ``runs.csv``,
their summary per controller to ``summary.json``.

    nice -n 10 python docs/reproduction/tanks_noise/noisy_tanks.py --runs 10 \
        --out docs/reproduction/tanks_noise
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

import snmpc
from snmpc.examples import tanks
from snmpc.experiment import controller_seed

SENSOR_STD = 0.01  # m: a level sensor's noise
CONTROLLERS = ("nominal", "backoff", "clustered")


def measuring(problem: snmpc.Problem, outputs: list[str]) -> snmpc.Problem:
    """The same problem (functions, bounds, scales) measuring only ``outputs``."""
    return snmpc.Problem(
        states=problem.states, inputs=problem.inputs,
        parameters=dict(zip(problem.parameters, problem.w_nominal.tolist(), strict=True)),
        dynamics=lambda x, u, w: problem.f(x, u, w),
        stage_cost=lambda x, u, w, u_prev: problem.stage(x, u, w, u_prev),
        terminal_cost=lambda x, w: problem.terminal(x, w),
        path_constraints=lambda x, u, w: problem.constraints(x, u, w),
        constraint_names=problem.constraint_names, tau=problem.tau, horizon=problem.horizon,
        u_lb=problem.u_lb, u_ub=problem.u_ub, x_scale=problem.x_scale.tolist(),
        u_scale=problem.u_scale.tolist(), substeps=problem.substeps, name=problem.name,
        outputs=outputs,
    )  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    base = tanks.experiment()
    study = base.replace(problem=measuring(base.problem, ["h2"]), n_samples=10)
    rows = []
    for name in CONTROLLERS:
        ctrl = study.controller(name)
        try:
            for i in range(args.runs):
                plant = snmpc.Plant(
                    study.problem, study.plant_parameters(i, args.seed),
                    measurement_std=[SENSOR_STD],
                )  # fmt: skip
                start = time.perf_counter()
                run = snmpc.simulate(
                    ctrl, plant, study.initial_state(i, args.seed), n_steps=study.n_steps,
                    apply_steps=1, seed=controller_seed(args.seed, i),
                )  # fmt: skip
                s = snmpc.run_summary(run)
                err = run["x_estimate"].values - run["x"].values
                noise = run["y"].values[:, 0] - run["x"].sel(state="h2").values
                rows.append({
                    "controller": name, "run": i, "violated": s["violated"],
                    "violation_steps": s["violation_steps"],
                    "max_violation_mm": s["max_violation"],
                    "closed_loop_cost": s["closed_loop_cost"],
                    "tracking_rmse": tanks.tracking_rmse(run),
                    "h1_estimate_rmse": float(np.sqrt(np.mean(err[:, 0] ** 2))),
                    "h2_sensor_std": float(np.std(noise)),
                    "failed_solves": s["failed_solves"],
                    "controlled_state": run.attrs["controlled_state"],
                    "wall_s": time.perf_counter() - start,
                })  # fmt: skip
        finally:
            ctrl.close() if hasattr(ctrl, "close") else None
    table = pd.DataFrame(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out / "runs.csv", index=False, float_format="%.6g")
    summary = {
        "study": "tanks, h2 measured with noise, h1 estimated (EKF)",
        "sensor_std_m": SENSOR_STD,
        "runs": args.runs,
        "seed": args.seed,
        "controllers": {
            name: {
                "violation_rate": float(g["violated"].mean()),
                "violation_steps_mean": float(g["violation_steps"].mean()),
                "max_violation_mm_max": float(g["max_violation_mm"].max()),
                "closed_loop_cost_median": float(g["closed_loop_cost"].median()),
                "tracking_rmse_median": float(g["tracking_rmse"].median()),
                "h1_estimate_rmse_median": float(g["h1_estimate_rmse"].median()),
                "failed_solves": int(g["failed_solves"].sum()),
            }
            for name, g in table.groupby("controller", sort=False)
        },
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary["controllers"], indent=2))


if __name__ == "__main__":
    main()
