"""A run's summary shows its first update apart: where a build put off until needed shows."""

from __future__ import annotations

import numpy as np
import pytest

from snmpc import Plan, Plant, run_summary, simulate


class FirstSlow:
    """Holds the lower input bound; its first update reports a long build."""

    name = "first-slow"

    def __init__(self, problem, first_s: float) -> None:
        self.problem, self.first_s, self.n = problem, first_s, 0

    def reset(self, seed=None) -> None:
        self.n = 0

    def plan(self, x, t, *, u_prev=None) -> Plan:
        self.n += 1
        update = self.first_s if self.n == 1 else 1e-3
        return Plan(
            u=np.tile(self.problem.u_lb, (self.problem.horizon, 1)),
            success=True,
            status="held",
            iterations=0,
            slack=np.zeros(1),
            timings={"batch": 0.0, "clustering": 0.0, "solve": update, "update": update},
        )


@pytest.mark.parametrize("model", ["tanks", "cancer"])
def test_the_first_update_is_summarized_apart(model, request):
    problem = request.getfixturevalue(model)
    x0 = np.array(problem.x0 if getattr(problem, "x0", None) is not None else problem.x_ub)
    x0 = np.clip(np.where(np.isfinite(x0), x0, 1.0), problem.x_lb, problem.x_ub)
    run = simulate(FirstSlow(problem, 0.25), Plant(problem, problem.w_nominal), x0, n_steps=4)
    s = run_summary(run)
    assert s["update_ms_first"] == pytest.approx(250.0)
    assert s["update_ms_median"] == pytest.approx(1.0)
    assert s["update_ms_max"] == pytest.approx(250.0)
    assert s["n_updates"] == 4
