"""A study's plants seen through noisy sensors: ``measurement_std`` and ``estimator`` of an
:class:`~snmpc.Experiment`, ``Problem.with_outputs`` and the estimate's error figures; on
two models of different fields (tanks: process control; bioreactor: biochemical
engineering).
"""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner
from signal_models import last_parameter_as_signal

import snmpc
from snmpc.cli import main
from snmpc.estimation import ExtendedKalmanFilter
from snmpc.examples import bioreactor, tanks
from snmpc.examples.bioreactor import bioreactor_problem
from snmpc.examples.tanks import tanks_problem
from snmpc.experiment import run_campaign
from snmpc.experiment._storage import read_run, run_path

MODELS = {"tanks": tanks_problem, "bioreactor": bioreactor_problem}
MEASURED = {"tanks": ["h2"], "bioreactor": ["X"]}
X0 = {"tanks": tanks.X0, "bioreactor": bioreactor.X0}


def study(model: str, **kw) -> snmpc.Experiment:
    """Four periods of the shipped problem measuring one state, short horizon."""
    pr = MODELS[model](horizon=4).with_outputs(MEASURED[model])
    box = snmpc.UniformSampler.relative(pr.w_nominal, 0.1)
    return snmpc.Experiment(
        problem=pr, x0=X0[model], duration=4 * pr.tau, apply_steps=1, plants=box, sampler=box,
        certify_samples=0, **kw,
    )  # fmt: skip


class Echo:
    """An estimator that believes the sensor on the measured states and the prior on the
    others, and counts its calls (to tell the study's own object from a run's copy)."""

    def __init__(self, problem: snmpc.Problem) -> None:
        self.index = [problem.states.index(n) for n in problem.output_names]
        self.calls = 0

    def reset(self, x0, seed=None):
        self.x = np.array(x0, dtype=float)

    def estimate(self, y, u, t):
        self.calls += 1
        self.x[self.index] = y
        return self.x.copy()


@pytest.mark.parametrize("model", MODELS)
def test_the_sensors_noise_is_the_settings_and_the_controller_acts_on_the_estimate(model):
    exact = study(model).run("nominal", 0)
    noisy = study(model, measurement_std=0.05 * float(MODELS[model]().x_scale[0])).run("nominal", 0)
    pr = study(model).problem
    j = pr.states.index(MEASURED[model][0])
    # the plant is the same (its draws are the run's): the same first state, then the
    # sensor's noise moves the estimate the controller acts on
    np.testing.assert_array_equal(exact["x"].values[0], noisy["x"].values[0])
    assert noisy.attrs["controlled_state"] == exact.attrs["controlled_state"] == "estimated"
    np.testing.assert_array_equal(exact["y"].values[:, 0], exact["x"].values[:, j])
    noise = noisy["y"].values[:, 0] - noisy["x"].values[:, j]
    assert np.all(noise != 0.0)
    assert not np.array_equal(exact["x_estimate"].values, noisy["x_estimate"].values)
    again = study(model, measurement_std=0.05 * float(MODELS[model]().x_scale[0])).run("nominal", 0)
    np.testing.assert_array_equal(noisy["y"].values, again["y"].values)


@pytest.mark.parametrize("model", MODELS)
def test_the_estimates_error_figures_are_the_runs(model):
    e = study(model, measurement_std=0.01)
    run = e.run("nominal", 1)
    figures = e.metrics_of(run)
    err = run["x_estimate"].values - run["x"].values
    for i, x in enumerate(e.problem.states):
        assert figures[f"estimate_rmse_{x}"] == pytest.approx(np.sqrt(np.mean(err[:, i] ** 2)))
        assert f"estimate_rmse_{x}" in e.metric_names()
    exact = snmpc.Experiment(
        problem=MODELS[model](horizon=4), x0=e.x0, duration=e.duration, plants=e.plants,
        sampler=e.sampler, apply_steps=1, certify_samples=0,
    )  # fmt: skip
    assert not any(n.startswith("estimate_rmse") for n in exact.metric_names())


