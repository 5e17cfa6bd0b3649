"""The clustered controller's update, with BatchedKMeans against scikit-learn's KMeans.

Usage::

    python scripts/update_times.py EXPERIMENT [--set NAME=VALUE ...] [--plants P]
        [--updates U] [--skip S] [--rounds R] [--jobs 1,2] [--out FILE.csv]
    python scripts/update_times.py --report FILE.csv   # the table of a stored file

For each number of batch processes, closed loops of the study's first ``P`` plants
(``U`` updates each, the first ``S`` left out) are run with the default clustering map
(BatchedKMeans) and with ``clusterer=KMeans(n_clusters, random_state, n_init)``, the two in
alternating order over ``R`` rounds, so that both see the same machine. The first three
updates are left out by default: the scenario SQP's Hessian choice makes its trials in
them and builds its exact-Hessian twin at the third. Prints, per
configuration, the median and 95th percentile of the whole update and of its parts
(batch, clustering, final solve) over all kept updates, and the ratio of the medians.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
from sklearn.cluster import KMeans

from snmpc import ClusteredMPC, Plant
from snmpc.experiment import controller_seed, load_experiment, parse_assignment

PARTS = ("update", "batch", "clustering", "solve")


def loop(e, clusterer, jobs: int, plant: int, updates: int, skip: int, seed: int = 0):
    p, s = e.problem, e.settings
    rows = []
    with ClusteredMPC(p, sampler=e.sampler, settings=s, n_jobs=jobs, clusterer=clusterer) as ctrl:
        ctrl.reset(controller_seed(seed, plant))
        true = Plant(p, e.plant_parameters(plant, seed))
        x = e.initial_state(plant, seed)
        m = e.apply_steps
        for j in range(updates):
            plan = ctrl.plan(x, float(j * m * p.tau))
            if j >= skip:
                rows.append({part: 1e3 * plan.timings[part] for part in PARTS})
            x = true.run(x, np.clip(plan.u[:m], p.u_lb, p.u_ub))[-1]
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("experiment", nargs="?")
    ap.add_argument("--report", type=Path, help="print the table of a stored file")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--plants", type=int, default=2)
    ap.add_argument("--updates", type=int, default=22)
    ap.add_argument("--skip", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--jobs", default="1,2")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    if args.report:
        report(pd.read_csv(args.report))
        return
    if args.experiment is None:
        ap.error("EXPERIMENT is needed to run the loops")
    e = load_experiment(args.experiment, dict(parse_assignment(s) for s in args.set))
    s = e.settings
    maps = {
        "BatchedKMeans": None,
        "KMeans": KMeans(n_clusters=s.n_clusters, random_state=s.random_state, n_init=s.n_init),
    }
    rows = []
    for r in range(args.rounds):
        for jobs in (int(j) for j in args.jobs.split(",")):
            names = list(maps) if r % 2 == 0 else list(maps)[::-1]
            for plant in range(args.plants):
                for name in names:
                    for row in loop(e, maps[name], jobs, plant, args.updates, args.skip):
                        rows.append({"map": name, "jobs": jobs, "round": r, "plant": plant, **row})
    table = pd.DataFrame(rows)
    if args.out:
        table.to_csv(args.out, index=False)
    report(table)


def report(table: pd.DataFrame) -> None:
    print(f"{table.groupby(['map', 'jobs']).size().iloc[0]} updates per configuration")
    print("| map | processes | " + " | ".join(f"{p} median / p95 (ms)" for p in PARTS) + " |")
    print("|---|---:|" + "---:|" * len(PARTS))
    med = {}
    for (name, jobs), g in table.groupby(["map", "jobs"]):
        cells = [f"{g[p].median():.2f} / {g[p].quantile(0.95):.2f}" for p in PARTS]
        med[name, jobs] = g["update"].median()
        print(f"| {name} | {jobs} | " + " | ".join(cells) + " |")
    for jobs in sorted(table.jobs.unique()):
        ratio = med["BatchedKMeans", jobs] / med["KMeans", jobs]
        print(f"update median, BatchedKMeans / KMeans, {jobs} processes: {ratio:.2f}")


if __name__ == "__main__":
    main()
