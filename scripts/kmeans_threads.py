"""The clustering's KMeans on one OpenMP thread or on all: alone, and in closed loop.

One-off measurement quoted in benchmarks/README.md ("The clustering's KMeans"). Run from
the repository root: ``python scripts/kmeans_threads.py``.

* alone: ``KMeans(3, n_init=10)`` on 100 random rows of 12 features (a buffer of the
  cancer example's size), 100 fits, on an idle machine and with one core kept busy by
  another process;
* in closed loop: the cancer example (both presets), one plant, ``fast``, 2 batch workers,
  20 updates with the first 2 left out, the two settings alternating ``--repeats`` times.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import time
from pathlib import Path

import numpy as np
from sklearn.cluster import KMeans
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("SNMPC_JIT", "wait")


def _busy(seconds: float) -> None:
    end = time.time() + seconds
    while time.time() < end:
        pass


def _fit_ms(X: np.ndarray, fits: int = 100) -> float:
    km = KMeans(3, random_state=0, n_init=10)
    for _ in range(5):
        km.fit_predict(X)
    t = time.perf_counter()
    for _ in range(fits):
        km.fit_predict(X)
    return (time.perf_counter() - t) / fits * 1e3


def alone() -> None:
    X = np.random.default_rng(0).normal(size=(100, 12))
    for load in ("idle", "one busy core"):
        busy = None
        if load != "idle":
            busy = multiprocessing.Process(target=_busy, args=(60.0,), daemon=True)
            busy.start()
        for _ in range(2):
            every = _fit_ms(X)
            with threadpool_limits(1, "openmp"):
                one = _fit_ms(X)
            print(f"alone, {load:13s}: all threads {every:6.2f} ms, one thread {one:6.2f} ms")
        if busy is not None:
            busy.terminate()


def closed_loop(repeats: int) -> None:
    import snmpc._clustering as clustering
    from benchmarks.__main__ import _update_times
    from snmpc.experiment import load_experiment

    chunk = clustering.KMEANS_CHUNK
    for preset in ("literal", "paper"):
        e = load_experiment("cancer", {"preset": preset}).replace(solver="fast")
        for rep in range(repeats):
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    alone()
    closed_loop(args.repeats)


if __name__ == "__main__":
    main()
