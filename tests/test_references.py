"""The reference controllers: the oracle told each plant's parameters, constant inputs."""

from __future__ import annotations

import numpy as np
import pytest

import snmpc
from snmpc.examples.cancer import experiment as cancer_experiment
from snmpc.examples.tanks import experiment as tanks_experiment
from snmpc.experiment import load_experiment


@pytest.fixture(scope="module", params=["tanks", "cancer"])
def study(request):
    if request.param == "tanks":
        return tanks_experiment().replace(duration=20.0, certify_samples=0)
    return cancer_experiment().replace(duration=2.0, certify_samples=0)


def test_the_oracle_plans_with_the_true_plant_of_each_run(study):
    oracle = study.controller("oracle")
    assert isinstance(oracle, snmpc.OracleMPC) and oracle.name == "oracle"
    for index in (0, 1):
        run = study.run(oracle, index, seed=3)
        w = study.plant_parameters(index, seed=3)
        np.testing.assert_array_equal(oracle.w, w)
        # its first plan is the deterministic problem solved at the true parameters
        nmpc = snmpc.nmpc.DeterministicNMPC(
            study.problem,
            rho=study.rho,
            penalty=study.stochastic_penalty,  # the oracle's: exact, see below
            solver=study.solver,
        )
        first = nmpc.solve(study.initial_state(index, seed=3), w)
        np.testing.assert_allclose(run["u"].values[0], first.u[0], rtol=1e-6, atol=1e-8)
    assert not np.allclose(oracle.w, study.problem.w_nominal)


@pytest.mark.parametrize(("model", "duration"), [("tanks", 60.0), ("cartpole", 1.0)])
def test_the_studys_oracle_does_not_ride_over_the_bound(model, duration):
    """With the quadratic slack penalty of the deterministic problems the clairvoyant MPC
    keeps a little slack on its active constraint and violates it by a hair; the study's
    oracle solves with the exact (linear) penalty: no violation, at nearly the same cost."""
    e = load_experiment(model).replace(duration=duration, certify_samples=0, solver="fast")
    assert e.deterministic_penalty == "quadratic" and e.stochastic_penalty == "linear"
    quadratic = snmpc.OracleMPC(e.problem, settings=e.settings)
    try:
        hair = e.metrics_of(e.run(quadratic, 0))
    finally:
        quadratic.close()
    exact = e.metrics_of(e.run("oracle", 0))
    assert hair["violated"] == 1.0 and hair["max_violation"] < 1000 * e.violation_tol
    assert exact["violated"] == 0.0
    assert exact["closed_loop_cost"] == pytest.approx(hair["closed_loop_cost"], rel=1e-3)


def test_a_controller_that_is_not_clairvoyant_is_told_nothing(study):
    assert not isinstance(study.controller("nominal"), snmpc._controller.Clairvoyant)
    assert isinstance(study.controller("oracle"), snmpc._controller.Clairvoyant)


def test_constant_inputs_apply_the_same_inputs_whatever_the_state(study):
    p = study.problem
    u = (np.asarray(p.u_lb) + np.asarray(p.u_ub)) / 2
    study2 = study.replace(
        controllers={
            "constant": lambda e, n: snmpc.ConstantInputs(e.problem, u=u, apply_steps=e.apply_steps)
        }
    )
    run = study2.run("constant", 0)
    np.testing.assert_array_equal(run["u"].values, np.repeat(u[None, :], run.sizes["step"], 0))
    with pytest.raises(ValueError, match="u"):
        snmpc.ConstantInputs(p, u=np.asarray(p.u_ub) + 1.0)
    with pytest.raises(ValueError, match="u"):
        snmpc.ConstantInputs(p, u=[np.nan] * p.nu)


def test_every_summary_gives_the_cost_gap_to_the_oracle(tmp_path):
    from snmpc.experiment import run_campaign, summarize

    e = tanks_experiment().replace(duration=10.0, certify_samples=0)
    out = tmp_path / "c"
    run_campaign(e, ["oracle", "nominal"], 3, out, progress=False)
    summary = summarize(out, write=False)["controllers"]
    costs = {
        c: np.array([snmpc.run_summary(e.run(c, i))["closed_loop_cost"] for i in range(3)])
        for c in ("oracle", "nominal")
    }
    gap = costs["nominal"] - costs["oracle"]
    assert summary["nominal"]["oracle_gap_n"] == 3
    assert summary["nominal"]["oracle_gap_median"] == pytest.approx(np.median(gap), rel=1e-9)
    low, high = summary["nominal"]["oracle_gap_median_ci95"]
    assert low <= np.median(gap) <= high
    assert summary["oracle"]["oracle_gap_median"] == 0.0


def test_a_controller_of_ones_own_added_since_keeps_a_stored_study_resumable(tmp_path):
    """The runs stored do not depend on a controller added to the experiment later; a
    stored one whose code changed still makes the folder another study."""
    from snmpc.experiment import run_campaign

    e = tanks_experiment().replace(duration=4.0, certify_samples=0)
    out = tmp_path / "c"
    run_campaign(e, ["nominal"], 1, out, progress=False)
    more = e.replace(
        controllers={"constant": lambda e, n: snmpc.ConstantInputs(e.problem, u=[0.5])}
    )
    run_campaign(more, ["nominal", "constant"], 1, out, resume=True, progress=False)
    other = e.replace(
        controllers={"constant": lambda e, n: snmpc.ConstantInputs(e.problem, u=[0.2])}
    )
    with pytest.raises(ValueError, match="controllers_code"):
        run_campaign(other, ["nominal", "constant"], 1, out, resume=True, progress=False)
