"""The cancer study's presets and its constant reference policy.

The ``long_horizon`` preset is the reading under which a controller has something to
decide: on a patient whose immunity does not clear the tumor, the MPC told the patient's
parameters gives chemotherapy and beats both constant policies, where with the paper's
2-day horizon the MPC loses to the constant policy.
"""

from __future__ import annotations

import numpy as np

import snmpc
from snmpc._simulate import closed_loop_cost
from snmpc.examples import cancer as cm


def _no_therapy(e: snmpc.Experiment, n_jobs: int) -> snmpc.ConstantInputs:
    return snmpc.ConstantInputs(e.problem, u=[0.0, 0.0], name="none", apply_steps=e.apply_steps)


def test_every_preset_loads_and_the_long_horizon_is_the_one_documented():
    for name in cm.PRESETS:
        study = cm.experiment(preset=name)
        assert study.parameters["preset"] == name
        assert "constant" in study.controller_names
    study = cm.experiment(preset="long_horizon")
    assert study.problem.horizon == 50 and study.problem.tau == cm.TAU  # 10 days
    assert study.rho == 1e7
    assert study.parameters["u_weights"] == [1.0, 1.0]  # |u| = u1 + u2 as written
    # everything else is the paper's
    assert study.parameters["rho_f"] == 1000.0 and study.parameters["rho_u"] == 1.0
    assert study.apply_steps == 5 and study.duration == 40.0


def test_the_constant_policy_is_a_controller_of_the_study():
    study = cm.experiment(preset="paper").replace(duration=2.0, certify_samples=0)
    run = study.run("constant", 0)
    u = run["u"].values
    assert u.shape == (10, 2)
    np.testing.assert_array_equal(u, np.tile(cm.CONSTANT_U, (10, 1)))
    assert run.attrs["run"] == 0


def _runs(preset: str, controllers: tuple[str, ...], index: int | None) -> dict:
    study = cm.experiment(preset=preset).replace(certify_samples=0)
    study = study.replace(controllers={**study.controllers, "none": _no_therapy})
    return {c: study.run(c, index) for c in controllers}


def test_under_the_long_horizon_chemotherapy_pays_on_a_patient_immunity_does_not_cure():
    """Run 4 of study seed 0: without therapy its tumor grows (x1(40) > 1); the MPC told
    its parameters (``oracle``) waits, then gives chemotherapy, and beats both constant
    policies: full immunotherapy without chemotherapy, and no therapy."""
    runs = _runs("long_horizon", ("oracle", "constant", "none"), 4)
    oracle, constant, none = runs["oracle"], runs["constant"], runs["none"]
    assert bool(oracle["success"].all())
    assert none["x"].values[-1, 0] > 1.0  # immunity alone does not cure this patient
    u2 = oracle["u"].values[:, 1]
    on = np.flatnonzero(u2 > 0.1)
    assert on.size > 0  # it gives chemotherapy ...
    assert oracle["step"].values[on[0]] > 5.0  # ... not from the start ...
    assert constant["u"].values[:, 1].max() == 0.0  # ... where the constant policy does not
    cost = {k: closed_loop_cost(r) for k, r in runs.items()}
    assert cost["oracle"] < 0.75 * cost["constant"]  # and it beats both clearly
    assert cost["oracle"] < 0.1 * cost["none"]
    assert oracle["u"].values[:, 0].mean() < 2.5  # with less immunotherapy than u1 = 5


def test_with_the_papers_horizon_the_mpc_loses_to_the_constant_policy():
    """What the long horizon changes: with N = 10 (2 days) the MPC on the nominal patient
    (who is its model: the oracle) gives chemotherapy from the start and ends with a higher
    closed-loop cost than the constant policy (myopia)."""
    runs = _runs("relative", ("nominal", "constant"), None)
    assert runs["nominal"]["u"].values[:5, 1].max() > 0.1
    assert closed_loop_cost(runs["nominal"]) > closed_loop_cost(runs["constant"])
