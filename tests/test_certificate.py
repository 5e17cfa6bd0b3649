"""The chance-constraint certificate of a plan, on the cancer and tanks models.

Its count of violating samples is checked against rollouts written out sample by
sample, its bound against the closed form and against the true probability of a plan
(estimated on many samples), and its place in a run: the run is the same with or
without it, and its figures reach the summaries.
"""

from __future__ import annotations

import functools
import math

import casadi as ca
import numpy as np
import pytest

import snmpc
from snmpc import Certificate
from snmpc._certificate import certificate_rng, clopper_pearson_upper, samples_to_certify
from snmpc.examples import cancer, tanks

STUDIES = {
    "cancer": cancer.experiment(preset="paper"),
    "tanks": tanks.experiment(duration=40.0),
}


@pytest.fixture(params=sorted(STUDIES))
def study(request) -> snmpc.Experiment:
    return STUDIES[request.param]


@functools.cache
def _plan(name: str) -> tuple[np.ndarray, np.ndarray]:
    """A state and an input sequence from the nominal MPC's closed loop that violate on
    some of the sampled models and not on others (the case that tests the count)."""
    study = STUDIES[name]
    p = study.problem
    run = study.replace(certify_samples=0).run("nominal", 0)
    x, u = run["x"].values, run["u"].values
    probe = Certificate(p, study.sampler, n_samples=200)
    best, chosen = 1.0, None
    for k in range(0, u.shape[0] - p.horizon + 1, study.apply_steps):
        eps_hat = probe.check(x[k], u[k : k + p.horizon], np.random.default_rng(0))["eps_hat"]
        if abs(eps_hat - 0.4) < best:
            best, chosen = abs(eps_hat - 0.4), (x[k], u[k : k + p.horizon])
    assert chosen is not None and best < 0.3, f"no plan of {name} violates on some samples"
    return chosen


def _violates(problem: snmpc.Problem, x0, U, w, tol: float) -> bool:
    x = np.asarray(x0, dtype=float)
    for k in range(problem.horizon):
        x = np.asarray(problem.step(x, U[k], w)).ravel()
        g = np.asarray(problem.constraints(x, U[k], w)).ravel()
        if not np.all(g <= tol):
            return True
    return False


@pytest.mark.parametrize("n", [1, 10, 29, 100])
def test_the_bound_with_no_violation_has_its_closed_form(n):
    assert clopper_pearson_upper(0, n, 0.95) == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-9)
    assert clopper_pearson_upper(n, n, 0.95) == 1.0


@pytest.mark.parametrize(("eps", "beta"), [(0.1, 0.05), (0.05, 0.01), (0.2, 0.1), (0.01, 0.01)])
def test_the_sample_size_that_certifies_eps_with_no_violation(eps, beta):
    n = samples_to_certify(eps, beta)
    assert n == math.ceil(math.log(1 / beta) / math.log(1 / (1 - eps)))
    assert clopper_pearson_upper(0, n, 1 - beta) <= eps
    assert clopper_pearson_upper(0, n - 1, 1 - beta) > eps


def test_the_count_is_that_of_rollouts_sample_by_sample(study):
    p = study.problem
    x0, U = _plan(study.name)
    cert = Certificate(p, study.sampler, n_samples=40, eps=study.eps_g)
    verdict = cert.check(x0, U, np.random.default_rng(5))
    W = study.sampler.sample(np.random.default_rng(5), 40)
    k = sum(_violates(p, x0, U, w, cert.tol) for w in W)
    assert verdict["eps_hat"] == k / 40
    assert verdict["eps_upper"] == pytest.approx(clopper_pearson_upper(k, 40, 0.95))
    assert verdict["certified"] == float(verdict["eps_upper"] <= study.eps_g)
    assert 0 < k < 40, "the nominal plan should violate on some samples, not all"


def test_the_bound_covers_the_plans_true_violation_probability(study):
    p = study.problem
    x0, U = _plan(study.name)
    reference = Certificate(p, study.sampler, n_samples=20_000)
    p_true = reference.check(x0, U, np.random.default_rng(0))["eps_hat"]
    cert = Certificate(p, study.sampler, n_samples=50, beta=0.1)
    rng = np.random.default_rng(1)
    verdicts = [cert.check(x0, U, rng) for _ in range(300)]
    covered = np.mean([v["eps_upper"] >= p_true for v in verdicts])
    assert covered >= 0.87  # at least 1 - beta = 0.9, less the Monte Carlo error
    assert np.mean([v["eps_hat"] for v in verdicts]) == pytest.approx(p_true, abs=0.03)


def test_a_run_is_the_same_with_its_certificate_and_records_it(study):
    p = study.problem
    cert = study.certificate()
    assert cert is not None and cert.n_samples == study.certify_samples
    ctrl = study.controller("clustered")
    plant = snmpc.Plant(p, study.plant_parameters(0))
    args = (ctrl, plant, study.initial_state(0))
    kw = {"n_steps": 6, "apply_steps": study.apply_steps, "seed": 4}
    with_cert = snmpc.simulate(*args, **kw, certificate=cert)
    without = snmpc.simulate(*args, **kw)
    np.testing.assert_array_equal(with_cert["u"].values, without["u"].values)
    assert "cert_eps_hat" not in without
    # the first update's certificate: the first plan, on the first draws of its generator
    ctrl.reset(4)
    plan = ctrl.plan(study.initial_state(0), 0.0, u_prev=with_cert["u_init"].values)
    first = cert.check(study.initial_state(0), plan.u, certificate_rng(4))
    assert with_cert["cert_eps_hat"].values[0] == first["eps_hat"]
    assert with_cert["cert_eps_upper"].values[0] == first["eps_upper"]
    assert with_cert.attrs["cert_samples"] == cert.n_samples
    s = snmpc.run_summary(with_cert)
    upper = with_cert["cert_eps_upper"].values
    assert s["certificate_checks"] == with_cert.sizes["update"]
    assert s["certified_updates"] == int(np.sum(upper <= study.eps_g))
    assert s["cert_eps_hat_mean"] == pytest.approx(np.mean(with_cert["cert_eps_hat"].values))
    assert snmpc.run_summary(without)["certificate_checks"] == 0
    assert math.isnan(snmpc.run_summary(without)["cert_eps_upper_mean"])


