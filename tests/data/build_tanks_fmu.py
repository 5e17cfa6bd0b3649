"""Build ``tests/data/tanks.fmu``: snmpc's two-tank model as an FMI 3.0 model-exchange FMU.

The equations are those of :mod:`snmpc.examples.tanks` (same constants, same smooth
square root), written with CasADi's ``DaeBuilder`` and exported by its ``export_fmu``,
compiled by ``compile_fmu`` (the C compiler on the path, gcc here) against the FMI 3
headers that fmpy ships, and zipped by ``pack_fmu``. The archive holds the C sources
too. Run from anywhere, once per platform (the committed binary is linux x86_64)::

    python tests/data/build_tanks_fmu.py
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import casadi as ca
import fmpy
import numpy as np

from snmpc.examples.tanks import AREA, EPS, GRAVITY, NOMINAL, smooth_sqrt

OUT = Path(__file__).resolve().parent / "tanks.fmu"


def build(out: Path = OUT) -> Path:
    """Write the FMU to ``out`` and return its path."""
    dae = ca.DaeBuilder("tanks")
    h1 = dae.add("h1", "local", "continuous", {})
    h2 = dae.add("h2", "local", "continuous", {})
    q = dae.add("q", "input", "continuous", {"start": 0.0})
    a1, a2, k = (dae.add(n, "parameter", "tunable", {"start": NOMINAL[n]}) for n in NOMINAL)
    c = np.sqrt(2.0 * GRAVITY)
    out1 = a1 * c * smooth_sqrt(h1, EPS)
    out2 = a2 * c * smooth_sqrt(h2, EPS)
    dae.eq(dae.der(h1), (k * q - out1) / AREA)
    dae.eq(dae.der(h2), (out1 - out2) / AREA)
    include = os.path.join(os.path.dirname(fmpy.__file__), "c-code")  # fmi3Functions.h
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)
        try:
            files = dae.export_fmu({"no_warning": True, "with_serialization": False})
            files = dae.compile_fmu(files, {"include_dirs": [include]})
            packed = dae.pack_fmu(files, {})
            shutil.move(os.path.join(tmp, packed), out)
        finally:
            os.chdir(cwd)
    return out


if __name__ == "__main__":
    path = build()
    print(path, path.stat().st_size, "bytes", fmpy.supported_platforms(str(path)))
