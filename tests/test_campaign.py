"""Monte Carlo campaigns of any experiment: storage, summaries, resume, backends, bad input.

Every campaign test runs on two models of different fields: the paper's cancer study
(shortened) and the bioreactor of ``tests/studies/bioreactor.py``, loaded from its file as
a user's study is. The crash of a campaign is simulated by patching ``Experiment.run``
(the campaign runs in-process with ``jobs=1``) with a wrapper that raises a
``BaseException`` subclass after some runs, as a kill would stop the parent: the runs
finished before it are stored, nothing else is.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import xarray as xr

import snmpc
import snmpc.experiment._backends as backends
import snmpc.experiment._task as task
from snmpc import Experiment, run_summary
from snmpc._simulate import VIOLATION_TOL
from snmpc.examples import cancer
from snmpc.experiment import (
    controller_seed,
    load_experiment,
    run_campaign,
    summarize,
    summarize_records,
)
from snmpc.experiment._campaign import RUNS_CSV
from snmpc.experiment._stats import rate_interval, ratio_interval
from snmpc.experiment._storage import (
    LOCK_FILE,
    RUNS_DIR,
    atomic_write,
    error_path,
    read_run,
    record_path,
    run_path,
    stored_runs,
    write_run,
)

ROOT = Path(__file__).resolve().parents[1]
STUDY = f"{ROOT / 'tests' / 'studies' / 'bioreactor.py'}:experiment"
DATA = ROOT / "tests" / "data"
CREATION_ATTRS = ("created_unix",)


def _studies() -> dict[str, Experiment]:
    return {
        "cancer": cancer.experiment().replace(
            duration=2.0, n_samples=4, buffer_batches=2, n_clusters=2
        ),
        "bioreactor": load_experiment(STUDY),
    }


STUDIES = _studies()


@pytest.fixture(params=sorted(STUDIES))
def study(request) -> Experiment:
    return STUDIES[request.param]


def _science(ds: xr.Dataset) -> xr.Dataset:
    """A run without its timing variables and creation-time attrs."""
    out = ds.drop_vars([v for v in ds.data_vars if str(v).endswith("_time")])
    out.attrs = {k: v for k, v in ds.attrs.items() if k not in CREATION_ATTRS}
    return out


def _finished(out: Path) -> set[tuple[str, int]]:
    return {k for k, files in stored_runs(out).items() if files["record"] is not None}


def _assert_same_runs(a: Path, b: Path, controllers=("nominal",), n=2) -> None:
    assert _finished(a) == _finished(b) == {(c, i) for c in controllers for i in range(n)}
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
        attrs={"controller": "nominal", "run": 3},
    )
    path = run_path(tmp_path, "nominal", 3)
    assert path == tmp_path / "runs" / "nominal" / "run_0003.nc"
    assert record_path(tmp_path, "nominal", 3).name == "run_0003.json"
    write_run(path, ds)
    back = read_run(path)
    xr.testing.assert_identical(back, ds)
    assert back["status"].values.tolist() == ["Solve_Succeeded", "Maximum_Iterations_Exceeded"]
    assert back["success"].dtype == bool
    open_files = {os.path.realpath(f"/proc/self/fd/{fd}") for fd in os.listdir("/proc/self/fd")}
    assert str(path.resolve()) not in open_files  # read_run closed the file

    # a write that dies half-way leaves neither the final file nor a temporary one
    def broken(self, target, *args, **kwargs):
        Path(target).write_bytes(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(xr.Dataset, "to_netcdf", broken)
    with pytest.raises(OSError, match="disk full"):
        write_run(run_path(tmp_path, "nominal", 4), ds)
    assert sorted(p.name for p in path.parent.iterdir()) == ["run_0003.nc"]


def test_stored_runs_tells_runs_records_and_errors_apart(tmp_path):
    folder = tmp_path / "runs" / "nominal"
    folder.mkdir(parents=True)
    (folder / "run_0000.nc").write_bytes(b"x")
    (folder / "run_0000.json").write_text("{}")
    (folder / "run_0001.nc").write_bytes(b"x")  # a run whose record was never written
    (folder / ".run_0002.abc123.nc.tmp").write_bytes(b"half")  # a writer died
    (folder / "run_0003.error.json").write_text("{}")  # a failed run
    (folder / "run_0004.nc").write_bytes(b"")  # empty
    (folder / "patient_005.nc").write_bytes(b"x")  # snmpc 0.1's name
    (tmp_path / "runs" / "stray.nc").write_bytes(b"x")
    got = stored_runs(tmp_path)
    assert set(got) == {("nominal", 0), ("nominal", 1), ("nominal", 3), ("nominal", 5)}
    assert got[("nominal", 0)]["record"] is not None and got[("nominal", 1)]["record"] is None
    assert got[("nominal", 3)]["error"] is not None and got[("nominal", 3)]["run"] is None
    assert _finished(tmp_path) == {("nominal", 0)}
    assert stored_runs(tmp_path / "nowhere") == {}


# --------------------------------------------------------------------------- campaign


def test_campaign_files_and_summary(tmp_path, study):
    out = tmp_path / "c"
    names = ["nominal", "clustered"]
    result = run_campaign(study, names, 2, out, seed=3, progress=False)

    manifest = json.loads((out / "campaign.json").read_text())
    assert manifest["format"] == 2 and manifest["seed"] == 3
    assert manifest["experiment"] == json.loads(json.dumps(study.to_dict()))
    assert manifest["controllers"] == names and manifest["n_runs"] == 2
    assert manifest["presentation"]["constraints"] == list(study.problem.constraint_names)
    assert manifest["source"] == (None if study.source is None else dict(study.source))

    summary = json.loads((out / "summary.json").read_text())
    assert summary == result
    assert summary["experiment"] == manifest["experiment"] and summary["n_runs"] == 2

    table = pd.read_csv(out / "runs.csv", keep_default_na=False)
    assert list(table.columns[:2]) == ["controller", "run"] and table.columns[-1] == "error"
    for c in names:
        runs = [read_run(run_path(out, c, i)) for i in range(2)]
        for i, r in enumerate(runs):
            assert r.attrs["controller"] == c and int(r.attrs["run"]) == i
            assert int(r.attrs["study_seed"]) == 3 and r.attrs["snmpc_version"]
            assert json.loads(r.attrs["experiment_json"]) == manifest["experiment"]
            np.testing.assert_array_equal(r["w_true"].values, study.plant_parameters(i, 3))
            np.testing.assert_array_equal(r["x"].values[0], study.initial_state(i, 3))
            row = table[(table.controller == c) & (table.run == i)].iloc[0]
            for key, val in study.metrics_of(r).items():
                assert float(row[key]) == pytest.approx(val, rel=1e-12, abs=1e-300), key
            assert row["error"] == ""
        # runs are paired across controllers, not repeated
        assert not np.array_equal(runs[0]["w_true"].values, runs[1]["w_true"].values)

        s = summary["controllers"][c]
        assert s["n_runs"] == 2 and s["failed_runs"] == 0 and s["n_missing"] == 0
        violated = [float(np.max(r["c"].values) > VIOLATION_TOL) for r in runs]
        assert s["violation_rate"] == np.mean(violated)
        solve_ms = np.concatenate([r["solve_time"].values for r in runs]) * 1e3
        assert s["solve_ms_mean"] == pytest.approx(np.mean(solve_ms), rel=1e-12)
        assert s["solve_ms_std"] == pytest.approx(np.std(solve_ms), rel=1e-9)
        update_ms = np.concatenate([r["update_time"].values for r in runs]) * 1e3
        assert s["update_ms_mean"] == pytest.approx(np.mean(update_ms), rel=1e-12)
        assert s["failed_solves"] == int(sum((~r["success"].values).sum() for r in runs))
        assert s["n_updates"] == sum(r.sizes["update"] for r in runs)
        cost = [run_summary(r)["closed_loop_cost"] for r in runs]
        assert s["closed_loop_cost_median"] == pytest.approx(np.median(cost), rel=1e-12)
        assert s["closed_loop_cost_p90"] == pytest.approx(np.quantile(cost, 0.9), rel=1e-12)
        for con in study.problem.constraint_names:
            j = list(study.problem.constraint_names).index(con)
            rate = np.mean([np.max(r["c"].values[:, j]) > VIOLATION_TOL for r in runs])
            assert s[f"violation_rate_{con}"] == rate
            margin = [-np.max(r["c"].values[:, j]) for r in runs]
            assert s[f"min_margin_{con}_median"] == pytest.approx(np.median(margin), rel=1e-12)
        for m in study.metrics:
            values = np.array([m(r) for r in runs])
            assert s[f"{m.name}_median"] == pytest.approx(np.median(values), rel=1e-12)
            assert s[f"{m.name}_mean"] == pytest.approx(np.mean(values), rel=1e-12)
            for t in m.thresholds:
                assert s[f"{m.name}_frac_below_{t:g}"] == np.mean(values < t)

        lo, hi = s["violation_rate_ci95"]
        assert lo <= s["violation_rate"] <= hi and hi - lo > 0.3  # 2 runs: a wide interval
        # the per-step violation frequency over the plants, from the run files
        bad = np.array([np.any(r["c"].values > VIOLATION_TOL, axis=1) for r in runs])
        assert s["step_violation_rate"] == pytest.approx(bad.mean(), rel=1e-12)
        # the steps of a run share its plant: the pooled rate's interval resamples runs
        assert s["step_violation_rate_ci95"] == ratio_interval(bad.sum(1), [b.size for b in bad])
        per_step = bad.mean(axis=0)
        assert s["step_violation_rate_max"] == pytest.approx(per_step.max(), rel=1e-12)
        assert s["step_violation_rate_max_step"] == int(np.argmax(per_step)) + 1
        assert s["step_violation_rate_max_ci95"] == rate_interval(int(bad.sum(0).max()), 2)
        # every plan certified, and the share from the runs' own bounds
        upper = np.concatenate([r["cert_eps_upper"].values for r in runs])
        assert s["certificate_checks"] == upper.size == s["n_updates"]
        assert s["certified_share"] == pytest.approx(np.mean(upper <= study.eps_g), rel=1e-12)
        lo, hi = s["closed_loop_cost_median_ci95"]
        assert lo <= s["closed_loop_cost_median"] <= hi
    # the controllers compared on the same runs, the clustered one the reference
    paired = summary["paired"]
    assert paired["reference"] == "clustered" and paired["nominal"]["n"] == 2
    vio = {c: [float(np.max(read_run(run_path(out, c, i))["c"].values) > 1e-4) for i in range(2)]
           for c in names}  # fmt: skip
    a_only = sum(a and not b for a, b in zip(vio["nominal"], vio["clustered"], strict=True))
    assert paired["nominal"]["violated"]["a_only"] == a_only
    assert "closed_loop_cost" in paired["nominal"]

    # summarize rebuilds the same from the stored records, without reading a run file
    # (it only looks at their sizes: zeros in their place go unnoticed by it)
    (out / "summary.json").unlink()
    for f in (out / "runs").glob("*/*.nc"):
        f.write_bytes(bytes(f.stat().st_size))
    assert summarize(out) == summary and (out / "summary.json").is_file()
    assert summarize_records([])["violation_rate"] is None


def test_failed_run_is_recorded_and_retried_on_resume(tmp_path, monkeypatch, capsys, study):
    out = tmp_path / "c"
    real = Experiment.run

    def flaky(self, controller, index=None, **kw):
        if index == 1:
            raise RuntimeError("plant blew up\non run 1")
        return real(self, controller, index, **kw)

    monkeypatch.setattr(Experiment, "run", flaky)
    summary = run_campaign(study, ["nominal"], 2, out, progress=True)
    bar = capsys.readouterr().err
    assert "2/2" in bar and "failed_runs=1" in bar

    s = summary["controllers"]["nominal"]
    assert s["n_runs"] == 1 and s["failed_runs"] == 1
    assert _finished(out) == {("nominal", 0)} and error_path(out, "nominal", 1).is_file()
    table = pd.read_csv(out / "runs.csv", keep_default_na=False)
    assert table["error"].tolist() == ["", "RuntimeError: plant blew up on run 1"]

    monkeypatch.setattr(Experiment, "run", real)
    summary = run_campaign(study, ["nominal"], 2, out, resume=True, progress=False)
    assert summary["controllers"]["nominal"]["failed_runs"] == 0
    assert summary["controllers"]["nominal"]["n_runs"] == 2
    assert not error_path(out, "nominal", 1).exists()


def test_resume_after_crash_equals_uninterrupted(tmp_path, monkeypatch, study):
    n = 4
    ref = tmp_path / "ref"
    run_campaign(study, ["nominal"], n, ref, progress=False)

    out = tmp_path / "crashed"
    real = Experiment.run
    calls: list[int] = []

    def dies_after_three(self, controller, index=None, **kw):
        if len(calls) == 3:
            raise _Crash
        calls.append(index)
        return real(self, controller, index, **kw)

    monkeypatch.setattr(Experiment, "run", dies_after_three)
    with pytest.raises(_Crash):
        run_campaign(study, ["nominal"], n, out, progress=False)
    assert _finished(out) == {("nominal", i) for i in range(3)}
    assert not (out / "summary.json").exists() and (out / "campaign.json").is_file()
    # the kill also hit writers: a stray temporary file, and a run file whose record is
    # missing (killed between the two writes); and one finished run was lost
    stray = run_path(out, "nominal", 3).with_name(".run_0003.x1y2z3.nc.tmp")
    stray.write_bytes(b"half a file")
    record_path(out, "nominal", 1).unlink()
    run_path(out, "nominal", 0).unlink()
    record_path(out, "nominal", 0).unlink()

    redone: list[int] = []

    def counting(self, controller, index=None, *, seed=0, **kw):
        redone.append(index)
        run = real(self, controller, index, seed=seed, **kw)
        expected = controller_seed(seed, index)
        assert run.attrs["run"] == index and run.attrs["study_seed"] == seed
        assert expected.spawn_key == (1, index)
        return run

    monkeypatch.setattr(Experiment, "run", counting)
    summary = run_campaign(study, ["nominal"], n, out, resume=True, progress=False)
    assert sorted(redone) == [0, 1, 3]  # run 2 was read back
    assert not stray.exists()
    _assert_same_runs(out, ref, n=n)
    assert _no_timing(summary) == _no_timing(json.loads((ref / "summary.json").read_text()))
    timing = [c for c in pd.read_csv(ref / "runs.csv").columns if "_ms_" in c]
    pd.testing.assert_frame_equal(
        pd.read_csv(out / "runs.csv").drop(columns=timing),
        pd.read_csv(ref / "runs.csv").drop(columns=timing),
    )
    # a second resume has nothing left to do
    redone.clear()
    run_campaign(study, ["nominal"], n, out, resume=True, progress=False)
    assert redone == []


@pytest.mark.parametrize("solver", ["ipopt", "fast"])
def test_reused_controllers_give_the_runs_of_new_ones(tmp_path, solver, study):
    # jobs=1 runs in this process: runs 1 and 2 reuse the controllers run 0 built
    n, names, e = 3, ["nominal", "clustered"], study.replace(solver=solver)
    task._BUILT.__dict__.pop("cache", None)
    run_campaign(e, names, n, tmp_path, jobs=1, progress=False)
    assert set(task._BUILT.cache) == {(e.token, c) for c in names}
    for c in names:
        for i in reversed(range(n)):
            fresh = e.run(c, i)
            xr.testing.assert_equal(_science(read_run(run_path(tmp_path, c, i))), _science(fresh))


def test_every_controller_of_a_campaign_is_built_once_per_worker(tmp_path, monkeypatch, study):
    # Tasks cycle through the controllers run by run: a cache smaller than their
    # number rebuilt a controller at every task.
    names = ["nominal", "nominal_linear", "backoff", "clustered", "random", "unsupervised"]
    task._BUILT.__dict__.pop("cache", None)
    built: list[str] = []
    original = Experiment.controller

    def counting(self, name, **kw):
        built.append(name)
        return original(self, name, **kw)

    monkeypatch.setattr(Experiment, "controller", counting)
    e = study.replace(n_samples=3, buffer_batches=1, certify_samples=0)
    run_campaign(e, names, 2, tmp_path, jobs=1, progress=False)
    assert sorted(built) == sorted(names)


def test_a_run_that_raises_drops_its_controller(tmp_path, monkeypatch, study):
    task._BUILT.__dict__.pop("cache", None)

    def boom(self, controller, index=None, **kw):
        raise RuntimeError("solver library crashed")

    monkeypatch.setattr(Experiment, "run", boom)
    summary = run_campaign(study, ["nominal"], 1, tmp_path, jobs=1, progress=False)
    assert summary["controllers"]["nominal"]["failed_runs"] == 1
    assert (study.token, "nominal") not in task._BUILT.cache


def test_backends_give_identical_runs_of_a_study_file(tmp_path):
    # the study comes from a file the worker processes cannot import: its functions
    # (dynamics, metric) travel to loky and Dask workers by value
    e, n, names = load_experiment(STUDY), 3, ["nominal", "clustered"]
    dirs = {"jobs1": tmp_path / "j1", "jobs2": tmp_path / "j2", "dask": tmp_path / "dk"}
    run_campaign(e, names, n, dirs["jobs1"], jobs=1, progress=False)
    run_campaign(e, names, n, dirs["jobs2"], jobs=2, progress=False)
    summary = run_campaign(e, names, n, dirs["dask"], dask_local=2, progress=False)
    assert summary["controllers"]["clustered"]["n_runs"] == n
    _assert_same_runs(dirs["jobs1"], dirs["jobs2"], names, n=n)
    _assert_same_runs(dirs["jobs1"], dirs["dask"], names, n=n)
    table = pd.read_csv(dirs["dask"] / "runs.csv")
    assert "productivity" in table.columns and table["productivity"].notna().all()


def test_a_campaign_keeps_a_copy_of_its_study_file(tmp_path):
    e = load_experiment(STUDY)
    run_campaign(e, ["nominal"], 1, tmp_path / "c", progress=False)
    copy = tmp_path / "c" / "experiment_source.py"
    assert copy.read_text() == Path(e.source["path"]).read_text()
    manifest = json.loads((tmp_path / "c" / "campaign.json").read_text())
    assert manifest["source"]["spec"] == STUDY and manifest["source"]["parameters"] == {}


def test_a_campaign_runs_again_from_its_folder_through_the_api(tmp_path):
    from snmpc.experiment import load_campaign

    e = load_experiment(f"{STUDY.rpartition(':')[0]}:make", {"spread": 0.1, "rho": 50.0})
    run_campaign(e, ["nominal", "clustered"], 2, tmp_path / "a", seed=4, progress=False)
    stored = load_campaign(tmp_path / "a")
    again = load_experiment(stored.source["spec"], stored.source["parameters"])
    assert again.to_dict() == e.to_dict()
    run_campaign(again, stored.controllers, stored.n_runs, tmp_path / "b", seed=stored.seed,
                 progress=False)  # fmt: skip
    _assert_same_runs(tmp_path / "a", tmp_path / "b", ("nominal", "clustered"), n=2)


# --------------------------------------------------------------------------- snmpc 0.1


def test_a_folder_of_snmpc_0_1_still_summarizes_and_reports(tmp_path):
    out = tmp_path / "legacy"
    shutil.copytree(DATA / "legacy_campaign", out)
    old = pd.read_csv(out / "runs.csv")
    summary = summarize(out)
    assert summary["n_runs"] == 2 and set(summary["controllers"]) == {"nominal", "clustered"}
    new = pd.read_csv(out / "runs.csv")
    assert len(new) == len(old) == 4
    # the experiment is loaded again from the folder's settings: the example's own
    # figures come back, equal to what snmpc 0.1 computed
    for key in ("violated", "max_violation", "failed_solves", "terminal_tumor", "min_lymphocytes"):
        np.testing.assert_allclose(new[key].values, old[key].values, rtol=1e-12, err_msg=key)
    s = summary["controllers"]["clustered"]
    assert s["terminal_tumor_median"] == pytest.approx(np.median(old.terminal_tumor[2:]))
    assert s["closed_loop_cost_median"] is None  # not recorded by snmpc 0.1
    from snmpc import write_report

    md = write_report(out).read_text()
    assert "| clustered | 2 |" in md and "patient" in md
    with pytest.raises(ValueError, match="older snmpc"):
        run_campaign(STUDIES["cancer"], ["nominal"], 1, out, progress=False)


# --------------------------------------------------------------------------- bad input


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    if not root.exists():
        return {}
    return {
        str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*")
    }


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"controllers": ["nominal", "mystery"]}, ValueError, "mystery"),
        ({"controllers": ["nominal", "nominal"]}, ValueError, "duplicate"),
        ({"controllers": "nominal"}, TypeError, "controllers"),
        ({"n_runs": 0}, ValueError, "n_runs"),
        ({"n_runs": 2.5}, TypeError, "n_runs"),
        ({"seed": -1}, ValueError, "seed"),
        ({"jobs": 0}, ValueError, "jobs"),
        ({"scheduler": "tcp://127.0.0.1:8786", "dask_local": 2}, ValueError, "at most one"),
        ({"dask_local": 0}, ValueError, "dask_local"),
        ({"dask_local": 2, "jobs": 2}, ValueError, "jobs"),
        ({"experiment": {"duration": 2}}, TypeError, "Experiment"),
    ],
)
def test_bad_arguments_raise_before_writing(tmp_path, kwargs, error, match):
    out = tmp_path / "c"
    args = {"experiment": STUDIES["bioreactor"], "controllers": ["nominal"], "n_runs": 2, **kwargs}
    with pytest.raises(error, match=match):
        run_campaign(
            args.pop("experiment"),
            args.pop("controllers"),
            args.pop("n_runs"),
            out,
            progress=False,
            **args,
        )
    assert not out.exists()


def test_bad_out_dir_raises_before_writing(tmp_path, study):
    # a folder that is not a campaign
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    before = _snapshot(foreign)
    with pytest.raises(ValueError, match="not a campaign folder"):
        run_campaign(study, ["nominal"], 1, foreign, progress=False)
    with pytest.raises(ValueError, match="not a campaign folder"):
        run_campaign(study, ["nominal"], 1, foreign, resume=True, progress=False)
    assert _snapshot(foreign) == before

    # a campaign of another experiment, or another seed, with or without resume
    other = tmp_path / "other"
    run_campaign(study.replace(duration=1.0, rho=3.0), ["nominal"], 1, other, progress=False)
    before = _snapshot(other)
    with pytest.raises(ValueError, match="differs from the given one in duration, n_steps, rho"):
        run_campaign(study, ["nominal"], 1, other, progress=False)
    with pytest.raises(ValueError, match="cannot resume.*duration, n_steps, rho"):
        run_campaign(study, ["nominal"], 1, other, resume=True, progress=False)
    with pytest.raises(ValueError, match="in seed"):
        run_campaign(study.replace(duration=1.0, rho=3.0), ["nominal"], 1, other, seed=1,
                     resume=True, progress=False)  # fmt: skip
    assert _snapshot(other) == before

    # an out_dir that is a file
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(ValueError, match="not a folder"):
        run_campaign(study, ["nominal"], 1, a_file, progress=False)


def test_atomic_files_get_the_permissions_of_a_plain_open(tmp_path):
    import stat

    mask = os.umask(0o022)
    try:
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
        path = atomic_write(tmp_path / "atomic.txt", "x")
    finally:
        os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode) == 0o644


# --------------------------------------------------------------------------- worker deaths

_DYING_STUDY = """
import json, os, time
from snmpc import Metric
from snmpc.examples import tanks

