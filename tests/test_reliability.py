"""Reliability under interruption, damaged files, concurrent use, OS errors and scale.

Each case of the reliability issue is kept here, so that a later change cannot bring it
back: interrupts that a solve swallows, signals to a campaign and its workers, damaged
run files and records, a folder used twice, OS errors, unreachable schedulers, values too
large to run, a plant whose integration fails, and the smaller refusals. Most run the
command line in a subprocess, as a user does, with the study file of
``tests/studies/bioreactor.py`` or the built-in experiments.
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd
import pytest
import xarray as xr
from click.testing import CliRunner

import snmpc
from snmpc import _jit
from snmpc._controller import Plan
from snmpc._interrupt import Terminated, check, interruptible, shielded
from snmpc.cli import main
from snmpc.experiment import load_experiment, run_campaign, summarize
from snmpc.experiment._storage import (
    LOCK_FILE,
    atomic_write,
    atomic_write_set,
    folder_lock,
    record_path,
    run_path,
    write_run,
)

ROOT = Path(__file__).resolve().parents[1]
STUDY = f"{ROOT / 'tests' / 'studies' / 'bioreactor.py'}:experiment"
#: The command line as the ``snmpc`` script runs it (a signal during its imports, as under
#: load, ends it as one during the command does).
CLI = [sys.executable, "-c", "import sys; from snmpc_launcher import main; sys.exit(main())"]


def _cli(*args: str, **kw) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=300, **kw)


def _one_line(res, message: str, code: int = 1) -> None:
    err = res.stderr if hasattr(res, "stderr") and res.stderr is not None else res.output
    assert res.returncode == code if hasattr(res, "returncode") else res.exit_code == code
    assert message in err, err
    assert "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err


def _no_timing(folder: Path) -> pd.DataFrame:
    table = pd.read_csv(folder / "runs.csv")
    return table.drop(columns=[c for c in table.columns if "_ms_" in c or c.endswith("_ms")])


def _wait_for(condition, timeout: float = 120.0, period: float = 0.05) -> None:
    t0 = time.monotonic()
    while not condition():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out waiting")
        time.sleep(period)


# --------------------------------------------------------------------------- interrupts


class SwallowsCtrlC:
    """A controller whose solve receives Ctrl-C and swallows it, as CasADi's solvers do."""

    name = "swallows"

    def __init__(self, problem, at_update: int) -> None:
        self.problem, self.at, self.updates = problem, at_update, 0

    def reset(self, seed=None) -> None:
        self.updates = 0

    def plan(self, x, t, *, u_prev=None) -> Plan:
        self.updates += 1
        if self.updates == self.at:
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.5)  # the signal arrives "inside the solve" ...
            except KeyboardInterrupt:
                pass  # ... which reports a failed solve and goes on
        u = np.tile(self.problem.u_lb, (self.problem.horizon, 1))
        timings = {"solve": 0.0, "update": 0.0, "batch": 0.0, "clustering": 0.0}
        return Plan(
            u=u, success=True, status="ok", iterations=1, slack=np.zeros(0), timings=timings
        )


def test_an_interrupt_a_solve_swallows_still_stops_the_closed_loop():
    e = load_experiment(STUDY)
    ctrl = SwallowsCtrlC(e.problem, at_update=3)
    with pytest.raises(KeyboardInterrupt):
        snmpc.simulate(ctrl, snmpc.Plant(e.problem), e.initial_state(0), n_steps=20)
    assert ctrl.updates == 3  # it stopped at the update that swallowed the signal
    # the handlers are restored: a later loop runs normally
    run = snmpc.simulate(SwallowsCtrlC(e.problem, at_update=99), snmpc.Plant(e.problem),
                         e.initial_state(0), n_steps=4)  # fmt: skip
    assert run.sizes["step"] == 4


def test_a_shield_outside_interruptible_lets_the_write_end_first(tmp_path):
    # as `snmpc simulate` writes its files, after the closed loop's interruptible block
    before = signal.getsignal(signal.SIGINT)
    done = []

    def slow(tmp: str) -> None:
        Path(tmp).write_text("x")
        if not done:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C while the first file is written
        time.sleep(0.05)
        done.append(tmp)

    with pytest.raises(KeyboardInterrupt):
        atomic_write_set(tmp_path, {"a.txt": slow, "b.txt": slow})
    assert len(done) == 2 and (tmp_path / "a.txt").exists() and (tmp_path / "b.txt").exists()
    assert signal.getsignal(signal.SIGINT) is before


def test_a_second_signal_is_not_held_back_by_a_shield():
    # a solve that does not end: pressing Ctrl-C twice stops it
    reached = []
    with interruptible(), pytest.raises(KeyboardInterrupt), shielded():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        reached.append("after the first")
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        reached.append("after the second")
    assert reached == ["after the first"]


def test_an_ignored_sigint_stays_ignored_in_a_shield():
    # a batch worker ignores Ctrl-C (its owner handles it): its shielded solves must not
    # start catching it, or the owner's Ctrl-C would fail the worker's task
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with shielded():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
        check()  # nothing recorded
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


def test_sigterm_wins_over_an_earlier_sigint():
    # a SIGINT that a solve swallowed, then SIGTERM: the CLI exits with 143, not 130.
    # BaseException is caught so that a KeyboardInterrupt fails this test, not the session.
    with interruptible():
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                os.kill(os.getpid(), sig)
                time.sleep(0.05)
            except (KeyboardInterrupt, Terminated):
                pass  # swallowed
        with pytest.raises(BaseException) as at_check:
            check()
        with pytest.raises(BaseException) as at_shield_end, shielded():
            pass
    with interruptible(), pytest.raises(BaseException) as at_second, shielded():
        os.kill(os.getpid(), signal.SIGTERM)  # waits for the shield ...
        time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)  # ... until a second signal: still SIGTERM
        time.sleep(0.05)
    assert (at_check.type, at_shield_end.type, at_second.type) == (Terminated,) * 3


BACKENDS = {"jobs 1": ["--jobs", "1"], "jobs 2": ["--jobs", "2"], "dask": ["--dask-local", "2"]}


#: The campaign the signal tests interrupt: long enough to be stopped in the middle.
_INTERRUPTED = ["campaign", "cancer", "--set", "preset=paper", "--duration", "4",
                "--controllers", "nominal,clustered", "--runs", "8", "--no-progress"]  # fmt: skip


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> pd.DataFrame:
    """The runs of :data:`_INTERRUPTED` in one process, never stopped: what every
    interrupted and resumed campaign must end with, whatever its backend or signal."""
    ref = tmp_path_factory.mktemp("uninterrupted") / "ref"
    assert _cli(*_INTERRUPTED, "--jobs", "1", "--out", str(ref)).returncode == 0
    return _no_timing(ref)


