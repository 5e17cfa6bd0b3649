"""The closed loop with outputs: the plant measures, the estimator estimates, the controller acts.

On two models of different fields (a tank process, a chemical reactor), each measuring only
part of its state with noise: the run records the measurements, the estimates and which
state the controller used; the filter's estimates follow the true states; the same seed
gives the same run; a problem without outputs keeps today's exact-state loop.
"""

from __future__ import annotations

import numpy as np
import pytest

import snmpc
from snmpc.examples import cstr, tanks

MODELS = {"tanks": tanks.tanks_problem, "cstr": cstr.cstr_problem}
#: The states each model measures: the lower tank's level; the product and the reactor temperature.
MEASURED = {"tanks": ["h2"], "cstr": ["cB", "TR"]}


def _measuring(pr: snmpc.Problem, names: list[str]) -> snmpc.Problem:
    """``pr`` with the states ``names`` as its measured outputs."""
    return snmpc.Problem(
        states=pr.states, inputs=pr.inputs,
        parameters=dict(zip(pr.parameters, pr.w_nominal.tolist(), strict=True)),
        dynamics=lambda x, u, w: pr.f(x, u, w),
        stage_cost=lambda x, u, w, u_prev: pr.stage(x, u, w, u_prev),
        terminal_cost=lambda x, w: pr.terminal(x, w),
        path_constraints=(lambda x, u, w: pr.constraints(x, u, w)) if pr.nc else None,
        constraint_names=pr.constraint_names if pr.nc else None,
        tau=pr.tau, horizon=pr.horizon, u_lb=pr.u_lb, u_ub=pr.u_ub, x_lb=pr.x_lb.tolist(),
        x_ub=pr.x_ub.tolist(), x_scale=pr.x_scale.tolist(), u_scale=pr.u_scale.tolist(),
        substeps=pr.substeps, positive_parameters=pr.positive_parameters, name=pr.name,
        outputs=names,
    )  # fmt: skip


@pytest.fixture(params=sorted(MODELS))
def model(request):
    pr = MODELS[request.param]()
    return pr, _measuring(pr, MEASURED[request.param])


def _x0(pr):
    lb = np.where(np.isfinite(pr.x_lb), pr.x_lb, 0.0)
    return np.maximum(lb, 0.5 * pr.x_scale)


def _run(pr, seed=0, **kw):
    idx = [pr.states.index(n) for n in pr.output_names]
    std = 0.02 * pr.x_scale[idx]
    plant = snmpc.Plant(pr, w=1.05 * pr.w_nominal, measurement_std=std)
    return snmpc.simulate(snmpc.NominalMPC(pr), plant, x0=_x0(pr), n_steps=12, seed=seed, **kw)


def test_the_loop_records_measurements_estimates_and_the_state_it_used(model):
    pr, measured = model
    x0 = _x0(pr)
    j = pr.states.index(measured.output_names[0])
    prior = x0 * np.where(np.arange(pr.nx) == j, 1.0, 1.3)  # wrong where unmeasured
    run = _run(measured, x0_estimate=prior)
    assert run.attrs["controlled_state"] == "estimated"
    assert "ExtendedKalmanFilter" in run.attrs["estimator"]
    assert run["y"].shape == (13, measured.ny) and run["x_estimate"].shape == (13, pr.nx)
    X, XH, Y = run["x"].values, run["x_estimate"].values, run["y"].values
    # the measurement is the measured state plus noise of the plant's size
    noise = Y[:, 0] - X[:, j]
    assert 0 < np.std(noise) < 0.1 * pr.x_scale[j]
    # the estimate of the measured state stays within the noise's reach of the truth,
    # and the estimates as a whole end nearer the truth than the prior was
    assert np.max(np.abs(XH[:, j] - X[:, j])) < 0.1 * pr.x_scale[j]
    err0 = np.linalg.norm((prior - X[0]) / pr.x_scale)
    err_end = np.linalg.norm((XH[-1] - X[-1]) / pr.x_scale)
    assert err_end < err0
    # the controller acted on the estimate: with the exact state its inputs differ
    exact = snmpc.simulate(
        snmpc.NominalMPC(pr), snmpc.Plant(pr, w=1.05 * pr.w_nominal), x0=x0, n_steps=12, seed=0
    )
    assert exact.attrs["controlled_state"] == "true" and "y" not in exact
    assert not np.allclose(exact["u"].values, run["u"].values)


def test_the_same_seed_gives_the_same_noisy_run_and_another_seed_another(model):
    _, measured = model
    a, b, c = _run(measured, seed=3), _run(measured, seed=3), _run(measured, seed=4)
    np.testing.assert_array_equal(a["y"].values, b["y"].values)
    np.testing.assert_array_equal(a["u"].values, b["u"].values)
    assert not np.array_equal(a["y"].values, c["y"].values)


def test_an_estimator_of_ones_own_is_used_and_a_bad_one_refused(model):
    pr, measured = model

    class Frozen:
        """Always the prior: the controller never sees the plant move."""

        def reset(self, x0, seed):
            self.x = np.asarray(x0, dtype=float)

        def estimate(self, y, u, t):
            return self.x

    run = _run(measured, estimator=Frozen())
    np.testing.assert_array_equal(run["x_estimate"].values, np.tile(_x0(pr), (13, 1)))
    with pytest.raises(TypeError):
        _run(measured, estimator=object())
    with pytest.raises(ValueError, match="has no outputs"):
        snmpc.simulate(
            snmpc.NominalMPC(pr), snmpc.Plant(pr), x0=_x0(pr), n_steps=2,
            estimator=Frozen(),
        )  # fmt: skip
    with pytest.raises(ValueError, match="measurement_std needs outputs"):
        snmpc.Plant(pr, measurement_std=[0.1])
    with pytest.raises(ValueError, match="measurement_std must be >= 0"):
        snmpc.Plant(measured, measurement_std=[-0.1] * measured.ny)
