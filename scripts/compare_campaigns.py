"""Compare two campaigns of any model run by run (paired), as Markdown.

Usage: python scripts/compare_campaigns.py A_LABEL=DIR_A B_LABEL=DIR_B [METRIC ...]

Both campaigns must have the same study seed, so that run ``i`` has the same plant in
both. Per controller found in both: the share of runs that violate a constraint in A and
in B with 95 % Clopper-Pearson intervals and McNemar's exact test on the discordant runs;
for ``closed_loop_cost``, ``update_ms_mean``, ``latency_ms_median`` and each METRIC
given (any column of runs.csv, e.g. ``terminal_tumor``): the medians in A and B with
bootstrap 95 % intervals and Wilcoxon's signed-rank test on the paired differences.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd

from snmpc.experiment._stats import mcnemar, median_interval, rate_interval, wilcoxon

DEFAULT_METRICS = ("closed_loop_cost", "update_ms_mean", "latency_ms_median")


def _load(spec: str) -> tuple[str, pd.DataFrame]:
    label, _, folder = spec.partition("=")
    if not folder:
        raise SystemExit(f"expected LABEL=DIR, got {spec!r}")
    table = pd.read_csv(Path(folder) / "runs.csv", keep_default_na=False)
    return label, table[table["error"] == ""]


def _interval(ci: list[float] | None, fmt: str) -> str:
    return "–" if ci is None else f"[{ci[0]:{fmt}}, {ci[1]:{fmt}}]"


def compare(spec_a: str, spec_b: str, metrics: list[str]) -> str:
    la, ta = _load(spec_a)
    lb, tb = _load(spec_b)
    lines = [f"A = {la}, B = {lb}; paired by run.", ""]
    for controller in [c for c in ta["controller"].unique() if c in set(tb["controller"])]:
        m = ta[ta.controller == controller].merge(
            tb[tb.controller == controller], on="run", suffixes=("_a", "_b")
        )
        va = pd.to_numeric(m.violated_a).to_numpy() > 0.5
        vb = pd.to_numeric(m.violated_b).to_numpy() > 0.5
        test = mcnemar(va, vb)
        ca = _interval(rate_interval(int(va.sum()), va.size), ".0%")
        cb = _interval(rate_interval(int(vb.sum()), vb.size), ".0%")
        lines += [
            f"**{controller}** ({len(m)} runs in both)",
            "",
            "| figure | A | B | test |",
            "|---|---:|---:|---:|",
            f"| runs violating | {va.mean():.0%} {ca} | {vb.mean():.0%} {cb} "
            f"| McNemar {test['a_only']} / {test['b_only']}, p = {test['p']:.3g} |",
        ]  # fmt: skip
        for name in [*DEFAULT_METRICS, *metrics]:
            a = pd.to_numeric(m[f"{name}_a"], errors="coerce").to_numpy()
            b = pd.to_numeric(m[f"{name}_b"], errors="coerce").to_numpy()
            w = wilcoxon(a, b)
            p = "–" if w["p"] is None else f"{w['p']:.3g}"
            lines.append(
                f"| {name}, median | {np.nanmedian(a):.4g} {_interval(median_interval(a), '.4g')} "
                f"| {np.nanmedian(b):.4g} {_interval(median_interval(b), '.4g')} "
                f"| Wilcoxon p = {p} |"
            )  # fmt: skip
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    print(compare(argv[0], argv[1], argv[2:]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
