"""Run a command and report its wall time and peak memory: the client's and a worker's.

Usage: python scripts/peak_memory.py OUT.json -- COMMAND [ARGS...]

Every 0.2 s the resident set size of the command's process (the client: the campaign's or
sweep's driver) and of each of its descendants (joblib or Dask workers, batch workers) is
read with psutil; the peaks are written to OUT.json with the wall time and the command.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import psutil


def main(argv: list[str]) -> int:
    if len(argv) < 3 or argv[1] != "--":
        raise SystemExit(__doc__)
    out, cmd = Path(argv[0]), argv[2:]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd)
    root = psutil.Process(proc.pid)
    client = worker = 0
    n_workers = 0
    while proc.poll() is None:
        try:
            client = max(client, root.memory_info().rss)
            children = root.children(recursive=True)
            n_workers = max(n_workers, len(children))
            for child in children:
                try:
                    worker = max(worker, child.memory_info().rss)
                except psutil.Error:
                    pass
        except psutil.Error:
            pass
        time.sleep(0.2)
    wall = time.perf_counter() - t0
    report = {
        "command": cmd,
        "returncode": proc.returncode,
        "wall_s": wall,
        "client_peak_mib": client / 2**20,
        "worker_peak_mib": worker / 2**20,
        "descendants_max": n_workers,
    }
    out.write_text(json.dumps(report, indent=2))
    print(json.dumps(report))
    return proc.returncode


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
