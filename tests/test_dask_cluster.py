"""A real Dask cluster: a scheduler and two workers started with the ``dask`` command line.

Not an in-process LocalCluster: separate processes, reached through ``--scheduler`` as a
user reaches a cluster. A campaign and a sweep run there give the runs joblib gives.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from click.testing import CliRunner

from snmpc.cli import main
from snmpc.experiment._storage import read_run, run_path

DASK = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
pytestmark = [
    pytest.mark.skipif(DASK is None, reason="the dask command line is not installed"),
    # one test process starts the cluster (a module fixture each process would repeat)
    pytest.mark.xdist_group("dask-cluster"),
]

STUDY = ["tanks", "--duration", "6", "--buffer-batches", "1", "--set", "n_samples=3",
         "--set", "certify_samples=10"]  # fmt: skip


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """The address of a scheduler with two single-threaded workers, stopped afterwards."""
    folder = tmp_path_factory.mktemp("cluster")
    sched_file = folder / "scheduler.json"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    procs = [
        subprocess.Popen(
            [
                DASK,
                "scheduler",
                "--scheduler-file",
                str(sched_file),
                "--port",
                "0",
                "--no-dashboard",
            ],
            cwd=folder,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )  # fmt: skip
    ]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert sched_file.is_file(), "the scheduler did not start"
        address = json.loads(sched_file.read_text())["address"]
        procs.append(
            subprocess.Popen(
                [DASK, "worker", address, "--nworkers", "2", "--nthreads", "1", "--no-dashboard"],
                cwd=folder,
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )  # fmt: skip
        )
        from dask.distributed import Client

        with Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=120)
            pids = client.run(os.getpid)
        assert len(set(pids.values())) == 2 and os.getpid() not in pids.values()
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:  # pragma: no cover - a stuck worker
                p.kill()


def _science(path: Path) -> xr.Dataset:
    ds = read_run(path)
    out = ds.drop_vars([v for v in ds.data_vars if str(v).endswith("_time")])
    out.attrs = {k: v for k, v in ds.attrs.items() if k != "created_unix"}
    return out


def _invoke(args: list[str]) -> None:
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output


def test_a_campaign_on_the_cluster_gives_the_runs_of_joblib(tmp_path, cluster):
    common = ["campaign", *STUDY, "--controllers", "nominal,clustered", "--runs", "3",
              "--no-progress"]  # fmt: skip
    _invoke([*common, "--scheduler", cluster, "--out", str(tmp_path / "dask")])
    _invoke([*common, "--jobs", "2", "--out", str(tmp_path / "joblib")])
    for name in ("nominal", "clustered"):
        for k in range(3):
            on_dask = _science(run_path(tmp_path / "dask", name, k))
            on_joblib = _science(run_path(tmp_path / "joblib", name, k))
            xr.testing.assert_identical(on_dask, on_joblib)


def test_a_sweep_on_the_cluster_gives_the_sweep_of_joblib(tmp_path, cluster):
    common = ["sweep", *STUDY, "--grid", "n_clusters=1,2", "--controllers", "clustered",
              "--runs", "2", "--no-progress"]  # fmt: skip
    _invoke([*common, "--scheduler", cluster, "--out", str(tmp_path / "dask")])
    _invoke([*common, "--jobs", "1", "--out", str(tmp_path / "joblib")])
    with xr.open_dataset(tmp_path / "dask" / "sweep.nc") as a, \
            xr.open_dataset(tmp_path / "joblib" / "sweep.nc") as b:  # fmt: skip
        timing = [v for v in a.data_vars if "_ms_" in str(v) or "startup" in str(v)]
        xr.testing.assert_identical(a.drop_vars(timing), b.drop_vars(timing))
        assert np.isfinite(a["closed_loop_cost_median"]).all()
