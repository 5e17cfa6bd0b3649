"""Per-run storage of a campaign: one netCDF file per (controller, run), written atomically.

Layout of a campaign folder ``DIR``::

    DIR/campaign.json                        experiment, controllers, runs, seed, source
    DIR/runs/<controller>/run_<iiii>.nc      one finished run (the run Dataset)
    DIR/runs/<controller>/run_<iiii>.json    its record: figures and the file's SHA-256
    DIR/runs/<controller>/run_<iiii>.error.json   a run that raised (error text)
    DIR/runs.csv, DIR/summary.json           rebuilt from the records by ``summarize``

A run is finished when its record exists: the record is written after the run file, so
a writer killed between the two leaves a run that ``--resume`` computes again. The record
holds the run file's SHA-256 and a checksum of its own content: a truncated, replaced or
patched file (or record) is found wherever it is read (:func:`verified_record`,
:func:`read_run` with ``sha256``). Folders of snmpc 0.1 (no records, run files named
``<label>_<iii>.nc``) are read too.

``DIR/.snmpc.lock`` marks a folder in use (:func:`folder_lock`): the process id and host
of its owner; a lock whose process is gone is stale and taken over, by one process only
(``DIR/.snmpc.lock.takeover`` makes takeovers take turns).

Every file is written to a temporary file in its own folder (``.<name>.<random>[.nc].tmp``),
flushed to disk with ``fsync`` and moved into place with :func:`os.replace`, so a reader
(or a campaign that is killed) sees either the whole file or none. Temporary files left
by a killed writer are never taken for finished runs.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import secrets
import socket
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import xarray as xr

from .._interrupt import shielded

__all__ = [
    "ENGINE",
    "atomic_write",
    "atomic_write_via",
    "write_run",
    "read_run",
    "run_path",
    "record_path",
    "error_path",
    "stored_runs",
    "read_record",
    "remove_temporaries",
    "snmpc_version",
    "file_sha256",
    "seal",
    "verified_record",
    "folder_lock",
    "check_writable",
    "atomic_write_set",
    "LOCK_FILE",
]

LOCK_FILE = ".snmpc.lock"

#: xarray engine of the run files. The netCDF C library reads and writes a run several
#: times faster than h5netcdf, which a summary or report of every run pays for
#: (benchmarks/README.md, the study's steps under "Results"); it also reads the files
#: h5netcdf wrote for earlier versions.
ENGINE = "netcdf4"

RUNS_DIR = "runs"
#: Run files: ``run_<index>.nc``; snmpc 0.1 named them ``<label>_<index>.nc``.
_RUN_FILE = re.compile(r"^([A-Za-z]+)_(\d+)\.nc$")
_ERROR_FILE = re.compile(r"^([A-Za-z]+)_(\d+)\.error\.json$")
_TMP_SUFFIX = ".tmp"


def snmpc_version() -> str:
    """The installed snmpc version (``"unknown"`` when it cannot be read)."""
    try:
        from importlib.metadata import version

        return version("snmpc")
    except Exception:  # pragma: no cover - not installed as a distribution
        return "unknown"


def _create_temporary(
    folder: str | os.PathLike[str], prefix: str, suffix: str, mode: int = 0o666
) -> str:
    """Create a new empty file ``folder/<prefix><random><suffix>``; return its path.

    Unlike :func:`tempfile.mkstemp` (private, 0600), the file gets the permissions a
    plain ``open()`` gives (results are meant to be shared): the kernel applies the
    umask to ``mode``. Reading the umask would mean setting it, for every thread.
    """
    for _ in range(100):
        tmp = os.path.join(folder, f"{prefix}{secrets.token_hex(6)}{suffix}")
        try:
            os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, mode))
        except FileExistsError:  # pragma: no cover - 48 random bits taken
            continue
        return tmp
    raise FileExistsError(  # pragma: no cover
        f"cannot create a temporary file in {folder}: every name tried exists"
    )


def atomic_write(path: str | os.PathLike[str], data: bytes | str) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file, fsync, :func:`os.replace`).

    Parameters
    ----------
    path : path-like
        Destination; its folder is created when missing.
    data : bytes or str
        Content; a ``str`` is encoded as UTF-8.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    payload = data.encode("utf-8") if isinstance(data, str) else bytes(data)

    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            fh.write(payload)

    return atomic_write_via(path, write)


def atomic_write_via(path: str | os.PathLike[str], write: Callable[[str], None]) -> Path:
    """Let ``write`` fill a temporary file beside ``path``, fsync it, rename it onto ``path``.

    A signal during the write waits for its end (:func:`snmpc._interrupt.shielded`).
    """
    with shielded():
        return _atomic_unshielded(path, write)


def _atomic_unshielded(path: str | os.PathLike[str], write: Callable[[str], None]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.name.endswith(".nc"):  # .run_0000.<random>.nc.tmp
        prefix, suffix = f".{path.name[:-3]}.", ".nc" + _TMP_SUFFIX
    else:  # .summary.json.<random>.tmp
        prefix, suffix = f".{path.name}.", _TMP_SUFFIX
    tmp = _create_temporary(path.parent, prefix, suffix)
    try:
        _fill(tmp, write)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)
    return path


def _fill(tmp: str, write: Callable[[str], None]) -> None:
    """Let ``write`` fill the temporary file ``tmp`` and flush it to disk."""
    write(tmp)
    fd = os.open(tmp, os.O_RDWR)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def check_writable(folder: str | os.PathLike[str]) -> Path:
    """Create ``folder`` if needed and make sure a file can be written in it, or raise.

    Done before the work starts, so that hours of computing do not end in a folder
    that cannot take their results.

    Raises
    ------
    OSError
        If the folder cannot be made or written (its ``filename`` names the path).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fd, probe = tempfile.mkstemp(dir=folder, prefix=".snmpc-probe.", suffix=_TMP_SUFFIX)
    os.close(fd)
    os.unlink(probe)
    return folder