@pytest.mark.parametrize(
    ("backend", "sig", "code"),
    [
        ("jobs 1", signal.SIGINT, 130),
        ("jobs 1", signal.SIGTERM, 143),
        ("jobs 2", signal.SIGINT, 130),
        ("jobs 2", signal.SIGTERM, 143),
        ("dask", signal.SIGINT, 130),  # a terminal's Ctrl-C reaches every worker too
    ],
)
def test_a_signal_stops_a_campaign_promptly_and_nothing_half_done_is_finished(
    tmp_path, uninterrupted, backend, sig, code
):
    out, args = tmp_path / "c", _INTERRUPTED
    jobs = BACKENDS[backend]
    proc = subprocess.Popen(
        [*CLI, *args, *jobs, "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # a terminal's Ctrl-C reaches the whole process group
    )
    _wait_for(lambda: len(list(out.glob("runs/clustered/*.json"))) >= 1)
    t0 = time.monotonic()
    os.killpg(proc.pid, sig)
    _, err = proc.communicate(timeout=60)
    assert time.monotonic() - t0 < 10.0
    assert proc.returncode == code, err
    assert "interrupted" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    assert not (out / "summary.json").exists() and not (out / LOCK_FILE).exists()
    # every run stored as finished is a whole run: resuming ends with the uninterrupted study
    assert _cli(*args, *jobs, "--out", str(out), "--resume").returncode == 0
    pd.testing.assert_frame_equal(_no_timing(out), uninterrupted)


def test_simulate_stops_promptly_on_ctrl_c(tmp_path):
    proc = subprocess.Popen(
        [
            *CLI,
            "simulate",
            "cancer",
            "--controller",
            "clustered",
            "--solver",
            "ipopt",
            "--out",
            str(tmp_path / "s"),
        ],  # fmt: skip
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    # into the closed loop (40 days with IPOPT take about 15 s), or, on a loaded machine,
    # still in the imports: the same exit and one line either way
    time.sleep(4.0)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert time.monotonic() - t0 < 5.0 and proc.returncode == 130, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "s" / "summary.json").exists()


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _loky(pid: int) -> list[int]:
    """The loky processes of ``pid``: its joblib workers and their resource tracker."""
    out = []
    for child in _children(pid):
        try:
            if "loky" in Path(f"/proc/{child}/cmdline").read_text():
                out.append(child)
        except OSError:
            continue
    return out


#: When the campaign is killed: what is waited for first, and how long its workers may
#: take to notice.
_KILLED = {
    "with runs stored": (lambda out, pid: len(list(out.glob("runs/*/*.json"))) >= 2, 10.0),
    "as its workers start": (lambda out, pid: len(_loky(pid)) >= 3, 3.0),  # none has a task
}


@pytest.mark.parametrize("when", list(_KILLED))
def test_workers_do_not_outlive_a_killed_campaign(tmp_path, when):
    proc = subprocess.Popen(
        [*CLI, "campaign", STUDY, "--controllers", "nominal,clustered", "--runs", "40",
         "--jobs", "2", "--no-progress", "--out", str(tmp_path / "c")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    ready, grace = _KILLED[when]
    _wait_for(lambda: ready(tmp_path / "c", proc.pid), period=0.01)
    workers = _loky(proc.pid)
    assert workers, "no worker process found"
    proc.kill()  # kill -9: the campaign cannot tell its workers
    proc.wait()
    _wait_for(lambda: not any(_running(p) for p in workers), timeout=grace)


# --------------------------------------------------------------------------- damaged files


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("finished") / "c"
    run_campaign(load_experiment(STUDY), ["nominal", "clustered"], 4, out, progress=False)
    return out


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize(
    "damage",
    [
        "truncated run file",
        "garbage run file",
        "patched run file",
        "patched record",
        "garbage record",
    ],
)
def test_a_damaged_run_is_found_named_and_computed_again(finished, tmp_path, damage):
    out = _copy(finished, tmp_path / "c")
    nc, rec = run_path(out, "clustered", 2), record_path(out, "clustered", 2)
    if damage == "truncated run file":
        nc.write_bytes(nc.read_bytes()[:500])
    elif damage == "garbage run file":
        nc.write_bytes(b"not netCDF at all")
    elif damage == "patched run file":  # one byte flipped: same size, other content
        data = bytearray(nc.read_bytes())
        data[len(data) // 2] ^= 0xFF
        nc.write_bytes(bytes(data))
    elif damage == "patched record":  # a number changed, the checksum left as it was
        record = json.loads(rec.read_text())
        record["metrics"]["closed_loop_cost"] += 1.0
        rec.write_text(json.dumps(record))
    else:
        rec.write_text("{ not json")
    if damage != "patched run file":  # a same-size patch is found where the file is read
        summary = summarize(out)
        assert summary["controllers"]["clustered"]["n_damaged"] == 1
        assert summary["controllers"]["clustered"]["n_runs"] == 3
        table = pd.read_csv(out / "runs.csv", keep_default_na=False)
        assert (
            table.loc[(table.controller == "clustered") & (table.run == 2), "error"]
            .iloc[0]
            .startswith("damaged")
        )
        res = CliRunner().invoke(main, ["report", str(out)])
        assert res.exit_code == 0, res.output
        assert "Damaged runs" in (out / "report" / "report.md").read_text()
    # --resume finds it (the run file against its recorded SHA-256) and computes it again
    args = ["campaign", STUDY, "--controllers", "nominal,clustered", "--runs", "4"]
    res = CliRunner().invoke(main, [*args, "--no-progress", "--resume", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "1 damaged run(s)" in res.stderr and "clustered 2" in res.stderr
    pd.testing.assert_frame_equal(_no_timing(out), _no_timing(finished))


def test_reading_a_patched_run_file_is_refused(finished, tmp_path):
    from snmpc.experiment._storage import DamagedRun
    from snmpc.experiment._summary import scan

    out = _copy(finished, tmp_path / "c")
    nc = run_path(out, "nominal", 1)
    data = bytearray(nc.read_bytes())
    data[-100] ^= 0x01
    nc.write_bytes(bytes(data))
    st = scan(out)
    st.read("nominal", 0)  # an intact run reads
    with pytest.raises(DamagedRun, match="not the file its record describes"):
        st.read("nominal", 1)


# --------------------------------------------------------------------------- the folder lock


def test_a_folder_in_use_is_refused_and_a_stale_lock_taken_over(finished, tmp_path):
    out = _copy(finished, tmp_path / "c")
    before = (out / "campaign.json").read_text()
    with folder_lock(out, "snmpc campaign"):
        res = _cli("campaign", STUDY, "--runs", "2", "--out", str(out))
        _one_line(res, f"is in use by snmpc campaign (process {os.getpid()}")
        res = _cli("report", str(out))
        _one_line(res, "is in use by snmpc campaign")
    assert (out / "campaign.json").read_text() == before and not (out / LOCK_FILE).exists()
    # a lock left by a process that is gone
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / LOCK_FILE).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(),
                                             "what": "snmpc campaign", "since": 0}))  # fmt: skip
    assert _cli("report", str(out)).returncode == 0
    assert not (out / LOCK_FILE).exists()


_RACER = """
import os, sys, time
from pathlib import Path
from snmpc.experiment._storage import folder_lock

def note(folder, text):
    fd = os.open(os.path.join(folder, "log"), os.O_WRONLY | os.O_APPEND | os.O_CREAT)
    os.write(fd, text.encode())
    os.close(fd)

print("ready", flush=True)
for folder in sys.argv[1:]:
    end = time.monotonic() + 120
    while not os.path.exists(os.path.join(folder, "go")):  # spin: all start at once
        if time.monotonic() > end:
            sys.exit("no go")
    try:
        with folder_lock(folder, "race"):
            note(folder, f"enter {os.getpid()}\\n")
            time.sleep(0.2)
            note(folder, f"exit {os.getpid()}\\n")
        outcome = "held"
    except ValueError as exc:
        outcome = str(exc)
    Path(folder, f".result.{os.getpid()}").write_text(outcome)
    os.rename(os.path.join(folder, f".result.{os.getpid()}"),
              os.path.join(folder, f"result.{os.getpid()}"))
"""


@pytest.mark.parametrize("stale", [False, True], ids=["free", "stale lock"])
def test_the_folder_lock_is_held_by_one_process_at_a_time(tmp_path, stale):
    racers, trials = 8, 5
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    folders = [tmp_path / f"t{i}" for i in range(trials)]
    for folder in folders:
        folder.mkdir()
        if stale:  # left by a process that is gone: every racer finds it stale
            (folder / LOCK_FILE).write_text(json.dumps({"pid": dead.pid, "what": "old",
                                                        "host": socket.gethostname(),
                                                        "since": 0}))  # fmt: skip
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _RACER, *map(str, folders)], stdout=subprocess.PIPE, text=True
        )  # fmt: skip
        for _ in range(racers)
    ]
    try:
        for proc in procs:
            assert proc.stdout.readline().strip() == "ready"
        for folder in folders:
            (folder / "go").touch()
            _wait_for(lambda f=folder: len(list(f.glob("result.*"))) == racers, timeout=60)
            holder = None
            for line in (folder / "log").read_text().splitlines():
                event, pid = line.split()
                assert (event == "enter" and holder is None) or (
                    event == "exit" and holder == pid
                ), f"two processes held {folder} at once: {line!r} while {holder} held it"
                holder = pid if event == "enter" else None
            outcomes = [f.read_text() for f in folder.glob("result.*")]
            assert "held" in outcomes
            for refused in (o for o in outcomes if o != "held"):
                assert refused.startswith(f"{folder} is in use by race (process "), refused
            # released, and no takeover or temporary file left behind
            assert not [p.name for p in folder.iterdir() if LOCK_FILE in p.name]
    finally:
        for proc in procs:
            proc.kill()
            proc.wait()


