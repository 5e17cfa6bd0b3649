"""A study of a real plant: its built-in scenario controllers told the disturbances'
distribution (``disturbances_known``), and a stored run replayed on its own plant (its
signals drawn per run, its disturbances, a state estimated from outputs); on two models of
different fields (tanks: process control; bioreactor: biochemical engineering).

This file is also the study file the command line loads (``:study``).
"""

from __future__ import annotations

import inspect
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from signal_models import last_parameter_as_signal

import snmpc
from snmpc.cli import main
from snmpc.examples.bioreactor import bioreactor_problem
from snmpc.examples.tanks import tanks_problem
from snmpc.experiment import run_campaign
from snmpc.experiment._storage import read_run, run_path

MODELS = {"tanks": tanks_problem, "bioreactor": bioreactor_problem}
#: The state an additive disturbance enters (the upper tank's level; the substrate), and
#: the state measured when the study has a sensor (the lower tank's level; the biomass).
DISTURBED = {"tanks": 0, "bioreactor": 1}
MEASURED = {"tanks": "h2", "bioreactor": "X"}
STUDY = f"{Path(__file__).resolve()}:study"
SCENARIO = ("clustered", "unsupervised", "random", "full")


def real_problem(model: str, *, sensor: bool = False, horizon: int = 5) -> snmpc.Problem:
    """The shipped problem with its last parameter a known signal, an additive disturbance
    ``x_scale[j] * d`` on the rate of one state, drawn per period, and (``sensor``) one
    measured state."""
    pr = MODELS[model]()
    last = pr.nw - 1
    return last_parameter_as_signal(
        pr, float(pr.w_nominal[last]), horizon=horizon, disturbed=DISTURBED[model],
        outputs=[MEASURED[model]] if sensor else None,
    )  # fmt: skip


def _x0(pr: snmpc.Problem) -> np.ndarray:
    lb = np.where(np.isfinite(pr.x_lb), pr.x_lb, 0.0)
    return np.maximum(lb, 0.5 * pr.x_scale)


def step_of_the_signal(rng: np.random.Generator) -> list[list[float]]:
    """A run's signal: +20 % from a time drawn per run, in units of the nominal value
    and of the first period (module level: it travels to a campaign's workers)."""
    return [[0.0, 1.0], [float(rng.uniform(1.0, 3.0)), 1.2]]


def study(model: str = "tanks", sensor: bool = False, **settings) -> snmpc.Experiment:
    """A study of :func:`real_problem`: its signal drawn per run, the certificate off."""
    pr = real_problem(model, sensor=sensor)
    name, nominal = pr.signal_names[0], float(pr.signal_values(0.0, 1)[0, 0])

    def draw(rng):
        return np.asarray(step_of_the_signal(rng)) * [pr.tau, nominal]

    box = snmpc.UniformSampler.relative(pr.w_nominal, 0.1)
    return snmpc.Experiment(
        problem=pr, x0=_x0(pr), duration=4 * pr.tau, apply_steps=1, plants=box,
        sampler=box, certify_samples=0, n_samples=4, buffer_batches=2, n_clusters=2,
        signals={name: draw}, **settings,
    )  # fmt: skip


@pytest.fixture(params=sorted(MODELS))
def model(request):
    return request.param


def _one_line(res, text):
    assert res.exit_code != 0
    assert text in res.output, res.output
    assert "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) == 1, res.output


# -- the built-in scenario controllers told the disturbances' distribution ---------------------
def _batch_widths(ctrl: snmpc.Controller, x0: np.ndarray) -> set[int]:
    """The widths of the uncertainties one update of ``ctrl`` solved."""
    ctrl.reset(0)
    ctrl.plan(x0, 0.0)
    return {int(np.asarray(w).size) for w in ctrl.buffer.data().w}


