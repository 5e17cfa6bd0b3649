"""What a calibrated update costs against an uncalibrated one, side by side, per model.

    python scripts/calibrated_update_cost.py [--runs 2] [--steps 20] [--models tanks,cstr]

For every model of the set, the same closed loops (runs 0 .. runs-1 of seed 0, the first
``--steps`` sampling periods, ``N_n = 10``, ``solver="fast"``, no certificate) under
the clustered controller with the paper's margin and with ``margin="calibrated"``, and
under the nominal MPC and ``backoff_calibrated``, the pairs interleaved run by run in one
process so that both see the same machine. Printed per model and pair: the median and
95th percentile of the update time of each, and the ratio of the medians.
"""

from __future__ import annotations

import argparse

import numpy as np

from snmpc.experiment import load_experiment

MODELS = {
    "cancer": {"preset": "long_horizon"},
    "tanks": {},
    "cstr": {},
    "cartpole": {},
    "bioreactor": {},
}
PAIRS = [("clustered", "paper", "clustered", "calibrated"),
         ("nominal", "paper", "backoff_calibrated", "paper")]  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--models", default=",".join(MODELS))
    args = parser.parse_args()
    print(
        "| model | plain | calibrated | plain ms (median, p95) | calibrated ms (median, p95) "
        "| ratio of medians |"
    )
    print("|---|---|---|---|---|---|")
    for model in args.models.split(","):
        params = MODELS[model]
        for c0, m0, c1, m1 in PAIRS:
            a, b = [], []
            for k in range(args.runs):  # interleaved: run k of one, then of the other
                a.append(_one(model, params, c0, m0, k, args.steps))
                b.append(_one(model, params, c1, m1, k, args.steps))
            ta, tb = 1e3 * np.concatenate(a), 1e3 * np.concatenate(b)
            print(
                f"| {model} | {c0} ({m0}) | {c1} ({m1}) | {np.median(ta):.1f}, "
                f"{np.percentile(ta, 95):.1f} | {np.median(tb):.1f}, {np.percentile(tb, 95):.1f} "
                f"| {np.median(tb) / np.median(ta):.2f} |",
                flush=True,
            )


def _one(model: str, params: dict, controller: str, margin: str, index: int, steps: int):
    exp = load_experiment(model, params).replace(
        n_samples=10, solver="fast", margin=margin, certify_samples=0
    )
    exp = exp.replace(duration=steps * exp.problem.tau)
    return exp.run(controller, index)["update_time"].values


if __name__ == "__main__":
    main()