def test_an_empty_lock_is_live_while_young_and_stale_when_old(tmp_path):
    lock = tmp_path / LOCK_FILE
    lock.write_text("")  # as a writer without hard links leaves it for a moment
    with pytest.raises(ValueError, match=r"is in use by another process .*delete .*\.snmpc\.lock"):
        with folder_lock(tmp_path, "test"):
            pass
    assert lock.exists()
    old = time.time() - 3600
    os.utime(lock, (old, old))  # its writer was killed an hour ago
    with folder_lock(tmp_path, "test"):
        assert json.loads(lock.read_text())["pid"] == os.getpid()
    assert not lock.exists()


def test_a_stale_lock_replaced_meanwhile_is_not_taken_over(tmp_path):
    from snmpc.experiment._storage import _observe, _take_over

    lock = tmp_path / LOCK_FILE
    lock.write_text(json.dumps({"pid": 2**22 + 1, "host": "gone", "since": 0}))
    stale = _observe(lock)
    lock.unlink()  # another process took it over while this one looked ...
    with folder_lock(tmp_path, "winner"):
        live = lock.read_text()
        # ... and this one, which saw it stale, must leave the winner's lock alone
        assert not _take_over(lock, stale, json.dumps({"pid": 1, "what": "loser"}))
        assert lock.read_text() == live
        with pytest.raises(ValueError, match=f"is in use by winner \\(process {os.getpid()}"):
            with folder_lock(tmp_path, "loser"):
                pass
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_files_get_the_umask_permissions_without_changing_the_umask(tmp_path, monkeypatch):
    # os.umask(0) to read it would leave the other threads' files world-writable
    def no_umask(mask):
        raise AssertionError("the process umask was changed")

    real = os.umask
    before = real(0o027)
    try:
        monkeypatch.setattr(os, "umask", no_umask)
        atomic_write(tmp_path / "a.json", "{}")
        atomic_write_set(tmp_path, {"b.csv": lambda tmp: Path(tmp).write_text("x")})
        write_run(tmp_path / "run_0000.nc", xr.Dataset({"x": ("t", np.arange(3.0))}))
        monkeypatch.undo()
    finally:
        real(before)
    for name in ("a.json", "b.csv", "run_0000.nc"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o640, name


# --------------------------------------------------------------------------- OS errors


def test_os_errors_end_in_one_line_naming_the_path(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    res = _cli("simulate", "tanks", "--duration", "4", "--out", str(a_file / "sub"))
    _one_line(res, f"cannot use {a_file / 'sub'}")
    res = _cli("campaign", "tanks", "--runs", "1", "--out", str(a_file / "sub"))
    _one_line(res, str(a_file))
    res = _cli("replay", "cancer", "--schedule", str(ROOT / "tests/data/nominal_drug_delivery.csv"),
               "--out", str(a_file / "traj.csv"))  # fmt: skip
    _one_line(res, str(a_file))
    # stdout on a full device
    with open("/dev/full", "w") as full:
        res = subprocess.run([*CLI, "examples"], stdout=full, stderr=subprocess.PIPE, text=True)
    _one_line(res, "No space left on device")


def test_a_full_disk_leaves_no_half_written_simulation(tmp_path, monkeypatch):
    real = xr.Dataset.to_netcdf

    def full(self, path=None, *args, **kwargs):
        real(self, path, *args, **kwargs)
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr(xr.Dataset, "to_netcdf", full)
    out = tmp_path / "sim"
    res = CliRunner().invoke(main, ["simulate", "tanks", "--duration", "4", "--out", str(out)])
    assert res.exit_code == 1 and "No space left on device" in res.output
    assert "Traceback" not in res.output
    assert not out.exists()  # no file without the rest, and no folder of its own left behind


@pytest.mark.parametrize("command", ["replay", "campaign", "report"])
def test_permission_denied_ends_in_one_line_naming_the_path(finished, tmp_path, monkeypatch,
                                                            command):  # fmt: skip
    import snmpc.experiment._storage as storage

    def denied(src, dst):
        raise PermissionError(13, "Permission denied", str(dst))

    out = _copy(finished, tmp_path / "c") if command == "report" else tmp_path / "c"
    args = {
        "replay": ["replay", "cancer", "--schedule",
                   str(ROOT / "tests/data/nominal_drug_delivery.csv"), "--out", str(out)],
        "campaign": ["campaign", "tanks", "--runs", "1", "--no-progress", "--out", str(out)],
        "report": ["report", str(out)],
    }[command]  # fmt: skip
    monkeypatch.setattr(storage.os, "replace", denied)
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 1 and "Permission denied" in res.output and str(out) in res.output
    assert "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1
    assert not list(out.parent.glob("**/*.tmp"))  # no temporary left behind


# --------------------------------------------------------------------------- schedulers


def test_a_bad_scheduler_address_fails_fast_in_one_line_and_writes_nothing(tmp_path):
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]

    def answer_garbage():
        conn, _ = server.accept()
        conn.sendall(b"HTTP/1.1 200 OK\r\n\r\n" + b"\xff" * 1024)
        conn.close()

    threading.Thread(target=answer_garbage, daemon=True).start()
    out = tmp_path / "c"
    t0 = time.monotonic()
    res = _cli("campaign", "tanks", "--runs", "1", "--scheduler", f"tcp://127.0.0.1:{port}",
               "--out", str(out))  # fmt: skip
    _one_line(res, "not in Dask's protocol")
    assert time.monotonic() - t0 < 30 and not out.exists()
    server.close()


# --------------------------------------------------------------------------- too large


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["simulate", "cancer", "--duration", "1e308"], "too long to simulate"),
        (["simulate", "cancer", "--duration", "1e13"], "too long to simulate"),
        (["simulate", "cancer", "--n-samples", "1000000000000"], "n_samples=1000000000000 is too"),
        (["simulate", "cancer", "--horizon", "1000000"], "horizon=1000000 is too large"),
        (["campaign", "cancer", "--runs", "1000000000"], "2000000000 runs is too large"),
        (["simulate", "cancer", "--solver", "ampl"], "'ampl' does not solve here"),
        (["simulate", "tanks", "--set", "solver_options={'ipopt.bogus': 1}"],
         "No such IPOPT option: bogus"),
        (["simulate", "tanks", "--set", "solver_options={'ipopt.max_iter': 'abc'}"],
         "refused option 'ipopt.max_iter'='abc' (solver_options): type mismatch, an integer"),
        (["simulate", "cancer", "--solver", "fast", "--set",
          "solver_options={'print_time': False, 'ipopt.tol': 'small'}"],
         "refused option 'ipopt.tol'='small' (solver_options): type mismatch, a number"),
        (["simulate", "tanks", "--solver", "fast", "--set",
          "solver_options={'sqp': {'max_iter': 'abc'}}"],
         "refused option 'max_iter'='abc' (solver_options['sqp'])"),
        (["simulate", "tanks", "--out", ""], "the empty one would write into the current folder"),
        (["campaign", "tanks", "--jobs", "2", "--dask-local", "2"], "--jobs"),
    ],
)  # fmt: skip
def test_what_cannot_run_is_refused_quickly_in_one_line(tmp_path, args, message):
    out = [] if "--out" in args else ["--out", str(tmp_path / "o")]
    t0 = time.monotonic()
    res = CliRunner().invoke(main, [*args, *out])
    assert time.monotonic() - t0 < 20
    assert res.exit_code != 0 and message in res.output, res.output
    assert "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


