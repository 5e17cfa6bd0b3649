"""Monte Carlo campaigns: per-run storage, summaries, resume, backends, bad input.

The crash of a campaign is simulated by monkeypatching ``snmpc._campaign.run_closed_loop``
(the campaign runs in-process with ``jobs=1``) with a wrapper that raises a
``BaseException`` subclass after some runs, as a kill would stop the parent: the runs
finished before it are stored, nothing else is.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import xarray as xr

import snmpc._campaign as campaign
from snmpc._campaign import run_campaign, summarize, summarize_runs
from snmpc._experiment import (
    Settings,
    controller_seed,
    make_problem,
    patient_parameters,
    run_closed_loop,
    run_metrics,
)
from snmpc._simulate import VIOLATION_TOL, run_summary
from snmpc._storage import (
    error_path,
    finished_runs,
    read_run,
    run_path,
    write_run,
)

SETTINGS = Settings().replace(days=3)
FAST = Settings().replace(days=2)
SUMMARY_KEYS = {
    "n_runs",
    "violation_rate",
    "solve_ms_mean",
    "solve_ms_std",
    "update_ms_mean",
    "batch_ms_mean",
    "clustering_ms_mean",
    "failed_solves",
    "failed_runs",
    "terminal_tumor_median",
    "terminal_tumor_frac_below_0.01",
    "min_lymphocytes_median",
}
CREATION_ATTRS = ("created_unix",)


def _science(ds: xr.Dataset) -> xr.Dataset:
    """A run without its timing variables and creation-time attrs."""
    out = ds.drop_vars([v for v in ds.data_vars if str(v).endswith("_time")])
    out.attrs = {k: v for k, v in ds.attrs.items() if k not in CREATION_ATTRS}
    return out


def _assert_same_runs(a: Path, b: Path, controllers=("nominal",), n=2) -> None:
    assert finished_runs(a) == finished_runs(b) == {(c, i) for c in controllers for i in range(n)}
    for c in controllers:
        for i in range(n):
            ra, rb = read_run(run_path(a, c, i)), read_run(run_path(b, c, i))
            xr.testing.assert_identical(_science(ra), _science(rb))


def _no_timing(summary: dict) -> dict:
    drop = ("_ms_mean", "_ms_std")
    return {
        c: {k: v for k, v in s.items() if not k.endswith(drop)}
        for c, s in summary["controllers"].items()
    }


class _Crash(BaseException):
    """Stands for the parent being killed."""


# --------------------------------------------------------------------------- storage


def test_write_read_run_roundtrip_and_atomicity(tmp_path, monkeypatch):
    ds = xr.Dataset(
        {
            "x": (("time", "state"), np.arange(6.0).reshape(3, 2)),
            "status": (("update",), np.array(["Solve_Succeeded", "Maximum_Iterations_Exceeded"])),
            "success": (("update",), np.array([True, False])),
        },
        attrs={"controller": "nominal", "patient": 3},
    )
    path = run_path(tmp_path, "nominal", 3)
    assert path == tmp_path / "runs" / "nominal" / "patient_003.nc"
    write_run(path, ds)
    back = read_run(path)
    xr.testing.assert_identical(back, ds)
    assert back["status"].values.tolist() == ["Solve_Succeeded", "Maximum_Iterations_Exceeded"]
    assert back["success"].dtype == bool
    open_files = {os.path.realpath(f"/proc/self/fd/{fd}") for fd in os.listdir("/proc/self/fd")}
    assert str(path.resolve()) not in open_files  # read_run closed the file
    assert finished_runs(tmp_path) == {("nominal", 3)}

    # a write that dies half-way leaves neither the final file nor a temporary one
    def broken(self, target, *args, **kwargs):
        Path(target).write_bytes(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(xr.Dataset, "to_netcdf", broken)
    with pytest.raises(OSError, match="disk full"):
        write_run(run_path(tmp_path, "nominal", 4), ds)
    assert sorted(p.name for p in path.parent.iterdir()) == ["patient_003.nc"]


def test_finished_runs_ignores_temporary_and_partial_files(tmp_path):
    folder = tmp_path / "runs" / "nominal"
    folder.mkdir(parents=True)
    (folder / "patient_000.nc").write_bytes(b"x")  # the name of a finished run
    (folder / ".patient_001.abc123.nc.tmp").write_bytes(b"half")  # a writer died
    (folder / "patient_002.nc.tmp").write_bytes(b"half")
    (folder / "patient_003.error.json").write_text("{}")  # a failed run
    (folder / "patient_004.nc").write_bytes(b"")  # empty
    (tmp_path / "runs" / "stray.nc").write_bytes(b"x")
    assert finished_runs(tmp_path) == {("nominal", 0)}
    assert finished_runs(tmp_path / "nowhere") == set()


# --------------------------------------------------------------------------- campaign


def test_tiny_campaign_files_and_summary(tmp_path):
    out = tmp_path / "c"
    result = run_campaign(SETTINGS, ["nominal"], 2, out, progress=False)

    manifest = json.loads((out / "campaign.json").read_text())
    assert manifest["settings"] == json.loads(json.dumps(SETTINGS.to_dict()))
    assert manifest["controllers"] == ["nominal"] and manifest["n_patients"] == 2

    summary = json.loads((out / "summary.json").read_text())
    assert summary == result
    assert summary["settings"] == manifest["settings"] and summary["n_patients"] == 2
    s = summary["controllers"]["nominal"]
    assert SUMMARY_KEYS <= set(s)
    assert s["n_runs"] == 2 and s["failed_runs"] == 0

    runs = [read_run(run_path(out, "nominal", i)) for i in range(2)]
    problem = make_problem(SETTINGS)
    for i, r in enumerate(runs):
        assert r.attrs["controller"] == "nominal" and int(r.attrs["patient"]) == i
        assert int(r.attrs["study_seed"]) == SETTINGS.seed and r.attrs["snmpc_version"]
        assert json.loads(r.attrs["settings_json"]) == manifest["settings"]
        w = patient_parameters(problem, i, SETTINGS.sigma, seed=SETTINGS.seed)
        np.testing.assert_array_equal(r["w_true"].values, w)
        assert r["status"].dtype.kind == "U" and all(len(v) for v in r["status"].values)
    # the two patients differ: they are paired across controllers, not repeated
    assert not np.array_equal(runs[0]["w_true"].values, runs[1]["w_true"].values)

    violated = [float(np.max(r["c"].values) > VIOLATION_TOL) for r in runs]
    assert s["violation_rate"] == pytest.approx(np.mean(violated), abs=0)
    solve_ms = np.concatenate([r["solve_time"].values for r in runs]) * 1e3
    assert s["solve_ms_mean"] == pytest.approx(np.mean(solve_ms), rel=1e-12)
    assert s["solve_ms_std"] == pytest.approx(np.std(solve_ms), rel=1e-12)
    update_ms = np.concatenate([r["update_time"].values for r in runs]) * 1e3
    assert s["update_ms_mean"] == pytest.approx(np.mean(update_ms), rel=1e-12)
    assert s["failed_solves"] == int(sum((~r["success"].values).sum() for r in runs))
    tumor = [float(r["x"].values[-1, 0]) for r in runs]
    assert s["terminal_tumor_median"] == pytest.approx(np.median(tumor), rel=1e-12)
    assert s["terminal_tumor_frac_below_0.01"] == np.mean(np.array(tumor) < 0.01)
    lympho = [float(r["x"].values[:, 1].min()) for r in runs]
    assert s["min_lymphocytes_median"] == pytest.approx(np.median(lympho), rel=1e-12)

    table = pd.read_csv(out / "runs.csv", keep_default_na=False)
    assert list(table.columns[:2]) == ["controller", "patient"] and table.columns[-1] == "error"
    assert set(run_metrics(runs[0])) <= set(table.columns)
    assert table["patient"].tolist() == [0, 1] and (table["error"] == "").all()
    for i, r in enumerate(runs):
        for key, val in run_metrics(r).items():
            assert float(table.loc[i, key]) == pytest.approx(val, rel=1e-12)

    # summarize rebuilds the same from the stored runs; summarize_runs of one run (the
    # CLI's single-run summary) agrees with that run's own figures
    (out / "summary.json").unlink()
    assert summarize(out) == summary and (out / "summary.json").is_file()
    one = summarize_runs([runs[0]])
    own = run_summary(runs[0])
    assert one["n_runs"] == 1 and one["violation_rate"] == own["violated"]
    assert one["solve_ms_mean"] == pytest.approx(own["solve_ms_mean"], rel=1e-12)
    assert summarize_runs([])["violation_rate"] is None
    # runs of different lengths: the means are over all updates, not means of run means
    short = runs[1].isel(update=slice(0, 1))
    both = summarize_runs([runs[0], short])
    ms = np.concatenate([runs[0]["solve_time"].values, short["solve_time"].values]) * 1e3
    assert both["solve_ms_mean"] == pytest.approx(np.mean(ms), rel=1e-12)
    assert both["n_updates"] == runs[0].sizes["update"] + 1


def test_failed_run_is_recorded_and_retried_on_resume(tmp_path, monkeypatch, capsys):
    out = tmp_path / "c"
    real = campaign.run_closed_loop

    def flaky(settings, name, w, *, seed=None):
        if np.array_equal(
            w, patient_parameters(make_problem(settings), 1, settings.sigma, seed=settings.seed)
        ):
            raise RuntimeError("plant blew up\non patient 1")
        return real(settings, name, w, seed=seed)

    monkeypatch.setattr(campaign, "run_closed_loop", flaky)
    summary = run_campaign(FAST, ["nominal"], 2, out, progress=True)
    bar = capsys.readouterr().err
    assert "2/2" in bar and "failed_runs=1" in bar

    s = summary["controllers"]["nominal"]
    assert s["n_runs"] == 1 and s["failed_runs"] == 1
    assert finished_runs(out) == {("nominal", 0)} and error_path(out, "nominal", 1).is_file()
    table = pd.read_csv(out / "runs.csv", keep_default_na=False)
    assert table["error"].tolist() == ["", "RuntimeError: plant blew up on patient 1"]

    monkeypatch.setattr(campaign, "run_closed_loop", real)
    summary = run_campaign(FAST, ["nominal"], 2, out, resume=True, progress=False)
    assert summary["controllers"]["nominal"]["failed_runs"] == 0
    assert summary["controllers"]["nominal"]["n_runs"] == 2
    assert not error_path(out, "nominal", 1).exists()


def test_resume_after_crash_equals_uninterrupted(tmp_path, monkeypatch):
    n = 3
    ref = tmp_path / "ref"
    run_campaign(FAST, ["nominal"], n, ref, progress=False)

    out = tmp_path / "crashed"
    real = campaign.run_closed_loop
    calls: list[int] = []

    def dies_after_two(settings, name, w, *, seed=None):
        if len(calls) == 2:
            raise _Crash
        calls.append(1)
        return real(settings, name, w, seed=seed)

    monkeypatch.setattr(campaign, "run_closed_loop", dies_after_two)
    with pytest.raises(_Crash):
        run_campaign(FAST, ["nominal"], n, out, progress=False)
    assert finished_runs(out) == {("nominal", 0), ("nominal", 1)}
    assert not (out / "summary.json").exists() and (out / "campaign.json").is_file()
    # the kill also hit a writer (a stray temporary file), and one finished run was lost
    stray = run_path(out, "nominal", 2).with_name(".patient_002.x1y2z3.nc.tmp")
    stray.write_bytes(b"half a file")
    run_path(out, "nominal", 0).unlink()

    redone: list[int] = []
    problem = make_problem(FAST)

    def counting(settings, name, w, *, seed=None):
        # which patient is it? its parameters say; its controller seed must match
        i = next(
            k for k in range(n) if np.array_equal(w, patient_parameters(problem, k, 0.2, seed=0))
        )
        expected = controller_seed(FAST.seed, i)
        assert (seed.entropy, seed.spawn_key) == (expected.entropy, expected.spawn_key)
        redone.append(i)
        return real(settings, name, w, seed=seed)

    monkeypatch.setattr(campaign, "run_closed_loop", counting)
    summary = run_campaign(FAST, ["nominal"], n, out, resume=True, progress=False)
    assert sorted(redone) == [0, 2]  # patient 1 was read back
    assert not stray.exists()
    _assert_same_runs(out, ref, n=n)
    assert _no_timing(summary) == _no_timing(json.loads((ref / "summary.json").read_text()))
    timing = [c for c in pd.read_csv(ref / "runs.csv").columns if c.endswith(("_mean", "_std"))]
    pd.testing.assert_frame_equal(
        pd.read_csv(out / "runs.csv").drop(columns=timing),
        pd.read_csv(ref / "runs.csv").drop(columns=timing),
    )
    # a second resume has nothing left to do
    redone.clear()
    run_campaign(FAST, ["nominal"], n, out, resume=True, progress=False)
    assert redone == []


@pytest.mark.parametrize("solver", ["ipopt", "fast"])
def test_reused_controllers_give_the_runs_of_new_ones(tmp_path, solver):
    # jobs=1 runs in this process: patient 1 and 2 reuse the controllers patient 0 built
    n, names, s = 3, ["nominal", "clustered"], FAST.replace(solver=solver, days=3)
    campaign._BUILT.__dict__.pop("cache", None)
    run_campaign(s, names, n, tmp_path, jobs=1, progress=False)
    assert set(campaign._BUILT.cache) == {(c, s) for c in names}
    problem = make_problem(s)
    for c in names:
        for i in reversed(range(n)):
            w = patient_parameters(problem, i, s.sigma, seed=s.seed)
            fresh = run_closed_loop(s, c, w, seed=controller_seed(s.seed, i))
            xr.testing.assert_equal(_science(read_run(run_path(tmp_path, c, i))), _science(fresh))


def test_a_run_that_raises_drops_its_controller(tmp_path, monkeypatch):
    campaign._BUILT.__dict__.pop("cache", None)

    def boom(settings, ctrl, w, *, seed=None):
        raise RuntimeError("solver library crashed")

    monkeypatch.setattr(campaign, "run_closed_loop", boom)
    summary = run_campaign(FAST, ["nominal"], 1, tmp_path, jobs=1, progress=False)
    assert summary["controllers"]["nominal"]["failed_runs"] == 1
    assert ("nominal", FAST) not in campaign._BUILT.cache


def test_backends_give_identical_runs(tmp_path):
    n = 3
    dirs = {"jobs1": tmp_path / "j1", "jobs2": tmp_path / "j2", "dask": tmp_path / "dk"}
    run_campaign(FAST, ["nominal"], n, dirs["jobs1"], jobs=1, progress=False)
    run_campaign(FAST, ["nominal"], n, dirs["jobs2"], jobs=2, progress=False)
    summary = run_campaign(FAST, ["nominal"], n, dirs["dask"], dask_local=2, progress=False)
    assert summary["controllers"]["nominal"]["n_runs"] == n
    _assert_same_runs(dirs["jobs1"], dirs["jobs2"], n=n)
    _assert_same_runs(dirs["jobs1"], dirs["dask"], n=n)


# --------------------------------------------------------------------------- bad input


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    if not root.exists():
        return {}
    return {
        str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*")
    }


def _write_manifest(out: Path, settings: Settings) -> None:
    out.mkdir(parents=True)
    doc = {"settings": settings.to_dict(), "controllers": ["nominal"], "n_patients": 1}
    (out / "campaign.json").write_text(json.dumps(doc))


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"controllers": ["nominal", "mystery"]}, ValueError, "mystery"),
        ({"controllers": ["nominal", "nominal"]}, ValueError, "duplicate"),
        ({"controllers": "nominal"}, TypeError, "controllers"),
        ({"n_patients": 0}, ValueError, "n_patients"),
        ({"n_patients": 2.5}, TypeError, "n_patients"),
        ({"jobs": 0}, ValueError, "jobs"),
        ({"scheduler": "tcp://127.0.0.1:8786", "dask_local": 2}, ValueError, "at most one"),
        ({"dask_local": 0}, ValueError, "dask_local"),
        ({"dask_local": 2, "jobs": 2}, ValueError, "jobs"),
        ({"settings": {"days": 2}}, TypeError, "Settings"),
    ],
)
def test_bad_arguments_raise_before_writing(tmp_path, kwargs, error, match):
    out = tmp_path / "c"
    args = {"settings": FAST, "controllers": ["nominal"], "n_patients": 2, **kwargs}
    with pytest.raises(error, match=match):
        run_campaign(
            args.pop("settings"),
            args.pop("controllers"),
            args.pop("n_patients"),
            out,
            progress=False,
            **args,
        )
    assert not out.exists()


def test_bad_out_dir_raises_before_writing(tmp_path):
    # a folder that is not a campaign
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    before = _snapshot(foreign)
    with pytest.raises(ValueError, match="not a campaign folder"):
        run_campaign(FAST, ["nominal"], 1, foreign, progress=False)
    with pytest.raises(ValueError, match="not a campaign folder"):
        run_campaign(FAST, ["nominal"], 1, foreign, resume=True, progress=False)
    assert _snapshot(foreign) == before

    # a campaign with other settings, with or without resume
    other = tmp_path / "other"
    _write_manifest(other, FAST.replace(days=5, rho=3.0))
    before = _snapshot(other)
    with pytest.raises(ValueError, match="different settings.*days, rho"):
        run_campaign(FAST, ["nominal"], 1, other, progress=False)
    with pytest.raises(ValueError, match="resume.*days, rho"):
        run_campaign(FAST, ["nominal"], 1, other, resume=True, progress=False)
    assert _snapshot(other) == before

    # an out_dir that is a file
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(ValueError, match="not a folder"):
        run_campaign(FAST, ["nominal"], 1, a_file, progress=False)


def test_atomic_files_get_the_permissions_of_a_plain_open(tmp_path):
    import os
    import stat

    from snmpc._storage import atomic_write

    mask = os.umask(0o022)
    try:
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
        path = atomic_write(tmp_path / "atomic.txt", "x")
    finally:
        os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode) == 0o644
