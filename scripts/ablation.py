"""Is it the clustering? The ablation study of any registered experiment.

Usage::

    python scripts/ablation.py cancer --set preset=paper --runs 100 --seeds 0 1 2 \
        --jobs 2 --out runs/ablation-cancer

For every study seed it runs one campaign with every built-in controller (the same plants
for all, so that they are compared run by run) and one campaign of the clustered SNMPC
per variant: the margin rules ``cantelli`` and ``gaussian``, the buffer without the
current batch, the clustering without standardization, the stepwise slack. Then it
pools the seeds and prints one Markdown table: per controller or variant, the share of
runs that violate a constraint (95 % Clopper-Pearson interval) and the share of sampling
periods that end in a violation (95 % bootstrap interval over runs), the metrics'
medians (bootstrap intervals) and shares below their thresholds, the share of certified
updates, the mean update time, and the exact McNemar p-value of the violations against
the clustered SNMPC on the same plants. The table and the figures (JSON) are written to
the output folder.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from snmpc.experiment import load_experiment, parse_assignment, run_campaign
from snmpc.experiment._stats import mcnemar, median_interval, rate_interval, ratio_interval

CONTROLLERS = ["clustered", "nominal", "nominal_linear", "backoff", "full", "random",
               "unsupervised"]  # fmt: skip
VARIANTS: dict[str, dict[str, Any]] = {
    "clustered, margin cantelli": {"margin": "cantelli"},
    "clustered, margin gaussian": {"margin": "gaussian"},
    "clustered, buffer of previous batches": {"buffer_reading": "previous"},
    "clustered, no standardization": {"standardize": False},
    "clustered, stepwise slack": {"slack": "stepwise"},
}


def _campaigns(args: argparse.Namespace) -> dict[str, list[Path]]:
    """Run (or resume) every campaign; return the folders of each row, one per seed."""
    params = dict(parse_assignment(a) for a in args.set)
    base = load_experiment(args.experiment, params)
    out = Path(args.out)
    rows: dict[str, list[Path]] = {c: [] for c in args.controllers}
    rows.update({v: [] for v in args.variants})
    for seed in args.seeds:
        folder = out / f"seed{seed}" / "controllers"
        _run(base, args.controllers, folder, seed, args)
        for c in args.controllers:
            rows[c].append(folder)
        for label in args.variants:
            folder = out / f"seed{seed}" / _slug(label)
            _run(base.replace(**VARIANTS[label]), ["clustered"], folder, seed, args)
            rows[label].append(folder)
    return rows


def _run(experiment: Any, controllers: list[str], folder: Path, seed: int, args: Any) -> None:
    t0 = time.perf_counter()
    resume = (folder / "campaign.json").is_file()
    run_campaign(experiment, controllers, args.runs, folder, seed=seed, jobs=args.jobs,
                 resume=resume, progress=False)  # fmt: skip
    print(f"{folder}: {time.perf_counter() - t0:.0f} s", flush=True)


def _slug(label: str) -> str:
    return label.replace("clustered, ", "").replace(" ", "_")


def _table(folders: list[Path], controller: str) -> pd.DataFrame:
    parts = []
    for seed, folder in enumerate(folders):
        t = pd.read_csv(folder / "runs.csv", keep_default_na=False)
        t = t[t.controller == controller].copy()
        t["seed_folder"] = seed
        parts.append(t)
    return pd.concat(parts, ignore_index=True)


def _own_metrics(rows: dict[str, list[Path]]) -> list[dict[str, Any]]:
    """The experiment's own metrics (the built-in ones are columns of their own)."""
    first = json.loads((rows["clustered"][0] / "campaign.json").read_text())
    own = set(first["experiment"]["metrics"])
    return [m for m in first["presentation"]["metrics"] if m["name"] in own]