def test_an_experiment_can_turn_it_off(study):
    off = study.replace(certify_samples=0)
    assert off.certificate() is None
    run = off.run("nominal", 0)
    assert "cert_eps_hat" not in run and "certify_samples" in off.to_dict()


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"n_samples": 0}, ValueError, "n_samples"),
        ({"n_samples": 2.5}, TypeError, "n_samples"),
        ({"beta": 1.0}, ValueError, "beta"),
        ({"eps": 0.0}, ValueError, "eps"),
        ({"tol": -1.0}, ValueError, "tol"),
    ],
)
def test_bad_settings_are_refused(study, kwargs, error, match):
    with pytest.raises(error, match=match):
        Certificate(study.problem, study.sampler, **kwargs)


def test_bad_use_is_refused_before_the_run(study):
    other = STUDIES["tanks" if study.problem is STUDIES["cancer"].problem else "cancer"]
    cert = Certificate(other.problem, other.sampler)
    plant = snmpc.Plant(study.problem, study.problem.w_nominal)
    with pytest.raises(ValueError, match="certificate is built on problem"):
        snmpc.simulate(
            study.controller("nominal"),
            plant,
            study.initial_state(0),
            n_steps=1,
            certificate=cert,
        )
    with pytest.raises(TypeError, match="certificate must be"):
        snmpc.simulate(
            study.controller("nominal"),
            plant,
            study.initial_state(0),
            n_steps=1,
            certificate="yes",
        )
    own = Certificate(study.problem, study.sampler)
    with pytest.raises(ValueError, match="plan to certify"):
        own.check(study.initial_state(0), np.zeros((1, study.problem.nu)), np.random.default_rng())
    with pytest.raises(ValueError, match="certify_samples"):
        study.replace(certify_samples=-1)
    with pytest.raises(ValueError, match="certify_beta"):
        study.replace(certify_beta=0.0)


def test_a_sample_on_which_the_model_blows_up_counts_against_the_plan():
    # x' = -w sqrt(x): finite after the first step, NaN once x has gone negative
    p = snmpc.Problem(
        name="drain",
        states=["x"],
        inputs=["u"],
        parameters={"w": 1.0},
        dynamics=lambda x, u, w: -w[0] * ca.sqrt(x[0]) + u[0],
        stage_cost=lambda x, u, w: u[0] ** 2,
        path_constraints=lambda x, u, w: -1.0 - x[0],  # never binding while finite
        tau=1.0,
        horizon=4,
        u_lb=[0.0],
        u_ub=[1.0],
    )
    fast = snmpc.UniformSampler([5.0], [6.0])  # drains past zero within the horizon
    cert = Certificate(p, fast, n_samples=10)
    verdict = cert.check(np.array([4.0]), np.zeros((4, 1)), np.random.default_rng(0))
    assert verdict["eps_hat"] == 1.0 and verdict["certified"] == 0.0


def test_a_controller_of_another_horizon_gets_a_certificate_of_its_own(study):
    short = study.problem.horizon - 2
    cert = study.certificate(short)
    assert cert.problem.horizon == short and study.certificate(short) is cert
    assert study.certificate() is not cert
    ctrl = snmpc.NominalMPC(study.problem.with_horizon(short))
    run = study.run(ctrl, 0)
    assert run.sizes["update"] == int(np.sum(np.isfinite(run["cert_eps_upper"].values)))


def test_the_peaks_count_what_check_counts(study):
    p = study.problem
    x0, U = _plan(study.name)
    cert = Certificate(p, study.sampler, n_samples=50, eps=study.eps_g)
    W = cert.sampler.sample(np.random.default_rng(8), 50)
    peaks = cert.peaks(x0, U, W)
    assert peaks.shape == (50, p.nc)
    for i in range(5):
        _, g = _reference_peaks(p, x0, U, W[i])
        np.testing.assert_allclose(peaks[i], g, rtol=1e-9, atol=1e-12)
    k = cert.count(peaks)
    assert k == round(cert.check(x0, U, np.random.default_rng(8))["eps_hat"] * 50)
    blown = peaks.copy()
    blown[0] = np.nan  # a model that blew up violates
    assert cert.count(blown) == k + (0 if k and not np.all(peaks[0] <= cert.tol) else 1)


def _reference_peaks(problem, x0, U, w):
    x, best = np.asarray(x0, dtype=float), None
    for k in range(problem.horizon):
        x = np.asarray(problem.step(x, U[k], w)).ravel()
        g = np.asarray(problem.constraints(x, U[k], w)).ravel()
        best = g if best is None else np.maximum(best, g)
    return x, best
