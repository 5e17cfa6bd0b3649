"""Compare two studies of the same patients, patient by patient (paired).

Usage: python scripts/compare_studies.py A_LABEL=DIR_A B_LABEL=DIR_B

Each DIR holds the ``runs.csv`` of a campaign (``snmpc campaign`` / ``snmpc reproduce``)
with the same study seed, so that patient ``i`` has the same true parameters in both.
For every controller found in both it prints, as Markdown:

* each binary indicator (x2 >= 0.05 violated, terminal tumor below 0.01) in A and in B,
  the discordant pairs (yes in A and no in B, and the converse) and the two-sided exact
  McNemar p-value (a binomial test on the discordant pairs): a small p says the two
  studies differ by more than the patients that flip either way would by chance;
* the terminal tumor and the minimum x2: medians in A and B, the median and the 10-90 %
  range of the paired differences B - A, the two-sided Wilcoxon signed-rank p-value, and
  how many patients agree within 1e-6 and 1e-3 relative;
* how many patients are equal in every figure of ``FIGURES``, to the bit.

Closed loops of the clustered controller amplify differences in the last digits of a
solve (a KMeans label flips, a bang-bang switch moves by one period), so two solvers that
reach the same optima to 1e-8 still give different trajectories for some patients; this
table says whether the *study* changes, which is what the paper's figures summarize.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

TUMOR_SMALL = 0.01


def _load(spec: str) -> tuple[str, pd.DataFrame]:
    label, _, folder = spec.partition("=")
    if not folder:
        raise SystemExit(f"expected LABEL=DIR, got {spec!r}")
    table = pd.read_csv(Path(folder) / "runs.csv", keep_default_na=False)
    table = table.rename(columns={"run": "patient"})  # snmpc 0.2 names the column "run"
    table = table[table["error"] == ""]
    return label, table


def _binary_row(name: str, a: np.ndarray, b: np.ndarray) -> str:
    yes_no = int(np.sum(a & ~b))
    no_yes = int(np.sum(~a & b))
    n_disc = yes_no + no_yes
    p = stats.binomtest(min(yes_no, no_yes), n_disc, 0.5).pvalue if n_disc else 1.0
    return f"| {name} | {a.mean():.2f} | {b.mean():.2f} | {yes_no} / {no_yes} | {p:.3g} |"


def _continuous_row(name: str, a: np.ndarray, b: np.ndarray) -> str:
    d = b - a
    rel = np.abs(d) / np.maximum(np.abs(a), 1e-300)
    nonzero = d[d != 0]
    p = stats.wilcoxon(nonzero).pvalue if nonzero.size else 1.0
    q10, q50, q90 = np.quantile(d, [0.1, 0.5, 0.9])
    return (
        f"| {name} | {np.median(a):.4g} | {np.median(b):.4g} | {q50:.2g} [{q10:.2g}, {q90:.2g}] "
        f"| {p:.3g} | {int(np.sum(rel <= 1e-6))} | {int(np.sum(rel <= 1e-3))} |"
    )


#: The per-run figures of a study (its timings apart) that the bit-for-bit count compares.
FIGURES = ("violated", "max_violation", "failed_solves", "n_updates", "terminal_tumor",
           "min_lymphocytes")  # fmt: skip


def _identical(m: pd.DataFrame) -> int:
    same = np.ones(len(m), dtype=bool)
    for name in FIGURES:
        a, b = m[f"{name}_a"].to_numpy(float), m[f"{name}_b"].to_numpy(float)
        same &= (a == b) | (np.isnan(a) & np.isnan(b))
    return int(same.sum())


def compare(spec_a: str, spec_b: str) -> str:
    """The Markdown comparison of two studies (see the module docstring)."""
    la, ta = _load(spec_a)
    lb, tb = _load(spec_b)
    lines = [f"A = {la}, B = {lb}; paired by patient.", ""]
    for controller in [c for c in ta["controller"].unique() if c in set(tb["controller"])]:
        m = ta[ta.controller == controller].merge(
            tb[tb.controller == controller], on="patient", suffixes=("_a", "_b")
        )
        lines += [
            f"**{controller}** ({len(m)} patients in both)",
            "",
            "| indicator | A | B | A yes, B no / A no, B yes | McNemar p |",
            "|---|---:|---:|---:|---:|",
            _binary_row(
                "x2 >= 0.05 violated",
                m.violated_a.to_numpy() > 0.5,
                m.violated_b.to_numpy() > 0.5,
            ),
            _binary_row(
                "terminal tumor < 0.01",
                m.terminal_tumor_a.to_numpy() < TUMOR_SMALL,
                m.terminal_tumor_b.to_numpy() < TUMOR_SMALL,
            ),
            "",
            "| figure | median A | median B | B - A: median [10 %, 90 %] | Wilcoxon p "
            "| agree 1e-6 | agree 1e-3 |",
            "|---|---:|---:|---:|---:|---:|---:|",
            _continuous_row(
                "terminal tumor", m.terminal_tumor_a.to_numpy(), m.terminal_tumor_b.to_numpy()
            ),
            _continuous_row(
                "min x2", m.min_lymphocytes_a.to_numpy(), m.min_lymphocytes_b.to_numpy()
            ),
            "",
            f"Patients equal in every figure ({', '.join(FIGURES)}), to the bit: "
            f"{_identical(m)} of {len(m)}.",
            "",
        ]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    print(compare(argv[0], argv[1]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
