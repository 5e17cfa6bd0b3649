"""The risk-matched table of one or more campaign folders of the same model and seed.

    python scripts/risk_matched.py FOLDER [FOLDER ...] [--csv OUT.csv]

Each (folder, controller) is a row, labelled ``controller`` and, for the scenario
controllers, the folder's margin rule. Per row, from the stored run files:

* ``worst_period_share``: the largest, over the sampling periods, share of runs whose
  plant violates a constraint in that period, with its exact 95 % interval;
* ``violating_runs``: the share of runs that violate at some period;
* ``certified``: the share of updates whose plan the run's independent certificate
  certified at ``eps_g`` (its own draws, not the calibration's);
* ``unforeseen``: of the runs that violate, the share whose last certificate before the
  first violation had certified the plan (risk the certificate could not see: beyond
  the horizon, or outside the belief);
* ``gap_median``: the median over paired runs of the closed-loop cost minus the
  oracle's on the same plant (the folder holding an ``oracle`` row), with its bootstrap
  95 % interval;
* ``update_ms``: the median update time.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np
import xarray as xr

from snmpc.experiment._stats import median_interval, rate_interval

SCENARIO = {"clustered", "unsupervised", "random", "full"}


def _runs(folder: Path, controller: str) -> dict[int, xr.Dataset]:
    out = {}
    for path in sorted((folder / "runs" / controller).glob("run_*.nc")):
        with xr.open_dataset(path) as ds:
            out[int(path.stem.split("_")[1])] = ds.load()
    return out


def _cost(run: xr.Dataset) -> float:
    return float(run["stage_cost"].sum() + run["terminal_cost"].sum())


def _row(label: str, runs: dict[int, xr.Dataset], oracle: dict[int, float]) -> dict:
    tol = float(next(iter(runs.values())).attrs.get("violation_tol", 1e-4))
    viol = [np.any(r["c"].values > tol, axis=1) for r in runs.values()]
    n_steps = min(v.size for v in viol)
    per_period = np.array([v[:n_steps] for v in viol])
    counts = per_period.sum(axis=0)
    k = int(counts.max()) if counts.size else 0
    n = len(runs)
    certified, checks, unforeseen, violated = 0, 0, 0, 0
    for r in runs.values():
        if "cert_eps_upper" not in r:
            continue
        eps = float(r.attrs["cert_eps"])
        ok = r["cert_eps_upper"].values <= eps
        certified += int(ok.sum())
        checks += ok.size
        v = np.any(r["c"].values > tol, axis=1)
        if v.any():
            violated += 1
            first = int(np.argmax(v))
            m = int(r.attrs.get("apply_steps", 1))
            last = min(first // m, ok.size - 1)
            unforeseen += int(ok[last])
    gaps = np.array([_cost(r) - oracle[i] for i, r in runs.items() if i in oracle])
    gap_ci = median_interval(gaps) if gaps.size else None
    update = np.concatenate([r["update_time"].values for r in runs.values()])
    return {
        "row": label,
        "runs": n,
        "worst_period_share": k / n if n else float("nan"),
        "worst_period_ci": rate_interval(k, n),
        "violating_runs": float(np.mean([v.any() for v in viol])),
        "certified": certified / checks if checks else float("nan"),
        "unforeseen": unforeseen / violated if violated else float("nan"),
        "gap_median": float(np.median(gaps)) if gaps.size else float("nan"),
        "gap_ci": gap_ci,
        "cost_median": float(np.median([_cost(r) for r in runs.values()])),
        "update_ms": 1e3 * float(np.median(update)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--csv", type=Path)
    args = parser.parse_args()
    stored = []
    for folder in args.folders:
        meta = json.loads((folder / "campaign.json").read_text())
        margin = meta["experiment"].get("margin", "paper")
        for c in meta["controllers"]:
            label = f"{c} ({margin})" if c in SCENARIO else c
            stored.append((label, c, _runs(folder, c)))
    oracle_runs = next((runs for _, c, runs in stored if c == "oracle"), {})
    oracle = {i: _cost(r) for i, r in oracle_runs.items()}
    rows = [_row(label, runs, oracle) for label, _, runs in stored if runs]

    def ci(v: list[float] | None, f: str = ".2f") -> str:
        return "" if v is None else f"[{v[0]:{f}}, {v[1]:{f}}]"

    print(
        "| row | runs | worst period violating | 95 % interval | runs violating | certified "
        "| unforeseen | cost median | gap to oracle (median) | 95 % interval | update ms |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['row']} | {r['runs']} | {r['worst_period_share']:.2f} | "
            f"{ci(r['worst_period_ci'])} | {r['violating_runs']:.2f} | {r['certified']:.2f} | "
            f"{r['unforeseen']:.2f} | {r['cost_median']:.3g} | {r['gap_median']:.3g} | "
            f"{ci(r['gap_ci'], '.3g')} | {r['update_ms']:.1f} |"
        )
    if args.csv:
        with args.csv.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        print(f"wrote {args.csv}", file=sys.stderr)


if __name__ == "__main__":
    main()
