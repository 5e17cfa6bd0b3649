"""Clustered updates with KMeans on one OpenMP thread or on all, side by side.

One-off measurement quoted in benchmarks/README.md: the cancer example (both presets),
one plant, ``fast`` solver, 2 batch workers, 20 updates with the first 2 left out,
alternating the two settings ``--repeats`` times. Run from the repository root:
``python scripts/kmeans_threads.py``.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("SNMPC_JIT", "wait")

import snmpc._clustering as clustering  # noqa: E402
from benchmarks.__main__ import _update_times  # noqa: E402
from snmpc.experiment import load_experiment  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    chunk = clustering.KMEANS_CHUNK
    for preset in ("literal", "paper"):
        e = load_experiment("cancer", {"preset": preset}).replace(solver="fast")
        for rep in range(args.repeats):
            for label, rows in (("one thread", chunk), ("all threads", 0)):
                clustering.KMEANS_CHUNK = rows
                d = _update_times(e, "clustered", jobs=2, updates=20, skip=2)
                print(
                    f"{preset:8s} {rep} {label:12s} update {d['update']:6.2f} "
                    f"p90 {d['update_p90']:6.2f} batch {d['batch']:5.2f} "
                    f"clustering {d['clustering']:5.2f} solve {d['solve']:5.2f} ms",
                    flush=True,
                )
    clustering.KMEANS_CHUNK = chunk


if __name__ == "__main__":
    main()