@pytest.mark.parametrize("model", MODELS)
def test_an_estimator_of_ones_own_runs_on_a_copy_per_run(model):
    pr = study(model).problem
    mine = Echo(pr)
    e = study(model, measurement_std=0.01, estimator=mine)
    run = e.run("nominal", 0)
    j = pr.states.index(MEASURED[model][0])
    np.testing.assert_array_equal(run["x_estimate"].values[:, j], run["y"].values[:, 0])
    assert mine.calls == 0  # the study's object is left as given
    assert "Echo" in e.identity["estimator"]["repr"]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"measurement_std": (0.1, 0.2)}, "gives 2 values for the 1 outputs"),
        ({"measurement_std": -0.1}, "measurement_std must be >= 0"),
        ({"measurement_std": (0.1, float("nan"))}, r"measurement_std\[1\] must be finite"),
        ({"estimator": object()}, "lacks reset, estimate"),
    ],
)
@pytest.mark.parametrize("model", MODELS)
def test_bad_sensing_is_refused_by_name(model, change, message):
    with pytest.raises((TypeError, ValueError), match=message):
        study(model, **change)


@pytest.mark.parametrize("model", MODELS)
def test_sensing_needs_outputs(model):
    pr = MODELS[model](horizon=4)
    box = snmpc.UniformSampler.relative(pr.w_nominal, 0.1)
    base = {"problem": pr, "x0": X0[model], "duration": pr.tau, "plants": box, "sampler": box}
    with pytest.raises(ValueError, match=f"problem {pr.name!r} has no outputs"):
        snmpc.Experiment(**base, measurement_std=0.1)
    with pytest.raises(ValueError, match="estimator=.* has no outputs"):
        snmpc.Experiment(**base, estimator=Echo(pr.with_outputs(pr.states[:1])))


def test_with_outputs_keeps_the_model_and_changes_the_fingerprint():
    for make in MODELS.values():
        pr = make()
        measured = pr.with_outputs(pr.states[-1])
        assert measured.output_names == (pr.states[-1],) and not pr.has_outputs
        assert measured.f is pr.f and measured.constraints is pr.constraints
        assert measured.fingerprint() != pr.fingerprint()
        assert measured.with_outputs(None).fingerprint() == pr.fingerprint()
        x = pr.x_scale * 0.7
        y = np.asarray(measured.output(x, pr.u_scale, pr.w_nominal)).ravel()
        assert y.tolist() == [x[-1]]
        with pytest.raises(ValueError, match="'nope' is no state"):
            pr.with_outputs(["nope"])


def test_the_command_line_carries_a_noisy_sensor(tmp_path):
    out = tmp_path / "c"
    args = [
        "campaign", "tanks", "--set", "measured=h2", "--set", "measurement_std=0.02",
        "--controllers", "nominal", "--runs", "1", "--duration", "8", "--out", str(out),
    ]  # fmt: skip
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    runs = (out / "runs.csv").read_text()
    assert "estimate_rmse_h1" in runs.splitlines()[0]
    bad_args = [*args[:4], "--set", "measurement_std=-1", *args[6:-1], str(tmp_path / "c2")]
    bad = CliRunner().invoke(main, bad_args)
    assert bad.exit_code != 0 and "measurement_std must be >= 0, got -1" in bad.output
    assert not (tmp_path / "c2").exists()


@pytest.mark.parametrize("model", MODELS)
def test_the_sensors_noise_is_in_the_fingerprint_only_when_set(model):
    exact, noisy = study(model), study(model, measurement_std=(0.02,))
    assert "measurement_std" not in exact.to_dict()  # stored studies keep their records
    assert noisy.to_dict()["measurement_std"] == [0.02]  # JSON: a list
    assert noisy.run_plant(0).measurement_std.tolist() == [0.02]
    assert exact.run_plant(0).measurement_std.tolist() == [0.0]