def test_a_studys_scenario_controllers_are_told_the_distribution_when_known(model):
    base = study(model)
    told = base.replace(disturbances_known=True)
    pr = base.problem
    wide = pr.nw + pr.horizon * pr.n_disturbances
    for name in SCENARIO:
        for s, known in ((base, False), (told, True)):
            ctrl = s.controller(name)
            try:
                assert ctrl.settings.disturbances_known is known
                assert (ctrl.disturbance_sampler is pr.disturbance_sampler) is known
                if name == "clustered":  # the samples carry a sequence over the horizon
                    assert _batch_widths(ctrl, s.initial_state(0)) == {wide if known else pr.nw}
            finally:
                ctrl.close()
    # the nominal controllers are not scenario controllers: they plan as before
    a, b = (s.run("nominal", 0, seed=2) for s in (base, told))
    np.testing.assert_array_equal(a["u"].values, b["u"].values)


def test_told_scenarios_change_the_plan_and_a_controllers_own_belief_comes_first(model):
    base = study(model)
    told = base.replace(disturbances_known=True)
    a, b = (s.run("clustered", 0, seed=2) for s in (base, told))
    np.testing.assert_array_equal(a["d"].values, b["d"].values)  # the same plant's draws
    assert not np.array_equal(a["u"].values, b["u"].values)
    # the same update as a controller given the problem's sampler by hand
    own = snmpc.ClusteredMPC(
        base.problem, sampler=base.sampler, settings=base.settings,
        disturbance_sampler=base.problem.disturbance_sampler,
    )  # fmt: skip
    c = base.run(own, 0, seed=2)
    own.close()
    np.testing.assert_array_equal(b["u"].values, c["u"].values)
    narrow = snmpc.UniformSampler([0.0], [1e-9])
    mine = snmpc.RandomScenarioMPC(
        base.problem, sampler=base.sampler, settings=told.settings, disturbance_sampler=narrow
    )
    np.testing.assert_array_equal(mine.disturbance_sampler.upper, [1e-9])
    mine.close()


def test_disturbances_known_reaches_the_record_only_when_set(model):
    base = study(model)
    assert "disturbances_known" not in base.to_dict()  # stored studies' records unchanged
    assert "disturbances_known" not in base.settings.fingerprint()
    told = base.replace(disturbances_known=True)
    assert told.to_dict()["disturbances_known"] is True
    assert told.settings.to_dict()["disturbances_known"] is True
    assert told.to_dict() != base.to_dict()
    assert snmpc.Settings(disturbances_known=True).sampling.disturbances_known is True
    assert "\n    disturbances_known : bool, default False\n" in snmpc.Experiment.__doc__
    assert "disturbances_known" in inspect.signature(snmpc.Experiment).parameters
    for cls in (snmpc.ClusteredMPC, snmpc.FullScenarioMPC):
        assert "disturbances_known" in inspect.signature(cls).parameters
    assert "disturbances_known" not in inspect.signature(snmpc.NominalMPC).parameters


def test_disturbances_known_from_the_command_line_reaches_the_stored_study(tmp_path, model):
    runner = CliRunner()
    for k, flag in enumerate((["--disturbances-known"], ["--set", "disturbances_known=True"])):
        out = tmp_path / f"sim{k}"
        args = ["simulate", STUDY, "--set", f"model={model}", "--controller", "clustered"]
        res = runner.invoke(main, [*args, *flag, "--out", str(out)])
        assert res.exit_code == 0, res.output
        stored = json.loads((out / "summary.json").read_text())["experiment"]
        assert stored["disturbances_known"] is True
    res = runner.invoke(main, ["simulate", STUDY, "--set", f"model={model}", "--out",
                               str(tmp_path / "plain")])  # fmt: skip
    assert res.exit_code == 0, res.output
    stored = json.loads((tmp_path / "plain" / "summary.json").read_text())["experiment"]
    assert "disturbances_known" not in stored


