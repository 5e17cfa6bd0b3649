"""prepare(): a loop on a plant's clock builds before its first update what the fast
solver puts off until first needed, and plans the same bits as without it."""

from __future__ import annotations

import numpy as np
import pytest

import snmpc
from snmpc import ClusteredMPC, NominalMPC
from snmpc.experiment import load_experiment
from snmpc.realtime import run_realtime


def _put_off(tr):
    """What of a transcription's fast solver is not built yet."""
    left = []
    if tr.backend.secondary.function is None:
        left.append("ipopt")
    state = tr.sqp._state
    if state is not None and state.choice.late and state.calls.exact_function is None:
        left.append("exact-hessian sqp")
    return left


def _plans(ctrl, e, n):
    p = e.problem
    plant = snmpc.Plant(p, e.plant_parameters(0, 0))
    x, out = e.initial_state(0, 0), []
    ctrl.reset(3)
    for k in range(n):
        plan = ctrl.plan(x, float(k * e.apply_steps * p.tau))
        out.append(plan.u)
        x = plant.run(x, np.clip(plan.u[: e.apply_steps], p.u_lb, p.u_ub))[-1]
    return np.array(out)


@pytest.mark.parametrize("model", ["cancer", "cartpole"])
def test_prepare_builds_what_was_put_off_and_plans_the_same(model):
    e = load_experiment(model, {"solver": "fast", "n_samples": 6})
    lazy = ClusteredMPC(e.problem, sampler=e.sampler, settings=e.settings)
    eager = ClusteredMPC(e.problem, sampler=e.sampler, settings=e.settings)
    assert "exact-hessian sqp" in _put_off(eager.stochastic.transcription)
    assert "ipopt" in _put_off(eager.stochastic.transcription)
    assert eager.prepare() > 0.0
    assert _put_off(eager.stochastic.transcription) == []
    assert _put_off(eager.batch._local.transcription) == []
    # the choice of Hessian trials over the first updates: the same bits either way
    np.testing.assert_array_equal(_plans(lazy, e, 4), _plans(eager, e, 4))


def test_the_nominal_mpc_prepares_its_fallback():
    e = load_experiment("tanks", {"solver": "fast"})
    ctrl = NominalMPC(e.problem, settings=e.settings)
    assert _put_off(ctrl.nmpc.transcription) == ["ipopt"]
    ctrl.prepare()
    assert _put_off(ctrl.nmpc.transcription) == []


class Recorded(snmpc.ConstantInputs):
    prepared = 0

    def prepare(self) -> float:
        type(self).prepared += 1
        return super().prepare()


def test_a_real_time_run_prepares_its_controller_before_the_loop():
    p = load_experiment("tanks").problem
    from snmpc.examples import tanks

    ctrl = Recorded(p, u=p.u_lb)
    run = run_realtime(ctrl, snmpc.Plant(p), tanks.X0, period_s=2e-3, n_steps=2)
    assert Recorded.prepared == 1 and run.sizes["update"] == 2