def signal_study(model: str, estimator: str | None) -> snmpc.Experiment:
    """The shipped problem with its last parameter a known signal given as a lambda, drawn
    per run (a step of its own time), one state measured with noise; ``estimator``:
    ``None`` for the default filter, ``"given"`` for the same filter given to the study."""
    pr = MODELS[model](horizon=4)
    nominal = float(pr.w_nominal[pr.nw - 1])
    sig = last_parameter_as_signal(
        pr, lambda t: nominal, horizon=pr.horizon, outputs=MEASURED[model]
    )

    def stepping(rng):
        at = float(rng.uniform(1.0, 3.0)) * pr.tau
        return lambda t: nominal * (1.0 if t < at else 1.3)

    box = snmpc.UniformSampler.relative(sig.w_nominal, 0.1)
    filt = ExtendedKalmanFilter(
        sig, measurement_std=[0.01], process_std=1e-3 * sig.x_scale,
        initial_std=1e-1 * sig.x_scale,
    )  # fmt: skip
    return snmpc.Experiment(
        problem=sig, x0=X0[model], duration=6 * pr.tau, apply_steps=1, plants=box,
        sampler=box, certify_samples=0, measurement_std=0.01,
        signals={pr.parameters[-1]: stepping},
        estimator=filt if estimator == "given" else None,
    )  # fmt: skip


@pytest.mark.parametrize("model", MODELS)
def test_a_given_estimator_predicts_with_the_runs_own_signals(model):
    """The default filter and the same filter given to the study estimate alike: the given
    one is copied for the run (signals given as lambdas included) and follows the run's
    drawn signals."""
    default = signal_study(model, None).run("nominal", 0)
    given = signal_study(model, "given").run("nominal", 0)
    np.testing.assert_allclose(given["x_estimate"].values, default["x_estimate"].values)
    assert not np.all(default["p"].values == default["p"].values[0])  # the signal steps


@pytest.mark.parametrize("model", MODELS)
def test_a_study_tells_two_tunings_of_its_filter_apart(model):
    pr = study(model).problem
    make = ExtendedKalmanFilter
    a = make(pr, measurement_std=[0.01], process_std=1e-3 * pr.x_scale, initial_std=pr.x_scale)
    b = make(pr, measurement_std=[10.0], process_std=1e-3 * pr.x_scale, initial_std=pr.x_scale)
    ia, ib = (study(model, estimator=f).to_dict()["estimator"] for f in (a, b))
    assert ia != ib and ia["code"] == ib["code"]


class Locked(Echo):
    def __init__(self, problem):
        super().__init__(problem)
        import threading

        self.lock = threading.Lock()


@pytest.mark.parametrize("model", MODELS)
def test_an_estimator_that_cannot_serve_the_study_is_refused_when_built(model):
    pr = study(model).problem
    other = ExtendedKalmanFilter(
        pr.with_outputs(list(pr.states)), measurement_std=0.1, process_std=0.0,
        initial_std=pr.x_scale,
    )  # fmt: skip
    with pytest.raises(ValueError, match="measuring .* but problem .* measures"):
        study(model, estimator=other)
    with pytest.raises(TypeError, match="cannot be copied for each run"):
        study(model, estimator=Locked(pr))
    with pytest.raises(TypeError, match="has no follow_signals"):
        signal_study(model, None).replace(estimator=Echo(signal_study(model, None).problem))
    with pytest.raises(ValueError, match="estimate_rmse_"):
        study(model, metrics={f"estimate_rmse_{pr.states[0]}": lambda run: 0.0})
    arr = study(model, measurement_std=np.array([0.02]))
    assert arr.settings.measurement_std == (0.02,)


@pytest.mark.parametrize("model", MODELS)
def test_a_noisy_campaign_is_the_same_with_one_worker_or_two(model, tmp_path):
    """The sensors' noise and the given estimator travel to the workers: the runs, their
    measurements included, do not depend on the number of processes."""
    pr = study(model).problem
    filt = ExtendedKalmanFilter(
        pr, measurement_std=[0.01], process_std=1e-3 * pr.x_scale, initial_std=pr.x_scale
    )
    e = study(model, measurement_std=0.01, estimator=filt)
    runs = {}
    for jobs in (1, 2):
        run_campaign(e, ["nominal"], 2, tmp_path / f"j{jobs}", jobs=jobs, progress=False)
        runs[jobs] = [read_run(run_path(tmp_path / f"j{jobs}", "nominal", i)) for i in (0, 1)]
    for one, two in zip(runs[1], runs[2], strict=True):
        np.testing.assert_array_equal(one["y"].values, two["y"].values)
        np.testing.assert_array_equal(one["x_estimate"].values, two["x_estimate"].values)
    assert not np.array_equal(runs[1][0]["y"].values, runs[1][1]["y"].values)
