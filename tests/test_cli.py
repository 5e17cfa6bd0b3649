"""The command line for any experiment: built-in names, study files, modules; bad input.

The whole pipeline (campaign with --jobs 2 and with Dask, resume, summary, report, a
re-run from the stored configuration) runs on the bioreactor of
``tests/studies/bioreactor.py``, a study file as a user writes one; replay and simulate
run on it and on the built-in cancer and tanks experiments.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from snmpc.cli import main
from snmpc.experiment import load_experiment

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
SCHEDULE = DATA / "nominal_drug_delivery.csv"
STUDY_FILE = ROOT / "tests" / "studies" / "bioreactor.py"
STUDY = f"{STUDY_FILE}:experiment"
FAST_CANCER = ["--duration", "2", "--n-samples", "4", "--buffer-batches", "2", "--n-clusters", "2"]


@pytest.fixture
def runner():
    return CliRunner()


def _ok(res):
    assert res.exit_code == 0, res.output
    return res


def _one_line_error(res, message):
    assert res.exit_code != 0
    assert message in res.output, res.output
    assert "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) == 1, res.output


def _nominal_range():
    h = pd.read_csv(DATA / "terminal_tumor_histogram.csv")
    h = h[(h.controller == "nominal") & (h.height_normalized_to_max_bin > 0)]
    return h.bin_position.min(), h.bin_position.max()


# --------------------------------------------------------------------------- examples


def test_examples_lists_the_registered_experiments_one_line_each(runner):
    res = _ok(runner.invoke(main, ["examples"]))
    lines = res.output.strip().splitlines()
    names = [line.split()[0] for line in lines]
    assert names == ["bioreactor", "building", "cancer", "cartpole", "cstr", "tanks"]
    assert all(len(line.split(None, 1)[1]) > 20 for line in lines)


# --------------------------------------------------------------------------- cache


def test_cache_lists_and_clears_the_compiled_solvers_but_not_a_compile_under_way(
    runner, tmp_path, monkeypatch
):
    folder = tmp_path / "cache"
    folder.mkdir()
    monkeypatch.setenv("SNMPC_CACHE_DIR", str(folder))
    (folder / "sqp-a.casadi").write_bytes(b"x" * 2**20)
    (folder / "sqp-a.casadi.seconds").write_text("3.1 4000\n")
    (folder / "sqp-b.casadi.failed").write_text("RuntimeError: no compiler\n")
    (folder / "sqp-c.casadi.lock").write_bytes(b"")  # a compile under way
    (folder / "fn-d.casadi").write_bytes(b"y" * 2**20)  # a certificate's rollouts
    out = _ok(runner.invoke(main, ["cache"])).output
    assert f"{folder}: 1 compiled solvers, 1 compiled rollouts, 2.0 MiB; 1 compiling now" in out
    assert "failed: sqp-b.casadi: RuntimeError: no compiler" in out
    out = _ok(runner.invoke(main, ["cache", "--clear"])).output
    assert out.strip() == f"removed 4 files from {folder}"
    assert [f.name for f in folder.iterdir()] == ["sqp-c.casadi.lock"]


# --------------------------------------------------------------------------- replay


def test_replay_writes_the_trajectory_of_the_schedule(runner, tmp_path):
    out = tmp_path / "traj.csv"
    _ok(runner.invoke(main, ["replay", "cancer", "--schedule", str(SCHEDULE), "--out", str(out)]))
    traj = pd.read_csv(out)
    assert list(traj.columns) == ["t", "tumor", "lymphocytes", "drug", "effector"]
    assert len(traj) == len(pd.read_csv(SCHEDULE)) + 1
    np.testing.assert_allclose(traj.t.values, np.arange(len(traj)) * 0.2, atol=1e-9)
    np.testing.assert_allclose(traj.iloc[0, 1:].values, [1.0, 0.15, 0.0, 1.0])
    lo, hi = _nominal_range()
    assert lo <= traj.tumor.iloc[-1] <= hi
    # the inputs may be named as in the problem instead of u1, u2
    named = tmp_path / "named.csv"
    named.write_text(SCHEDULE.read_text().replace("t,u1,u2", "t,immune_rate,chemo_rate", 1))
    again = tmp_path / "again.csv"
    _ok(runner.invoke(main, ["replay", "cancer", "--schedule", str(named), "--out", str(again)]))
    pd.testing.assert_frame_equal(pd.read_csv(again), traj)


def test_replay_of_a_study_file_and_run_index(runner, tmp_path):
    sched = tmp_path / "s.csv"
    sched.write_text("t,u1\n" + "".join(f"{0.5 * k},0.2\n" for k in range(6)))
    paths = [tmp_path / f"{k}.csv" for k in ("a", "b", "c")]
    for path, index in zip(paths, ["3", "3", "4"], strict=True):
        args = ["replay", STUDY, "--schedule", str(sched), "--run", index, "--out", str(path)]
        _ok(runner.invoke(main, args))
    a, b, c = (pd.read_csv(p) for p in paths)
    pd.testing.assert_frame_equal(a, b)
    assert not np.allclose(a.biomass.values, c.biomass.values)  # another true plant
    study = load_experiment(STUDY)
    from snmpc import Plant

    X = Plant(study.problem, study.plant_parameters(3, 0)).run(study.initial_state(3), [[0.2]] * 6)
    np.testing.assert_allclose(a[["biomass", "substrate"]].values, X, rtol=1e-10)


def _write(tmp_path, text, name="bad.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


GOOD_ROWS = "t,u1,u2\n0,5,1\n0.2,5,1\n0.4,0,0\n"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("t,u1\n0,5\n", "lacks column(s) ['u2']"),
        ("t,u1,u2\n0,5,abc\n", "not a number ('abc')"),
        ("t,u1,u2\n0,5,1\n0.2,nan,1\n", "line 3 column u1: value nan is not finite"),
        ("t,u1,u2\n0,5,1\n0.2,5\n", "line 3 has 2 values, the header 3"),
        ("t,u1,u2\n0,5,1\n0.2,inf,1\n", "not finite"),
        ("t,u1,u2\n0,5,1\n0.3,5,1\n", "line 3: t=0.3"),
        ("t,u1,u2\n0,6,1\n", "u1=6.0 is outside its bounds [0.0, 5.0]"),
        ("t,u1,u2\n0,5,-0.5\n", "u2=-0.5 is outside"),
        ("t,u1,u2\n", "has no rows"),
        ("", "malformed schedule file"),
    ],
)
def test_replay_refuses_bad_schedules_in_one_line(runner, tmp_path, text, message):
    out = tmp_path / "traj.csv"
    res = runner.invoke(
        main, ["replay", "cancer", "--schedule", str(_write(tmp_path, text)), "--out", str(out)]
    )
    _one_line_error(res, message)
    assert not out.exists()


def test_replay_refuses_missing_file_unknown_experiment_and_bad_run(runner, tmp_path):
    out = tmp_path / "o.csv"
    res = runner.invoke(main, ["replay", "cancer", "--schedule", "/no/such.csv", "--out", str(out)])
    assert res.exit_code != 0 and "/no/such.csv" in res.output
    sched = _write(tmp_path, GOOD_ROWS, "good.csv")
    res = runner.invoke(main, ["replay", "tumour", "--schedule", str(sched), "--out", str(out)])
    _one_line_error(res, "unknown experiment 'tumour'")
    res = runner.invoke(
        main, ["replay", "cancer", "--schedule", str(sched), "--run", "-3", "--out", str(out)]
    )
    assert res.exit_code != 0 and "-3" in res.output
    res = runner.invoke(
        main, ["replay", "cancer", "--schedule", str(sched), "--run", "bob", "--out", str(out)]
    )
    assert res.exit_code != 0 and "'bob'" in res.output
    assert not out.exists()


# --------------------------------------------------------------------------- simulate


@pytest.mark.parametrize(
    ("spec", "extra", "metric"),
    [
        ("cancer", ["--duration", "2"], "terminal_tumor"),
        (STUDY, [], "productivity"),
        ("tanks", ["--duration", "20", "--horizon", "8"], "tracking_rmse"),
    ],
    ids=["cancer", "study-file", "tanks"],
)
def test_simulate_writes_trajectory_summary_run_and_figure(runner, tmp_path, spec, extra, metric):
    out = tmp_path / "sim"
    res = _ok(runner.invoke(main, ["simulate", spec, "--controller", "nominal", *extra,
                                   "--out", str(out)]))  # fmt: skip
    printed = json.loads(res.stdout)  # stdout is one JSON document; the file list is on stderr
    summary = json.loads((out / "summary.json").read_text())
    for key in ("violated", "closed_loop_cost", "solve_ms_mean", "update_ms_mean", metric):
        assert key in summary and summary[key] == printed[key], key
    traj = pd.read_csv(out / "trajectory.csv")
    study = load_experiment(spec, {"duration": float(extra[1])} if extra else {})
    assert len(traj) == study.n_steps + 1
    assert list(traj.columns) == ["t", *study.problem.states, *study.problem.inputs]
    assert summary["closed_loop_cost"] == pytest.approx(
        study.metrics_of(study.run("nominal"))["closed_loop_cost"], rel=1e-6
    )
    assert summary["experiment"]["duration"] == study.duration
    assert (out / "trajectory.png").stat().st_size > 1000
    assert (out / "run.nc").exists()


def test_simulate_clustered_reports_the_three_timing_parts(runner, tmp_path):
    out = tmp_path / "sim"
    _ok(runner.invoke(main, ["simulate", "cancer", "--controller", "clustered", *FAST_CANCER,
                             "--run", "1", "--out", str(out)]))  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    assert summary["batch_ms_mean"] > 0 and summary["clustering_ms_mean"] > 0
    assert summary["solve_ms_mean"] > 0
    assert summary["update_ms_mean"] >= summary["batch_ms_mean"]
    assert summary["experiment"]["n_samples"] == 4 and summary["run"] == 1


def test_set_and_explicit_options_combine(runner, tmp_path):
    out = tmp_path / "sim"
    _ok(runner.invoke(main, ["simulate", "cancer", "--set", "preset=paper", "--rho", "123",
                             "--duration", "1", "--out", str(out)]))  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    assert summary["experiment"]["rho"] == 123.0  # explicit beats preset
    assert summary["experiment"]["parameters"]["u_weights"] == [0.0, 1.0]  # from the preset
    assert summary["source"]["parameters"] == {"preset": "paper", "rho": 123.0, "duration": 1.0}
    # a study file's own parameter, through its factory
    _ok(runner.invoke(main, ["simulate", f"{STUDY_FILE}:make", "--set", "spread=0.3",
                             "--set", "n_samples=5", "--out", str(out)]))  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    assert "lower=[0.35," in summary["experiment"]["plants"]  # mu_max 0.5 (1 - 0.3)
    assert summary["experiment"]["n_samples"] == 5
    # the readings of the paper's open points, and a flag, reach the experiment
    args = ["--controller", "clustered", "--buffer-reading", "previous", "--no-standardize",
            "--slack", "stepwise", "--margin", "cantelli", "--n-init", "2",
            "--out", str(out)]  # fmt: skip
    _ok(runner.invoke(main, ["simulate", f"{STUDY_FILE}:make", *args]))
    e = json.loads((out / "summary.json").read_text())["experiment"]
    assert (e["buffer_reading"], e["standardize"], e["slack"], e["margin"]) == (
        "previous",
        False,
        "stepwise",
        "cantelli",
    )
    assert e["n_init"] == 2


@pytest.mark.parametrize("spec", ["cancer", STUDY], ids=["cancer", "study-file"])
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--controller", "mpc"], "unknown controller 'mpc'"),
        (["--eps-j", "1.5"], "eps_j must lie in (0, 1), got 1.5"),
        (["--eps-g", "0"], "eps_g"),
        (["--n-clusters", "200"], "n_clusters=200 exceeds the buffer size"),
        (["--n-samples", "0"], "n_samples must be >= 1, got 0"),
        (["--buffer-batches", "0"], "buffer_batches"),
        (["--horizon", "0"], "horizon"),
        (["--duration", "0"], "duration must be > 0"),
        (["--duration", "-1"], "duration"),
        (["--duration", "nan"], "duration must be finite"),
        (["--apply-steps", "11"], "apply_steps=11 exceeds the horizon"),
        (["--rho", "-1"], "rho must be >= 0"),
        (["--solver", "ampl-nope"], "unknown solver 'ampl-nope'"),
        (["--jobs", "0"], "--jobs"),
        (["--set", "no_such_setting=3"], "unknown parameter 'no_such_setting'"),
        (["--set", "rho"], "--set takes NAME=VALUE, got 'rho'"),
        (["--set", "rho=2", "--rho", "3"], "rho is given twice"),
    ],
)
def test_simulate_refuses_bad_settings_before_any_work(runner, tmp_path, spec, args, message):
    out = tmp_path / "sim"
    res = runner.invoke(main, ["simulate", spec, *args, "--out", str(out)])
    assert res.exit_code != 0
    assert message in res.output, res.output
    assert "Traceback" not in res.output
    assert not out.exists()


def test_cancer_parameters_are_set_with_set(runner, tmp_path):
    res = runner.invoke(main, ["simulate", "cancer", "--set", "sigma=-0.1", "--out", str(tmp_path)])
    _one_line_error(res, "sigma must be >= 0")
    res = runner.invoke(
        main, ["simulate", "cancer", "--set", "preset=best", "--out", str(tmp_path)]
    )
    _one_line_error(res, "unknown preset 'best'")


@pytest.mark.parametrize(
    ("content", "name", "message"),
    [
        ("x = (\n", "experiment", "cannot import study file"),
        ("raise RuntimeError('no licence')\n", "experiment", "RuntimeError: no licence (line 1)"),
        (
            "import snmpc\n\nbox = snmpc.UniformSampler([1.0], [0.5])\n",
            "box",
            "lower[0]=1.0 is above upper[0]=0.5 (line 3)",
        ),
        ("def f(:\n", "f", "SyntaxError: invalid syntax (line 1)"),
        ("import snmpc\nfoo = 3\n", "experiment", "has no 'experiment'"),
        ("foo = 3\n", "foo", "foo is a int, not a snmpc.Experiment"),
        ("def make():\n    return 3\n", "make", "returned int, not a snmpc.Experiment"),
    ],
)
def test_a_study_file_that_fails_gets_one_line(runner, tmp_path, content, name, message):
    path = tmp_path / "study.py"
    path.write_text(content)
    out = tmp_path / "out"
    res = runner.invoke(main, ["simulate", f"{path}:{name}", "--out", str(out)])
    _one_line_error(res, message)
    assert not out.exists()


def test_missing_files_and_modules_get_one_line(runner, tmp_path):
    res = runner.invoke(main, ["simulate", "/no/such/study.py:experiment", "--out", str(tmp_path)])
    _one_line_error(res, "no study file /no/such/study.py")
    res = runner.invoke(main, ["simulate", "no_such_package.models:study", "--out", str(tmp_path)])
    _one_line_error(res, "cannot import module 'no_such_package.models'")
    res = runner.invoke(main, ["simulate", "snmpc.examples.tanks:nothing", "--out", str(tmp_path)])
    _one_line_error(res, "has no 'nothing'")
    # a module of a package is as good as a file
    _ok(runner.invoke(main, ["simulate", "snmpc.examples.tanks:experiment", "--duration", "4",
                             "--out", str(tmp_path / "t")]))  # fmt: skip


def test_a_campaign_whose_runs_all_fail_says_why_and_fails(runner, tmp_path):
    study = tmp_path / "broken_metric.py"
    study.write_text(
        STUDY_FILE.read_text()
        + "\n\ndef broken(run):\n    return run['x'].sel(state='no_such_state')\n\n"
        + "experiment = make().replace(\n"
        + "    metrics=[snmpc.Metric('broken', broken)], typical_by='closed_loop_cost'\n)\n"
    )
    out = tmp_path / "c"
    res = runner.invoke(main, ["campaign", f"{study}:experiment", "--controllers", "nominal",
                               "--runs", "2", "--no-progress", "--out", str(out)])  # fmt: skip
    assert res.exit_code == 1
    assert (
        "nominal: 2 run(s) failed (see runs.csv); the first, run 0: RuntimeError: "
        "metric 'broken' raised KeyError" in res.stderr
    )
    assert "no run of the campaign" in res.stderr and "Traceback" not in res.output


# --------------------------------------------------------------------------- the pipeline


def _runs(folder: Path) -> pd.DataFrame:
    table = pd.read_csv(folder / "runs.csv")
    return table.drop(columns=[c for c in table.columns if "_ms_" in c])


def test_the_whole_pipeline_on_a_study_file(runner, tmp_path):
    src = tmp_path / "my_study.py"
    shutil.copyfile(STUDY_FILE, src)
    spec = f"{src}:experiment"
    common = ["--controllers", "nominal,clustered", "--runs", "4", "--no-progress"]
    a, b = tmp_path / "jobs2", tmp_path / "dask"
    res = _ok(runner.invoke(main, ["campaign", spec, *common, "--jobs", "2", "--out", str(a)]))
    assert res.stdout.startswith("nominal: {") and "productivity_median" in res.stdout
    _ok(runner.invoke(main, ["campaign", spec, *common, "--dask-local", "2", "--out", str(b)]))
    pd.testing.assert_frame_equal(_runs(a), _runs(b))
    summary = json.loads((a / "summary.json").read_text())
    assert summary["controllers"]["clustered"]["n_runs"] == 4
    assert summary["source"]["spec"] == spec

    # an interrupted campaign: two runs lost, --resume computes them and only them
    for path in [*a.glob("runs/clustered/run_0002.*"), *a.glob("runs/nominal/run_0000.json")]:
        path.unlink()
    kept = (a / "runs" / "clustered" / "run_0001.nc").stat().st_mtime_ns
    _ok(runner.invoke(main, ["campaign", spec, *common, "--resume", "--out", str(a)]))
    assert (a / "runs" / "clustered" / "run_0001.nc").stat().st_mtime_ns == kept
    pd.testing.assert_frame_equal(_runs(a), _runs(b))

    # the report
    res = _ok(runner.invoke(main, ["report", str(a)]))
    report = (a / "report" / "report.md").read_text()
    assert "| clustered | 4 |" in report and "productivity" in report

    # run again from the stored configuration, also once the study file is gone
    c, d = tmp_path / "again", tmp_path / "again_from_copy"
    _ok(runner.invoke(main, ["campaign", "--config", str(a / "campaign.json"), "--out", str(c),
                             "--no-progress"]))  # fmt: skip
    pd.testing.assert_frame_equal(_runs(a), _runs(c))
    src.unlink()
    res = _ok(runner.invoke(main, ["campaign", "--config", str(a / "campaign.json"),
                                   "--out", str(d), "--no-progress"]))  # fmt: skip
    assert "using the copy" in res.stderr
    pd.testing.assert_frame_equal(_runs(a), _runs(d))


def test_campaign_with_set_parameters_reruns_from_its_config(runner, tmp_path):
    a, c = tmp_path / "a", tmp_path / "c"
    args = ["campaign", "cancer", "--set", "preset=paper", *FAST_CANCER, "--runs", "2",
            "--controllers", "nominal", "--seed", "5", "--no-progress",
            "--out", str(a)]  # fmt: skip
    _ok(runner.invoke(main, args))
    _ok(runner.invoke(main, ["campaign", "--config", str(a / "campaign.json"), "--out", str(c),
                             "--no-progress"]))  # fmt: skip
    pd.testing.assert_frame_equal(_runs(a), _runs(c))
    assert json.loads((c / "campaign.json").read_text())["seed"] == 5
    res = runner.invoke(main, ["campaign", "--config", str(a / "campaign.json"), "--rho", "3"])
    _one_line_error(res, "--config runs the stored campaign as it was")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["campaign", "cancer"], "give --out"),
        (["campaign", "--out", "x"], "give an EXPERIMENT"),
        (["campaign", "cancer", "--controllers", "nominal,mystery", "--out", "x"], "mystery"),
        (["campaign", "cancer", "--jobs", "2", "--dask-local", "2", "--out", "x"], "--jobs"),
        (["campaign", "--config", "/no/campaign.json"], "no campaign file"),
    ],
)
def test_campaign_refuses_bad_input_before_writing(runner, tmp_path, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(main, args)
    assert res.exit_code != 0 and message in res.output and "Traceback" not in res.output
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- help


def _options(command):
    return [p for p in command.params if p.param_type_name == "option"]


def test_every_option_of_every_command_is_explained():
    runner = CliRunner()
    ctx = main.make_context("snmpc", ["--help"], resilient_parsing=True)
    names = main.list_commands(ctx)
    assert {"examples", "replay", "simulate", "campaign", "report", "reproduce"} <= set(names)
    for name in names:
        command = main.get_command(ctx, name)
        assert command.help, name
        for option in _options(command):
            assert option.help and len(option.help) > 10, (name, option.name)
        res = runner.invoke(main, [name, "--help"])
        assert res.exit_code == 0
        for option in _options(command):
            assert option.opts[0] in res.output, (name, option.opts[0])


def test_python_dash_m_snmpc_is_the_command_line():
    import subprocess
    import sys

    import snmpc

    res = subprocess.run([sys.executable, "-m", "snmpc", "--version"], capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"snmpc, version {snmpc.__version__}"


@pytest.mark.parametrize(
    ("study", "extra"),
    [
        ("cancer", ["--set", "preset=paper", *FAST_CANCER]),
        ("tanks", ["--duration", "8", "--n-samples", "4"]),
    ],
)
def test_campaign_in_async_mode_with_a_simulated_deadline(runner, tmp_path, study, extra):
    out = tmp_path / "c"
    # in campaign workers of their own: the controller's batch workers are grandchildren
    args = ["campaign", study, *extra, "--controllers", "clustered", "--runs", "2", "--jobs", "2",
            "--mode", "async", "--deadline-ms", "5", "--iteration-ms", "1", "--solver", "fast",
            "--no-progress", "--out", str(out)]  # fmt: skip
    _ok(runner.invoke(main, args))
    table = pd.read_csv(out / "runs.csv")
    assert table["error"].isna().all(), table["error"].tolist()
    assert (table["batch_missed"] > 0).all() and (table["latency_ms_median"] > 0).all()
    config = json.loads((out / "campaign.json").read_text())
    assert config["experiment"]["mode"] == "async" and config["experiment"]["deadline_ms"] == 5


def test_a_deadline_without_its_clock_is_refused_in_one_line(runner):
    res = runner.invoke(main, ["campaign", "tanks", "--deadline-ms", "5", "--out", "x"])
    _one_line_error(res, "deadline_ms=5.0 on the simulated clock needs iteration_ms")


def test_an_async_campaign_in_worker_processes_exits_when_done(tmp_path):
    # the campaign's workers keep their controllers, whose batch workers are the
    # grandchildren of this command: at exit they are shut down, not waited for forever
    import subprocess
    import sys

    out = tmp_path / "c"
    cmd = [sys.executable, "-m", "snmpc", "campaign", "tanks", "--duration", "6",
           "--n-samples", "4", "--controllers", "clustered", "--runs", "2", "--jobs", "2",
           "--mode", "async", "--no-progress", "--out", str(out)]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert pd.read_csv(out / "runs.csv")["error"].isna().all()
