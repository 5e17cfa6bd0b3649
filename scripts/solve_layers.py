"""Where a deterministic solve of the batch spends its time, layer by layer.

One-off measurement quoted in benchmarks/README.md ("The batch in two processes"): the
cancer example (paper preset), ``fast``, compiled; the batch problems of one clustered
closed loop (patient 0) are recorded, then 400 of them are solved again in one process
with a timer around each layer (inclusive times, microseconds per solve) and around
every call of a compiled function. Run from the repository root:
``python scripts/solve_layers.py``.
"""

from __future__ import annotations

import collections
import os
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("SNMPC_JIT", "wait")

import snmpc._deterministic as det  # noqa: E402
import snmpc._nlp as nlp  # noqa: E402
import snmpc._solvers as solvers  # noqa: E402
import snmpc._transcription as transcription  # noqa: E402
from snmpc._interrupt import interruptible  # noqa: E402
from snmpc.experiment import load_experiment  # noqa: E402

LAYERS = [
    (det.DeterministicNMPC, "solve", "DeterministicNMPC.solve"),
    (transcription.ScenarioTranscription, "_solve", "ScenarioTranscription._solve"),
    (solvers.Fallback, "solve", "Fallback.solve"),
    (solvers.CondensedSQP, "solve", "CondensedSQP.solve"),
    (solvers.CondensedSQP, "attempt", "CondensedSQP.attempt"),
    (solvers.CondensedSQP, "once", "CondensedSQP.once"),
    (solvers.CondensedSQP, "_better_vertex", "CondensedSQP._better_vertex"),
]


def _timed(fn: Callable[..., Any], label: str, totals: dict[str, float]) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            totals[label] += time.perf_counter() - t

    return wrapper


def main() -> None:
    recorded: list[tuple[Any, tuple, dict]] = []
    solve = det.DeterministicNMPC.solve

    def recording(self: Any, *args: Any, **kwargs: Any) -> Any:
        recorded.append((self, args, kwargs))
        return solve(self, *args, **kwargs)

    det.DeterministicNMPC.solve = recording
    e = load_experiment("cancer", {"preset": "paper"})
    e.run(e.controller("clustered"), 0, seed=0)
    det.DeterministicNMPC.solve = solve
    sample = recorded[::3][:400]

    totals: dict[str, float] = collections.defaultdict(float)
    with interruptible():  # as inside simulate: no signal handler installed per solve
        for nmpc, args, kwargs in sample:  # warm
            solve(nmpc, *args, **kwargs)
        t = time.perf_counter()
        for nmpc, args, kwargs in sample:
            solve(nmpc, *args, **kwargs)
        plain = (time.perf_counter() - t) / len(sample) * 1e6
        for cls, name, label in LAYERS:
            setattr(cls, name, _timed(getattr(cls, name), label, totals))
        call = nlp.Buffered.__call__
        nlp.Buffered.__call__ = lambda self, *a: _timed(call, self.function.name(), totals)(
            self, *a
        )
        for nmpc, args, kwargs in sample:
            det.DeterministicNMPC.solve(nmpc, *args, **kwargs)
    print(f"untimed: {plain:.1f} µs per solve ({len(sample)} solves)")
    for label, total in totals.items():
        print(f"{label:40s} {total / len(sample) * 1e6:8.1f} µs per solve")


if __name__ == "__main__":
    main()
