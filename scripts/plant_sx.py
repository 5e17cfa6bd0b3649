"""The plant's CVODES on SX symbols against MX symbols, on every model of the set.

One-off measurement quoted in benchmarks/README.md ("The plant"): per model, a 200-step
trajectory from the experiment's first initial state under random inputs, stepped by
the SX plant and by the same integrator built on MX symbols (the plant before), the two
alternating ``--repeats`` times; the largest difference between the two trajectories.
Run from the repository root: ``python scripts/plant_sx.py``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.__main__ import MODEL_SET  # noqa: E402
from snmpc import Plant  # noqa: E402
from snmpc.experiment import load_experiment  # noqa: E402


def _mx_integrator(plant: Plant) -> ca.Function:
    p = plant.problem
    x, u = ca.MX.sym("x", p.nx), ca.MX.sym("u", p.nu + p.nw)
    rhs = p.f(x, u[: p.nu], u[p.nu :])
    return ca.integrator(
        "plant_mx", "cvodes", {"x": x, "u": u, "ode": rhs}, 0.0, p.tau,
        {"abstol": plant.atol, "reltol": plant.rtol, "max_num_steps": 100000},
    )  # fmt: skip


def _trajectory(plant: Plant, x0: np.ndarray, inputs: np.ndarray) -> tuple[np.ndarray, float]:
    xs = [x0]
    t = time.perf_counter()
    for u in inputs:
        xs.append(plant.step(xs[-1], u))
    return np.array(xs), (time.perf_counter() - t) / len(inputs)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print("| model | SX: µs per step | MX: µs per step | MX / SX | largest difference |")
    print("|---|---:|---:|---:|---:|")
    for label, spec, params in MODEL_SET:
        e = load_experiment(spec, dict(params))
        p = e.problem
        sx = Plant(p, e.plant_parameters(0, 0))
        mx = Plant(p, sx.w)
        mx._integrator = _mx_integrator(mx)
        x0 = np.asarray(e.initial_state(0, 0), dtype=float)
        inputs = np.random.default_rng(0).uniform(p.u_lb, p.u_ub, (200, p.nu))
        times: dict[str, list[float]] = {"SX": [], "MX": []}
        diff = 0.0
        for _ in range(args.repeats):
            a, t_sx = _trajectory(sx, x0, inputs)
            b, t_mx = _trajectory(mx, x0, inputs)
            times["SX"].append(t_sx)
            times["MX"].append(t_mx)
            diff = max(diff, float(np.max(np.abs(a - b))))
        t_sx, t_mx = (1e6 * float(np.median(times[k])) for k in ("SX", "MX"))
        print(f"| {label} | {t_sx:.0f} | {t_mx:.0f} | {t_mx / t_sx:.2f} | {diff:.1e} |")


if __name__ == "__main__":
    main()
