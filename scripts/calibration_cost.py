"""What the calibrated tightening costs per update, on the tanks and CSTR models.

A short closed loop per model and problem: at each update of the scenario problem
``N_n`` samples are solved into a buffer, the paper's supervised selector picks three
representatives, and the scenario problem is solved twice at the measured state, with
the paper's margin rule (one solve) and calibrated
(:class:`snmpc._calibration.Calibration`, its defaults); the nominal problem likewise,
untightened and with its back-off calibrated at the update. The calibrated plan is
applied to one plant drawn from the belief. Printed per model: the trials per update
(median, max), the solves and the calibration's time relative to one uncalibrated
solve, how a trial's time splits between the solve and the rollouts, and the updates
whose search ran out or found no certified plan.

Usage: ``python scripts/calibration_cost.py [--updates 15] [--samples 20]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from snmpc import Certificate
from snmpc._calibration import Calibration, calibration_rng
from snmpc.clustering import FIFOBuffer, SupervisedSelector
from snmpc.examples import cstr, tanks
from snmpc.nmpc import BatchSolver, DeterministicNMPC, StochasticNMPC


def measure(study, updates: int, n_samples: int, problem: str, seed: int = 0) -> dict:
    """The figures of one short closed loop; ``problem`` is "scenario" or "nominal"."""
    p, sampler = study.problem, study.sampler
    rng = np.random.default_rng(seed)
    plant_w = sampler.sample(np.random.default_rng(seed + 100), 1)[0]
    scenario = problem == "scenario"
    batch_solver = BatchSolver(p) if scenario else None
    buffer = FIFOBuffer(4)
    selector = SupervisedSelector(3)
    if scenario:
        plain, calibrated = StochasticNMPC(p, n_scenarios=3), StochasticNMPC(p, n_scenarios=3)
    else:
        plain, calibrated = DeterministicNMPC(p), DeterministicNMPC(p)
    cal = Calibration(p, sampler, eps=study.eps_g)
    cal_rng = calibration_rng(seed)
    rollouts = Certificate(p, sampler, n_samples=cal.n_rollouts)
    x = np.asarray(study.x0, dtype=float)
    guess_plain = guess_cal = None
    rows = []
    for _ in range(updates):
        if scenario:
            batch, _ = batch_solver.solve(x, sampler.sample(rng, n_samples))
            buffer.push(batch)
            scenarios = selector.select(buffer.data(), rng)
        t0 = time.perf_counter()
        if scenario:
            sol = plain.solve(x, scenarios, guess=guess_plain)
        else:
            sol = plain.solve(x, guess=guess_plain)
        t_plain = time.perf_counter() - t0
        guess_plain = sol.guess.shifted(1)
        t0 = time.perf_counter()
        if scenario:
            best, record = cal.solve_scenarios(calibrated, x, scenarios, cal_rng, guess=guess_cal)
        else:
            best, record = cal.solve_nominal(calibrated, x, cal_rng, guess=guess_cal)
        t_cal = time.perf_counter() - t0
        guess_cal = best.guess.shifted(1)
        t0 = time.perf_counter()
        rollouts.check(x, best.u, np.random.default_rng(1))
        t_roll = time.perf_counter() - t0
        rows.append((t_plain, t_cal, t_roll, record))
        x = np.asarray(p.step(x, np.clip(best.u[0], p.u_lb, p.u_ub), plant_w)).ravel()
    t_plain, t_cal, t_roll = (np.array([r[i] for r in rows]) for i in range(3))
    records = [r[3] for r in rows]
    trials = np.array([r.trials for r in records])
    solves = np.array([r.extra_solves + 1 for r in records])
    return {
        "updates": updates,
        "trials_median": float(np.median(trials)),
        "trials_max": int(trials.max()),
        "trials_median_after_first": float(np.median(trials[1:])) if updates > 1 else np.nan,
        "solves_median": float(np.median(solves)),
        "plain_solve_ms": 1e3 * float(np.median(t_plain)),
        "calibrated_ms": 1e3 * float(np.median(t_cal)),
        "ratio_median": float(np.median(t_cal / t_plain)),
        "ratio_max": float(np.max(t_cal / t_plain)),
        "rollouts_ms_per_trial": 1e3 * float(np.median(t_roll)),
        "kappa_median": float(np.median([r.kappa for r in records])),
        "kappa_range": f"{min(r.kappa for r in records):.3g}-{max(r.kappa for r in records):.3g}",
        "eps_hat_median": float(np.median([r.eps_hat for r in records])),
        "not_certified": int(sum(not r.certified for r in records)),
        "budget_exhausted": int(sum(r.budget_exhausted for r in records)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=15)
    parser.add_argument("--samples", type=int, default=20)
    args = parser.parse_args()
    for name, study in (("tanks", tanks.experiment()), ("cstr", cstr.experiment())):
        for problem in ("scenario", "nominal"):
            figures = measure(study, args.updates, args.samples, problem)
            print(f"{name}, {problem} problem")
            for key, value in figures.items():
                shown = f"{value:.4g}" if isinstance(value, float) else str(value)
                print(f"  {key:28s} {shown}")


if __name__ == "__main__":
    main()
