"""Experiment: the paper's defaults, validation that names the bad value, seed streams,
controllers of one's own, and pickling -- on the tanks process and the bioreactor file."""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import cloudpickle
import numpy as np
import pytest
import xarray as xr

import snmpc
from snmpc.clustering import SupervisedSelector
from snmpc.examples import tanks
from snmpc.experiment import Experiment, Metric, load_experiment, run_campaign

ROOT = Path(__file__).resolve().parents[1]
STUDY = f"{ROOT / 'tests' / 'studies' / 'bioreactor.py'}:experiment"


def _models():
    return {"tanks": tanks.experiment(duration=20.0), "bioreactor": load_experiment(STUDY)}


MODELS = _models()


@pytest.fixture(params=sorted(MODELS))
def study(request) -> Experiment:
    return MODELS[request.param]


def _kw(study: Experiment, **over):
    kw = {
        "problem": study.problem,
        "x0": study.x0,
        "duration": study.duration,
        "apply_steps": study.apply_steps,
        "plants": study.plants,
        "sampler": study.sampler,
    }
    kw.update(over)
    return kw


def test_controller_settings_default_to_the_papers(study):
    e = Experiment(**_kw(study))
    assert (e.n_clusters, e.n_samples, e.buffer_batches) == (3, 25, 4)
    assert (e.eps_j, e.eps_g, e.rho) == (0.1, 0.1, 10.0)
    assert (e.deterministic_penalty, e.stochastic_penalty, e.slack) == (
        "quadratic",
        "linear",
        "vector",
    )
    assert e.solver == "ipopt" and e.name == study.problem.name and e.run_label == "run"
    assert e.n_steps == math.ceil(study.duration / study.problem.tau - 1e-9)
    json.dumps(e.to_dict())  # plain JSON
    assert e.to_dict() == Experiment(**_kw(study)).to_dict()
    assert e.to_dict() != e.replace(rho=11.0).to_dict()
    assert (e.buffer_reading, e.standardize, e.margin) == ("current", True, "paper")
    assert e.n_init == 10
    # a setting added later is left out of the record at its default: a campaign stored
    # before it existed keeps its identity; set, it is recorded
    assert "n_init" not in e.to_dict() and e.replace(n_init=3).to_dict()["n_init"] == 3


def test_the_readings_reach_the_controllers(study):
    e = study.replace(buffer_reading="previous", standardize=False, slack="stepwise", n_init=2)
    for name in ("clustered", "unsupervised", "full", "random"):
        ctrl = e.controller(name)
        assert ctrl.buffer_reading == "previous", name
        assert ctrl.stochastic.transcription.n_slack == e.problem.horizon, name
        if name in ("clustered", "unsupervised"):
            assert ctrl.selector.standardize is False, name
            assert ctrl.selector.n_init == 2, name


def _bad(study):
    nx, nw = study.problem.nx, study.problem.nw
    return [
        ({"x0": [0.1] * (nx + 1)}, ValueError, f"x0 must have length {nx}"),
        ({"x0": [math.nan] * nx}, ValueError, "x0 must be finite"),
        ({"duration": 0.0}, ValueError, "duration must be > 0"),
        ({"duration": 1e300}, ValueError, "too long to simulate"),
        ({"apply_steps": study.problem.horizon + 1}, ValueError, "exceeds the horizon"),
        ({"apply_steps": 1.5}, TypeError, "apply_steps must be an integer"),
        ({"plants": snmpc.UniformSampler([0.1], [0.2])}, ValueError, f"the problem has {nw}"),
        ({"sampler": lambda rng, n: np.ones((n, nw + 1))}, ValueError, "sampler: <lambda>"),
        ({"sampler": "gauss"}, TypeError, "sampler must be a sampler"),
        ({"n_clusters": 9, "n_samples": 2, "buffer_batches": 2}, ValueError, "n_clusters=9"),
        ({"eps_g": 1.0}, ValueError, "eps_g must lie in (0, 1)"),
        ({"rho": -1.0}, ValueError, "rho must be >= 0"),
        ({"slack": "matrix"}, ValueError, "unknown slack 'matrix'"),
        ({"solver": "nope"}, ValueError, "unknown solver 'nope'"),
        ({"u_prev": [99.0] * study.problem.nu}, ValueError, "u_prev"),
        ({"metrics": [3]}, TypeError, "a metric must be a Metric or a callable"),
        ({"metrics": {"closed_loop_cost": len}}, ValueError, "taken by a built-in figure"),
        ({"metrics": [Metric("m", len), Metric("m", len)]}, ValueError, "metric name 'm' repeats"),
        ({"controllers": {"nominal": lambda e, n: None}}, ValueError, "built-in controller's"),
        ({"controllers": {"mine": 3}}, TypeError, "factory must be callable"),
        ({"typical_by": "happiness"}, ValueError, "typical_by 'happiness' is not a metric"),
        ({"labels": {"x": 3}}, TypeError, "labels must map names to strings"),
        ({"run_label": ""}, TypeError, "run_label must be a non-empty string"),
        ({"labels": {"Tcc": "coolant"}}, ValueError, "labels names 'Tcc', which is no state"),
        ({"units": {"nope": "K"}}, ValueError, "units names 'nope'"),
        ({"violation_tol": 0.0}, ValueError, "violation_tol must be > 0"),
        ({"buffer_reading": "last"}, ValueError, "unknown buffer_reading 'last'"),
        ({"standardize": "no"}, TypeError, "standardize must be a bool"),
        ({"n_init": 0}, ValueError, "n_init must be >= 1, got 0"),
        ({"n_init": 2.5}, TypeError, "n_init must be an integer, got 2.5"),
        ({"certify_samples": -1}, ValueError, "certify_samples must be >= 0"),
        ({"certify_beta": 1.0}, ValueError, "certify_beta must lie in (0, 1)"),
        ({"margin": "chebyshev"}, ValueError, "unknown margin 'chebyshev'"),
    ]


