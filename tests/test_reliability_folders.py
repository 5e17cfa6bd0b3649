"""Reliability of campaign folders, sweeps and reports under faults a harness injected.

Each case is one fault, kept so that a later change cannot bring it back: a lost Dask
scheduler, a second sweep into a folder in use, a ``campaign.json`` edited by hand, a
run file patched in place, a metric that cannot be pickled, Ctrl-C on a local Dask
cluster. A fault ends in one of two ways: refused (one line of error, a non-zero exit,
no traceback, nothing written), or recorded as what it is, with ``--resume`` giving the
result of a campaign that never met it.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner

import snmpc
from snmpc.cli import main
from snmpc.examples import tanks
from snmpc.experiment import run_campaign, run_sweep
from snmpc.experiment._storage import LOCK_FILE, folder_lock, run_path

#: The command line as the ``snmpc`` script runs it (a signal during its imports, as under
#: load, ends it as one during the command does).
CLI = [sys.executable, "-c", "import sys; from snmpc_launcher import main; sys.exit(main())"]
DASK = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
#: The small tanks study of the Dask tests, on the command line and as an experiment.
TANKS = ["tanks", "--duration", "6", "--buffer-batches", "1", "--set", "n_samples=3",
         "--set", "certify_samples=10"]  # fmt: skip
STUDY = tanks.experiment().replace(duration=6.0, buffer_batches=1, n_samples=3,
                                   certify_samples=10)  # fmt: skip
NAMES = ["nominal", "clustered"]


def _one_line(code: int, err: str, message: str) -> None:
    assert code != 0, err
    assert message in err, err
    assert "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err


def _snapshot(folder: Path) -> dict[str, bytes]:
    """Every file below ``folder`` (but the lock), by its path: to see that nothing changed."""
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != LOCK_FILE
    }


def _no_timing(folder: Path) -> pd.DataFrame:
    table = pd.read_csv(folder / "runs.csv")
    timing = [c for c in table.columns if "_ms_" in c or c.endswith("_ms") or "startup" in c]
    return table.drop(columns=timing)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A campaign of the two controllers, three runs each, with its summaries."""
    out = tmp_path_factory.mktemp("finished") / "c"
    run_campaign(STUDY, NAMES, 3, out, progress=False)
    return out


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# --------------------------------------------------------------------- campaign.json


def _set(field: str, value):
    def edit(manifest: dict) -> None:
        manifest[field] = value

    return edit


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (_set("n_runs", -1), "its 'n_runs' must be a whole number from 1 to"),
        (_set("n_runs", 1.5), "its 'n_runs' must be a whole number"),
        (_set("n_runs", True), "its 'n_runs' must be a whole number"),
        (_set("n_runs", 10**8), "its 'n_runs' must be a whole number from 1 to 10000000"),
        (_set("controllers", "nominal"), "its 'controllers' must be a list of distinct"),
        (_set("controllers", ["nominal", "nominal"]), "its 'controllers' must be a list"),
        (_set("controllers", ["../x"]), "its 'controllers' must be a list"),
        (_set("seed", -3), "its 'seed' must be a whole number >= 0"),
        (_set("experiment", [1]), "its 'experiment' must be an object"),
        (_set("source", "tanks"), "its 'source' must be an object or null"),
        (_set("presentation", {"metrics": "cost"}), "its 'presentation.metrics' must be"),
    ],
    ids=[
        "n_runs -1",
        "n_runs 1.5",
        "n_runs true",
        "n_runs 1e8",
        "controllers a string",
        "controllers twice",
        "controllers a path",
        "seed -3",
        "experiment a list",
        "source a string",
        "metrics a string",
    ],  # fmt: skip
)
def test_a_campaign_file_edited_by_hand_is_refused_naming_its_field(
    finished, tmp_path, edit, message
):
    out = _copy(finished, tmp_path / "c")
    manifest = json.loads((out / "campaign.json").read_text())
    edit(manifest)
    (out / "campaign.json").write_text(json.dumps(manifest))
    before = _snapshot(out)
    res = CliRunner().invoke(main, ["report", str(out)])
    _one_line(res.exit_code, res.output, message)
    assert f"{out / 'campaign.json'} is not a campaign file" in res.output
    assert _snapshot(out) == before  # neither runs.csv nor summary.json rewritten