def _figures(rows: dict[str, list[Path]]) -> dict[str, dict[str, Any]]:
    ref = _table(rows["clustered"], "clustered")
    metrics = _own_metrics(rows)
    out: dict[str, dict[str, Any]] = {}
    for label, folders in rows.items():
        controller = label if label in CONTROLLERS else "clustered"
        t = _table(folders, controller)
        ok = t[t.error == ""]
        violated = ok.violated.astype(float).to_numpy() > 0
        steps, bad = ok.n_steps.astype(float).sum(), ok.violation_steps.astype(float).sum()
        checks = ok.certificate_checks.astype(float).sum()
        certified = ok.certified_updates.astype(float).sum()
        f: dict[str, Any] = {
            "runs": int(len(ok)),
            "failed_runs": int(len(t) - len(ok)),
            "violation_rate": float(violated.mean()),
            "violation_rate_ci95": rate_interval(int(violated.sum()), len(ok)),
            "violation_rate_per_seed": [
                float(g.violated.astype(float).gt(0).mean()) for _, g in ok.groupby("seed_folder")
            ],
            "step_violation_rate": float(bad / steps) if steps else None,
            "step_violation_rate_ci95": ratio_interval(
                ok.violation_steps.to_numpy(float), ok.n_steps.to_numpy(float)
            ),
            "certified_share": float(certified / checks) if checks else None,
            "update_ms_mean": float(
                (ok.update_ms_mean.astype(float) * ok.n_updates.astype(float)).sum()
                / ok.n_updates.astype(float).sum()
            ),
            "closed_loop_cost_median": float(np.median(ok.closed_loop_cost.astype(float))),
            "closed_loop_cost_median_ci95": median_interval(ok.closed_loop_cost.to_numpy(float)),
        }
        for m in metrics:
            v = ok[m["name"]].astype(float).to_numpy()
            f[f"{m['name']}_median"] = float(np.median(v))
            f[f"{m['name']}_median_ci95"] = median_interval(v)
            for th in m.get("thresholds", ()):
                k = int(np.sum(v < th))
                f[f"{m['name']}_frac_below_{th:g}"] = k / len(v)
                f[f"{m['name']}_frac_below_{th:g}_ci95"] = rate_interval(k, len(v))
        if label != "clustered":
            both = ok.merge(ref[ref.error == ""], on=["seed_folder", "run"], suffixes=("", "_c"))
            test = mcnemar(both.violated.astype(float).to_numpy() > 0,
                           both.violated_c.astype(float).to_numpy() > 0)  # fmt: skip
            f["violations_vs_clustered"] = test
        out[label] = f
    return out


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.0f}"


def _ci(ci: list[float] | None, scale: float = 100.0, fmt: str = ".0f") -> str:
    return "" if ci is None else f" [{scale * ci[0]:{fmt}}, {scale * ci[1]:{fmt}}]"


def _markdown(figures: dict[str, dict[str, Any]], metrics: list[dict[str, Any]]) -> str:
    cols = ["controller", "runs", "violating runs %", "violating steps %"]
    for m in metrics:
        cols.append(f"{m['name']} median")
        cols += [f"{m['name']} < {th:g} %" for th in m.get("thresholds", ())]
    cols += ["certified updates %", "update ms", "McNemar p vs clustered"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for label, f in figures.items():
        row = [label, str(f["runs"]),
               _pct(f["violation_rate"]) + _ci(f["violation_rate_ci95"]),
               f"{100 * f['step_violation_rate']:.1f}"
               + _ci(f["step_violation_rate_ci95"], fmt=".1f")]  # fmt: skip
        for m in metrics:
            name = m["name"]
            row.append(f"{f[f'{name}_median']:.3g}" + _ci(f[f"{name}_median_ci95"], 1.0, ".3g"))
            for th in m.get("thresholds", ()):
                key = f"{name}_frac_below_{th:g}"
                row.append(_pct(f[key]) + _ci(f[f"{key}_ci95"]))
        test = f.get("violations_vs_clustered")
        row += [_pct(f["certified_share"]), f"{f['update_ms_mean']:.0f}",
                "" if test is None else f"{test['p']:.2g}"]  # fmt: skip
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("experiment")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--controllers", nargs="+", default=CONTROLLERS)
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    if "clustered" not in args.controllers:
        raise SystemExit("the controllers must include 'clustered', the reference")
    rows = _campaigns(args)
    figures = _figures(rows)
    table = _markdown(figures, _own_metrics(rows))
    out = Path(args.out)
    (out / "ablation.json").write_text(json.dumps(figures, indent=1))
    (out / "ablation.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
