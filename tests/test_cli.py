"""The command line: replay, simulate and their refusals of bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from snmpc.cli import main

DATA = Path(__file__).parent / "data"
SCHEDULE = DATA / "nominal_drug_delivery.csv"


@pytest.fixture
def runner():
    return CliRunner()


def _nominal_range():
    h = pd.read_csv(DATA / "terminal_tumor_histogram.csv")
    h = h[(h.controller == "nominal") & (h.height_normalized_to_max_bin > 0)]
    return h.bin_position.min(), h.bin_position.max()


def test_replay_writes_the_trajectory_of_the_schedule(runner, tmp_path):
    out = tmp_path / "traj.csv"
    res = runner.invoke(main, ["replay", "cancer", "--schedule", str(SCHEDULE), "--out", str(out)])
    assert res.exit_code == 0, res.output
    traj = pd.read_csv(out)
    assert list(traj.columns) == ["t", "x1", "x2", "x3", "x4"]
    assert len(traj) == len(pd.read_csv(SCHEDULE)) + 1
    np.testing.assert_allclose(traj.t.values, np.arange(len(traj)) * 0.2, atol=1e-9)
    np.testing.assert_allclose(traj.iloc[0, 1:].values, [1.0, 0.15, 0.0, 1.0])
    lo, hi = _nominal_range()
    assert lo <= traj.x1.iloc[-1] <= hi
    assert traj.x1.iloc[-1] == pytest.approx(float(traj.x1.values[-1]))


def test_replay_patient_seed_draws_another_patient_reproducibly(runner, tmp_path):
    paths = [tmp_path / f"{k}.csv" for k in ("a", "b", "c")]
    for path, patient in zip(paths, ["3", "3", "4"], strict=True):
        res = runner.invoke(
            main,
            ["replay", "cancer", "--schedule", str(SCHEDULE), "--patient", patient,
             "--out", str(path)],
        )  # fmt: skip
        assert res.exit_code == 0, res.output
    a, b, c = (pd.read_csv(p) for p in paths)
    pd.testing.assert_frame_equal(a, b)
    assert not np.allclose(a.x1.values, c.x1.values)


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
        ("t,u1,u2\n0,5,1\n0.2,nan,1\n", "row 2 column u1"),
        ("t,u1,u2\n0,5,1\n0.2,inf,1\n", "not finite"),
        ("t,u1,u2\n0,5,1\n0.3,5,1\n", "t=0.3"),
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
    assert res.exit_code != 0
    assert message in res.output
    assert "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) == 1
    assert not out.exists()


def test_replay_refuses_missing_file_unknown_example_and_bad_patient(runner, tmp_path):
    out = tmp_path / "o.csv"
    res = runner.invoke(main, ["replay", "cancer", "--schedule", "/no/such.csv", "--out", str(out)])
    assert res.exit_code != 0 and "/no/such.csv" in res.output
    sched = _write(tmp_path, GOOD_ROWS, "good.csv")
    res = runner.invoke(main, ["replay", "tumour", "--schedule", str(sched), "--out", str(out)])
    assert res.exit_code != 0 and "'tumour'" in res.output
    res = runner.invoke(
        main, ["replay", "cancer", "--schedule", str(sched), "--patient", "-3", "--out", str(out)]
    )
    assert res.exit_code != 0 and "-3" in res.output
    res = runner.invoke(
        main, ["replay", "cancer", "--schedule", str(sched), "--patient", "bob", "--out", str(out)]
    )
    assert res.exit_code != 0 and "'bob'" in res.output
    assert not out.exists()


def test_simulate_writes_trajectory_summary_run_and_figure(runner, tmp_path):
    out = tmp_path / "sim"
    res = runner.invoke(
        main, ["simulate", "cancer", "--controller", "nominal", "--days", "2", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    summary = json.loads((out / "summary.json").read_text())
    for key in (
        "n_runs", "violation_rate", "solve_ms_mean", "solve_ms_std", "update_ms_mean",
        "failed_solves", "terminal_tumor_median", "terminal_tumor_frac_below_0.01",
        "batch_ms_mean", "clustering_ms_mean",
    ):  # fmt: skip
        assert key in summary, key
    traj = pd.read_csv(out / "trajectory.csv")
    assert len(traj) == 11 and {"x1", "u1", "u2"} <= set(traj.columns)
    assert summary["n_runs"] == 1
    assert summary["terminal_tumor_median"] == pytest.approx(traj.x1.iloc[-1], rel=1e-9)
    assert summary["settings"]["days"] == 2.0
    assert (out / "trajectory.png").stat().st_size > 1000
    assert (out / "run.nc").exists()


def test_simulate_clustered_reports_the_three_timing_parts(runner, tmp_path):
    out = tmp_path / "sim"
    res = runner.invoke(
        main,
        ["simulate", "cancer", "--controller", "clustered", "--days", "2", "--n-samples", "4",
         "--buffer-batches", "2", "--n-clusters", "2", "--patient", "1", "--out", str(out)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["batch_ms_mean"] > 0 and summary["clustering_ms_mean"] > 0
    assert summary["solve_ms_mean"] > 0
    assert summary["update_ms_mean"] >= summary["batch_ms_mean"]
    assert summary["settings"]["n_samples"] == 4


def test_preset_and_explicit_options_combine(runner, tmp_path):
    out = tmp_path / "sim"
    res = runner.invoke(
        main,
        ["simulate", "cancer", "--preset", "paper", "--rho", "123", "--days", "1",
         "--out", str(out)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    settings = json.loads((out / "summary.json").read_text())["settings"]
    assert settings["rho"] == 123.0  # explicit beats preset
    assert settings["u_weights"] == [0.0, 1.0]  # from the preset


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--controller", "mpc"], "'mpc'"),
        (["--eps-j", "1.5"], "eps_j must lie in (0, 1), got 1.5"),
        (["--eps-g", "0"], "eps_g"),
        (["--n-clusters", "200"], "n_clusters=200 exceeds the buffer size"),
        (["--n-samples", "0"], "n_samples must be >= 1, got 0"),
        (["--buffer-batches", "0"], "buffer_batches"),
        (["--sigma", "-0.1"], "sigma must be >= 0"),
        (["--horizon", "0"], "horizon"),
        (["--days", "0"], "days must be > 0"),
        (["--days", "-1"], "days"),
        (["--days", "nan"], "days must be finite"),
        (["--apply-steps", "11"], "apply_steps=11 exceeds the horizon 10"),
        (["--rho", "-1"], "rho must be >= 0"),
        (["--jobs", "0"], "--jobs"),
    ],
)
def test_simulate_refuses_bad_settings_before_any_work(runner, tmp_path, args, message):
    out = tmp_path / "sim"
    res = runner.invoke(main, ["simulate", "cancer", *args, "--out", str(out)])
    assert res.exit_code != 0
    assert message in res.output, res.output
    assert "Traceback" not in res.output
    assert not out.exists()


def _options(command):
    return [p for p in command.params if p.param_type_name == "option"]


def test_every_option_of_every_command_is_explained():
    for name, command in main.commands.items():
        assert command.help, name
        for option in _options(command):
            assert option.help and len(option.help) > 10, (name, option.name)
    runner = CliRunner()
    for name in main.commands:
        res = runner.invoke(main, [name, "--help"])
        assert res.exit_code == 0
        for option in _options(main.commands[name]):
            assert option.opts[0] in res.output, (name, option.opts[0])
