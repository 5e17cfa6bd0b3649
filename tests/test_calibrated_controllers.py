"""The calibrated margins in the controllers: every update chooses its tightening, records
it, and draws on a stream of its own."""

from __future__ import annotations

import numpy as np
import pytest

import snmpc
from snmpc.examples.cancer import experiment as cancer_experiment
from snmpc.examples.tanks import experiment as tanks_experiment

CALIBRATED = dict(margin="calibrated", calibration_rollouts=300, calibration_trials=4, eps_g=0.2)


@pytest.fixture(scope="module", params=["tanks", "cancer"])
def study(request):
    if request.param == "tanks":
        e = tanks_experiment().replace(duration=8.0)
    else:
        e = cancer_experiment().replace(duration=1.0)
    return e.replace(certify_samples=0, n_samples=6, buffer_batches=2, n_clusters=2, **CALIBRATED)


def test_a_calibrated_update_records_its_search(study):
    run = study.run("clustered", 0)
    kappa = run["info_calibration_kappa"].values
    trials = run["info_calibration_trials"].values
    assert np.all(np.isfinite(kappa)) and np.all(kappa >= 0)
    assert np.all((trials >= 1) & (trials <= 4))
    extra = run["info_calibration_extra_solves"].values
    # every trial past the first is an extra solve; the first update also solves a pilot
    np.testing.assert_array_equal(extra[1:], trials[1:] - 1)
    assert extra[0] == trials[0]
    certified = run["info_calibration_certified"].values.astype(bool)
    upper = run["info_calibration_eps_upper"].values
    np.testing.assert_array_equal(certified, upper <= 0.2)
    # a fallback is an uncertified update, and the tightening applied is kappa times S
    fallback = run["info_calibration_fallback"].values.astype(bool)
    assert not np.any(fallback & certified)
    assert np.all(run["info_max_margin"].values >= 0)


def test_calibrating_changes_none_of_the_controllers_other_draws(study):
    """The batch samples of a calibrated controller are those of an uncalibrated one."""
    plain = study.replace(margin="paper").controller("clustered")
    calibrated = study.controller("clustered")
    x0 = study.initial_state(0)
    for ctrl in (plain, calibrated):
        ctrl.reset(7)
        ctrl.plan(x0, 0.0)
    np.testing.assert_array_equal(plain.buffer.data().w, calibrated.buffer.data().w)
    assert calibrated.calibration is not None and plain.calibration is None


def test_every_selector_and_the_nominal_problem_get_a_calibrated_margin():
    """Zero-variance selectors (random, full) and the back-off are calibrated too."""
    e = tanks_experiment().replace(
        duration=4.0, certify_samples=0, n_samples=6, buffer_batches=2, n_clusters=1,
        **CALIBRATED,
    )  # fmt: skip
    for name in ("random", "full", "unsupervised", "backoff_calibrated"):
        run = e.run(name, 1)
        assert "info_calibration_kappa" in run, name
        assert np.all(np.isfinite(run["info_calibration_eps_hat"].values)), name
    with pytest.raises(TypeError, match="does not use the setting 'n_clusters'"):
        snmpc.CalibratedBackoffMPC(e.problem, sampler=e.sampler, n_clusters=3)


def test_bad_calibration_settings_are_refused_in_one_line():
    p = tanks_experiment().problem
    box = snmpc.UniformSampler.relative(p.w_nominal, 0.2)
    for kw, words in [
        ({"calibration_rollouts": 0}, "calibration_rollouts"),
        ({"calibration_beta": 1.5}, "calibration_beta"),
        ({"calibration_trials": 2.5}, "calibration_trials"),
        ({"calibration_rollouts": 10}, "n_rollouts=10 cannot certify"),
        ({"margin": "calibrate"}, "margin"),
    ]:
        with pytest.raises((TypeError, ValueError), match=words) as info:
            snmpc.ClusteredMPC(p, sampler=box, margin="calibrated", **kw)
        assert "\n" not in str(info.value)