#: Each example's cost weights: the factory, the weight, the term it is measured against.
_WEIGHTS = [
    ("cancer", "cancer_problem", "rho_f", "the tumor's weight"),
    ("cancer", "cancer_problem", "rho_u", "the tumor's weight"),
    ("tanks", "tanks_problem", "r_u", "the tracking error's weight"),
    ("tanks", "tanks_problem", "rho_f", "the tracking error's weight"),
    ("cstr", "cstr_problem", "r_f", "the tracking error's weight"),
    ("bioreactor", "bioreactor_problem", "r_u", "the product's weight"),
]


@pytest.mark.parametrize(("model", "factory", "name", "term"), _WEIGHTS)
def test_a_weight_beyond_one_over_eps_is_refused_naming_it(model, factory, name, term):
    import importlib

    build = getattr(importlib.import_module(f"snmpc.examples.{model}"), factory)
    eps = np.finfo(float).eps
    build(**{name: 0.5 / eps})  # large, and still a cost of all its terms
    refused = rf"^{re.escape(name)}=\S+ is more than 1/eps = 4.5e\+15 times {re.escape(term)}"
    for value in (2 / eps, 1e308):
        with pytest.raises(ValueError, match=refused) as info:
            build(**{name: value})
        assert "\n" not in str(info.value)
    for value in (np.inf, np.nan):
        with pytest.raises(ValueError, match=rf"^{re.escape(name)} must be a finite number"):
            build(**{name: value})


def test_a_cost_that_overflows_at_the_initial_state_is_named(cancer):
    from snmpc._validation import check_cost_finite
    from snmpc.examples import cstr

    for module in (snmpc.examples.tanks, snmpc.examples.cancer, cstr):
        e = module.experiment()
        check_cost_finite(e.problem, e.x0)  # the shipped models' costs are finite there
    x0 = snmpc.examples.tanks.X0
    with pytest.raises(ValueError, match=r"^stage_cost is inf at x0=\[0.1, 0.1\] \(inputs at "
                                         r"the middle of their bounds"):  # fmt: skip
        check_cost_finite(snmpc.examples.tanks.tanks_problem(h2_ref=1e200), x0)  # (h2 - ref)^2
    heavy = _variant(cancer, move_penalty=1e308)  # 2e308 (u - u_prev) at u = u_prev: inf * 0
    with pytest.raises(ValueError, match=r"^the gradient of stage_cost is nan at x0="):
        check_cost_finite(heavy, snmpc.examples.cancer.X0)
    # zero at the nominal parameters times an overflow: NaN (a literal 0 * ... is folded away)
    zero = lambda w: w[0] - cancer.w_nominal[0]  # noqa: E731
    nan = _variant(cancer, terminal_cost=lambda x, w: zero(w) * (1.7e308 * (x[0] + 2)))
    with pytest.raises(ValueError, match=r"^terminal_cost is nan at x0="):
        check_cost_finite(nan, snmpc.examples.cancer.X0)


