"""The risk-matched table of campaign folders of one model and seed, through a per-run file.

    python scripts/risk_matched.py extract FOLDER[:CONTROLLER,...] [...] --out PER_RUN.csv
    python scripts/risk_matched.py table PER_RUN.csv [--csv T.csv] [--against ROW] [--oracle ROW]
    python scripts/risk_matched.py compare A.csv B.csv
    python scripts/risk_matched.py merge PER_RUN.csv NEW.csv --out MERGED.csv [--old-suffix S]

``extract`` reads the stored run files of the folders and writes one line per (row, run)
with everything the table needs, so that a study of thousands of runs can be kept as one
small file; ``table`` computes the table from that file alone; ``merge`` adds the rows of
another per-run file (a row run again keeps its old runs under its label plus the
suffix). A row is a (folder,
controller) -- all the folder's controllers, or those named after a colon -- labelled
``controller`` and, for the scenario controllers, the folder's margin rule, a single
cluster, and the steps a calibration counts when not the whole horizon. Per row:

* ``worst_period_share``: the largest, over the sampling periods, share of runs whose
  plant violates a constraint in that period, with its exact 95 % interval;
* ``violating_runs``: the share of runs that violate at some period;
* ``certified``: the share of updates whose plan the run's independent certificate
  certified at ``eps_g`` (its own draws, not the calibration's);
* ``self_certified``: for the calibrated rows, the share of updates whose calibration
  ended with a certified plan (the controller's own test, on the draws it chose from);
* ``unforeseen``: of the runs that violate, the share whose last certificate before the
  first violation had certified the plan (risk the certificate could not see: beyond
  the horizon, or outside the belief);
* ``gap_median``: the median over paired runs of the closed-loop cost minus the
  oracle's on the same plant (the row ``oracle``), with its bootstrap 95 % interval;
* ``update_ms``: the median over runs of each run's median update time.

``--against ROW`` adds, for every other row, the paired comparison with ROW on the runs
both hold: the violating runs only one of them has (McNemar's exact p) and the median of
the paired cost differences (row minus ROW) with its bootstrap interval.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np
import xarray as xr

from snmpc.experiment._stats import mcnemar, median_interval, rate_interval

SCENARIO = {"clustered", "unsupervised", "random", "full"}
FIELDS = [
    "row", "controller", "folder", "run", "cost", "n_periods", "violating_periods",
    "cert_checks", "cert_ok", "unforeseen", "cal_checks", "cal_certified",
    "cal_fallbacks", "update_ms",
]  # fmt: skip


def _cost(run: xr.Dataset) -> float:
    return float(run["stage_cost"].sum() + run["terminal_cost"].sum())


def _label(meta: dict, controller: str) -> str:
    exp = meta["experiment"]
    steps = exp.get("calibration_steps")
    calibrated = controller == "backoff_calibrated" or (
        controller in SCENARIO and exp.get("margin") == "calibrated"
    )
    if controller not in SCENARIO:
        return f"{controller} (steps = {steps})" if calibrated and steps is not None else controller
    label = f"{controller} ({exp.get('margin', 'paper')}"
    if controller != "full" and exp.get("n_clusters") == 1:
        label += ", n_cl = 1"
    if calibrated and steps is not None:
        label += f", steps = {steps}"
    return label + ")"


def _per_run(row: str, controller: str, folder: Path, index: int, r: xr.Dataset) -> dict:
    tol = float(r.attrs.get("violation_tol", 1e-4))
    v = np.any(r["c"].values > tol, axis=1)
    out = {
        "row": row, "controller": controller, "folder": folder.name, "run": index,
        "cost": _cost(r), "n_periods": int(v.size),
        "violating_periods": ";".join(str(int(k)) for k in np.flatnonzero(v)),
        "cert_checks": 0, "cert_ok": 0, "unforeseen": "", "cal_checks": 0,
        "cal_certified": 0, "cal_fallbacks": 0,
        "update_ms": 1e3 * float(np.median(r["update_time"].values)),
    }  # fmt: skip
    if "cert_eps_upper" in r:
        ok = r["cert_eps_upper"].values <= float(r.attrs["cert_eps"])
        out["cert_checks"], out["cert_ok"] = int(ok.size), int(ok.sum())
        if v.any():
            last = min(int(np.argmax(v)) // int(r.attrs.get("apply_steps", 1)), ok.size - 1)
            out["unforeseen"] = int(ok[last])
    if "info_calibration_certified" in r:
        cal = r["info_calibration_certified"].values.astype(float)
        out["cal_checks"], out["cal_certified"] = int(cal.size), int(np.nansum(cal))
        out["cal_fallbacks"] = int(np.nansum(r["info_calibration_fallback"].values))
    return out


def extract(specs: list[str], out: Path) -> None:
    lines = []
    for spec in specs:
        name, _, only = spec.partition(":")
        folder = Path(name)
        meta = json.loads((folder / "campaign.json").read_text())
        for c in meta["controllers"]:
            if only and c not in only.split(","):
                continue
            row = _label(meta, c)
            for path in sorted((folder / "runs" / c).glob("run_*.nc")):
                with xr.open_dataset(path) as ds:
                    r = ds.load()
                lines.append(_per_run(row, c, folder, int(path.stem.split("_")[1]), r))
    with out.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(lines)
    print(f"wrote {out}: {len(lines)} runs", file=sys.stderr)


def _read(path: Path) -> dict[str, dict[int, dict]]:
    rows: dict[str, dict[int, dict]] = {}
    with path.open(newline="") as fh:
        for line in csv.DictReader(fh):
            periods = line["violating_periods"]
            line["violating"] = [int(k) for k in periods.split(";")] if periods else []
            rows.setdefault(line["row"], {})[int(line["run"])] = line
    return rows


def _row(label: str, runs: dict[int, dict], oracle: dict[int, float]) -> dict:
    n = len(runs)
    n_steps = min(int(r["n_periods"]) for r in runs.values())
    counts = np.zeros(n_steps, dtype=int)
    for r in runs.values():
        for k in r["violating"]:
            if k < n_steps:
                counts[k] += 1
    k = int(counts.max()) if counts.size else 0
    violating = [r for r in runs.values() if r["violating"]]
    seen = [int(r["unforeseen"]) for r in violating if r["unforeseen"] != ""]
    checks = sum(int(r["cert_checks"]) for r in runs.values())
    cal_checks = sum(int(r["cal_checks"]) for r in runs.values())
    costs = {i: float(r["cost"]) for i, r in runs.items()}
    gaps = np.array([c - oracle[i] for i, c in costs.items() if i in oracle])
    return {
        "row": label,
        "runs": n,
        "worst_period_share": k / n,
        "worst_period_ci": rate_interval(k, n),
        "violating_runs": len(violating) / n,
        "certified": sum(int(r["cert_ok"]) for r in runs.values()) / checks
        if checks else float("nan"),
        "self_certified": sum(int(r["cal_certified"]) for r in runs.values()) / cal_checks
        if cal_checks else float("nan"),
        "unforeseen": float(np.mean(seen)) if seen else float("nan"),
        "gap_median": float(np.median(gaps)) if gaps.size else float("nan"),
        "gap_ci": median_interval(gaps) if gaps.size else None,
        "cost_median": float(np.median(list(costs.values()))),
        "update_ms": float(np.median([float(r["update_ms"]) for r in runs.values()])),
    }  # fmt: skip


def _paired(runs: dict[int, dict], ref: dict[int, dict]) -> dict:
    both = sorted(set(runs) & set(ref))
    a = np.array([bool(runs[i]["violating"]) for i in both])
    b = np.array([bool(ref[i]["violating"]) for i in both])
    test = mcnemar(a, b)
    d = np.array([float(runs[i]["cost"]) - float(ref[i]["cost"]) for i in both])
    return {
        "paired_runs": len(both),
        "only_row_violates": test["a_only"],
        "only_ref_violates": test["b_only"],
        "mcnemar_p": test["p"],
        "cost_difference_median": float(np.median(d)) if d.size else float("nan"),
        "cost_difference_ci": median_interval(d) if d.size else None,
    }


def _ci(v: list[float] | None, f: str = ".2f") -> str:
    return "" if v is None else f"[{v[0]:{f}}, {v[1]:{f}}]"


def table(path: Path, out: Path | None, against: str | None, reference: str = "oracle") -> None:
    stored = _read(path)
    if reference != "oracle" and reference not in stored:
        raise SystemExit(f"--oracle {reference!r}: no such row (rows: {', '.join(stored)})")
    oracle = {i: float(r["cost"]) for i, r in stored.get(reference, {}).items()}
    rows = [_row(label, runs, oracle) for label, runs in stored.items()]
    print(
        "| row | runs | worst period violating | 95 % interval | runs violating | certified "
        "| self-certified | unforeseen | cost median | gap to oracle (median) | 95 % interval "
        "| update ms |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['row']} | {r['runs']} | {r['worst_period_share']:.2f} | "
            f"{_ci(r['worst_period_ci'])} | {r['violating_runs']:.2f} | {r['certified']:.2f} | "
            f"{r['self_certified']:.2f} | {r['unforeseen']:.2f} | {r['cost_median']:.3g} | "
            f"{r['gap_median']:.3g} | {_ci(r['gap_ci'], '.3g')} | {r['update_ms']:.1f} |"
        )
    if against is not None:
        if against not in stored:
            raise SystemExit(f"--against {against!r}: no such row (rows: {', '.join(stored)})")
        print(f"\nPaired against {against} (cost difference: row minus {against}):\n")
        print(
            "| row | paired runs | only row violates | only ref violates | McNemar p "
            "| cost difference (median) | 95 % interval |"
        )
        print("|---|---|---|---|---|---|---|")
        for label, runs in stored.items():
            if label == against:
                continue
            p = _paired(runs, stored[against])
            p["row"] = label
            for r in rows:
                if r["row"] == label:
                    r.update({f"vs_{k}": v for k, v in p.items() if k != "row"})
            print(
                f"| {label} | {p['paired_runs']} | {p['only_row_violates']} | "
                f"{p['only_ref_violates']} | {p['mcnemar_p']:.3g} | "
                f"{p['cost_difference_median']:.3g} | {_ci(p['cost_difference_ci'], '.3g')} |"
            )
    if out:
        fields = list(dict.fromkeys(k for r in rows for k in r))
        with out.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=fields)
            writer.writeheader()
            writer.writerows(rows)
        print(f"wrote {out}", file=sys.stderr)


def compare(a_path: Path, b_path: Path) -> None:
    """Print how many (row, run) pairs two per-run files share, and how many are equal."""
    a, b = _read(a_path), _read(b_path)
    shared = equal = 0
    for row, runs in a.items():
        for i, r in runs.items():
            other = b.get(row, {}).get(i)
            if other is None:
                continue
            shared += 1
            same_cost = abs(float(r["cost"]) - float(other["cost"])) <= 1e-9 * max(
                1.0, abs(float(other["cost"]))
            )
            equal += int(same_cost and r["violating"] == other["violating"])
    print(f"{shared} (row, run) pairs in both; {equal} with the same cost and violating periods")


def merge(base: Path, new: Path, out: Path, old_suffix: str) -> None:
    """The runs of ``base`` with those of ``new`` added; a row of ``base`` that ``new``
    also has is kept under its label plus ``old_suffix`` (a study's row run again)."""
    with new.open(newline="") as fh:
        added = list(csv.DictReader(fh))
    labels = {line["row"] for line in added}
    with base.open(newline="") as fh:
        kept = list(csv.DictReader(fh))
    for line in kept:
        if line["row"] in labels:
            line["row"] += old_suffix
    with out.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows([*added, *kept])  # the new rows first: a new oracle leads the table
    print(f"wrote {out}: {len(kept)} runs kept, {len(added)} added", file=sys.stderr)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    ex = sub.add_parser("extract", help="the per-run file of campaign folders")
    ex.add_argument("folders", nargs="+")
    ex.add_argument("--out", type=Path, required=True)
    tb = sub.add_parser("table", help="the table of a per-run file")
    tb.add_argument("per_run", type=Path)
    tb.add_argument("--csv", type=Path)
    tb.add_argument("--against")
    tb.add_argument("--oracle", default="oracle", help="the row the gaps are measured to")
    mg = sub.add_parser("merge", help="a per-run file with the rows of another added")
    mg.add_argument("base", type=Path)
    mg.add_argument("new", type=Path)
    mg.add_argument("--out", type=Path, required=True)
    mg.add_argument("--old-suffix", default=" (before)")
    cp = sub.add_parser("compare", help="the runs two per-run files share, and their equality")
    cp.add_argument("a", type=Path)
    cp.add_argument("b", type=Path)
    args = parser.parse_args()
    if args.command == "extract":
        extract(args.folders, args.out)
    elif args.command == "merge":
        merge(args.base, args.new, args.out, args.old_suffix)
    elif args.command == "compare":
        compare(args.a, args.b)
    else:
        table(args.per_run, args.csv, args.against, args.oracle)


if __name__ == "__main__":
    main()