def atomic_write_set(
    folder: str | os.PathLike[str], writers: dict[str, Callable[[str], None]]
) -> None:
    """Write several files of ``folder`` as one: all of them, or none.

    Every ``writers[name](tmp)`` fills a temporary file first; only when all succeeded
    are they renamed onto their names (a rename does not run out of space).
    """
    with shielded():
        _write_set(Path(folder), writers)


def _write_set(folder: Path, writers: dict[str, Callable[[str], None]]) -> None:
    temporaries: dict[str, str] = {}
    try:
        for name, write in writers.items():
            tmp = _create_temporary(folder, f".{name}.", _TMP_SUFFIX)
            temporaries[name] = tmp
            _fill(tmp, write)
        for name, tmp in temporaries.items():
            os.replace(tmp, folder / name)
    except BaseException:
        for tmp in temporaries.values():
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
        raise
    _fsync_dir(folder)


def _fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (no-op where directories cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. Windows
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _check_controller(controller: Any) -> str:
    if not isinstance(controller, str) or not controller or "/" in controller or "\\" in controller:
        raise ValueError(f"controller must be a plain non-empty name, got {controller!r}")
    return controller


def run_path(
    out_dir: str | os.PathLike[str], controller: str, index: int, label: str = "run"
) -> Path:
    """Path of run ``(controller, index)``: ``out_dir/runs/<controller>/run_<iiii>.nc``.

    Parameters
    ----------
    out_dir : path-like
        Campaign folder.
    controller : str
        Controller name (one path component).
    index : int
        Run index, >= 0 (written with at least four digits).
    label : str, default "run"
        File name prefix (snmpc 0.1 folders used another, with three digits).

    Returns
    -------
    pathlib.Path
        The run file's path (it need not exist).
    """
    index = _check_index(index)
    digits = 4 if label == "run" else 3
    return (
        Path(out_dir) / RUNS_DIR / _check_controller(controller) / f"{label}_{index:0{digits}d}.nc"
    )


def record_path(out_dir: str | os.PathLike[str], controller: str, index: int) -> Path:
    """Path of the record of a finished run: ``.../run_<iiii>.json``."""
    p = run_path(out_dir, controller, index)
    return p.with_name(p.name[: -len(".nc")] + ".json")


def error_path(
    out_dir: str | os.PathLike[str], controller: str, index: int, label: str = "run"
) -> Path:
    """Path of the error record of a run that raised: ``.../run_<iiii>.error.json``."""
    p = run_path(out_dir, controller, index, label)
    return p.with_name(p.name[: -len(".nc")] + ".error.json")


def _check_index(index: Any) -> int:
    import numbers

    if isinstance(index, bool) or not isinstance(index, numbers.Integral) or index < 0:
        raise ValueError(f"run index must be a non-negative integer, got {index!r}")
    return int(index)


def file_sha256(path: str | os.PathLike[str]) -> str:
    """The SHA-256 of a file's bytes, in hexadecimal."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_run(path: str | os.PathLike[str], ds: xr.Dataset) -> Path:
    """Write a run Dataset to ``path`` as netCDF-4 (netCDF4 engine), atomically.

    The file is first written in full to a temporary file in the same folder, flushed to
    disk, then renamed onto ``path``: a concurrent reader or a killed writer never leaves
    a partial file under the final name.

    Parameters
    ----------
    path : path-like
        Destination (usually :func:`run_path`).
    ds : xarray.Dataset
        The run; string variables (``status``) round-trip.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    if not isinstance(ds, xr.Dataset):
        raise TypeError(f"ds must be an xarray.Dataset, got {type(ds).__name__}")
    # Written through a path, not to bytes: inside a Dask worker xarray takes a
    # distributed lock named after the target, which an in-memory buffer cannot have.
    return atomic_write_via(path, lambda tmp: ds.to_netcdf(tmp, mode="w", engine=ENGINE))


class DamagedRun(ValueError):
    """A run file or record that is not what was written (truncated, replaced, patched)."""


def read_run(path: str | os.PathLike[str], sha256: str | None = None) -> xr.Dataset:
    """Read a run file written by :func:`write_run`, loaded into memory (the file is closed).

    Parameters
    ----------
    path : path-like
        The run file.
    sha256 : str, optional
        The SHA-256 its record holds; the file is checked against it first.

    Returns
    -------
    xarray.Dataset
        The run, with its attrs; string variables come back as strings.

    Raises
    ------
    FileNotFoundError
        If there is no file at ``path``.
    DamagedRun
        If the file is not the one its record describes, or not a readable netCDF file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no run file {path}")
    if sha256 is not None and file_sha256(path) != sha256:
        raise DamagedRun(f"run file {path} is damaged: it is not the file its record describes")
    try:
        with xr.open_dataset(path, engine=ENGINE) as f:
            ds = f.load()
    except (OSError, ValueError, RuntimeError) as exc:  # truncated or not netCDF at all
        raise DamagedRun(f"run file {path} is damaged: {type(exc).__name__}") from None
    return ds


def _digest(content: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


def seal(record: dict[str, Any]) -> dict[str, Any]:
    """``record`` with a ``checksum`` of the rest of its content (see :func:`verified_record`)."""
    content = {k: v for k, v in record.items() if k != "checksum"}
    return {**content, "checksum": _digest(content)}


def verified_record(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The record at ``path`` if it is intact; ``None`` if there is none.

    Raises
    ------
    DamagedRun
        If the record cannot be read or its content does not match its checksum.
    """
    path = Path(path)
    if not path.is_file():
        return None
    record = read_record(path)
    if record is None or "checksum" not in record:
        raise DamagedRun(f"record {path} is damaged: it is not a record snmpc wrote")
    content = {k: v for k, v in record.items() if k != "checksum"}
    if _digest(content) != record["checksum"]:
        raise DamagedRun(f"record {path} is damaged: its content does not match its checksum")
    return record


def stored_runs(out_dir: str | os.PathLike[str]) -> dict[tuple[str, int], dict[str, Any]]:
    """What ``out_dir/runs`` holds, per ``(controller, index)``.

    Temporary files of an unfinished write and empty files are ignored.

    Parameters
    ----------
    out_dir : path-like
        Campaign folder (it need not exist).

    Returns
    -------
    dict
        ``{(controller, index): {"run": Path or None, "record": Path or None,
        "error": Path or None}}`` for every pair with at least one of the three files.
    """
    root = Path(out_dir) / RUNS_DIR
    out: dict[tuple[str, int], dict[str, Any]] = {}
    if not root.is_dir():
        return out
    for folder in root.iterdir():
        if not folder.is_dir() or folder.name.startswith("."):
            continue
        for f in folder.iterdir():
            if f.name.startswith(".") or not f.is_file() or f.stat().st_size == 0:
                continue
            kind, m = None, _RUN_FILE.match(f.name)
            if m:
                kind = "run"
            elif (m := _ERROR_FILE.match(f.name)) is not None:
                kind = "error"
            elif f.suffix == ".json" and (m := _RUN_FILE.match(f.stem + ".nc")) is not None:
                kind = "record"
            if kind is None or m is None:
                continue
            entry = out.setdefault(
                (folder.name, int(m.group(2))), {"run": None, "record": None, "error": None}
            )
            entry[kind] = f
    return out


def read_record(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The JSON record at ``path``, or ``None`` when there is none (or it is unreadable)."""
    try:
        with open(path, encoding="utf-8") as fh:
            record = json.load(fh)
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return record if isinstance(record, dict) else None


def remove_temporaries(out_dir: str | os.PathLike[str]) -> list[Path]:
    """Delete the temporary files that killed writers left under ``out_dir``; return them."""
    root = Path(out_dir)
    removed: list[Path] = []
    if not root.is_dir():
        return removed
    for f in [*root.glob(".*" + _TMP_SUFFIX), *root.glob(f"{RUNS_DIR}/*/.*{_TMP_SUFFIX}")]:
        try:
            f.unlink()
            removed.append(f)
        except FileNotFoundError:  # pragma: no cover - raced with another cleaner
            pass
    return removed


#: An empty or unreadable lock younger than this (seconds) is taken for one that its
#: owner is still writing (where the folder's filesystem has no hard links, or snmpc 0.x
#: wrote it), not for a stale one.
_LOCK_FRESH = 5.0
#: A takeover of a stale lock holds ``.snmpc.lock.takeover`` for milliseconds; one
#: older than this (seconds) was left by a taker that was killed.
_TAKEOVER_STALE = 30.0
#: How long (seconds) a process retries while others take a stale lock over.
_LOCK_PATIENCE = 5.0
_TAKEOVER = LOCK_FILE + ".takeover"
# errno of os.link on a filesystem without hard links (FAT, some network shares)
_NO_HARD_LINKS = frozenset(
    getattr(errno, n) for n in ("EPERM", "EOPNOTSUPP", "ENOTSUP", "ENOSYS") if hasattr(errno, n)
)

_Seen = tuple[os.stat_result, bytes]


def _observe(path: Path) -> _Seen | None:
    """The file at ``path`` (its status and content), or ``None`` if there is none."""
    try:
        with open(path, "rb") as fh:
            return os.fstat(fh.fileno()), fh.read()
    except FileNotFoundError:
        return None
    except OSError:  # unreadable: known by its status only
        try:
            return os.stat(path), b""
        except FileNotFoundError:
            return None


def _same(a: _Seen | None, b: _Seen | None) -> bool:
    """Whether two observations are of one file, unchanged."""
    if a is None or b is None:
        return False
    key = ("st_ino", "st_dev", "st_size", "st_mtime_ns")
    return all(getattr(a[0], k) == getattr(b[0], k) for k in key) and a[1] == b[1]


def _lock_holder(data: bytes) -> dict[str, Any] | None:
    try:
        holder = json.loads(data.decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return holder if isinstance(holder, dict) and isinstance(holder.get("pid"), int) else None


def _alive(holder: dict[str, Any]) -> bool:
    if holder.get("host") != socket.gethostname():
        return True  # another machine's process: this one cannot tell, so it is in use
    try:
        os.kill(holder["pid"], 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # pragma: no cover - another user's process
        return True
    return True


def _link(src: str | Path, dst: Path) -> bool:
    """Give the file ``src`` the name ``dst`` unless ``dst`` exists (then ``False``)."""
    try:
        os.link(src, dst)
    except FileExistsError:
        return False
    except OSError as exc:
        if exc.errno not in _NO_HARD_LINKS:
            raise
        # No hard links: create exclusively, then write (a reader may see it empty for
        # a moment; _LOCK_FRESH covers that).
        try:
            fd = os.open(dst, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "wb") as fh, open(src, "rb") as content:
            fh.write(content.read())
    return True


def _publish(path: Path, content: str) -> bool:
    """Create ``path`` holding ``content`` unless it exists (then ``False``).

    The content goes to a temporary file first, which is then hard-linked to ``path``:
    the link fails if ``path`` exists, and no reader ever sees ``path`` half-written.
    """
    for _ in range(10):
        tmp = _create_temporary(path.parent, f".{path.name}.", _TMP_SUFFIX, mode=0o644)
        try:
            with open(tmp, "w", encoding="utf-8") as fh:
                fh.write(content)
            return _link(tmp, path)
        except FileNotFoundError:
            # remove_temporaries (a campaign starting in the folder) took tmp away
            if not path.parent.is_dir():
                raise
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
    raise ValueError(f"{path.parent} is being taken by another process; try again")


def _remove_if(path: Path, seen: _Seen) -> bool:
    """Remove ``path`` if it still is the file ``seen``; whether it was removed.

    The file is renamed to a name of its own first: of several processes, one only
    wins the rename; the winner gives the file back if it is another one by then.
    """
    moved = path.with_name(f".{path.name}.{secrets.token_hex(6)}.stale{_TMP_SUFFIX}")
    try:
        os.rename(path, moved)
    except FileNotFoundError:
        return False
    try:
        if _same(_observe(moved), seen):
            return True
        with contextlib.suppress(FileNotFoundError):  # remove_temporaries was faster
            _link(moved, path)  # a fresh file: its owner holds it
        return False
    finally:
        moved.unlink(missing_ok=True)


def _take_over(path: Path, seen: _Seen, content: str) -> bool:
    """Replace the stale lock ``seen`` with ``content``; ``False`` if another was faster.

    Takeovers take turns (``.snmpc.lock.takeover``), and each checks that the lock is
    still the stale one it saw before removing it: two processes that both found it
    stale cannot both remove a lock and the second remove the first one's new lock.
    """
    guard = path.with_name(_TAKEOVER)
    if not _publish(guard, content):
        other = _observe(guard)
        if other is not None:
            holder = _lock_holder(other[1])
            age = time.time() - other[0].st_mtime
            if age > _TAKEOVER_STALE or (holder is not None and not _alive(holder)):
                _remove_if(guard, other)  # its taker was killed
        return False
    try:
        if not _same(_observe(path), seen) or not _remove_if(path, seen):
            return False  # released, or taken over before this process got its turn
        return _publish(path, content)
    finally:
        mine = _observe(guard)
        if mine is not None and mine[1] == content.encode("utf-8"):
            guard.unlink(missing_ok=True)


@contextlib.contextmanager
def folder_lock(folder: str | os.PathLike[str], what: str) -> Iterator[None]:
    """Hold ``folder`` for ``what`` (e.g. "snmpc campaign"): refuse it while another holds it.

    The lock is ``folder/.snmpc.lock``, holding the owner's process id, host and start
    time: written whole to a temporary file, then hard-linked to its name (which fails
    when the lock exists), and removed at the end. A lock whose process no longer runs
    on this host is stale: it is taken over, by one process only.

    Parameters
    ----------
    folder : path-like
        An existing folder.
    what : str
        What holds it, for the message another process gets.

    Yields
    ------
    None
        While the folder is held.

    Raises
    ------
    ValueError
        If a live process holds the folder (the message names it).
    """
    path = Path(folder) / LOCK_FILE
    me = {"pid": os.getpid(), "host": socket.gethostname(), "what": what, "since": time.time()}
    content = json.dumps(me)
    deadline = time.monotonic() + _LOCK_PATIENCE
    while not _publish(path, content):
        seen = _observe(path)
        if seen is not None:  # else released meanwhile: try again at once
            holder = _lock_holder(seen[1])
            if holder is not None and _alive(holder):
                since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(holder.get("since", 0)))
                raise ValueError(
                    f"{folder} is in use by {holder.get('what', 'snmpc')} (process "
                    f"{holder['pid']} on {holder.get('host')}, since {since}): wait for it, "
                    f"or choose another folder (if that process is gone, delete {path})"
                )
            if holder is None and time.time() - seen[0].st_mtime < _LOCK_FRESH:
                raise ValueError(
                    f"{folder} is in use by another process (its lock was just created): "
                    f"wait for it, or choose another folder (if that process is gone, "
                    f"delete {path})"
                )
            if _take_over(path, seen, content):
                break
            time.sleep(0.01)  # another process is taking the stale lock over
        if time.monotonic() > deadline:
            raise ValueError(
                f"{folder} is being taken by another process; try again (if none is, "
                f"delete {path.with_name(_TAKEOVER)})"
            )
    try:
        yield
    finally:
        seen = _observe(path)
        if seen is not None and seen[1] == content.encode("utf-8") and os.getpid() == me["pid"]:
            path.unlink(missing_ok=True)