@pytest.mark.parametrize("model", ["tanks", "bioreactor"])
def test_a_study_or_a_loop_whose_cost_overflows_is_refused_before_any_solve(model):
    from snmpc.examples import bioreactor, tanks

    e = {"tanks": tanks, "bioreactor": bioreactor}[model].experiment()
    # the tanks' tracking error squared at a reference of 1e200; the product's weight
    overflowing = {
        "tanks": lambda: tanks.tanks_problem(h2_ref=1e200),
        "bioreactor": lambda: _variant(
            e.problem, stage_cost=lambda x, u, w: 1.7e308 * (x[2] - 2.0)
        ),
    }[model]()
    words = r"stage_cost is -?inf at x0=\["
    with pytest.raises(ValueError, match="^" + words) as info:
        e.replace(problem=overflowing)
    assert "\n" not in str(info.value)
    drawn = snmpc.UniformSampler(e.x0 * 0.9, e.x0 * 1.1 + 1e-3)  # a drawn x0 is checked too
    with pytest.raises(ValueError, match=r"at x0 \(drawn\)="):
        e.replace(problem=overflowing, x0=drawn)
    # the closed loop of a controller built on it, before its first update
    ctrl = snmpc.NominalMPC(overflowing)
    calls = []
    ctrl.plan = lambda *a, **k: calls.append(a)  # noqa: ARG005
    with pytest.raises(ValueError, match="^" + words):
        snmpc.simulate(ctrl, snmpc.Plant(overflowing), e.x0, n_steps=2)
    assert calls == []


def test_a_campaign_too_large_for_the_disk_is_refused_and_a_large_one_says_its_size(
    tmp_path, monkeypatch
):
    import shutil

    e = load_experiment(STUDY)
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage._replace(free=10_000_000))
    with pytest.raises(ValueError, match=r"needs about .* GB .* kB per run\) and .* has 0.01 GB"):
        run_campaign(e, ["nominal"], 1000, tmp_path / "c", progress=False)
    assert not (tmp_path / "c").exists()
    monkeypatch.undo()
    from snmpc.experiment import _campaign

    monkeypatch.setattr(_campaign, "LARGE", 2)
    with _Said() as said:  # not caplog: a command line run before stops records at "snmpc"
        run_campaign(e, ["nominal"], 1, tmp_path / "d", progress=False)
    assert not [line for line in said.lines if "a campaign of" in line]
    with _Said() as said:
        run_campaign(e, ["nominal", "clustered"], 1, tmp_path / "e", progress=False)
    assert any("a campaign of 2 runs: about" in s and "GB on disk" in s for s in said.lines)


# --------------------------------------------------------------------------- the plant


def _exploding():
    """dx/dt = a x^2: from x0 = 1 the state blows up at t = 1 / a."""
    return snmpc.Problem(
        states=["x"],
        inputs=["u"],
        parameters={"a": 1.0},
        dynamics=lambda x, u, w: w[0] * x**2 + 0 * u,
        stage_cost=lambda x, u, w: u[0] ** 2 + 0 * x[0],
        tau=0.25,
        horizon=2,
        u_lb=[0.0],
        u_ub=[1.0],
    )


def test_a_plant_whose_integration_fails_ends_the_run_cleanly(tmp_path):
    p = _exploding()
    run = snmpc.simulate(snmpc.NominalMPC(p), snmpc.Plant(p), [1.0], n_steps=12)
    assert run.attrs["stopped"].startswith("the plant's")
    assert 0 < run.sizes["step"] < 12 and np.all(np.isfinite(run["x"].values))
    box = snmpc.UniformSampler.relative(p.w_nominal, 0.1)
    e = snmpc.Experiment(problem=p, x0=[1.0], duration=3.0, apply_steps=1, plants=box,
                         sampler=box)  # fmt: skip
    summary = run_campaign(e, ["nominal"], 2, tmp_path / "c", progress=False)
    s = summary["controllers"]["nominal"]
    assert s["failed_runs"] == 2 and "RunStopped: the plant's" in s["first_error"]


# --------------------------------------------------------------------------- loading a study

_BAD_STUDY = """\
import snmpc.examples.tanks as tanks

def keyerror(spread=0.1):
    settings = {}
    return tanks.experiment().replace(duration=settings["duration"])

def attribute(spread=0.1):
    return tanks.experiment().no_such_field

def runtime(spread=0.1):
    raise RuntimeError("the model does not build")
"""


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("keyerror", "raised KeyError: 'duration' (line 5)"),
        ("attribute", "raised AttributeError: 'Experiment' object has no attribute "
                      "'no_such_field' (line 8)"),
        ("runtime", "raised RuntimeError: the model does not build (line 11)"),
    ],
)  # fmt: skip
def test_an_error_of_a_study_factory_is_one_line_with_its_line(tmp_path, monkeypatch, name,
                                                              message):  # fmt: skip
    study = tmp_path / "bad_study.py"
    study.write_text(_BAD_STUDY)
    spec = f"{study}:{name}"
    with pytest.raises(ValueError) as info:
        load_experiment(spec)
    assert str(info.value) == f"{spec} {message}"
    res = CliRunner().invoke(main, ["simulate", spec, "--out", str(tmp_path / "o")])
    assert res.exit_code == 1
    _one_line(res, f"{spec} {message}")
    # a factory of an importable module: the line is the module's
    (tmp_path / "pkg_bad_study.py").write_text(_BAD_STUDY)
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ValueError) as info:
        load_experiment(f"pkg_bad_study:{name}")
    assert str(info.value) == f"pkg_bad_study:{name} {message}"


@pytest.mark.parametrize("name", ["source", "parameters", "problem", "plants"])
@pytest.mark.parametrize("spec", ["tanks", STUDY], ids=["factory", "object"])
def test_set_takes_the_settings_only(tmp_path, spec, name):
    res = CliRunner().invoke(main, ["simulate", spec, "--set", f"{name}=None",
                                    "--out", str(tmp_path / "o")])  # fmt: skip
    _one_line(res, f"unknown parameter {name!r}")
    assert "the experiment settings are x0, duration, horizon, u_prev, n_samples" in res.output
    assert not (tmp_path / "o").exists()
    with pytest.raises(TypeError, match=f"unknown parameter {name!r}"):
        load_experiment(spec, {name: None})


# --------------------------------------------------------------------------- smaller ones


def test_campaign_files_missing_a_field_name_it(finished, tmp_path):
    out = _copy(finished, tmp_path / "c")
    manifest = json.loads((out / "campaign.json").read_text())
    del manifest["controllers"]
    (out / "campaign.json").write_text(json.dumps(manifest))
    res = CliRunner().invoke(main, ["report", str(out)])
    assert res.exit_code == 1 and "is not a campaign file: it has no 'controllers'" in res.output