LOG, MARK, KILLER, ONCE = {log!r}, {mark!r}, {killer}, {once}


def dies(run):
    i = int(run.attrs["run"])
    start = time.time()
    if i == KILLER and not (ONCE and os.path.exists(MARK)):
        open(MARK, "w").close()
        os._exit(9)  # as a crash in native code, or the kernel killing it for memory
    time.sleep(0.3)
    with open(LOG, "a") as fh:
        fh.write(json.dumps([i, start, time.time()]) + "\\n")
    return 0.0


experiment = tanks.experiment(duration=4.0).replace(
    metrics=[Metric("dies", dies)], certify_samples=0
)
"""


def _dying_study(tmp_path, killer: int, once: bool) -> tuple[Experiment, Path]:
    log = tmp_path / "calls.log"
    path = tmp_path / "dying.py"
    text = _DYING_STUDY.format(log=str(log), mark=str(tmp_path / "mark"), killer=killer, once=once)
    path.write_text(text)
    return load_experiment(f"{path}:experiment"), log


def test_a_run_that_kills_its_worker_is_failed_and_the_others_finish(tmp_path):
    e, log = _dying_study(tmp_path, killer=3, once=False)
    summary = run_campaign(e, ["nominal"], 8, tmp_path / "c", jobs=2, progress=False)
    s = summary["controllers"]["nominal"]
    assert s["failed_runs"] == 1 and s["n_runs"] == 7
    table = pd.read_csv(tmp_path / "c" / RUNS_CSV, keep_default_na=False)
    failed = table[table.error != ""]
    assert failed.run.tolist() == [3] and failed.error.iloc[0].startswith("worker lost")
    assert sorted({json.loads(line)[0] for line in log.read_text().splitlines()}) == [
        0, 1, 2, 4, 5, 6, 7,
    ]  # fmt: skip


def test_a_worker_killed_once_does_not_make_the_rest_run_one_at_a_time(tmp_path, monkeypatch):
    """The rounds the campaign hands to joblib, not the workers' timing: after the crash,
    one round of every run not stored, on both workers."""
    import joblib

    rounds = []

    class Recorded(joblib.Parallel):
        def __call__(self, iterable):
            tasks = list(iterable)
            rounds.append((self.n_jobs, len(tasks)))
            return super().__call__(tasks)

    monkeypatch.setattr(joblib, "Parallel", Recorded)
    e, log = _dying_study(tmp_path, killer=0, once=True)
    out = tmp_path / "c"
    summary = run_campaign(e, ["nominal"], 10, out, jobs=2, progress=False)
    s = summary["controllers"]["nominal"]
    assert s["failed_runs"] == 0 and s["n_runs"] == 10
    # every run stored once, the one that killed its worker included
    table = pd.read_csv(out / RUNS_CSV, keep_default_na=False)
    assert sorted(table.run.tolist()) == list(range(10)) and (table.error == "").all()
    assert all(record_path(out, "nominal", i).is_file() for i in range(10))
    # a run in flight on the other worker when the pool broke is not stored: it runs again
    # (its metric may have been called before), the rest once
    calls = [json.loads(line)[0] for line in log.read_text().splitlines()]
    assert sorted(set(calls)) == list(range(10)) and len(calls) - 10 <= 1, calls
    # the crash's round, then one more of the runs not stored, in parallel: none alone
    assert len(rounds) == 2 and rounds[0] == (2, 10) and rounds[1][0] == 2, rounds


def test_a_task_of_a_campaign_that_is_gone_writes_nothing(tmp_path, study):
    run = study.replace(certify_samples=0).run("nominal", 0)
    out = tmp_path / "c"
    (out / RUNS_DIR / "nominal").mkdir(parents=True)
    (out / LOCK_FILE).write_text('{"pid": 1, "since": 2}')
    with pytest.raises(task.CampaignGone, match="no longer held"):
        task.store_run(out, study, "nominal", 0, run, lease='{"pid": 1, "since": 1}')
    assert list((out / RUNS_DIR / "nominal").iterdir()) == []
    task.store_run(out, study, "nominal", 0, run, lease='{"pid": 1, "since": 2}')
    assert record_path(out, "nominal", 0).is_file()
    # nor does its failure remove what the folder's campaign stored
    task.record_failure(out, "nominal", 0, "boom", "", lease='{"pid": 1, "since": 1}')
    assert record_path(out, "nominal", 0).is_file()
    assert not error_path(out, "nominal", 0).exists()


class _Box:
    """A sampler of one's own, as the Sampler protocol allows: no ``__repr__``."""

    def __init__(self, lower, upper) -> None:
        self.lower, self.upper, self.nw = np.asarray(lower), np.asarray(upper), len(lower)

    def sample(self, rng, n):
        return rng.uniform(self.lower, self.upper, size=(n, self.nw))


