"""Memory and time of campaigns of many runs: the summary must not grow with the run files.

Usage: python -m benchmarks.scale [--runs N [N ...]] [--synthetic N [N ...]] [--out FILE.json]

* **real campaigns** of ``N`` short runs of a one-state heater (the nominal MPC, one
  update per run): the wall time of the campaign and of ``summarize`` and the peak memory
  Python allocates in each (``tracemalloc``), and the process's peak resident set;
* **synthetic folders** of ``N`` records (as a campaign writes them, with run files of the
  recorded size): the same figures for ``summarize`` alone, to show how its memory grows
  with the number of runs when no closed loop is computed.

The figures are printed and written to ``--out``; benchmarks/README.md quotes them.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import snmpc
from snmpc.experiment import run_campaign, summarize
from snmpc.experiment._campaign import _manifest
from snmpc.experiment._storage import atomic_write, record_path, run_path, seal


def heater() -> snmpc.Experiment:
    """A one-state room (the README's), 2 periods per run: a run takes milliseconds."""
    problem = snmpc.Problem(
        states=["T"],
        inputs=["u"],
        parameters={"a": 0.3, "b": 4.0},
        dynamics=lambda x, u, w: -w[0] * (x - 10.0) + w[1] * u,
        stage_cost=lambda x, u, w: (x[0] - 21.0) ** 2 + 0.1 * u[0],
        path_constraints=lambda x, u, w: x[0] - 22.0,
        tau=0.25,
        horizon=4,
        u_lb=[0.0],
        u_ub=[1.0],
        name="room",
    )
    box = snmpc.UniformSampler.relative(problem.w_nominal, 0.3)
    return snmpc.Experiment(
        problem=problem, x0=[15.0], duration=0.5, apply_steps=2, plants=box, sampler=box
    )


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _traced(fn: Any) -> tuple[Any, float, float]:
    """``fn()``, its wall time in s and the peak of Python's allocations during it, in MB."""
    tracemalloc.start()
    t0 = time.perf_counter()
    out = fn()
    wall = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] / 1e6
    tracemalloc.stop()
    return out, wall, peak


def real(n: int, root: Path) -> dict[str, Any]:
    e = heater()
    out = root / f"real_{n}"
    _, wall, peak = _traced(lambda: run_campaign(e, ["nominal"], n, out, progress=False))
    _, s_wall, s_peak = _traced(lambda: summarize(out))
    return {
        "runs": n,
        "campaign_s": round(wall, 1),
        "campaign_peak_mb": round(peak, 1),
        "summarize_s": round(s_wall, 2),
        "summarize_peak_mb": round(s_peak, 2),
        "process_peak_rss_mb": round(_peak_rss_mb(), 0),
        "disk_mb": round(sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 1e6, 1),
    }


def synthetic(n: int, root: Path) -> dict[str, Any]:
    """A folder of ``n`` records whose figures are those of one real run."""
    e = heater()
    out = root / f"synthetic_{n}"
    template = root / "template"
    run_campaign(e, ["nominal"], 1, template, progress=False)
    record = json.loads(record_path(template, "nominal", 0).read_text())
    atomic_write(out / "campaign.json", _manifest(e, ["nominal"], n, 0))
    size = run_path(template, "nominal", 0).stat().st_size
    blob = bytes(size)
    for i in range(n):
        run_path(out, "nominal", i).parent.mkdir(parents=True, exist_ok=True)
        run_path(out, "nominal", i).write_bytes(blob)
        rec = seal({**record, "run": i})
        record_path(out, "nominal", i).write_text(json.dumps(rec))
    _, wall, peak = _traced(lambda: summarize(out))
    shutil.rmtree(out)
    return {"runs": n, "summarize_s": round(wall, 2), "summarize_peak_mb": round(peak, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, nargs="*", default=[200, 2000])
    parser.add_argument("--synthetic", type=int, nargs="*", default=[1000, 10000, 100000])
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    results: dict[str, Any] = {"real": [], "synthetic": []}
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.runs:
            results["real"].append(real(n, Path(tmp)))
            print("real", results["real"][-1], flush=True)
        for n in args.synthetic:
            results["synthetic"].append(synthetic(n, Path(tmp)))
            print("synthetic", results["synthetic"][-1], flush=True)
    if args.out is not None:
        args.out.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