def test_help_says_what_leaving_out_resume_does_and_names_the_environment():
    res = CliRunner().invoke(main, ["campaign", "--help"])
    assert "stored runs of these controllers are deleted" in " ".join(res.output.split())
    res = CliRunner().invoke(main, ["--help"])
    text = " ".join(res.output.split())
    assert "SNMPC_CACHE_DIR" in text and "SNMPC_JIT=0" in text


def test_failed_samples_and_fallbacks_are_in_the_table_and_the_summary(finished):
    table = pd.read_csv(finished / "runs.csv")
    summary = json.loads((finished / "summary.json").read_text())
    for key in ("failed_samples", "fallbacks", "slack_updates"):
        assert key in table.columns
        for c in ("nominal", "clustered"):
            assert summary["controllers"][c][key] == int(table[table.controller == c][key].sum())


@pytest.mark.parametrize("model", ["cancer", "tanks"])
def test_a_batch_whose_worker_died_starts_a_new_pool_next_time(model, request):
    import os
    import signal as signals
    from concurrent.futures.process import BrokenProcessPool

    from snmpc import GaussianSampler
    from snmpc.nmpc import BatchSolver

    p = request.getfixturevalue(model)
    W = GaussianSampler(p.w_nominal, sigma=0.05).sample(np.random.default_rng(0), 4)
    from snmpc.examples import cancer as cancer_example
    from snmpc.examples import tanks as tanks_example

    x0 = {"cancer": cancer_example.X0, "tanks": tanks_example.X0}[model]
    with BatchSolver(p, n_jobs=2) as batch:
        assert batch.start() > 0 and batch.start() == 0.0  # started once
        reference, _ = batch.solve(x0, W)
        for pid in list(batch._pool._processes):
            os.kill(pid, signals.SIGKILL)
        with pytest.raises(BrokenProcessPool):
            batch.solve(x0, W)
        again, _ = batch.solve(x0, W)  # a fresh pool
        np.testing.assert_array_equal(again.u, reference.u)


# --------------------------------------------------------------------------- inputs from files


@pytest.mark.parametrize(
    "encode",
    [
        lambda text: b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode(),  # a spreadsheet
        lambda text: b"\xef\xbb\xbf" + text.encode(),
        lambda text: text.replace("\n", "\r\n").encode(),
    ],
    ids=["bom and crlf", "bom", "crlf"],
)
def test_a_schedule_saved_by_a_spreadsheet_reads_as_the_plain_one(tmp_path, cancer, encode):
    from snmpc._schedule import read_schedule

    plain = ROOT / "tests/data/nominal_drug_delivery.csv"
    saved = tmp_path / "saved.csv"
    saved.write_bytes(encode(plain.read_text()))
    np.testing.assert_array_equal(read_schedule(saved, cancer), read_schedule(plain, cancer))
    out, ref = tmp_path / "traj.csv", tmp_path / "ref.csv"
    for schedule, path in ((saved, out), (plain, ref)):
        res = CliRunner().invoke(main, ["replay", "cancer", "--schedule", str(schedule),
                                        "--out", str(path)])  # fmt: skip
        assert res.exit_code == 0, res.output
    assert out.read_text() == ref.read_text()


# --------------------------------------------------------------------------- samplers


class _Drifting:
    """A sampler that passes its trial draw of two rows and goes wrong on larger draws."""

    def __init__(self, nominal: np.ndarray, fault: str) -> None:
        self.nominal, self.nw, self.fault = nominal, nominal.size, fault

    def sample(self, rng, n):
        W = np.tile(self.nominal, (n, 1)) * rng.uniform(0.9, 1.1, (n, self.nw))
        if n <= 2:
            return W
        return W[:-1] if self.fault == "row short" else -W


@pytest.mark.parametrize("model", ["tanks", "cancer"])
@pytest.mark.parametrize(
    ("fault", "error", "message"),
    [
        ("row short", ValueError, r"sampler: _Drifting.sample\(rng, 4\) returned shape "
                                  r"\(3, {nw}\), expected \(4, {nw}\)"),
        ("negative", ValueError, r"sampler: _Drifting.sample\(rng, 4\) drew {name}=-[0-9.e+-]+ "
                                 r"<= 0 \(row 0\), but the problem's parameters are positive"),
        ("none", TypeError, r"plants: plants\(rng, 1\) returned None, expected an array of "
                            r"shape \(1, {nw}\)"),
    ],
)  # fmt: skip
def test_a_sampler_that_goes_wrong_at_run_time_is_named_with_the_shape(
    request, model, fault, error, message
):
    from snmpc._sampling import as_sampler

    p = request.getfixturevalue(model)
    message = message.format(nw=p.nw, name=p.parameters[0])
    x0 = {"tanks": snmpc.examples.tanks.X0, "cancer": snmpc.examples.cancer.X0}[model]
    if fault == "row short":  # as the controller draws at its first update
        ctrl = snmpc.ClusteredMPC(p, sampler=_Drifting(p.w_nominal, fault), n_samples=4,
                                  n_clusters=2)  # fmt: skip
        with pytest.raises(error, match=message):
            snmpc.simulate(ctrl, snmpc.Plant(p), x0, n_steps=2)
    elif fault == "negative":  # a problem of positive parameters
        sampler = as_sampler(_Drifting(p.w_nominal, fault), p.nw, "sampler",
                             positive=p.positive_parameters, names=p.parameters)  # fmt: skip
        with pytest.raises(error, match=message):
            sampler.sample(np.random.default_rng(0), 4)
    else:  # a plants function returning None for some runs
        box = snmpc.UniformSampler.relative(p.w_nominal, 0.1)

        def plants(rng, n):
            W = box.sample(rng, n)
            return None if n == 1 and W[0, 0] > p.w_nominal[0] else W

        e = snmpc.Experiment(problem=p, x0=x0, duration=2 * p.tau, apply_steps=1,
                             plants=plants, sampler=box)  # fmt: skip
        failed = []
        for k in range(8):
            try:
                e.plant_parameters(k)
            except error as exc:
                failed.append(str(exc))
        assert 0 < len(failed) < 8
        assert all(re.fullmatch(message, text) for text in failed), failed


# --------------------------------------------------------------------------- comparisons in a model


def _variant(base: snmpc.Problem, **override) -> snmpc.Problem:
    """``base`` with some of its functions replaced (base's own are CasADi functions)."""
    kw = dict(
        states=base.states, inputs=base.inputs, tau=base.tau, horizon=base.horizon,
        parameters=dict(zip(base.parameters, base.w_nominal, strict=True)),
        u_lb=base.u_lb, u_ub=base.u_ub, dynamics=base.f,
        stage_cost=lambda x, u, w: base.stage(x, u, w, u),
        terminal_cost=base.terminal, path_constraints=base.constraints,
    )  # fmt: skip
    kw.update(override)
    return snmpc.Problem(**kw)