def _resume(first: Experiment, second: Experiment, out: Path) -> str:
    run_campaign(first, ["nominal"], 1, out, progress=False)
    try:
        run_campaign(second, ["nominal"], 2, out, resume=True, progress=False)
    except ValueError as exc:
        return str(exc)
    return ""


def test_a_resume_tells_studies_apart_by_what_they_draw_and_compute(tmp_path, study):
    w = study.problem.w_nominal
    study = study.replace(certify_samples=0)
    box = lambda: _Box(0.9 * w, 1.1 * w)  # noqa: E731
    same = study.replace(plants=box(), sampler=box())
    assert _resume(same, study.replace(plants=box(), sampler=box()), tmp_path / "a") == ""
    data = snmpc.DataSampler(np.tile(w, (5, 1)) * 0.9)
    other = snmpc.DataSampler(np.tile(w, (5, 1)) * 1.1)
    refused = _resume(study.replace(plants=data), study.replace(plants=other), tmp_path / "b")
    assert refused.endswith("differs from the given one in plants_draws"), refused
    metric = snmpc.Metric("answer", lambda run: 42.0)
    changed = snmpc.Metric("answer", lambda run: 43.0)
    plain = study.replace(typical_by="closed_loop_cost")
    refused = _resume(
        plain.replace(metrics=[metric]), plain.replace(metrics=[changed]), tmp_path / "c"
    )
    assert refused.endswith("in metrics_code"), refused


