"""A clustered update's batch in one process or two: where the batch's time goes.

One-off measurement quoted in benchmarks/README.md ("The batch in two processes"): the
cancer example (paper preset), one plant, ``fast``, 20 updates with the first 2 left out, with
``n_jobs`` 1 and 2. Per batch (medians): the time of the calling process's own chunk
(all 25 problems with one process, 13 with two), the wait for the worker's chunk, and the
sum of the 25 solve times. Run from the repository root:
``python scripts/batch_processes.py``.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("SNMPC_JIT", "wait")

import snmpc._batch as batch  # noqa: E402
from benchmarks.__main__ import _update_times  # noqa: E402
from snmpc.experiment import load_experiment  # noqa: E402

_RECORDS: list[tuple[float, float, float]] = []
_SUBMIT, _COLLECT = batch.BatchSolver.submit, batch.BatchSolver.collect


def _submit(self, *args, **kwargs):
    t = time.perf_counter()
    pending = _SUBMIT(self, *args, **kwargs)
    pending.own_chunk_s = time.perf_counter() - t
    return pending


def _collect(self, pending):
    out = _COLLECT(self, pending)
    _RECORDS.append((pending.own_chunk_s, out[1].wait_time, out[1].solve_time_sum))
    return out


def main() -> None:
    batch.BatchSolver.submit, batch.BatchSolver.collect = _submit, _collect
    e = load_experiment("cancer", {"preset": "paper"}).replace(solver="fast")
    for jobs in (1, 2, 1, 2):
        _RECORDS.clear()
        d = _update_times(e, "clustered", jobs=jobs, updates=20, skip=2)
        own, wait, solves = 1e3 * np.median(np.array(_RECORDS[2:]), axis=0)
        print(
            f"n_jobs {jobs}: batch {d['batch']:5.2f} ms (own chunk {own:5.2f}, wait "
            f"{wait:5.2f}), sum of the 25 solve times {solves:5.2f} ms"
        )


if __name__ == "__main__":
    main()