_BOOLEAN_MODELS = {
    "a constraint x[0] >= 70": (
        {"path_constraints": lambda x, u, w: x[0] >= 70, "constraint_names": None},
        r"path_constraints component 'c0' is the comparison \(70<=x\[0\]\), 0 or 1, which "
        r"inverts the constraint: write `\(70-x\[0\]\)` for x\[0\] >= 70 \(c <= 0\)$",
    ),
    "a second component x[1] <= 3": (
        {"path_constraints": lambda x, u, w: ca.vertcat(x[0] - 1, x[1] <= 3),
         "constraint_names": ["low", "high"]},
        r"path_constraints component 'high' is the comparison \(x\[1\]<=3\), 0 or 1, .*"
        r"write `\(x\[1\]-3\)` for 3 >= x\[1\] \(c <= 0\)$",
    ),
    "a logical and": (
        {"path_constraints": lambda x, u, w: ca.logic_and(x[0] > 1, x[1] < 3),
         "constraint_names": None},
        r"component 'c0' is the logical expression .*: write each condition as its own",
    ),
    "an if_else between constants": (
        {"stage_cost": lambda x, u, w: ca.if_else(x[0] > 1, 1, 0)},
        r"^stage_cost is .*, which depends on its arguments only through comparisons: its "
        r"derivative is zero",
    ),
    "a scaled comparison": (
        {"terminal_cost": lambda x, w: 5 * (x[0] > 1)},
        r"^terminal_cost is \(5\*\(1<x\[0\]\)\), which depends on its arguments only",
    ),
    "a switched rate": (
        {"dynamics": lambda x, u, w: ca.vertcat(u[0] > 0.01, *ca.vertsplit(x[1:]))},
        r"^dynamics \(the rate of {state}\) is the comparison \(0.01<u(\[0\])?\), 0 or 1",
    ),
}  # fmt: skip


@pytest.mark.parametrize("model", ["tanks", "cancer"])
@pytest.mark.parametrize("case", list(_BOOLEAN_MODELS))
def test_a_comparison_as_a_model_output_is_refused_naming_the_function_and_the_fix(
    request, model, case
):
    base = request.getfixturevalue(model)
    override, message = _BOOLEAN_MODELS[case]
    with pytest.raises(ValueError, match=message.format(state=base.states[0])) as info:
        _variant(base, **override)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("model", ["tanks", "cancer"])
def test_a_comparison_inside_a_piecewise_model_stays_accepted(request, model):
    base = request.getfixturevalue(model)
    x0 = {"tanks": snmpc.examples.tanks.X0, "cancer": snmpc.examples.cancer.X0}[model]
    # a rate that switches between two expressions, a cost with a step penalty beside a
    # smooth term, a constraint active in one region: each has a path around its comparison
    piecewise = _variant(
        base,
        dynamics=lambda x, u, w: ca.if_else(x[0] > 1e3, 0.5 * base.f(x, u, w), base.f(x, u, w)),
        stage_cost=lambda x, u, w: base.stage(x, u, w, u) + 10 * (x[0] > 1e3),
        path_constraints=lambda x, u, w: ca.if_else(x[0] > -1, base.constraints(x, u, w), -1),
        constraint_names=base.constraint_names,
    )
    # below the switch the piecewise model is the model
    u = np.tile(base.u_lb, (3, 1))
    np.testing.assert_allclose(
        snmpc.Plant(piecewise).run(x0, u), snmpc.Plant(base).run(x0, u), rtol=1e-12
    )


# --------------------------------------------------------------------------- compiled solvers

_JIT_RACER = """
import os, sys
from snmpc.examples import tanks
from snmpc.nmpc import DeterministicNMPC
s = tanks.experiment()
nmpc = DeterministicNMPC(s.problem, rho=s.rho, solver="fast")
nmpc.solve(tanks.X0)
sqp = nmpc.transcription.backend.primary
print("compiled", sqp.wait_compiled(timeout=240) and sqp.compiled, flush=True)
os._exit(0)  # as a killed worker does: nothing is cleaned up at exit
"""


def _jit_racers(n: int, env: dict[str, str]) -> list[subprocess.CompletedProcess[str]]:
    procs = [
        subprocess.Popen([sys.executable, "-c", _JIT_RACER], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env)
        for _ in range(n)
    ]  # fmt: skip
    return [subprocess.CompletedProcess(p.args, p.wait(300), *p.communicate()) for p in procs]


