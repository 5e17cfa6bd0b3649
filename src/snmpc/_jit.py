"""Compiled condensed SQPs and rollouts, built in the background, cached on disk.

CasADi can compile the functions an NLP solver evaluates (``jit``), which makes the SQP
of a deterministic problem (``solver="fast"``) faster with the same result to the last
bit: ``-O1`` without ``-march`` and without contracting ``a*b+c`` into fused
multiply-adds, so the compiled code does the SX virtual machine's operations in their
order (``tests/test_jit.py``). A plain Function of SX (the rollouts of a certificate) is
compiled the same way, by the same mechanism: an entry of its own kind (``fn-``) beside
the solvers' (``sqp-``).
Compiling can take longer than a whole closed loop, more so on larger problems
(benchmarks/README.md, "The fast path"), so it never holds up a solve:

* :func:`request` starts the compile in a **separate process** and returns a
  :class:`Compile`; the caller keeps solving (or rolling out) uncompiled and swaps in
  the compiled Function when :meth:`Compile.poll` returns it. The two give the same bits, so when
  the swap happens changes no result.
* The compiled Function is saved with its binary embedded (``jit_serialize="embed"``)
  in the cache folder, **keyed per problem**: by the hash of the uncompiled one (a
  solver's functions and options; the CasADi version), the platform and the compiler flags. Any
  change of the model, horizon, weights or solver options is a new entry; every later
  process on the machine that solves the same problem loads it, far faster than a
  compile (benchmarks/README.md).
* One process compiles a given entry at a time (a lock file next to it); the others,
  the batch workers and campaign workers of the same study, wait for its result while
  they solve uncompiled. A compile that fails leaves a ``.failed`` file with the reason,
  and that problem is then solved uncompiled (delete the file to try again).
* The compiler's files (generated C source, object, library) are written only while
  compiling, in ``lib/<entry>/`` of the cache folder; the library stays there, and
  processes that load the entry use it. A process that finds it missing writes it from
  the entry, one process at a time (a second one would load a library half-written).
  Loading writes nothing else, so a killed process leaves nothing behind; a compile
  that was killed leaves its folder, which its next compile (or ``clear``) removes.

Without a C compiler (``gcc`` on the path), or with ``SNMPC_JIT=0`` in the environment,
nothing is compiled: slower, the same results. ``SNMPC_JIT=wait`` compiles before the
first solve instead (benchmarks time the compiled solver so). ``SNMPC_CACHE_DIR`` sets
the cache folder (default ``$XDG_CACHE_HOME/snmpc`` or ``~/.cache/snmpc``).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import pickle
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import casadi as ca

__all__ = [
    "JIT_ENV",
    "CACHE_ENV",
    "enabled",
    "waits",
    "cache_dir",
    "entry",
    "request",
    "Compile",
    "contents",
    "clear",
]

JIT_ENV = "SNMPC_JIT"
CACHE_ENV = "SNMPC_CACHE_DIR"
#: Compiler flags: every floating-point operation as written; ``-O1``, since ``-O2``
#: compiled the larger problems of the model set far more slowly for little speed
#: (benchmarks/README.md).
FLAGS = ["-O1", "-ffp-contract=off"]
_OFF = {"0", "false", "no", "off"}
_WAIT = "wait"
_JIT_NAME = "snmpc_jit"
#: The kinds of cache entry (the prefix of their names): compiled ``nlpsol`` solvers,
#: and plain Functions compiled as they are.
KINDS = ("sqp", "fn")
#: A lock older than this is taken for the leftover of a killed compile.
STALE_LOCK_S = 3600.0
#: Shortest interval between two looks at the cache while a compile runs.
POLL_S = 0.1
#: Compiles one process runs at a time; the others wait their turn (a study that builds
#: many problems must not start as many compilers at once).
MAX_RUNNING = 1
_RUNNING: list[Compile] = []
_warned = False


def _setting() -> str:
    return os.environ.get(JIT_ENV, "1").strip().lower()


def enabled() -> bool:
    """Whether condensed SQPs are compiled: a C compiler is found and not switched off."""
    if _setting() in _OFF:
        return False
    return shutil.which("gcc") is not None


def waits() -> bool:
    """Whether a compile is waited for before the first solve (``SNMPC_JIT=wait``)."""
    return _setting() == _WAIT


def cache_dir() -> Path:
    """The folder of the compiled solvers and functions."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "snmpc"


