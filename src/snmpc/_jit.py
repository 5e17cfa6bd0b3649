"""Compiled condensed SQPs of ``solver="fast"``, kept in a cache on disk.

CasADi can compile the functions an NLP solver evaluates (``jit``): the SQP of a
deterministic problem of the cancer example then takes 0.51 instead of 0.94 ms, with the
same result to the last bit (``-O2`` without ``-march`` and without contracting ``a*b+c``
into fused multiply-adds, so the compiled code does the SX virtual machine's operations
in its order; ``tests/test_jit.py``). Compiling takes seconds (tens of seconds for a large
problem: benchmarks/README.md) and says so on stderr, so a compiled solver is saved with
its binary embedded (``jit_serialize="embed"``) under the hash of the uncompiled one,
and every later process on the machine loads it in 0.03 s.

Without a C compiler (``gcc`` on the path), or with ``SNMPC_JIT=0`` in the environment,
the uncompiled solver is used: slower, the same results. ``SNMPC_CACHE_DIR`` sets the
cache folder (default ``$XDG_CACHE_HOME/snmpc`` or ``~/.cache/snmpc``).
"""

from __future__ import annotations

import hashlib
import os
import platform
import shutil
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import casadi as ca

__all__ = ["JIT_ENV", "CACHE_ENV", "enabled", "cache_dir", "compiled"]

JIT_ENV = "SNMPC_JIT"
CACHE_ENV = "SNMPC_CACHE_DIR"
#: Compiler flags: optimized, but every floating-point operation as written.
FLAGS = ["-O2", "-ffp-contract=off"]
_OFF = {"0", "false", "no", "off"}
_JIT_NAME = "snmpc_jit"
_warned = False


def enabled() -> bool:
    """Whether condensed SQPs are compiled: a C compiler is found and not switched off."""
    if os.environ.get(JIT_ENV, "1").strip().lower() in _OFF:
        return False
    return shutil.which("gcc") is not None


def cache_dir() -> Path:
    """The folder of the compiled solvers."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "snmpc"


def jit_options() -> dict[str, object]:
    """The CasADi options that compile an NLP solver's functions with :data:`FLAGS`."""
    tmp = tempfile.gettempdir()
    return {
        "jit": True,
        "compiler": "shell",
        "jit_serialize": "embed",
        # the objects go to the temporary folder (the C source, to the working folder
        # whatever this says, is removed by compiled())
        "jit_name": _JIT_NAME,
        "jit_options": {"flags": list(FLAGS), "verbose": False, "directory": tmp + os.sep},
    }


def compiled(
    plain: ca.Function, build: Callable[[], ca.Function], label: str = ""
) -> ca.Function | None:
    """The compiled version of solver ``plain``: from the cache, or ``build()`` and stored.

    Parameters
    ----------
    plain : casadi.Function
        The uncompiled solver; its serialization names the cache entry.
    build : callable
        Returns the same solver built with :func:`jit_options`.
    label : str, optional
        What the solver is for (the problem's name), in the message of a compile.

    Returns
    -------
    casadi.Function or None
        The compiled solver, or ``None`` when compiling is off or fails (a warning says
        why, once per process); the caller then keeps ``plain``.
    """
    if not enabled():
        return None
    # A shared home folder may serve machines of another kind: they get their own entry.
    where = [ca.__version__, sys.platform, platform.machine(), " ".join(FLAGS)]
    key = hashlib.sha256("\n".join([*where, plain.serialize()]).encode()).hexdigest()[:32]
    path = cache_dir() / f"sqp-{key}.casadi"
    if path.is_file():
        try:
            return ca.Function.load(str(path))
        except Exception:  # a damaged entry: compile again
            path.unlink(missing_ok=True)
    # CasADi writes the generated C source of an NLP solver's functions to the working
    # folder whatever the compiler's "directory"; it is not needed once compiled.
    here = Path.cwd()
    before = set(here.glob(f"{_JIT_NAME}*.c"))
    # A user must see why the first solve waits: a large problem takes tens of seconds.
    print(
        f"snmpc: compiling the fast solver of {label or plain.name()!r} for this machine, once "
        f"(cached in {cache_dir()}; {JIT_ENV}=0 skips it)...",
        file=sys.stderr,
        flush=True,
    )
    t0 = time.perf_counter()
    try:
        solver = build()
    except Exception as exc:  # no working compiler, missing headers, ...
        _warn_once(f"compiling the fast solver failed ({_brief(exc)}); using it uncompiled")
        return None
    finally:
        for leftover in set(here.glob(f"{_JIT_NAME}*.c")) - before:
            leftover.unlink(missing_ok=True)
    print(f"snmpc: compiled in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        try:
            solver.save(tmp)
            mask = os.umask(0)  # mkstemp makes the file private; give it open()'s mode
            os.umask(mask)
            os.chmod(tmp, 0o666 & ~mask)
            os.replace(tmp, path)  # concurrent writers of one key write the same solver
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    except Exception as exc:  # an unwritable cache: compiled again by the next process
        _warn_once(f"could not store the compiled solver in {path.parent} ({_brief(exc)})")
    return solver


def _brief(exc: BaseException) -> str:
    text = str(exc).splitlines()[0][:200] if str(exc) else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _warn_once(message: str) -> None:
    global _warned
    if not _warned:
        _warned = True
        warnings.warn(
            f"snmpc: {message} (same results, slower). Set {JIT_ENV}=0 to skip compiling.",
            RuntimeWarning,
            stacklevel=3,
        )
