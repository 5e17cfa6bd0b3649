"""Which reading of the cancer study lets a controller show skill? Candidate presets compared.

Usage::

    python scripts/cancer_presets.py --runs 12 --duration 40 --out runs/cancer-presets.csv
    python scripts/cancer_presets.py --candidates relative_n50 --runs 3

For each candidate (a dict of :func:`snmpc.examples.cancer.experiment` keywords) it runs
three controllers on the same patients (runs 0..R-1 of study seed 0, paired): the
``oracle`` (the nominal MPC told each patient's true parameters: the best a controller
with this horizon and cost can do), the ``nominal`` MPC, and the constant reference
policy ``constant`` (full immunotherapy, no chemotherapy, u = (5, 0)) and
``no_therapy`` (u = (0, 0): what chemotherapy alone has to beat). Every
closed-loop cost is the candidate's own cost along the plant's trajectory.

It prints one Markdown table: per candidate and controller, the closed-loop cost median,
the terminal tumor median and share below 0.01, the share of patients violating
x2 >= 0.05 (by more than 1e-4), the mean doses, the share of patients ever given
chemotherapy (u2 > 0.1) and the median day it starts; and per candidate the paired
median cost gaps constant - oracle and nominal - oracle with 95 % distribution-free
intervals (order statistics of the paired differences, a gap within 1e-6 of the
oracle's cost counted as 0) and how many patients cost more, the same or less than under
the oracle; then the same gaps in two groups of patients: those whose tumor grows
without therapy and the others. ``--out`` writes the per-run figures as CSV.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.stats import binom

from snmpc import ConstantInputs
from snmpc._simulate import VIOLATION_TOL, closed_loop_cost
from snmpc.examples import cancer as cm

#: Candidate readings: keywords of cancer.experiment (horizon N in periods of 0.2 day);
#: ``x0`` (not a reading of the paper, which starts every patient from cancer.X0) is
#: passed to Experiment.replace.
CANDIDATES: dict[str, dict[str, Any]] = {
    "paper": {"preset": "paper"},
    "paper_n25": {"preset": "paper", "horizon": 25},
    "paper_n50": {"preset": "paper", "horizon": 50},
    "relative": {"preset": "relative"},
    "relative_n25": {"preset": "relative", "horizon": 25},
    "relative_n50": {"preset": "relative", "horizon": 50},
    "literal_u_n25": {"preset": "paper", "u_weights": (1.0, 1.0), "horizon": 25},
    # the same as {"preset": "paper", "u_weights": (1.0, 1.0), "horizon": 50}
    "long_horizon": {"preset": "long_horizon"},
    "relative_n25_tumor5": {"preset": "relative", "horizon": 25, "x0": [5.0, 0.15, 0.0, 1.0]},
    "paper_n25_tumor5": {"preset": "paper", "horizon": 25, "x0": [5.0, 0.15, 0.0, 1.0]},
}
CONTROLLERS = ("oracle", "nominal", "constant", "no_therapy")
CHEMO_ON = 0.1


def median_ci(d: np.ndarray, level: float = 0.95) -> tuple[float, float, float]:
    """Median of ``d`` and its distribution-free interval (binomial order statistics).

    The interval is ``[d_(j), d_(n+1-j)]`` with ``j`` the largest rank such that
    ``P(B <= j - 1) <= (1 - level) / 2``, ``B ~ Binomial(n, 1/2)``; the whole range when
    ``n`` is too small for any such ``j``.
    """
    d = np.sort(np.asarray(d, dtype=float))
    n = d.size
    j = 0
    while binom.cdf(j, n, 0.5) <= (1 - level) / 2:
        j += 1
    lo = max(j - 1, 0)
    return float(np.median(d)), float(d[lo]), float(d[n - 1 - lo])


def figures(run: Any) -> dict[str, float]:
    """The figures of one run (an xarray Dataset of snmpc.simulate)."""
    x, u = run["x"].values, run["u"].values
    on = np.flatnonzero(u[:, 1] > CHEMO_ON)
    return {
        "cost": closed_loop_cost(run),
        "tumor": float(x[-1, 0]),
        "min_x2": float(x[:, 1].min()),
        "violated": float(run["c"].values.max() > VIOLATION_TOL),
        "u1_mean": float(u[:, 0].mean()),
        "u2_mean": float(u[:, 1].mean()),
        "chemo_day": float(run["step"].values[on[0]]) if on.size else math.nan,
    }


def _no_therapy(e: Any, n_jobs: int) -> ConstantInputs:
    return ConstantInputs(e.problem, u=[0.0, 0.0], name="no_therapy", apply_steps=e.apply_steps)


def study(
    label: str, runs: int, duration: float, seed: int, controllers: tuple[str, ...] = CONTROLLERS
) -> pd.DataFrame:
    """Every controller on runs 0..runs-1 of one candidate."""
    keywords = dict(CANDIDATES[label])
    extra = {"x0": np.asarray(keywords.pop("x0"))} if "x0" in keywords else {}
    exp = cm.experiment(**keywords).replace(duration=duration, certify_samples=0, **extra)
    exp = exp.replace(controllers={**exp.controllers, "no_therapy": _no_therapy})
    rows = []
    for name in controllers:
        t0 = time.perf_counter()
        ctrl = exp.controller(name)
        try:
            for k in range(runs):
                rows.append({"candidate": label, "controller": name, "run": k,
                             **figures(exp.run(ctrl, k, seed=seed))})  # fmt: skip
        finally:
            ctrl.close()
        print(f"{label} {name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    return pd.DataFrame(rows)


#: Paired costs closer than this (relative to the oracle's) count as tied.
TIE_RTOL = 1e-6


def _g(v: float) -> str:
    return "0" if abs(v) < 1e-9 else f"{v:.3g}"


def table(df: pd.DataFrame) -> str:
    """The Markdown table of every candidate and controller, with the paired cost gaps."""
    lines = [
        "| candidate | controller | runs | cost median | tumor median | tumor < 0.01 "
        "| violating | mean u1, u2 | chemo given (first day, median) "
        "| cost gap to oracle, median [95 %] | costlier / tied / cheaper |",
        "|---|---|---:|---:|---:|---:|---:|---|---|---|---:|",
    ]
    for label, part in df.groupby("candidate", sort=False):
        oracle = part[part.controller == "oracle"].set_index("run")
        for name, d in part.groupby("controller", sort=False):
            d = d.set_index("run")
            chemo = d["chemo_day"].dropna()
            chemo_txt = f"{len(chemo) / len(d):.0%}" + (
                f" ({np.median(chemo):.1f})" if len(chemo) else ""
            )
            gap_txt, counts = "", ""
            if name != "oracle":
                ref = oracle["cost"].reindex(d.index).to_numpy()
                gap = d["cost"].to_numpy() - ref
                tied = np.abs(gap) <= TIE_RTOL * np.maximum(1.0, np.abs(ref))
                m, lo, hi = median_ci(np.where(tied, 0.0, gap))
                gap_txt = f"{_g(m)} [{_g(lo)}, {_g(hi)}]"
                n_up, n_tie = int(np.sum(~tied & (gap > 0))), int(np.sum(tied))
                counts = f"{n_up} / {n_tie} / {gap.size - n_up - n_tie}"
            lines.append(
                f"| {label} | {name} | {len(d)} | {d['cost'].median():.3g} "
                f"| {d['tumor'].median():.3g} | {np.mean(d['tumor'] < cm.TUMOR_SMALL):.0%} "
                f"| {d['violated'].mean():.0%} | {d['u1_mean'].mean():.2f}, "
                f"{d['u2_mean'].mean():.3f} | {chemo_txt} | {gap_txt} | {counts} |"
            )
    return "\n".join(lines)


def groups(df: pd.DataFrame) -> str:
    """Paired gaps to the oracle, split by whether the tumor grows without therapy.

    A patient's tumor "grows" when, under ``no_therapy``, it ends larger than it
    started (``x1(T) > x1(0)``).
    """
    x1_0 = float(cm.X0[0])
    lines = [
        "| candidate | patients | tumor grows without therapy | controller "
        "| cost gap to oracle: median (min, max) |",
        "|---|---:|---|---|---|",
    ]
    for label, part in df.groupby("candidate", sort=False):
        by = part.set_index("run")
        if "no_therapy" not in set(part.controller):
            continue
        grows = by[by.controller == "no_therapy"]["tumor"] > x1_0
        oracle = by[by.controller == "oracle"]["cost"]
        for flag in (True, False):
            runs = grows.index[grows == flag]
            if runs.size == 0:
                continue
            for name in ("nominal", "constant"):
                gap = (by[by.controller == name]["cost"] - oracle).reindex(runs).to_numpy()
                lines.append(
                    f"| {label} | {runs.size} | {'yes' if flag else 'no'} | {name} "
                    f"| {_g(float(np.median(gap)))} ({_g(gap.min())}, {_g(gap.max())}) |"
                )
    return "\n".join(lines)


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--candidates", nargs="+", default=list(CANDIDATES), choices=CANDIDATES)
    ap.add_argument("--runs", type=int, default=12)
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS))
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="CSV of the per-run figures")
    ap.add_argument(
        "--table", type=Path, nargs="+", default=None, help="read these CSVs, run nothing"
    )
    args = ap.parse_args(argv)
    if args.table is not None:
        df = pd.concat([pd.read_csv(t) for t in args.table])
    else:
        ctrls = tuple(args.controllers)
        df = pd.concat(
            [study(c, args.runs, args.duration, args.seed, ctrls) for c in args.candidates]
        )
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            df.to_csv(args.out, index=False)
    print(table(df))
    print()
    print(groups(df))


if __name__ == "__main__":
    main(sys.argv[1:])