def test_bad_values_are_refused_with_their_name(study):
    for over, exc, match in _bad(study):
        with pytest.raises(exc, match=match.replace("(", r"\(").replace(")", r"\)")):
            Experiment(**_kw(study, **over))


def test_an_initial_state_outside_the_state_bounds_is_refused():
    e = load_experiment(STUDY)  # biomass and substrate are >= 0
    with pytest.raises(
        ValueError, match=r"x0\[1\]=-0.1 of 'substrate' is outside its state bounds"
    ):
        e.replace(x0=[2.0, -0.1])


def test_simulate_warns_of_an_initial_state_outside_the_state_bounds():
    e = load_experiment(STUDY)
    ctrl = e.controller("nominal")
    with pytest.warns(UserWarning, match=r"x0\[1\]=-0.1 of 'substrate' is outside"):
        snmpc.simulate(ctrl, snmpc.Plant(e.problem), [2.0, -0.1], n_steps=1)


def test_bad_metrics_fail_with_their_name():
    with pytest.raises(ValueError, match="metric name must be a plain name"):
        Metric("final level", len)
    with pytest.raises(TypeError, match="metric 'final': fn must be callable"):
        Metric("final", 3)
    m = Metric("words", lambda run: "many")
    with pytest.raises(TypeError, match="metric 'words' must return a real number, got str"):
        m(xr.Dataset())


def test_streams_pair_the_runs_and_are_independent(study):
    e = study
    w = [e.plant_parameters(i, seed=2) for i in range(3)]
    assert not np.array_equal(w[0], w[1])
    np.testing.assert_array_equal(w[1], e.plant_parameters(1, seed=2))
    np.testing.assert_array_equal(e.plant_parameters(None), e.problem.w_nominal)
    # the controllers' belief has its own stream: changing it changes no true plant
    other = e.replace(sampler=snmpc.UniformSampler.relative(e.problem.w_nominal, 0.01))
    np.testing.assert_array_equal(other.plant_parameters(1, seed=2), w[1])
    assert not np.array_equal(e.plant_parameters(1, seed=3), w[1])


def test_initial_states_drawn_per_run_from_their_own_stream(study):
    p = study.problem
    center = np.asarray(study.x0)

    def near(rng, n):
        return center * rng.uniform(0.9, 1.1, size=(n, p.nx))

    e = study.replace(x0=near, n_samples=3, buffer_batches=1, n_clusters=1)
    x = [e.initial_state(i, seed=1) for i in range(3)]
    assert not np.allclose(x[0], x[1])
    np.testing.assert_array_equal(e.initial_state(None, seed=1), x[0])  # nominal: run 0's
    np.testing.assert_array_equal(e.plant_parameters(2, 1), study.plant_parameters(2, 1))
    runs = {c: e.run(c, 2, seed=1) for c in ("nominal", "clustered")}
    for r in runs.values():  # the same start under every controller
        np.testing.assert_array_equal(r["x"].values[0], x[2])
    with pytest.raises(ValueError, match=r"x0: <lambda>.*returned shape"):
        e.replace(x0=lambda rng, n: np.ones((n, p.nx + 1)))


def test_a_controller_of_ones_own_runs_in_a_campaign(tmp_path, study):
    def single_cluster(e, n_jobs):
        return snmpc.ScenarioMPC(
            e.problem,
            SupervisedSelector(1),
            sampler=e.sampler,
            n_samples=3,
            buffer_batches=1,
            rho=e.rho,
            n_jobs=n_jobs,
            name="one_cluster",
        )

    e = study.replace(controllers={"one_cluster": single_cluster})
    assert e.controller_names[-1] == "one_cluster"
    summary = run_campaign(e, ["nominal", "one_cluster"], 2, tmp_path, progress=False)
    assert summary["controllers"]["one_cluster"]["n_runs"] == 2
    with pytest.raises(TypeError, match="returned int, not a controller"):
        e.replace(controllers={"broken": lambda e, n: 3}).controller("broken")


def test_replace_changes_the_horizon_through_the_problem(study):
    e = study.replace(horizon=6, apply_steps=1)
    assert e.problem.horizon == 6 and study.problem.horizon != 6
    with pytest.raises(ValueError, match="exceeds the horizon"):
        study.replace(horizon=1, apply_steps=2)