@pytest.mark.skipif(not _jit.enabled(), reason="no C compiler here")
def test_processes_sharing_a_fresh_cache_compile_once_without_alarm_or_temporary_files(tmp_path):
    cache, tmp = tmp_path / "cache", tmp_path / "tmp"
    tmp.mkdir()
    env = {**os.environ, "SNMPC_CACHE_DIR": str(cache), "TMPDIR": str(tmp)}
    env.pop("SNMPC_JIT", None)
    for round_ in ("fresh cache", "half-written library"):
        runs = _jit_racers(2, env)
        err = "".join(r.stderr for r in runs)
        assert [r.stdout.strip() for r in runs] == ["compiled True"] * 2, err
        assert err.count("compiling the fast solver") == (round_ == "fresh cache"), err
        assert "unusable" not in err and "without a result" not in err, err
        assert len(list(cache.glob("sqp-*.casadi"))) == 1 and not list(cache.glob("*.lock"))
        assert len(list(cache.glob("sqp-*.seconds"))) == 1  # compiled once
        # processes that loaded the solver and exited without cleaning up left nothing
        assert list(tmp.iterdir()) == []
        (library,) = cache.glob("lib/sqp-*/*.so")
        # a loader killed while it wrote the library out of the entry
        library.write_bytes(library.read_bytes()[: library.stat().st_size // 2])


# --------------------------------------------------------------------------- batch workers


def _batch_workers(pid: int) -> list[int]:
    """The worker processes a pool of ``pid`` started (not its resource tracker)."""
    out = []
    for child in _children(pid):
        try:
            if "spawn_main" in Path(f"/proc/{child}/cmdline").read_text():
                out.append(child)
        except OSError:
            continue
    return out


@pytest.mark.parametrize(("n_jobs", "max_batch", "workers"), [(64, 4, 3), (2, 4, 1)])
def test_no_more_batch_workers_start_than_a_batch_has_chunks(tanks, monkeypatch, n_jobs,
                                                             max_batch, workers):  # fmt: skip
    import snmpc._batch as batch_module
    from snmpc.nmpc import BatchSolver

    monkeypatch.setattr(batch_module, "_warned_cores", False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        batch = BatchSolver(tanks, n_jobs=n_jobs, max_batch=max_batch)
        BatchSolver(tanks, n_jobs=n_jobs, max_batch=max_batch).close()  # warned once
    alarms = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    if n_jobs > (os.cpu_count() or 1):
        assert len(alarms) == 1 and alarms[0].startswith(f"n_jobs={n_jobs} exceeds the")
        assert "\n" not in alarms[0]
    with batch:
        batch.start()
        assert len(_batch_workers(os.getpid())) == workers
        W = snmpc.GaussianSampler(tanks.w_nominal, sigma=0.05).sample(
            np.random.default_rng(0), max_batch
        )
        solved, _ = batch.solve(snmpc.examples.tanks.X0, W)
        assert len(_batch_workers(os.getpid())) == workers and solved.w.shape[0] == max_batch
    _wait_for(lambda: not _batch_workers(os.getpid()), timeout=30)


def _running(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, ended but not reaped yet by its new parent, does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


_OWNER = """
from snmpc.examples.tanks import tanks_problem
from snmpc.nmpc import BatchSolver
BatchSolver(tanks_problem(), n_jobs=4).start()
"""

#: A user's study: its model takes seconds to build outside the main guard, which a
#: spawned child runs again (multiprocessing's spawn does) before any code of its own.
_STUDY_SCRIPT = """
import time
from snmpc.examples.tanks import tanks_problem
from snmpc.nmpc import BatchSolver

problem = tanks_problem()
time.sleep(5)  # a larger model, built for seconds

if __name__ == "__main__":
    BatchSolver(problem, n_jobs=4).start()
"""

#: How the owner of the batch workers was started: its main module, then its arguments.
_OWNERS = {
    "a command": ["-c", _OWNER],
    "a script": ["study.py"],
    "a module": ["-m", "study"],
}


@pytest.mark.parametrize("started_as", list(_OWNERS))
def test_batch_workers_of_a_killed_owner_exit_while_still_importing(tmp_path, started_as):
    (tmp_path / "study.py").write_text(_STUDY_SCRIPT)
    owner = subprocess.Popen([sys.executable, *_OWNERS[started_as]], cwd=tmp_path,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        _wait_for(lambda: len(_batch_workers(owner.pid)) == 3, timeout=120, period=0.01)
        workers = _batch_workers(owner.pid)  # just started: importing snmpc and CasADi
        owner.kill()
        owner.wait()
        t0 = time.monotonic()
        _wait_for(lambda: not any(_running(p) for p in workers), timeout=2.0)
        assert time.monotonic() - t0 < 2.0
    finally:
        owner.kill()
        owner.wait()


_OWN_PROBLEM = """
import numpy as np
import snmpc
from snmpc.examples import tanks
from snmpc.nmpc import BatchSolver


class Tanks(snmpc.Problem):
    \"\"\"A problem class of the user's script: its workers need the script to unpickle it.\"\"\"


base = tanks.tanks_problem()
problem = Tanks(states=base.states, inputs=base.inputs, tau=base.tau, horizon=base.horizon,
                parameters=dict(zip(base.parameters, base.w_nominal)), u_lb=base.u_lb,
                u_ub=base.u_ub, dynamics=base.f,
                stage_cost=lambda x, u, w: base.stage(x, u, w, u))

if __name__ == "__main__":
    W = snmpc.GaussianSampler(problem.w_nominal, sigma=0.05).sample(np.random.default_rng(0), 4)
    solved = []
    for n_jobs in (1, 3):
        with BatchSolver(problem, n_jobs=n_jobs) as batch:
            solved.append(batch.solve(tanks.X0, W)[0].u)
    print(solved[1].shape == (4, base.horizon, 1), np.array_equal(*solved))
"""


def test_batch_workers_load_the_owners_script_when_the_problem_is_its_own(tmp_path):
    # the script is not run in a worker unless the worker needs it: here, for its class
    (tmp_path / "study.py").write_text(_OWN_PROBLEM)
    res = subprocess.run([sys.executable, "study.py"], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["True", "True"], res.stderr


# --------------------------------------------------------------------------- real time


class _Said(logging.Handler):
    """What the ``snmpc`` logger says (the command line's handler stops it at that logger)."""

    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())

    def __enter__(self) -> _Said:
        logging.getLogger("snmpc").addHandler(self)
        return self

    def __exit__(self, *exc: object) -> None:
        logging.getLogger("snmpc").removeHandler(self)


@pytest.mark.parametrize("model", ["tanks", "cancer"])
def test_a_real_time_run_whose_inputs_come_late_says_so(request, model):
    from snmpc.realtime import run_realtime

    p = request.getfixturevalue(model)
    x0 = {"tanks": snmpc.examples.tanks.X0, "cancer": snmpc.examples.cancer.X0}[model]
    ctrl = snmpc.NominalMPC(p, apply_steps=2)
    # a plant period far shorter than an update (a solve takes milliseconds)
    with _Said() as said:
        run = run_realtime(ctrl, snmpc.Plant(p), x0, period_s=2e-4, n_steps=8)
    s = snmpc.run_summary(run)
    delay = run["input_delay"].values
    assert s["input_delay_max"] == delay.max() > 2  # the update's two inputs both missed
    assert 0 < s["late_inputs"] <= 1
    assert s["late_inputs"] == np.minimum(np.floor(delay), 2).sum() / 8
    (line,) = [text for text in said.lines if "real-time run" in text]
    assert f"{100 * s['late_inputs']:.0f} % of the inputs arrived after" in line
    assert f"the worst {delay.max():.3g} periods" in line and "\n" not in line
    # a period the update keeps up with (even on a loaded machine): no input late
    with _Said() as said:
        run = run_realtime(snmpc.NominalMPC(p), snmpc.Plant(p), x0, period_s=3.0, n_steps=1)
    s = snmpc.run_summary(run)
    assert s["late_inputs"] == 0 and s["input_delay_max"] < 1 and not said.lines
    assert "late_inputs" not in snmpc.run_summary(snmpc.simulate(ctrl, snmpc.Plant(p), x0,
                                                                 n_steps=2))  # fmt: skip


_LATE = """
import snmpc
from snmpc.examples import tanks
from snmpc.realtime import run_realtime
p = tanks.tanks_problem()
run_realtime(snmpc.NominalMPC(p), snmpc.Plant(p), tanks.X0, period_s=2e-4, n_steps=4)
"""


def test_late_inputs_are_one_line_on_stderr():
    res = subprocess.run([sys.executable, "-c", _LATE], capture_output=True, text=True,
                         timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stderr
    _one_line(res, "of the inputs arrived after their sampling period had ended", code=0)
