"""Compiled condensed SQP at -O2 and -O1 against the uncompiled one, side by side.

The one-off measurement of benchmarks/README.md ("The fast path", the -O1 table): 200
deterministic problems per model, each solver compiled (SNMPC_JIT=wait) into a fresh
cache folder, the same bits checked. Run from the repository root::

    python scripts/compile_flags.py
"""

import os
import sys
import tempfile
import time
from pathlib import Path

os.environ["SNMPC_CACHE_DIR"] = tempfile.mkdtemp(prefix="snmpc-flags-")
os.environ["SNMPC_JIT"] = "wait"
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.cases import deterministic_nmpc, make_cases, side_by_side
from snmpc import _jit
from snmpc.experiment import load_experiment

if __name__ == "__main__":
    for spec, kw in (
        ("cancer", {"preset": "paper"}),
        ("cancer", {"preset": "literal"}),
        ("tanks", {}),
        ("cartpole", {}),
    ):
        s = load_experiment(spec, kw)
        det, _ = make_cases(s, plants=2, updates=5, samples=25)
        solvers = {}
        for flag in ("-O2", "-O1"):
            _jit.FLAGS[0] = flag
            t = time.perf_counter()
            solvers[flag] = deterministic_nmpc(s.problem, s, solver="fast")
            build = time.perf_counter() - t
            assert solvers[flag].transcription.backend.primary.compiled
        os.environ["SNMPC_JIT"] = "0"
        solvers["none"] = deterministic_nmpc(s.problem, s, solver="fast")
        r = side_by_side(solvers, det, reps=2)
        assert not solvers["none"].transcription.backend.primary.compiled
        os.environ["SNMPC_JIT"] = "wait"
        same = all(
            np.array_equal(a, b) for a, b in zip(r["-O1"].u, r["-O2"].u, strict=False)
        ) and all(np.array_equal(a, b) for a, b in zip(r["-O1"].u, r["none"].u, strict=False))
        print(
            spec,
            kw,
            len(det),
            {k: round(1e3 * float(np.median(v.time)), 3) for k, v in r.items()},
            "same bits",
            same,
            flush=True,
        )
    for f in sorted(os.listdir(os.environ["SNMPC_CACHE_DIR"])):
        if f.endswith(".seconds"):
            print(f, open(os.path.join(os.environ["SNMPC_CACHE_DIR"], f)).read().strip())
