"""Compare BatchedKMeans with scikit-learn's KMeans on every buffer of a study.

Usage::

    python scripts/kmeans_buffers.py EXPERIMENT [--set NAME=VALUE ...] [--controller C]
        [--runs N] [--first I] [--seed S] --out FILE.csv
    python scripts/kmeans_buffers.py --report FILE.csv   # the figures of a stored file

Runs the study's closed loops of controller ``C`` (``clustered`` or ``unsupervised``),
one process, with scikit-learn's ``KMeans(n_clusters, random_state, n_init)`` clustering
every buffer -- the study as it was computed before BatchedKMeans -- and fits
``BatchedKMeans`` with the same settings on the same features, the two in alternating
order, timing each. Writes one row per buffer (run, update, shape, both inertias, whether
the labels agree, and the partitions up to renaming the clusters, both times) and prints:

* the share of buffers where BatchedKMeans' inertia is equal to (within ``ROUNDOFF``
  relative: the same labels summed in another order) or lower than KMeans', the largest
  relative excess on the others, and the share with the same labels;
* the median and 95th percentile of both fit times and of their ratio, per buffer.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
from sklearn.base import BaseEstimator, ClusterMixin
from sklearn.cluster import KMeans

from snmpc import ClusteredMPC, UnsupervisedMPC
from snmpc.clustering import BatchedKMeans
from snmpc.experiment import load_experiment, parse_assignment

ROWS: list[dict] = []
#: Relative difference of two inertias that is the order of their summation, not the
#: clustering: the same labels give inertias this close.
ROUNDOFF = 1e-12


class Recorder(ClusterMixin, BaseEstimator):
    """Returns KMeans' labels; records BatchedKMeans' fit of the same rows beside them."""

    def __init__(self, n_clusters: int = 3, n_init: int = 10, random_state: int = 0) -> None:
        self.n_clusters = n_clusters
        self.n_init = n_init
        self.random_state = random_state

    def fit_predict(self, X, y=None):
        params = self.get_params()
        fits = {}
        order = ("sklearn", "batched") if len(ROWS) % 2 == 0 else ("batched", "sklearn")
        for name in order:
            cls = KMeans if name == "sklearn" else BatchedKMeans
            start = time.perf_counter()
            fitted = cls(**params).fit(X)
            fits[name] = (fitted, time.perf_counter() - start)
        (a, ta), (b, tb) = fits["sklearn"], fits["batched"]
        ROWS.append({
            "n": X.shape[0], "d": X.shape[1], "k": self.n_clusters,
            "inertia_sklearn": a.inertia_, "inertia_batched": b.inertia_,
            "same_labels": bool(np.array_equal(a.labels_, b.labels_)),
            "same_partition": _renamed(a.labels_) == _renamed(b.labels_),
            "ms_sklearn": 1e3 * ta, "ms_batched": 1e3 * tb,
        })  # fmt: skip
        return a.labels_


def _renamed(labels: np.ndarray) -> tuple[int, ...]:
    """The labels with clusters numbered by first member: equal for the same partition."""
    first = {}
    return tuple(first.setdefault(int(v), len(first)) for v in labels)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("experiment", nargs="?")
    ap.add_argument("--report", type=Path, help="print the figures of a stored file")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--controller", default="clustered", choices=["clustered", "unsupervised"])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--first", type=int, default=0, help="first run index")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    if args.report:
        report(pd.read_csv(args.report))
        return
    if args.experiment is None or args.out is None:
        ap.error("EXPERIMENT and --out are needed to run a study")
    e = load_experiment(args.experiment, dict(parse_assignment(s) for s in args.set))
    s = e.settings
    cls = ClusteredMPC if args.controller == "clustered" else UnsupervisedMPC
    rows = []
    for index in range(args.first, args.first + args.runs):
        ROWS.clear()
        clusterer = Recorder(n_clusters=s.n_clusters, n_init=s.n_init, random_state=s.random_state)
        ctrl = cls(e.problem, sampler=e.sampler, settings=s, clusterer=clusterer)
        e.run(ctrl, index, seed=args.seed)
        rows += [{"run": index, "update": u, **r} for u, r in enumerate(ROWS)]
    table = pd.DataFrame(rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out, index=False)
    report(table)


def report(table: pd.DataFrame) -> None:
    rel = (table.inertia_batched - table.inertia_sklearn) / table.inertia_sklearn
    worse = rel[rel > ROUNDOFF]
    ratio = table.ms_batched / table.ms_sklearn
    print(f"buffers: {len(table)} ({table.run.nunique()} runs)")
    print(
        f"inertia equal (within {ROUNDOFF:g} relative) or lower: {(rel <= ROUNDOFF).mean():.4f}; "
        f"worse on {len(worse)}, by at most {worse.max() if len(worse) else 0:.3g} relative; "
        f"largest difference either way {rel.abs().max():.3g} relative"
    )
    print(f"same labels: {table.same_labels.mean():.4f}")
    if "same_partition" in table:
        print(f"same partition (clusters renamed): {table.same_partition.mean():.4f}")
    for _, row in table[~table.same_labels].iterrows():
        print(
            f"  other labels: run {row['run']}, update {row['update']}: inertia "
            f"{row['inertia_batched']!r} (BatchedKMeans) against {row['inertia_sklearn']!r}"
        )
    for col in ("ms_sklearn", "ms_batched"):
        print(f"{col}: median {table[col].median():.3f}, p95 {table[col].quantile(0.95):.3f}")
    print(f"time ratio batched/sklearn per buffer: median {ratio.median():.3f}, "
          f"p95 {ratio.quantile(0.95):.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