def test_disturbances_known_without_disturbances_is_refused_in_one_line(tmp_path):
    for make in MODELS.values():
        pr = make()
        box = snmpc.UniformSampler.relative(pr.w_nominal, 0.1)
        with pytest.raises(ValueError, match=rf"disturbances_known=True, but problem "
                           rf"'{pr.name}' has no disturbances") as info:  # fmt: skip
            snmpc.Experiment(
                problem=pr, x0=_x0(pr), duration=pr.tau, plants=box, sampler=box,
                disturbances_known=True,
            )  # fmt: skip
        assert "\n" not in str(info.value)
        with pytest.raises(ValueError, match="has no disturbances") as info:
            snmpc.FullScenarioMPC(pr, sampler=box, disturbances_known=True)
        assert "\n" not in str(info.value)
    with pytest.raises(TypeError, match="disturbances_known must be a bool"):
        snmpc.Settings(disturbances_known="yes")
    res = CliRunner().invoke(
        main, ["simulate", "tanks", "--disturbances-known", "--out", str(tmp_path / "x")]
    )
    _one_line(res, "disturbances_known=True, but problem 'tanks' has no disturbances")


# -- replay: a stored run's inputs on the run's own plant give its states --------------------
def _schedule(run, path: Path) -> Path:
    """The run's inputs as a schedule, at full precision."""
    U = run["u"].values
    rows = [",".join(["t", *(f"u{j + 1}" for j in range(U.shape[1]))])]
    tau = float(run["step"].values[1] - run["step"].values[0])
    rows += [",".join(repr(float(v)) for v in (k * tau, *u)) for k, u in enumerate(U)]
    path.write_text("\n".join(rows) + "\n")
    return path


def _replay(tmp_path: Path, model: str, run, index: int, seed: int, *extra: str) -> str:
    out = tmp_path / f"replay_{index}.csv"
    args = ["replay", STUDY, "--set", f"model={model}", *extra, "--run", str(index)]
    res = CliRunner().invoke(
        main, [*args, "--seed", str(seed), "--schedule", str(_schedule(run, tmp_path / "u.csv")),
               "--out", str(out)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    return out.read_text()


def _trajectory(run) -> str:
    from snmpc._schedule import trajectory_csv

    tau = float(run["step"].values[1] - run["step"].values[0])
    return trajectory_csv(run["x"].values, tau, [str(s) for s in run["state"].values])


def test_replay_reproduces_a_stored_run_with_disturbances_and_drawn_signals(tmp_path, model):
    s = study(model, disturbances_known=True)
    out = tmp_path / "campaign"
    run_campaign(s, ["clustered"], 2, out, seed=7, progress=False)
    for index in (0, 1):
        run = read_run(run_path(out, "clustered", index))
        assert np.any(run["d"].values != 0.0) and "p" in run
        got = _replay(tmp_path, model, run, index, 7, "--disturbances-known")
        assert got == _trajectory(run)  # every state, to the CSV's last digit
    # the plant is the run's: another run's plant, or the nominal one, gives other states
    other = _replay(tmp_path, model, read_run(run_path(out, "clustered", 0)), 1, 7)
    assert other != _trajectory(read_run(run_path(out, "clustered", 0)))


def test_the_run_plant_is_the_one_its_closed_loop_meets(model):
    s = study(model, sensor=True)  # the controller acts on the filter's estimate
    for index in (None, 1):
        run = s.run("nominal", index, seed=3)
        assert run.attrs["controlled_state"] == "estimated"
        plant = s.run_plant(index, seed=3)
        np.testing.assert_array_equal(plant.w, run["w_true"].values)
        np.testing.assert_array_equal(plant.history(run.sizes["step"])[1], run["d"].values)
        np.testing.assert_array_equal(
            plant.problem.signal_values(0.0, run.sizes["step"]), run["p"].values
        )
        X = plant.run(s.initial_state(index, seed=3), run["u"].values)
        np.testing.assert_array_equal(X, run["x"].values)
    # the same plant under every controller; another seed draws other disturbances
    a, b = s.run_plant(1, seed=3), s.run_plant(1, seed=4)
    assert not np.array_equal(a.history(4)[1], b.history(4)[1])
    np.testing.assert_array_equal(
        s.run("clustered", 1, seed=3)["d"].values, s.run_plant(1, seed=3).history(4)[1]
    )