def test_an_experiment_pickles_and_runs_the_same(study):
    e = study.replace(n_samples=3, buffer_batches=1, n_clusters=1)
    back = pickle.loads(cloudpickle.dumps(e))
    assert back.to_dict() == e.to_dict()
    a, b = e.run("clustered", 1, seed=4), back.run("clustered", 1, seed=4)
    np.testing.assert_array_equal(a["u"].values, b["u"].values)
    assert e.metrics_of(a)["closed_loop_cost"] == back.metrics_of(b)["closed_loop_cost"]


def test_load_experiment_applies_parameters_to_factories_and_objects():
    made = load_experiment(f"{STUDY.rpartition(':')[0]}:make", {"spread": 0.05, "rho": 7.0})
    assert made.rho == 7.0 and "0.475" in repr(made.plants)  # mu_max 0.5 (1 - 0.05)
    assert made.source["parameters"] == {"spread": 0.05, "rho": 7.0}
    assert made.source["sha256"] and Path(made.source["path"]).is_file()
    with pytest.raises(TypeError, match="unknown parameter 'spread'.*an experiment object"):
        load_experiment(STUDY, {"spread": 0.05})  # an object has no parameters of its own
    with pytest.raises(
        TypeError, match=r"unknown parameter 'sprad'.*:make takes n_samples, spread"
    ):
        load_experiment(f"{STUDY.rpartition(':')[0]}:make", {"sprad": 0.05})
    t = load_experiment("tanks", {"spread": 0.1, "n_clusters": 2})
    assert t.n_clusters == 2 and t.parameters["spread"] == 0.1


def test_plants_that_change_a_parameters_sign_are_refused(study):
    p = study.problem
    signed = snmpc.UniformSampler(-p.w_nominal, 2 * p.w_nominal)
    with pytest.raises(ValueError, match=r"plants: .* drew \w+=-?[\d.e-]+ <= 0.*positive_par"):
        study.replace(plants=signed)
    with pytest.raises(ValueError, match=r"sampler: .* drew"):
        study.replace(sampler=signed)


def test_the_violation_tolerance_is_the_experiments(tmp_path):
    e = load_experiment(STUDY)
    run = e.run("nominal", 0)
    assert run.attrs["violation_tol"] == 1e-4
    c = run["c"].values.max()
    assert c > 1e-4  # the nominal MPC leaves substrate above its limit in run 0
    loose = e.replace(violation_tol=2 * c)
    run_loose = loose.run("nominal", 0)
    assert run_loose.attrs["violation_tol"] == 2 * c
    assert snmpc.run_summary(run)["violated"] == 1.0
    assert snmpc.run_summary(run_loose)["violated"] == 0.0
    np.testing.assert_array_equal(run["u"].values, run_loose["u"].values)


def test_updates_that_relax_a_constraint_are_counted(tmp_path):
    e = load_experiment(STUDY)
    run = e.run("nominal", 0)
    s = snmpc.run_summary(run)
    slack = run["slack_max"].values
    assert s["slack_updates"] == int(np.sum(slack > e.violation_tol)) and s["slack_updates"] > 0
    assert s["slack_max"] == slack.max()
    summary = run_campaign(e, ["nominal"], 2, tmp_path, progress=False)
    total = sum(snmpc.run_summary(e.run("nominal", i))["slack_updates"] for i in range(2))
    assert summary["controllers"]["nominal"]["slack_updates"] == total


def test_metric_errors_name_the_metric():
    def bad(run):
        return {}["x"]

    with pytest.raises(RuntimeError, match="metric 'bad' raised KeyError: 'x'"):
        Metric("bad", bad)(xr.Dataset())


def test_the_presentation_is_one_record_and_its_fields_are_shortcuts(study):
    from snmpc.experiment import Presentation

    state = study.problem.states[0]
    shown = Presentation(description="d", labels={state: "S"}, time_unit="h", run_label="unit")
    a = Experiment(**_kw(study), presentation=shown)
    b = Experiment(**_kw(study), description="d", labels={state: "S"}, time_unit="h",
                   run_label="unit")  # fmt: skip
    assert a.presentation == b.presentation
    assert (a.labels, a.time_unit, a.run_label) == ({state: "S"}, "h", "unit")
    assert a.name == study.problem.name  # the problem's name when none is given
    # a shortcut changes the record it is given with, and replace() routes it there
    c = Experiment(**_kw(study), presentation=shown, run_label="plant")
    assert (c.run_label, c.description) == ("plant", "d")
    assert a.replace(time_unit="s").presentation.time_unit == "s"
    assert (
        a.to_dict()
        == Experiment(**_kw(study))
        .replace(description="d", labels={state: "S"}, time_unit="h", run_label="unit")
        .to_dict()
    )
    with pytest.raises(TypeError, match="presentation must be"):
        Experiment(**_kw(study), presentation={"name": "x"})
    with pytest.raises(TypeError, match="run_label must be a non-empty string"):
        Presentation(run_label="")
    with pytest.raises(ValueError, match="labels names 'nope'"):
        Experiment(**_kw(study), labels={"nope": "N"})