def test_a_report_works_on_the_runs_stored_not_on_n_runs(finished, tmp_path, monkeypatch):
    from snmpc.experiment import _summary

    out = _copy(finished, tmp_path / "c")
    manifest = json.loads((out / "campaign.json").read_text())
    manifest["n_runs"] = 10**7  # by hand: three runs stored per controller
    (out / "campaign.json").write_text(json.dumps(manifest))
    looked_up = []
    files = _summary._files
    monkeypatch.setattr(_summary, "_files", lambda c, *a: looked_up.append(a) or files(c, *a))
    res = CliRunner().invoke(main, ["report", str(out)])
    assert res.exit_code == 0, res.output
    assert sorted(looked_up) == sorted((c, i) for c in NAMES for i in range(3))
    summary = json.loads((out / "summary.json").read_text())["controllers"]
    assert summary["clustered"]["n_runs"] == 3
    assert summary["clustered"]["n_missing"] == 10**7 - 3


def test_a_report_of_no_finished_run_writes_nothing(finished, tmp_path):
    out = _copy(finished, tmp_path / "c")
    for nc in out.glob("runs/*/run_*.json"):
        nc.unlink()  # the records gone: no finished run left
    before = _snapshot(out)
    res = CliRunner().invoke(main, ["report", str(out)])
    _one_line(res.exit_code, res.output, "has no finished run to report")
    assert _snapshot(out) == before


# --------------------------------------------------------------------- patched run files


@pytest.mark.parametrize("which", ["drawn", "not drawn"])
def test_the_report_verifies_the_run_files_it_draws_and_names_the_others(finished, tmp_path, which):
    out = _copy(finished, tmp_path / "c")
    res = CliRunner().invoke(main, ["report", str(out)])
    assert res.exit_code == 0, res.output
    text = (out / "report" / "report.md").read_text()
    typical = int(text.split("### Typical closed loops (run ")[1].split(")")[0])
    for c in NAMES:
        assert f"`{run_path(out, c, typical).name}` of {c}" in text
    assert "Not verified: the other 4 run files" in text
    index = typical if which == "drawn" else (typical + 1) % 3
    nc = run_path(out, "clustered", index)
    data = bytearray(nc.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one byte flipped: the size its record says, other content
    nc.write_bytes(bytes(data))
    res = CliRunner().invoke(main, ["report", str(out)])
    assert res.exit_code == 0, res.output
    text = (out / "report" / "report.md").read_text()
    typical_part = text.split("### Typical closed loops")[1].split("## Checks")[0]
    if which == "drawn":  # found where it is drawn, and not drawn from
        assert "not the file its record describes" in typical_part
        assert "typical_clustered.png" not in typical_part
    else:  # not read: the report says so
        assert "damaged" not in typical_part
        assert "Not verified: the other 4 run files" in text


# --------------------------------------------------------------------- pickling


def _unpicklable_metric() -> snmpc.Metric:
    lock = threading.Lock()  # no pickler can send a lock

    def held(run, lock=lock) -> float:
        return 0.0

    return snmpc.Metric("held", held)


@pytest.mark.parametrize("backend", [{"jobs": 2}, {"dask_local": 2}], ids=["jobs 2", "dask"])
def test_a_metric_that_cannot_be_pickled_is_one_error_before_any_work(tmp_path, backend):
    e = STUDY.replace(metrics=[_unpicklable_metric()])
    out = tmp_path / "c"
    with pytest.raises(ValueError) as info:
        run_campaign(e, ["nominal"], 4, out, progress=False, **backend)
    msg = str(info.value)
    assert "metric 'held' cannot be pickled" in msg and len(msg.splitlines()) == 1
    assert len(msg) < 400, msg  # not the task graph
    assert not out.exists()


# --------------------------------------------------------------------- sweeps


def test_a_second_sweep_into_a_folder_in_use_is_refused_before_writing(tmp_path):
    out = tmp_path / "s"
    run_sweep(STUDY, {"n_clusters": [1, 2]}, ["clustered"], 1, out, progress=False)
    before = _snapshot(out)
    with folder_lock(out, "snmpc sweep"):  # as the first sweep, still running, holds it
        res = CliRunner().invoke(
            main,
            ["sweep", *TANKS, "--grid", "n_clusters=1,2,3", "--controllers", "clustered",
             "--runs", "1", "--no-progress", "--resume", "--out", str(out)],
        )  # fmt: skip
    _one_line(res.exit_code, res.output, "is in use by snmpc sweep")
    assert _snapshot(out) == before
    assert json.loads((out / "sweep.json").read_text())["grid"] == {"n_clusters": [1, 2]}


# --------------------------------------------------------------------- Dask


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=300)