def test_a_folder_of_an_older_version_resumes_when_its_new_settings_are_defaults(tmp_path, study):
    out = tmp_path / "old"
    run_campaign(study, ["nominal"], 1, out, progress=False)
    manifest = json.loads((out / "campaign.json").read_text())
    for key in ("margin", "certify_samples", "sampler_draws", "metrics_code"):
        manifest["experiment"].pop(key)  # written before these existed
    (out / "campaign.json").write_text(json.dumps(manifest))
    run_campaign(study, ["nominal"], 2, out, resume=True, progress=False)
    assert _finished(out) == {("nominal", 0), ("nominal", 1)}
    with pytest.raises(ValueError, match="differs from the given one in margin"):
        run_campaign(study.replace(margin="cantelli"), ["nominal"], 3, out, resume=True)
    # the certificate changes no run: a resume may certify differently
    run_campaign(study.replace(certify_samples=0), ["nominal"], 3, out, resume=True)
    s = summarize(out)["controllers"]["nominal"]
    assert s["n_runs"] == 3 and s["certificate_checks"] == 2 * s["n_updates"] // 3


def test_a_folder_of_a_newer_version_says_so(tmp_path, study):
    run_campaign(study, ["nominal"], 1, tmp_path, progress=False)
    manifest = json.loads((tmp_path / "campaign.json").read_text())
    manifest["format"] = 99
    (tmp_path / "campaign.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="newer snmpc .format 99"):
        summarize(tmp_path)


@pytest.mark.parametrize("backend", [{"dask_local": 2}, {"scheduler": "tcp://127.0.0.1:1"}])
def test_dask_backends_without_dask_say_what_to_install(tmp_path, monkeypatch, backend, study):
    monkeypatch.setattr(backends, "has_dask", lambda: False)
    out = tmp_path / "study"
    with pytest.raises(ValueError, match=r"pip install 'snmpc\[dask\]'"):
        run_campaign(study, ["nominal"], 1, out, progress=False, **backend)
    assert not out.exists()  # refused before anything was written


# --------------------------------------------------------------------------- true plants


def _plants_equal_run_files(out: Path, label: str = "run") -> int:
    """Check every finished row's w_true_<p> against its run file; return the rows."""
    table = pd.read_csv(out / RUNS_CSV)
    rows = table[table["error"].isna()] if "error" in table else table
    checked = 0
    for _, row in rows.iterrows():
        run = read_run(run_path(out, row["controller"], int(row["run"]), label))
        columns = [f"w_true_{p}" for p in run["parameter"].values]
        np.testing.assert_array_equal(row[columns].to_numpy(float), run["w_true"].values)
        checked += 1
    return checked


def test_stored_folders_of_earlier_versions_get_their_plants_in_runs_csv(tmp_path):
    # snmpc 0.1 (cancer): from the run files it reads anyway
    legacy = tmp_path / "legacy"
    shutil.copytree(DATA / "legacy_campaign", legacy)
    summarize(legacy)
    assert _plants_equal_run_files(legacy, label="patient") == 4
    # a folder of this format (tanks) whose records predate the plants: from the study
    # loaded again by name, which still draws the same plants
    stored = tmp_path / "stored"
    shutil.copytree(ROOT / "docs" / "reproduction" / "risk_matched_tanks" / "paper", stored)
    summarize(stored)
    assert _plants_equal_run_files(stored) == 12
    snmpc.write_report(stored)
    assert "### Runs that violate a constraint" in (stored / "report" / "report.md").read_text()


def _strip_plants(out: Path) -> None:
    """Records as a version that did not store the plant's parameters wrote them."""
    from snmpc.experiment._storage import seal

    for path in out.glob("runs/*/run_*.json"):
        if path.name.endswith(".error.json"):
            continue
        record = json.loads(path.read_text())
        record.pop("checksum")
        record.pop("w_true", None)
        atomic_write(path, json.dumps(seal(record)))


@pytest.mark.parametrize("spec", ["cancer", "tanks"])
def test_plants_from_a_study_loaded_again_only_when_it_draws_the_same_plants(tmp_path, spec):
    parameters = {"duration": 2.0} if spec == "cancer" else {"duration": 6.0}
    study = load_experiment(spec, parameters).replace(n_samples=3, buffer_batches=1)
    out = tmp_path / "c"
    run_campaign(study, ["nominal"], 2, out, progress=False)
    _strip_plants(out)
    summarize(out)
    assert _plants_equal_run_files(out) == 2
    # the study's plants changed since (its draws' digest differs): left unknown, not wrong
    manifest = json.loads((out / "campaign.json").read_text())
    manifest["experiment"]["plants_draws"] = "0" * 16
    atomic_write(out / "campaign.json", json.dumps(manifest))
    summarize(out)
    table = pd.read_csv(out / RUNS_CSV)
    columns = [f"w_true_{p}" for p in study.problem.parameters]
    assert list(table.columns[-len(columns) - 1 : -1]) == columns
    assert table[columns].isna().all().all()