def jit_options(directory: Path | None = None) -> dict[str, object]:
    """The CasADi options that compile a Function (an NLP solver's functions) with :data:`FLAGS`.

    ``directory`` receives the compiler's files (the library's path is stored in the
    entry). Without a temporary suffix of the generated source's name, a loaded solver
    creates no file of its own (CasADi would make an empty ``snmpc_jit*.c`` in the
    system's temporary folder for every load, left there when the process is killed);
    nothing is removed at exit, since a loaded solver's files are not its own.
    """
    folder = str(directory) if directory is not None else tempfile.gettempdir()
    return {
        "jit": True,
        "compiler": "shell",
        "jit_serialize": "embed",
        "jit_name": _JIT_NAME,
        "jit_temp_suffix": False,
        "jit_cleanup": False,
        "jit_options": {
            "flags": list(FLAGS),
            "verbose": False,
            "directory": folder + os.sep,
            "cleanup": False,  # the library stays, for the processes that load the entry
        },
    }


def entry(plain: ca.Function, kind: str = "sqp") -> Path:
    """The cache file of the compiled version of ``plain``.

    Parameters
    ----------
    plain : casadi.Function
        The uncompiled solver or function; its serialization names the entry.
    kind : {"sqp", "fn"}, default "sqp"
        What the entry holds (a name in :data:`KINDS`): an ``nlpsol`` solver, or a
        plain Function compiled as it is.

    Returns
    -------
    pathlib.Path
        ``<cache>/<kind>-<hash>.casadi``.

    Raises
    ------
    ValueError
        If ``kind`` is not one of :data:`KINDS`.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {sorted(KINDS)}, got {kind!r}")
    # A shared home folder may serve machines of another kind: they get their own entry.
    # "lib": entries whose library lives in the cache folder (see the module docstring)
    where = [ca.__version__, sys.platform, platform.machine(), " ".join(FLAGS), "lib"]
    key = hashlib.sha256("\n".join([*where, plain.serialize()]).encode()).hexdigest()[:32]
    return cache_dir() / f"{kind}-{key}.casadi"


class Compile:
    """The compile of one solver or function: running in a background process, or waited for.

    Parameters
    ----------
    path : pathlib.Path
        The cache entry it writes.
    process : subprocess.Popen, optional
        The compiling process, when this one started it (else another process does).
    label : str
        What it is compiled for (the problem's name), for messages.
    what : str, default "the fast solver"
        What is compiled, for messages.
    """

    def __init__(
        self,
        path: Path,
        process: subprocess.Popen[bytes] | None,
        label: str,
        what: str = "the fast solver",
    ):
        self.path = path
        self.process = process
        self.label = label
        self.what = what
        #: Whether the job waits for a free compile slot of this process.
        self.queued = False
        self.payload: dict[str, Any] = {}
        #: Whether the compile is over (the solver is loaded, or it failed).
        self.done = False
        self._next_look = 0.0

    def due(self) -> bool:
        """Whether :meth:`poll` should look again: at most every :data:`POLL_S` seconds,
        so that a caller can ask before every solve."""
        if self.done:
            return False
        now = time.perf_counter()
        if now < self._next_look:
            return False
        self._next_look = now + POLL_S
        return True

    def poll(self) -> ca.Function | None:
        """The compiled Function if it is ready now, else ``None`` (also after a failure)."""
        return None if self.done else self._look()

    def wait(self, timeout: float | None = None) -> ca.Function | None:
        """Block until the compile is over; the compiled Function, or ``None``.

        Parameters
        ----------
        timeout : float, optional
            Seconds to wait at most.
        """
        end = None if timeout is None else time.perf_counter() + timeout
        while not self.done:
            solver = self._look()
            if solver is not None or self.done:
                return solver
            if end is not None and time.perf_counter() >= end:
                return None
            time.sleep(0.05)
        return None

    def _look(self) -> ca.Function | None:
        if self.queued:
            self._launch()
            if self.queued and not self.path.is_file():
                return None
        # Whether it runs is asked first: the entry is written before the compiling
        # process ends, so a compile seen over has left its entry or its reason.
        running = self.process.poll() is None if self.process is not None else _locked(self.path)
        if self.path.is_file():
            self.done = True
            self._reap()
            try:
                return _load(self.path)
            except Exception as exc:  # damaged: the next process compiles it again
                _discard(self.path)
                _warn_once(f"{self.what} compiled in {self.path} was unusable ({_brief(exc)})")
                return None
        failed = _failed(self.path)
        if failed.is_file():
            self.done = True
            self._reap()
            _warn_once(f"compiling {self.what} failed ({_read(failed)}; {failed})")
        elif not running:  # ended without an entry or a reason: killed
            self.done = True
            if self.process is not None:
                _lock(self.path).unlink(missing_ok=True)
            _warn_once(f"compiling {self.what} of {self.label} stopped without a result")
        return None

    def _reap(self) -> None:
        if self.process is not None:
            self.process.wait()
            if self in _RUNNING:
                _RUNNING.remove(self)

    def _launch(self) -> None:
        """Start the queued compile once fewer than :data:`MAX_RUNNING` of ours run.

        The lock is taken only here, so a queued job whose solver is dropped holds up
        no other process; if another process holds it, this one waits for its entry.
        """
        for job in list(_RUNNING):
            if job.process is not None and job.process.poll() is not None:
                job._reap()
        if len(_RUNNING) >= MAX_RUNNING or self.path.is_file():
            return
        self.queued = False
        lock = _lock(self.path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if lock.is_file() and time.time() - lock.stat().st_mtime > STALE_LOCK_S:
                lock.unlink(missing_ok=True)
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:  # another process compiles it: wait for its entry
            return
        except OSError as exc:  # an unwritable cache
            self.done = True
            _warn_once(f"cannot compile into {self.path.parent} ({_brief(exc)})")
            return
        if self.path.is_file():  # another process's compile ended since the look above
            os.close(fd)
            lock.unlink(missing_ok=True)
            return
        with os.fdopen(fd, "wb") as f:  # the lock carries the job to the compiler
            pickle.dump(self.payload, f)
        # A user must see why the solver gets faster later, or why the first solve waits.
        how = (
            f"waiting for it ({JIT_ENV}=wait)"
            if waits()
            else "the uncompiled one runs meanwhile, same results"
        )
        print(
            f"snmpc: compiling {self.what} of {self.label} in the background "
            f"({_estimate(self.path, self.payload['size'])}; {how}; cached per "
            f"problem in {self.path.parent}; {JIT_ENV}=0 skips it)",
            file=sys.stderr,
            flush=True,
        )
        self.process = subprocess.Popen(
            [sys.executable, "-m", "snmpc._jit", str(lock)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env={**os.environ, JIT_ENV: "1"},
            # its own session: a Ctrl-C of the study does not kill a compile half-way
            start_new_session=True,
        )
        _RUNNING.append(self)


def request(
    path: Path,
    source: dict[str, ca.SX] | ca.Function,
    options: dict[str, Any] | None = None,
    label: str = "",
    *,
    what: str | None = None,
) -> ca.Function | Compile | None:
    """The compiled Function of cache entry ``path``, or its compile under way.

    Only for Functions that survive a save and load unchanged: CasADi restores a loaded
    qpOASES without its print level, and it would print every QP.

    Parameters
    ----------
    path : pathlib.Path
        The entry, :func:`entry` of the uncompiled Function (kind ``"sqp"`` for an
        NLP, ``"fn"`` for a plain Function).
    source : dict of str to casadi.SX, or casadi.Function
        What is compiled: an NLP (``x``, ``p``, ``f``, ``g``, as given to ``nlpsol``),
        built as an ``sqpmethod`` solver; or a Function of SX, compiled as it is.
    options : dict, optional
        The solver's ``nlpsol`` options, without the compiler's (:func:`jit_options`
        adds them); unused for a plain Function.
    label : str, optional
        What it is compiled for (the problem's name), in messages.
    what : str, optional
        What is compiled, in messages: by default ``"the fast solver"`` for an NLP,
        the Function's name for a plain Function.

    Returns
    -------
    casadi.Function, Compile or None
        The compiled Function from the cache (or, with ``SNMPC_JIT=wait``, just
        compiled); a :class:`Compile` to poll while it is built in the background; or
        ``None`` when compiling is off or failed for this problem before.

    Raises
    ------
    TypeError
        If ``source`` is a Function that is not of SX (its expressions are needed).
    """
    if isinstance(source, ca.Function) and not source.is_a("SXFunction"):
        raise TypeError(f"only Functions of SX are compiled, got a {source.class_name()}")
    if not enabled():
        return None
    label = label or path.name
    if what is None:
        plain = isinstance(source, ca.Function)
        what = f"function {source.name()!r}" if plain else "the fast solver"
    if path.is_file():
        try:
            return _load(path)
        except Exception:  # a damaged entry: compile again
            _discard(path)
    if _failed(path).is_file():
        _warn_once(f"compiling {what} of {label} failed before ({_failed(path)})")
        return None
    job = Compile(path, None, label, what)
    job.payload = _payload(path, source, options or {})
    job.queued = True
    job._launch()
    if waits():
        return job.wait()
    return job


def _payload(
    path: Path, source: dict[str, ca.SX] | ca.Function, options: dict[str, Any]
) -> dict[str, Any]:
    """What the compiling process gets: the source serialized, and its options."""
    compiler = jit_options(_library(path))
    if isinstance(source, ca.Function):
        function, build = source, {"function": source.serialize(), "options": compiler}
    else:
        names = [k for k in ("x", "p") if k in source]
        function = ca.Function(
            "nlp", [source[k] for k in names], [source["f"], source["g"]], names, ["f", "g"]
        )
        build = {"problem": function.serialize(), "options": {**options, **compiler}}
    return {**build, "path": str(path), "size": function.n_instructions()}


def _build(payload: dict[str, Any]) -> ca.Function:
    """The compiled Function of a job's payload (:func:`_payload`)."""
    if "function" in payload:
        plain = ca.Function.deserialize(payload["function"])
        ins, options = plain.sx_in(), payload["options"]
        outs = plain.call(ins)
        return ca.Function(plain.name(), ins, outs, plain.name_in(), plain.name_out(), options)
    problem = ca.Function.deserialize(payload["problem"])
    return ca.nlpsol("snmpc_fast", "sqpmethod", problem, payload["options"])


def _estimate(path: Path, size: int) -> str:
    """About how long the compile of entry ``path``, of ``size`` instructions, takes here.

    From the compiles of entries of its kind in its folder (seconds per instruction,
    their median); without any, the range the model set spans (benchmarks/README.md).
    """
    folder, kind = path.parent, path.name.split("-", 1)[0]
    rates = []
    for f in folder.glob(f"{kind}-*.seconds"):
        try:
            seconds, n = f.read_text().split()
            rates.append(float(seconds) / max(int(n), 1))
        except (OSError, ValueError):
            continue
    if not rates:
        return "seconds to a minute"
    rates.sort()
    return f"about {max(1, round(rates[len(rates) // 2] * size))} s"


def _lock(path: Path) -> Path:
    return path.with_name(path.name + ".lock")


def _library(path: Path) -> Path:
    """The folder of entry ``path``'s compiler files: ``<cache>/lib/<entry name>``."""
    return path.parent / "lib" / path.stem


def _load(path: Path) -> ca.Function:
    """The compiled Function of entry ``path``, its library written if it is missing.

    CasADi writes the library embedded in the entry where the compile put it, unless a
    file is there already, which it loads: a process that loaded while another was
    writing it would fail ("handle!=nullptr") or crash (a library cut short). So loads
    take turns (a lock that the system releases when a process dies), and a library
    not recorded whole (written by a process killed meanwhile) is written again.
    """
    folder = _library(path)
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "load.lock", "a") as turn:
        with contextlib.suppress(ImportError, OSError):  # no fcntl: loads do not take turns
            import fcntl

            fcntl.flock(turn, fcntl.LOCK_EX)
        whole = _whole(folder)
        for f in folder.glob("*.so"):
            if f"{f.name} {f.stat().st_size}" not in whole:
                f.unlink(missing_ok=True)
        try:
            solver = ca.Function.load(str(path))
        except Exception:
            for f in folder.glob("*.so"):
                f.unlink(missing_ok=True)
            solver = ca.Function.load(str(path))
        _mark_whole(folder)
        return solver


def _whole(folder: Path) -> set[str]:
    """The libraries of ``folder`` known to be whole, as ``"<name> <size>"``."""
    try:
        return set((folder / "whole").read_text().splitlines())
    except OSError:
        return set()


def _mark_whole(folder: Path) -> None:
    """Record the libraries of ``folder`` as whole (just compiled, or just loaded)."""
    lines = sorted(f"{f.name} {f.stat().st_size}" for f in folder.glob("*.so"))
    if set(lines) != _whole(folder):
        _store(folder / "whole", lambda tmp: Path(tmp).write_text("\n".join(lines) + "\n"))


def _discard(path: Path) -> None:
    """Remove an unusable entry and its library (a running process keeps its copy)."""
    path.unlink(missing_ok=True)
    shutil.rmtree(_library(path), ignore_errors=True)


def _clean_leftovers(folder: Path) -> None:
    """Remove the compiler folders of compiles killed long ago (no entry, no lock)."""
    lib = folder / "lib"
    if not lib.is_dir():
        return
    for d in lib.iterdir():
        entry = folder / f"{d.name}.casadi"
        try:
            old = time.time() - d.stat().st_mtime > STALE_LOCK_S
        except OSError:
            continue
        if old and not entry.is_file() and not _locked(entry):
            shutil.rmtree(d, ignore_errors=True)


def _failed(path: Path) -> Path:
    return path.with_name(path.name + ".failed")


def _seconds(path: Path) -> Path:
    return path.with_name(path.name + ".seconds")


def _locked(path: Path) -> bool:
    return _lock(path).is_file()


def _read(path: Path) -> str:
    try:
        return path.read_text().strip()[:200]
    except OSError:
        return "reason unreadable"


def _compile_job(lock: Path) -> int:
    """Build the compiled Function of the job in ``lock`` and store it; 0 on success."""
    payload = pickle.loads(lock.read_bytes())
    path = Path(payload["path"])
    work = _library(path)
    try:
        _clean_leftovers(path.parent)
        # a killed compile's files (this process holds the lock)
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir(parents=True)
        os.chdir(work)  # and whatever CasADi writes to the working folder goes there too
        t0 = time.perf_counter()
        compiled = _build(payload)
        _seconds(path).write_text(f"{time.perf_counter() - t0:.2f} {payload['size']}\n")
        for f in work.iterdir():  # the library is all that loading needs
            if f.suffix != ".so":
                f.unlink(missing_ok=True)
        _mark_whole(work)
        _store(path, compiled.save)
        return 0
    except Exception as exc:
        shutil.rmtree(work, ignore_errors=True)
        _failed(path).write_text(_brief(exc) + "\n")
        return 1
    finally:
        lock.unlink(missing_ok=True)


def _store(path: Path, save: Callable[[str], None]) -> None:
    """Write ``path`` atomically, by ``save(tmp)`` and a rename."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        save(tmp)
        mask = os.umask(0)  # mkstemp makes the file private; give it open()'s mode
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)
        os.replace(tmp, path)  # atomic: a reader sees no entry or a whole one
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _files(folder: Path, suffix: str) -> list[Path]:
    """The files of ``folder`` of every kind of entry (:data:`KINDS`) ending in ``suffix``."""
    return [f for kind in KINDS for f in sorted(folder.glob(f"{kind}-*{suffix}"))]


def contents() -> dict[str, Any]:
    """What the cache folder holds: compiled solvers and functions, compiles, failures.

    Returns
    -------
    dict
        ``folder``, ``solvers`` and ``functions`` (counts of each kind of entry),
        ``bytes`` (the size of all entries), ``compiling`` (count) and ``failed``
        (entry name to the reason).
    """
    folder = cache_dir()
    if not folder.is_dir():
        return {
            "folder": folder,
            "solvers": 0,
            "functions": 0,
            "bytes": 0,
            "compiling": 0,
            "failed": {},
        }
    entries = _files(folder, ".casadi")
    return {
        "folder": folder,
        "solvers": sum(f.name.startswith("sqp-") for f in entries),
        "functions": sum(f.name.startswith("fn-") for f in entries),
        "bytes": sum(f.stat().st_size for f in entries),
        "compiling": len(_files(folder, ".lock")),
        "failed": {f.name.removesuffix(".failed"): _read(f) for f in _files(folder, ".failed")},
    }


def clear() -> int:
    """Remove the compiled solvers and functions, and the records of compiles; the number
    of files.

    A compile under way (its lock younger than :data:`STALE_LOCK_S`) is left to finish.
    """
    folder = cache_dir()
    if not folder.is_dir():
        return 0
    removed = 0
    compiling = set()
    for f in _files(folder, ""):
        young = f.suffix == ".lock" and time.time() - f.stat().st_mtime < STALE_LOCK_S
        if young:
            compiling.add(f.name.split(".", 1)[0])
        if f.is_file() and not young:
            f.unlink(missing_ok=True)
            removed += 1
    if (folder / "lib").is_dir():  # the compiler folders, but those of compiles under way
        for d in (folder / "lib").iterdir():
            if d.name not in compiling:
                shutil.rmtree(d, ignore_errors=True)
    return removed


def _brief(exc: BaseException) -> str:
    text = str(exc).splitlines()[0][:200] if str(exc) else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _warn_once(message: str) -> None:
    global _warned
    if not _warned:
        _warned = True
        warnings.warn(
            f"snmpc: {message}; it runs uncompiled (same results, slower). "
            f"Set {JIT_ENV}=0 to skip compiling.",
            RuntimeWarning,
            stacklevel=3,
        )


if __name__ == "__main__":
    sys.exit(_compile_job(Path(sys.argv[1])))
