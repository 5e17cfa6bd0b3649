"""Print the Markdown tables of REPRODUCTION.md from stored campaign folders.

Usage: python scripts/reproduction_tables.py LABEL=DIR[:N] [LABEL=DIR[:N] ...]

Each DIR is a campaign folder written by ``snmpc campaign`` or ``snmpc reproduce``;
``:N`` keeps its patients 0..N-1 only (to compare with a smaller campaign, paired).
For every controller of every folder it prints the paper's indicators: terminal tumor
(median, 10-90 % range, share below 0.01, share inside the paper's nominal range
0.19-0.25), violation rate of x2 >= 0.05 (by more than 1e-4), median minimum x2, the
day chemotherapy first exceeds 0.1, mean doses, solve and update times.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import xarray as xr

CHEMO_ON = 0.1


def _runs(folder: Path, controller: str, limit: int | None) -> list[xr.Dataset]:
    # run_<k>.nc since snmpc 0.2, patient_<k>.nc before
    found = (folder / "runs" / controller).glob("*_*.nc")
    paths = sorted(found, key=lambda p: int(p.stem.rpartition("_")[2]))
    return [xr.load_dataset(p) for p in paths[:limit]]


def _first_chemo_day(run: xr.Dataset) -> float:
    u2 = run["u"].values[:, 1]
    on = np.flatnonzero(u2 > CHEMO_ON)
    return float(run["step"].values[on[0]]) if on.size else float("nan")


def indicators(runs: list[xr.Dataset]) -> dict[str, float]:
    tumor = np.array([r["x"].values[-1, 0] for r in runs])
    min_x2 = np.array([r["x"].values[:, 1].min() for r in runs])
    violated = np.array([float(r["c"].values.max() > 1e-4) for r in runs])
    chemo = np.array([_first_chemo_day(r) for r in runs])
    solve = np.concatenate([r["solve_time"].values for r in runs]) * 1e3
    update = np.concatenate([r["update_time"].values for r in runs]) * 1e3
    failed = sum(int((~r["success"].values.astype(bool)).sum()) for r in runs)
    return {
        "n": len(runs),
        "tumor_median": float(np.median(tumor)),
        "tumor_p10": float(np.quantile(tumor, 0.1)),
        "tumor_p90": float(np.quantile(tumor, 0.9)),
        "tumor_below_0.01": float(np.mean(tumor < 0.01)),
        "tumor_in_0.19_0.25": float(np.mean((tumor >= 0.19) & (tumor <= 0.25))),
        "violation_rate": float(violated.mean()),
        "min_x2_median": float(np.median(min_x2)),
        "chemo_never": float(np.mean(np.isnan(chemo))),
        "first_chemo_day_median": float(np.nanmedian(chemo)) if np.any(~np.isnan(chemo)) else None,
        "u1_mean": float(np.mean([r["u"].values[:, 0].mean() for r in runs])),
        "u2_mean": float(np.mean([r["u"].values[:, 1].mean() for r in runs])),
        "solve_ms_mean": float(solve.mean()),
        "solve_ms_std": float(solve.std()),
        "update_ms_mean": float(update.mean()),
        "failed_solves": failed,
    }


def main(argv: list[str]) -> None:
    rows = []
    for arg in argv:
        label, _, spec = arg.rpartition("=")
        folder_text, _, n = spec.partition(":")
        folder = Path(folder_text)
        limit = int(n) if n else None
        settings = json.loads((folder / "campaign.json").read_text()).get("settings", {})
        for controller in sorted(p.name for p in (folder / "runs").iterdir() if p.is_dir()):
            rows.append((label, controller, settings, indicators(_runs(folder, controller, limit))))
    print(
        "| setting | controller | runs | tumor median [p10, p90] | tumor < 0.01 "
        "| tumor in [0.19, 0.25] | violation rate | min x2 median | first chemo day "
        "(median; never) | mean u1, u2 | solve ms mean (std) | update ms mean | failed solves |"
    )
    print("|---|---|---:|---|---:|---:|---:|---:|---|---|---|---:|---:|")
    for label, controller, _, d in rows:
        chemo = d["first_chemo_day_median"]
        chemo_txt = "—" if chemo is None else f"{chemo:.1f}"
        print(
            f"| {label} | {controller} | {d['n']} | {d['tumor_median']:.3g} "
            f"[{d['tumor_p10']:.2g}, {d['tumor_p90']:.2g}] | {d['tumor_below_0.01']:.0%} "
            f"| {d['tumor_in_0.19_0.25']:.0%} | {d['violation_rate']:.0%} "
            f"| {d['min_x2_median']:.4f} | {chemo_txt}; {d['chemo_never']:.0%} "
            f"| {d['u1_mean']:.2f}, {d['u2_mean']:.3f} "
            f"| {d['solve_ms_mean']:.1f} ({d['solve_ms_std']:.1f}) | {d['update_ms_mean']:.0f} "
            f"| {d['failed_solves']} |"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