def _wait_for(condition, timeout: float = 180.0) -> None:
    t0 = time.monotonic()
    while not condition():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out waiting")
        time.sleep(0.05)


@pytest.mark.skipif(DASK is None, reason="the dask command line is not installed")
@pytest.mark.xdist_group("dask-cluster")
def test_a_lost_scheduler_ends_the_campaign_and_stores_no_run_in_flight(tmp_path):
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    sched_file = tmp_path / "scheduler.json"
    quiet = {"cwd": tmp_path, "env": env, "stdout": subprocess.DEVNULL,
             "stderr": subprocess.DEVNULL}  # fmt: skip
    scheduler = subprocess.Popen(
        [DASK, "scheduler", "--scheduler-file", str(sched_file), "--port", "0",
         "--no-dashboard"], **quiet,
    )  # fmt: skip
    procs = [scheduler]
    out, ref = tmp_path / "c", tmp_path / "ref"
    args = ["campaign", *TANKS, "--controllers", "nominal,clustered", "--runs", "12",
            "--no-progress"]  # fmt: skip
    try:
        _wait_for(sched_file.is_file, 60)
        address = json.loads(sched_file.read_text())["address"]
        procs.append(
            subprocess.Popen(
                [DASK, "worker", address, "--nworkers", "2", "--nthreads", "1", "--no-dashboard"],
                **quiet,
            )  # fmt: skip
        )
        campaign = subprocess.Popen(
            [*CLI, *args, "--scheduler", address, "--out", str(out)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        procs.append(campaign)
        _wait_for(lambda: len(list(out.glob("runs/*/run_*.json"))) >= 2)
        scheduler.send_signal(signal.SIGKILL)
        _, err = campaign.communicate(timeout=120)
        _one_line(campaign.returncode, err, "lost the Dask cluster")
        assert "--resume" in err
    finally:
        for p in reversed(procs):
            p.kill()
            p.wait(timeout=30)
    assert not list(out.glob("runs/*/*.error.json"))  # no run is a failure of its controller
    assert not (out / LOCK_FILE).exists()
    res = _cli(*args, "--jobs", "1", "--resume", "--out", str(out))  # another "cluster"
    assert res.returncode == 0, res.stderr
    assert _cli(*args, "--jobs", "1", "--out", str(ref)).returncode == 0
    pd.testing.assert_frame_equal(_no_timing(out), _no_timing(ref))


@pytest.mark.skipif(DASK is None, reason="dask is not installed")
@pytest.mark.xdist_group("dask-cluster")
def test_a_local_dask_worker_that_cannot_start_is_one_line_and_stores_nothing(tmp_path):
    bad = tmp_path / "bad_preload.py"
    bad.write_text("raise RuntimeError('this worker cannot start')\n")
    out = tmp_path / "c"
    code = (
        "import sys, dask; from snmpc.cli import main; "
        f"dask.config.set({{'distributed.worker.preload': [{str(bad)!r}]}}); sys.exit(main())"
    )
    args = ["campaign", *TANKS, "--runs", "2", "--no-progress", "--dask-local", "2"]
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, "-c", code, *args, "--out", str(out)],
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert time.monotonic() - t0 < 120
    _one_line(res.returncode, res.stderr, "one of the 2 local Dask workers failed to start")
    assert not list(out.glob("runs/*/run_*.json")) and not (out / "summary.json").exists()


@pytest.mark.skipif(DASK is None, reason="dask is not installed")
@pytest.mark.xdist_group("dask-cluster")
def test_a_local_dask_campaign_beside_another_cluster_says_nothing_of_ports(tmp_path):
    import socket

    taken = socket.socket()  # the port of another cluster's dashboard, 8787, in use
    try:
        taken.bind(("", 8787))
        taken.listen(1)
    except OSError:
        pass  # in use already
    try:
        res = _cli("campaign", *TANKS, "--runs", "1", "--no-progress", "--dask-local", "1",
                   "--out", str(tmp_path / "c"))  # fmt: skip
    finally:
        taken.close()
    assert res.returncode == 0, res.stderr
    assert "already in use" not in res.stderr and "Traceback" not in res.stderr, res.stderr


def _spawned(pid: int) -> list[int]:
    """The processes that ``pid`` spawned with multiprocessing (Dask's workers among them)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if (
                int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid
                and "spawn_main" in (stat.parent / "cmdline").read_text()
            ):
                out.append(int(stat.parent.name))
        except (OSError, ValueError):
            continue
    return out


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


#: When the signal comes: what is waited for before it is sent.
_WHEN = {
    "with runs stored": lambda proc, out: len(list(out.glob("runs/*/run_*.json"))) >= 1,
    "while its cluster starts": lambda proc, out: bool(_spawned(proc.pid)),  # importing
}


@pytest.mark.skipif(DASK is None, reason="dask is not installed")
@pytest.mark.xdist_group("dask-cluster")
@pytest.mark.parametrize(
    ("when", "sig", "code"),
    [
        ("with runs stored", signal.SIGINT, 130),
        ("while its cluster starts", signal.SIGINT, 130),
        ("while its cluster starts", signal.SIGTERM, 143),
    ],
)
def test_ctrl_c_on_a_local_dask_cluster_is_one_line_and_resumes(tmp_path, when, sig, code):
    out, ref = tmp_path / "c", tmp_path / "ref"
    args = ["campaign", *TANKS, "--controllers", "nominal,clustered", "--runs", "8",
            "--no-progress"]  # fmt: skip
    proc = subprocess.Popen(
        [*CLI, *args, "--dask-local", "2", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,  # a terminal's Ctrl-C reaches the whole process group
    )  # fmt: skip
    try:
        _wait_for(lambda: _WHEN[when](proc, out))
        workers = _spawned(proc.pid)
        stored = {p.name for p in out.glob("runs/*/run_*.json")}
        t0 = time.monotonic()
        os.killpg(proc.pid, sig)
        _, err = proc.communicate(timeout=60)
        took = time.monotonic() - t0
    finally:
        proc.kill()
    assert proc.returncode == code, err
    _one_line(proc.returncode, err, f"interrupted ({sig.name})")
    assert "IOLoop" not in err and took < 10.0
    assert not (out / "summary.json").exists() and not (out / LOCK_FILE).exists()
    if when == "while its cluster starts":  # no run began, none is stored as finished
        assert not stored and not list(out.glob("runs/*/run_*.json"))
    _wait_for(lambda: not any(_running(p) for p in workers), timeout=5.0)
    assert _cli(*args, "--jobs", "1", "--resume", "--out", str(out)).returncode == 0
    assert _cli(*args, "--jobs", "1", "--out", str(ref)).returncode == 0
    pd.testing.assert_frame_equal(_no_timing(out), _no_timing(ref))
