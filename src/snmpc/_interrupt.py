"""Interrupts that stop the work promptly and never land inside a solve or a write.

SIGINT raises :class:`KeyboardInterrupt`, SIGTERM :class:`Terminated`; neither is an
``Exception``, so no ``except Exception`` stores a run that was cut short.

Inside :func:`interruptible` (in the main thread) a signal is *recorded* before anything
else happens: the handler notes it and raises, so that pure Python code stops at once.
Code that catches the raise (a library's ``except BaseException``) leaves the signal
recorded, and :func:`check` raises it again at the next safe point (after every update
and plant step of :func:`snmpc.simulate`).

Inside :func:`shielded` (around every solve and every file write) the first signal only
waits: it is raised when the block ends, so a solve is not ended as failed and a file is
not left half-written. A signal that finds another one recorded is raised at once, even
inside a shield: pressing Ctrl-C twice stops a solve that does not end. Of several
recorded signals, SIGTERM wins over SIGINT (the CLI then exits with 143, not 130).

A worker process of a pool also watches the process that owns it
(:func:`watch_owner`): when the owner is gone (killed with ``kill -9``, say) the worker
exits instead of living on, idle, holding the owner's terminal and files.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Iterator
from typing import Any

__all__ = ["OWNER_WATCH", "Terminated", "interruptible", "shielded", "check", "watch_owner"]


class Terminated(BaseException):
    """Raised by SIGTERM inside :func:`interruptible` (a batch scheduler, a container
    or a service manager stopping the work)."""


_PENDING: list[int] = []  # signals received and not yet turned into an exception here
_DEPTH = 0
_SHIELD = 0


def _exception() -> BaseException:
    """The exception of the recorded signals: SIGTERM if one came, else SIGINT."""
    if signal.SIGTERM in _PENDING:
        return Terminated("terminated (SIGTERM)")
    return KeyboardInterrupt()


def _handler(signum: int, frame: Any) -> None:
    _PENDING.append(signum)
    # A shield defers one signal; a second one means the user will not wait for it.
    if _SHIELD == 0 or len(_PENDING) > 1:
        raise _exception()


@contextlib.contextmanager
def shielded() -> Iterator[None]:
    """Let a signal wait until the block ends (a solve, writing a file, holding a lock).

    An exception raised by a signal handler can land anywhere, also between a lock's
    acquire and the ``try`` that releases it; writing a run file (xarray takes a lock)
    then deadlocks, and a solve that receives it ends as failed. Inside this block the
    first signal is recorded and raised when the block is left (after the solve, after
    the file is whole); a second one is raised at once. The block enters
    :func:`interruptible` itself, so that it shields outside one too (the files that
    ``snmpc simulate`` writes after its closed loop).
    """
    global _SHIELD
    if threading.current_thread() is not threading.main_thread():
        yield  # signals are handled in the main thread only: nothing to shield here
        return
    with interruptible():
        _SHIELD += 1
        try:
            yield
        finally:
            _SHIELD -= 1
        if _SHIELD == 0:
            check()


def check() -> None:
    """Raise the exception of a signal received inside :func:`interruptible`, if any.

    A solve that caught the handler's own raise leaves the signal pending: this raises it
    at the next safe point. Of several signals, a SIGTERM is raised.
    """
    if _PENDING:
        raise _exception()


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """Record SIGINT and SIGTERM inside the block (nested blocks share one recording).

    A signal that the process ignores (``SIG_IGN``) stays ignored. Outside the main
    thread (a Dask worker's task thread) signals cannot be handled: the block changes
    nothing there.
    """
    global _DEPTH
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if _DEPTH == 0:
        _PENDING.clear()
        # A signal the process ignores stays ignored: a batch worker leaves Ctrl-C to its
        # owner, a job started in the background by a shell has SIGINT ignored.
        previous = {
            s: signal.signal(s, _handler)
            for s in (signal.SIGINT, signal.SIGTERM)
            if signal.getsignal(s) is not signal.SIG_IGN
        }
    _DEPTH += 1
    try:
        yield
    finally:
        _DEPTH -= 1
        if _DEPTH == 0:
            for s, h in previous.items():
                signal.signal(s, h)
            _PENDING.clear()


#: Python source a worker process runs first, with ``exec`` and ``owner`` (its parent's
#: process id) in its namespace, before anything of its own is imported (snmpc, CasADi,
#: NumPy: seconds): a thread that ends the process once it is reparented, its owner
#: gone. The standard library is all it needs.
OWNER_WATCH = """
import os, threading, time

def _watch(owner):
    while os.getppid() == owner:  # reparented: the owner died
        time.sleep(0.2)
    os._exit(1)

threading.Thread(target=_watch, args=(owner,), name="snmpc-owner-watch", daemon=True).start()
"""

_WATCHED: set[int] = set()


def watch_owner(owner: int | None = None, period: float = 0.5) -> None:
    """In a worker process: exit when the process ``owner`` (the parent by default) is gone.

    A daemon thread polls the owner every ``period`` seconds; started once per process.
    """
    parent = os.getppid()
    owner = parent if owner is None else int(owner)
    if owner in _WATCHED or owner == os.getpid():
        return
    _WATCHED.add(owner)

    def gone() -> bool:
        if owner == parent and os.getppid() != parent:  # reparented: the parent died
            return True
        try:
            os.kill(owner, 0)
        except ProcessLookupError:
            return True
        except PermissionError:  # pragma: no cover - the pid now belongs to another user
            return True
        return False

    def watch() -> None:
        while not gone():
            time.sleep(period)
        os._exit(1)  # nobody will ever read what this process computes

    threading.Thread(target=watch, name="snmpc-owner-watch", daemon=True).start()
