"""Recompute the figures REPRODUCTION.md quotes from the stored files, and check its readings
of the code.

Usage::

    python scripts/reproduction_checks.py --per-run docs/reproduction/checks_runs.csv \
        --out docs/reproduction/checks.csv            # from the stored files (and the code)
    python scripts/reproduction_checks.py --no-code   # the stored summaries only
    python scripts/reproduction_checks.py --campaign DIR --stepwise DIR \
        --per-run docs/reproduction/checks_runs.csv --out docs/reproduction/checks.csv

where DIR are ``snmpc campaign cancer --set preset=paper --set certify_samples=0
--controllers clustered,unsupervised --seed 0 --out DIR`` and the same with
``--set slack=stepwise --controllers clustered`` (``--per-run`` then stores their
per-run figures, which the first command reads back).

Parts, each printed as ``part | figure | value | source`` and written to ``--out`` (CSV):

* ``solve_ratio``: the mean stochastic solve over the mean nominal one, from the
  ``summary.json`` of the four stored 100-patient studies (``docs/reproduction/*/``).
* ``ablation``: from ``docs/reproduction/ablation/cancer/ablation.json``, every row's
  per-seed violation rates and the McNemar counts of its violations against the
  clustered MPC; the stepwise-slack row beside the clustered one (its medians).
* ``campaign`` (with ``--campaign``, a folder of ``snmpc campaign`` with the
  controllers ``clustered`` and ``unsupervised``): the share of updates whose plan uses a
  slack above 1e-4 (the runs' ``slack_max``), the tumors below 0.01 and the McNemar
  counts of the two controllers on the same patients; with ``--stepwise`` (a campaign of
  the clustered MPC with ``slack=stepwise`` on the same patients) the same for it, and
  how many of its runs agree with the clustered MPC's.
* ``code``: what the controllers do, measured on a short closed loop of the ``paper``
  preset: the variances the ``random`` selector gives its representatives, how many
  batches are drawn per control update and per sampling period, and which feature
  columns survive the clustering's standardization.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import xarray as xr

ROOT = Path(__file__).resolve().parents[1]
STORED = ROOT / "docs" / "reproduction"
SLACK_TOL = 1e-4
Row = tuple[str, str, Any, str]


def solve_ratios() -> list[Row]:
    """Stochastic over nominal mean solve time of each stored study."""
    rows: list[Row] = []
    for study in ("literal", "literal_ipopt", "paper", "paper_ipopt"):
        path = STORED / study / "summary.json"
        c = json.loads(path.read_text())["controllers"]
        nom, clu = c["nominal"]["solve_ms_mean"], c["clustered"]["solve_ms_mean"]
        src = str(path.relative_to(ROOT))
        rows += [
            ("solve_ratio", f"{study}: nominal solve ms mean", round(nom, 4), src),
            ("solve_ratio", f"{study}: clustered solve ms mean", round(clu, 4), src),
            ("solve_ratio", f"{study}: clustered / nominal", round(clu / nom, 3), src),
        ]
    return rows


def ablation() -> list[Row]:
    """Per-seed violation rates, McNemar counts, and the stepwise row against the clustered."""
    path = STORED / "ablation" / "cancer" / "ablation.json"
    src = str(path.relative_to(ROOT))
    table = json.loads(path.read_text())
    rows: list[Row] = []
    for name, d in table.items():
        for seed, rate in enumerate(d["violation_rate_per_seed"]):
            rows.append(("ablation", f"{name}: violating runs, seed {seed}", rate, src))
        m = d.get("violations_vs_clustered")
        if m is not None:
            rows += [
                ("ablation", f"{name}: violates, clustered does not", m["a_only"], src),
                ("ablation", f"{name}: clustered violates, it does not", m["b_only"], src),
                ("ablation", f"{name}: McNemar p of violations", float(f"{m['p']:.2g}"), src),
            ]
    for name in ("clustered", "clustered, stepwise slack"):
        d = table[name]
        for key in (
            "terminal_tumor_median",
            "closed_loop_cost_median",
            "terminal_tumor_frac_below_0.01",
            "update_ms_mean",
        ):
            rows.append(("ablation", f"{name}: {key}", float(f"{d[key]:.4g}"), src))
    return rows


def _runs(folder: Path, controller: str) -> list[xr.Dataset]:
    paths = sorted(
        (folder / "runs" / controller).glob("run_*.nc"),
        key=lambda p: int(p.stem.rpartition("_")[2]),
    )
    return [xr.load_dataset(p) for p in paths]


def _per_run(folder: Path, controller: str) -> pd.DataFrame:
    out = []
    for r in _runs(folder, controller):
        s = r["slack_max"].values
        out.append(
            {
                "run": int(r.attrs["run"]),
                "updates": s.size,
                "slack_updates": int(np.sum(s > SLACK_TOL)),
                "tumor": float(r["x"].values[-1, 0]),
                "min_x2": float(r["x"].values[:, 1].min()),
            }
        )
    return pd.DataFrame(out).set_index("run")


def campaign_tables(folder: Path, stepwise: Path | None) -> dict[str, pd.DataFrame]:
    """Per run: updates, updates with a slack above 1e-4, terminal tumor, minimum x2."""
    tables = {c: _per_run(folder, c) for c in ("clustered", "unsupervised")}
    if stepwise is not None:
        tables["clustered, stepwise slack"] = _per_run(stepwise, "clustered")
    return tables


def campaign(tables: dict[str, pd.DataFrame], source: str) -> list[Row]:
    """Slack activity and paired tumor counts of the clustered and unsupervised controllers."""
    from snmpc.experiment._stats import mcnemar

    rows: list[Row] = []
    for name, t in tables.items():
        src = source
        share = t["slack_updates"].sum() / t["updates"].sum()
        rows += [
            ("campaign", f"{name}: runs", len(t), src),
            ("campaign", f"{name}: updates", int(t["updates"].sum()), src),
            ("campaign", f"{name}: updates with slack > 1e-4", int(t["slack_updates"].sum()), src),
            ("campaign", f"{name}: share of updates with slack > 1e-4", round(share, 4), src),
            (
                "campaign",
                f"{name}: runs with a slack > 1e-4",
                int((t["slack_updates"] > 0).sum()),
                src,
            ),
            ("campaign", f"{name}: tumor < 0.01", round(float((t["tumor"] < 0.01).mean()), 4), src),
            ("campaign", f"{name}: tumor median", float(f"{t['tumor'].median():.4g}"), src),
        ]
    clu = tables["clustered"]
    stored = pd.read_csv(STORED / "paper" / "runs.csv")
    stored = stored[stored.controller == "clustered"].set_index("patient")["terminal_tumor"]
    same = int((stored.reindex(clu.index) == clu["tumor"]).sum())
    src = "docs/reproduction/paper/runs.csv"
    rows.append(("campaign", "clustered: terminal tumor equal to the stored study's", same, src))
    for name, t in tables.items():
        if name == "clustered":
            continue
        idx = clu.index.intersection(t.index)
        m = mcnemar(t.loc[idx, "tumor"] < 0.01, clu.loc[idx, "tumor"] < 0.01)
        src = source
        rows += [
            ("campaign", f"{name}: tumor < 0.01 only with it", m["a_only"], src),
            ("campaign", f"{name}: tumor < 0.01 only with clustered", m["b_only"], src),
            ("campaign", f"{name}: McNemar p of tumor < 0.01", float(f"{m['p']:.2g}"), src),
        ]
        rel = np.abs(t.loc[idx, "tumor"] - clu.loc[idx, "tumor"]) / np.abs(clu.loc[idx, "tumor"])
        rows += [
            (
                "campaign",
                f"{name}: terminal tumor equal to clustered's",
                int((rel == 0).sum()),
                src,
            ),
            (
                "campaign",
                f"{name}: terminal tumor within 1e-6 rel of clustered's",
                int((rel <= 1e-6).sum()),
                src,
            ),
        ]
    return rows


def code(days: float) -> list[Row]:
    """What the controllers do, measured on the ``paper`` preset (run 0, ``days`` days)."""
    from snmpc._clustering import SupervisedClustering, _zscore
    from snmpc._selection import RandomSelector
    from snmpc.examples import cancer as cm

    rows: list[Row] = []
    src = f"paper preset, run 0, {days:g} days"
    study = cm.experiment(preset="paper").replace(duration=days, certify_samples=0)
    ctrl = study.controller("clustered")
    seen: list[Any] = []
    draws: list[int] = []
    select, sample = ctrl.selector.select, ctrl.sampler.sample

    def record_select(data: Any, rng: Any) -> Any:
        seen.append(data)
        return select(data, rng)

    def record_sample(rng: Any, n: int) -> Any:
        draws.append(n)
        return sample(rng, n)

    ctrl.selector.select = record_select  # type: ignore[method-assign]
    ctrl.sampler.sample = record_sample  # type: ignore[method-assign]
    try:
        run = study.run(ctrl, 0)
    finally:
        ctrl.close()
    periods, updates = int(run.sizes["step"]), int(run.sizes["update"])
    rows += [
        ("code", "sampling periods", periods, src),
        ("code", "control updates", updates, src),
        ("code", "batches drawn (sampler calls)", len(draws), src),
        ("code", "samples per batch", sorted(set(draws)), src),
    ]
    # the random selector's representatives on the buffers of this run
    rand = RandomSelector(3)
    rng = np.random.default_rng(0)
    var = [rand.select(d, rng) for d in seen]
    largest = max(max(np.max(s.var_cost), np.max(s.var_g)) for s in var)
    rows.append(("code", "random: largest variance of J* or g* over the updates", largest, src))
    # the columns left after the supervised clustering's standardization
    clus = SupervisedClustering(3)
    kept: dict[str, list[int]] = {"u1": [], "u2": [], "J*": [], "g*": []}
    for d in seen:
        z = _zscore(d.labels(), clus._blocks(d))
        alive = np.any(z != 0, axis=0)
        n_u = d.u.shape[1] * d.u.shape[2]
        u_alive = alive[:n_u].reshape(d.u.shape[1], d.u.shape[2])
        kept["u1"].append(int(u_alive[:, 0].sum()))
        kept["u2"].append(int(u_alive[:, 1].sum()))
        kept["J*"].append(int(alive[n_u]))
        kept["g*"].append(int(alive[n_u + 1 :].sum()))
    for k, v in kept.items():
        rows += [
            ("code", f"standardized {k} columns kept per update, min", min(v), src),
            ("code", f"standardized {k} columns kept per update, median", np.median(v), src),
            ("code", f"standardized {k} columns kept per update, max", max(v), src),
        ]
    return rows


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaign", type=Path, default=None)
    ap.add_argument("--stepwise", type=Path, default=None)
    ap.add_argument("--days", type=float, default=40.0, help="length of the closed loop of 'code'")
    ap.add_argument("--no-code", action="store_true", help="skip the closed loop of 'code'")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument(
        "--per-run",
        type=Path,
        default=None,
        help="with --campaign: write the per-run figures there; without: read them from there",
    )
    args = ap.parse_args(argv)
    rows = solve_ratios() + ablation()
    if args.campaign is not None:
        tables = campaign_tables(args.campaign, args.stepwise)
        if args.per_run is not None:
            both = pd.concat([t.assign(controller=c) for c, t in tables.items()])
            both.reset_index().to_csv(args.per_run, index=False)
        rows += campaign(tables, str(args.per_run or args.campaign))
    elif args.per_run is not None and args.per_run.is_file():
        both = pd.read_csv(args.per_run)
        tables = {
            c: t.drop(columns="controller").set_index("run")
            for c, t in both.groupby("controller", sort=False)
        }
        rows += campaign(tables, str(args.per_run))
    if not args.no_code:
        rows += code(args.days)
    for part, figure, value, src in rows:
        print(f"{part} | {figure} | {value} | {src}")
    if args.out is not None:
        with args.out.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["part", "figure", "value", "source"])
            w.writerows(rows)


if __name__ == "__main__":
    main(sys.argv[1:])
