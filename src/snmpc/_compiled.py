"""The compiled copy of a Function: asked for once, adopted when it is ready.

A condensed SQP (or a certificate's rollouts) evaluates its CasADi Function from the
start and swaps in a compiled copy (``snmpc._jit``: the cache, a compile in the
background) when one is at hand. The copy computes the same bits, so when it arrives
changes how fast a call is, never its result. :class:`CompiledCopy` holds where the copy
is in its life -- not asked for, being compiled, in use, or given up after a failed
compile -- so that its user only asks for it, looks whether it has come, and calls what
it is handed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import casadi as ca

from . import _jit

__all__ = ["CompiledCopy"]


class CompiledCopy:
    """The life of one solver's (or plain Function's) compiled copy.

    The methods that can hand over the copy (:meth:`request`, :meth:`poll`,
    :meth:`wait`) return it, once, at the moment it is taken into use; the solver then
    solves with it (with new memories) from there on.

    Parameters
    ----------
    source : dict of str to casadi.SX, or casadi.Function
        What is compiled: the NLP the solver solves, or a plain Function of SX (then the
        uncompiled Function itself).
    options : dict
        The solver's ``nlpsol`` options (unused for a plain Function).
    label : str
        What a compile is reported as (the problem's name).
    enabled : bool
        Whether the solver asks for a compiled copy at all.
    what : str, optional
        What is compiled, in messages (``snmpc._jit.request``).
    """

    def __init__(
        self,
        source: dict[str, ca.SX] | ca.Function,
        options: dict[str, Any],
        *,
        label: str,
        enabled: bool,
        what: str | None = None,
    ):
        self._source = source
        #: The kind of cache entry (``snmpc._jit.KINDS``).
        self.kind = "fn" if isinstance(source, ca.Function) else "sqp"
        self._options = options
        self._label = label
        self._what = what
        #: Whether a compiled copy is asked for at all.
        self.enabled = enabled
        self._requested = False
        self._entry: Path | None = None
        #: The compile under way, if one is.
        self.job: _jit.Compile | None = None
        #: Where the copy in use was loaded from (``None`` while uncompiled).
        self.path: Path | None = None

    @property
    def compiled(self) -> bool:
        """Whether the compiled copy is in use."""
        return self.path is not None

    @property
    def unasked(self) -> bool:
        """Whether the copy is wanted and not asked for yet (:meth:`request`)."""
        return self.enabled and not self._requested

    @property
    def due(self) -> bool:
        """Whether a compile is under way and due for a look (:meth:`poll`)."""
        return self.job is not None and self.job.due()

    def prepare(self, function: ca.Function) -> bool:
        """Note where ``function``'s copy is cached; whether to ask for it now.

        At once when it is in the cache, or when compiles are waited for (benchmarks
        time the compiled solver only); otherwise the solver asks at its first accepted
        result, so that a problem on which it is refused costs no compile.

        Parameters
        ----------
        function : casadi.Function
            The solver's uncompiled Function, just built.

        Returns
        -------
        bool
            Whether to :meth:`request` the copy before the first solve.
        """
        if not self.unasked or not _jit.enabled():
            return False
        self._entry = _jit.entry(function, self.kind)
        return _jit.waits() or self._entry.is_file()

    def request(self, function: ca.Function) -> ca.Function | None:
        """Ask for the copy (once): from the cache, or compiled meanwhile.

        Parameters
        ----------
        function : casadi.Function
            The solver's uncompiled Function (which names the cache entry).

        Returns
        -------
        casadi.Function or None
            The copy, when it was cached; ``None`` otherwise (a compile may have started).
        """
        if not self.unasked:
            return None
        self._requested = True
        path = self._entry if self._entry is not None else _jit.entry(function, self.kind)
        job = _jit.request(path, self._source, self._options, label=self._label, what=self._what)
        if isinstance(job, _jit.Compile):
            self.job = job
            return None
        if job is not None:
            self.path, self.job = path, None
        return job

    def poll(self) -> ca.Function | None:
        """Look once whether the compile under way has finished (when :attr:`due`).

        Returns
        -------
        casadi.Function or None
            The copy, if it has just been compiled.
        """
        job = self.job
        return None if job is None else self._taken(job, job.poll())

    def wait(self, timeout: float | None = None) -> ca.Function | None:
        """Wait for the compile under way.

        Parameters
        ----------
        timeout : float, optional
            Seconds to wait at most.

        Returns
        -------
        casadi.Function or None
            The copy, if it was compiled in time.
        """
        job = self.job
        return None if job is None else self._taken(job, job.wait(timeout))

    def arrived(self, function: ca.Function) -> ca.Function | None:
        """The copy if it is taken into use at this call: asked for at the first call,
        looked for at the later ones (when :attr:`due`).

        For a user that asks at its first call and swaps the copy in when it comes.

        Parameters
        ----------
        function : casadi.Function
            The uncompiled Function (which names the cache entry).

        Returns
        -------
        casadi.Function or None
            The copy, at the call that takes it into use; ``None`` at the others.
        """
        if self.unasked:
            return self.request(function)
        return self.poll() if self.due else None

    def awaited(self, function: ca.Function, timeout: float | None = None) -> ca.Function | None:
        """The copy, asked for now if it was not, its compile waited for at most ``timeout``
        seconds; ``None`` when it is not taken into use by this call.

        Parameters
        ----------
        function : casadi.Function
            The uncompiled Function (which names the cache entry).
        timeout : float, optional
            Seconds to wait at most.

        Returns
        -------
        casadi.Function or None
            The copy, if this call takes it into use.
        """
        copy = self.request(function)
        return copy if copy is not None or self.job is None else self.wait(timeout)

    def reload(self) -> ca.Function | None:
        """A new instance of the copy in use (a rebuild), ``None`` while uncompiled."""
        return None if self.path is None else ca.Function.load(str(self.path))

    def _taken(self, job: _jit.Compile, compiled: ca.Function | None) -> ca.Function | None:
        if compiled is not None:
            self.path, self.job = job.path, None
        elif job.done:  # failed: uncompiled for good
            self.job = None
        return compiled
