"""The clustering buffer: the paper's FIFO-Buffer box (Section 3.2).

At every control update the controller solves ``N_n`` deterministic problems, one per
fresh uncertainty sample, at the measured state; their solutions form one
:class:`Batch` (the paper's ``D_n(k)``). A :class:`FIFOBuffer` keeps the last ``q``
batches and stacks them, oldest first, into a :class:`BufferData` (the paper's
``D_b(k)``) for the clustering step. Before ``q`` updates have happened the buffer
holds only the batches available so far.

Arrays held by a :class:`Batch` or a :class:`BufferData` are private, read-only
copies: the containers are frozen and so are their contents.
"""

from __future__ import annotations

import numbers
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._validation import check_positive_int, check_real

__all__ = ["Batch", "BatchStats", "BufferData", "FIFOBuffer"]


def _as_array(owner: str, name: str, value: Any, ndim: int, layout: str) -> np.ndarray:
    """Return ``value`` as a read-only float copy with ``ndim`` dimensions, all finite."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{owner}.{name} must be numeric, got {value!r}") from exc
    if arr.ndim != ndim:
        raise ValueError(f"{owner}.{name} must be {ndim}-D {layout}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{owner}.{name} must be finite, got {arr.tolist()}")
    arr.flags.writeable = False
    return arr


def _check_rows(owner: str, arrays: dict[str, np.ndarray]) -> int:
    """Return the common first dimension of ``arrays`` or raise naming each shape."""
    rows = {name: arr.shape[0] for name, arr in arrays.items()}
    if len(set(rows.values())) > 1:
        shapes = ", ".join(f"{name} {arr.shape}" for name, arr in arrays.items())
        raise ValueError(f"{owner} fields disagree on the number of samples n: {shapes}")
    return next(iter(rows.values()))


def _check_sizes(owner: str, name: str, arr: np.ndarray, axes: dict[int, str]) -> None:
    """Raise unless the listed axes of ``arr`` are non-empty."""
    for axis, label in axes.items():
        if arr.shape[axis] < 1:
            raise ValueError(f"{owner}.{name} must have {label} >= 1, got shape {arr.shape}")


@dataclass(frozen=True, kw_only=True)
class BatchStats:
    """What the solve of one batch reports besides its :class:`Batch`.

    Parameters
    ----------
    n_failed : float, default 0
        Samples whose solve failed.
    n_missed : float, default 0
        Samples not solved by the deadline (0 without one).
    solve_time_sum : float, default 0
        Seconds of all the solves.
    iterations_mean : float, default 0
        Solver iterations per solved sample.
    n_fallback : float, default 0
        With ``solver="fast"``: solves where the condensed SQP was refused and IPOPT
        solved.
    n_sqp_skipped : float, default 0
        With ``solver="fast"``: solves where the gate left the SQP out and IPOPT solved.
    wait_time : float, default 0
        Seconds the caller waited for the batch.
    refusals : dict of str to int, optional
        Per reason of a refused SQP result, its number of solves.
    """

    n_failed: float = 0.0
    n_missed: float = 0.0
    solve_time_sum: float = 0.0
    iterations_mean: float = 0.0
    n_fallback: float = 0.0
    n_sqp_skipped: float = 0.0
    wait_time: float = 0.0
    refusals: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class Batch:
    """The solutions of the ``N_n`` deterministic problems of one control update.

    This is the paper's ``D_n = {(w^[j], u*^[j], J*^[j], g*^[j])}``. Samples whose
    solve failed are kept out of the arrays and only counted in ``n_failed``, so ``n``
    may be 0 (every solve failed).

    Parameters
    ----------
    t : float
        Time of the control update.
    x : array_like, shape (nx,)
        State the problems were solved at.
    w : array_like, shape (n, nw)
        The samples whose solve succeeded.
    u : array_like, shape (n, N, nu)
        Optimal input sequences ``u*``.
    cost : array_like, shape (n,)
        Optimal costs ``J*``.
    g : array_like, shape (n, nc)
        ``g*``: one value per constraint component (``nc`` may be 0).
    n_failed : int, default 0
        Samples drawn but whose solve failed.

    Raises
    ------
    ValueError
        If a shape is wrong, the fields disagree on ``n``, a value is not finite or
        ``n_failed`` is negative.
    TypeError
        If a field is not numeric or ``n_failed`` is not an integer.
    """

    t: float
    x: np.ndarray
    w: np.ndarray
    u: np.ndarray
    cost: np.ndarray
    g: np.ndarray
    n_failed: int = 0

    def __post_init__(self) -> None:
        owner = "Batch"
        object.__setattr__(self, "t", check_real("Batch.t", self.t))
        x = _as_array(owner, "x", self.x, 1, "(nx,)")
        _check_sizes(owner, "x", x, {0: "nx"})
        w = _as_array(owner, "w", self.w, 2, "(n, nw)")
        _check_sizes(owner, "w", w, {1: "nw"})
        u = _as_array(owner, "u", self.u, 3, "(n, N, nu)")
        _check_sizes(owner, "u", u, {1: "N", 2: "nu"})
        cost = _as_array(owner, "cost", self.cost, 1, "(n,)")
        g = _as_array(owner, "g", self.g, 2, "(n, nc)")
        _check_rows(owner, {"w": w, "u": u, "cost": cost, "g": g})
        nf = self.n_failed
        if isinstance(nf, bool) or not isinstance(nf, numbers.Integral):
            raise TypeError(f"Batch.n_failed must be an integer, got {nf!r}")
        if nf < 0:
            raise ValueError(f"Batch.n_failed must be >= 0, got {nf}")
        for name, value in (("x", x), ("w", w), ("u", u), ("cost", cost), ("g", g)):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "n_failed", int(nf))

    @property
    def n(self) -> int:
        """Number of samples whose solve succeeded.

        Returns
        -------
        int
            ``w.shape[0]``.
        """
        return int(self.w.shape[0])

    def _dims(self) -> dict[str, int]:
        return {
            "nx": self.x.shape[0],
            "nw": self.w.shape[1],
            "N": self.u.shape[1],
            "nu": self.u.shape[2],
            "nc": self.g.shape[1],
        }


@dataclass(frozen=True, kw_only=True)
class BufferData:
    """The stacked contents of the buffer (the paper's ``D_b``).

    Parameters
    ----------
    w : array_like, shape (n_b, nw)
        Uncertainty samples.
    u : array_like, shape (n_b, N, nu)
        Their optimal input sequences ``u*``.
    cost : array_like, shape (n_b,)
        Their optimal costs ``J*``.
    g : array_like, shape (n_b, nc)
        Their constraint indicators ``g*`` (``nc`` may be 0).
    batch : array_like of int, shape (n_b,)
        Index of the batch each sample came from, 0 being the oldest in the buffer.
    t : array_like, shape (n_b,)
        Time of that batch.

    Raises
    ------
    ValueError
        If a shape is wrong, the fields disagree on ``n_b``, a value is not finite
        or a batch index is negative or not integral.
    """

    w: np.ndarray
    u: np.ndarray
    cost: np.ndarray
    g: np.ndarray
    batch: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        owner = "BufferData"
        w = _as_array(owner, "w", self.w, 2, "(n_b, nw)")
        _check_sizes(owner, "w", w, {1: "nw"})
        u = _as_array(owner, "u", self.u, 3, "(n_b, N, nu)")
        _check_sizes(owner, "u", u, {1: "N", 2: "nu"})
        cost = _as_array(owner, "cost", self.cost, 1, "(n_b,)")
        g = _as_array(owner, "g", self.g, 2, "(n_b, nc)")
        batch_f = _as_array(owner, "batch", self.batch, 1, "(n_b,)")
        t = _as_array(owner, "t", self.t, 1, "(n_b,)")
        _check_rows(owner, {"w": w, "u": u, "cost": cost, "g": g, "batch": batch_f, "t": t})
        if np.any(batch_f < 0) or np.any(batch_f != np.round(batch_f)):
            raise ValueError(f"BufferData.batch must hold integers >= 0, got {batch_f.tolist()}")
        batch = batch_f.astype(np.intp)
        batch.flags.writeable = False
        for name, value in (("w", w), ("u", u), ("cost", cost), ("g", g), ("batch", batch)):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "t", t)

    def __len__(self) -> int:
        """Return the number of samples.

        Returns
        -------
        int
            ``n_b``.
        """
        return int(self.w.shape[0])

    def labels(self) -> np.ndarray:
        """Return the clustering features of the supervised clustering.

        These are the paper's triplets ``(u*, J*, g*)``: each row is ``u*`` flattened
        time-major (``u*(0), u*(1), ...``, each with its ``nu`` components), then
        ``J*``, then the ``nc`` components of ``g*``.

        Returns
        -------
        ndarray, shape (n_b, N * nu + 1 + nc)
            A new float array.
        """
        n_b = len(self)
        return np.hstack([self.u.reshape(n_b, -1), self.cost[:, None], self.g])


class FIFOBuffer:
    """First-in first-out store of the last ``q`` batches (the paper's FIFO-Buffer).

    Parameters
    ----------
    capacity : int
        Number ``q >= 1`` of batches kept; pushing one more evicts the oldest.

    Raises
    ------
    TypeError
        If ``capacity`` is not an integer.
    ValueError
        If ``capacity`` is below 1.

    Examples
    --------
    >>> import numpy as np
    >>> from snmpc._buffer import Batch, FIFOBuffer
    >>> buf = FIFOBuffer(2)
    >>> for k in range(3):
    ...     buf.push(Batch(t=float(k), x=np.zeros(1), w=np.full((2, 1), k),
    ...                    u=np.zeros((2, 3, 1)), cost=np.zeros(2), g=np.zeros((2, 0))))
    >>> buf.n_batches, len(buf), buf.data().t.tolist()
    (2, 4, [1.0, 1.0, 2.0, 2.0])
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = check_positive_int("capacity", capacity)
        self._batches: deque[Batch] = deque(maxlen=self.capacity)

    def push(self, batch: Batch) -> None:
        """Append a batch, evicting the oldest when more than ``capacity`` are held.

        Parameters
        ----------
        batch : Batch
            The solutions of one control update.

        Raises
        ------
        TypeError
            If ``batch`` is not a :class:`Batch`.
        ValueError
            If its dimensions (``nx``, ``nw``, ``N``, ``nu``, ``nc``) differ from those
            of the batches already held.
        """
        if not isinstance(batch, Batch):
            raise TypeError(f"FIFOBuffer.push expects a Batch, got {type(batch).__name__}")
        if self._batches:
            held = self._batches[-1]._dims()
            new = batch._dims()
            diff = [f"{k} {new[k]} (held: {held[k]})" for k in held if held[k] != new[k]]
            if diff:
                raise ValueError(
                    "batch does not match the batches in the buffer: "
                    + ", ".join(diff)
                    + "; clear() the buffer first to change problem dimensions"
                )
        self._batches.append(batch)

    def clear(self) -> None:
        """Remove every batch."""
        self._batches.clear()

    def replace_newest(self, batch: Batch) -> None:
        """Put ``batch`` in place of the newest batch held (the same update solved again).

        Parameters
        ----------
        batch : Batch
            Its ``t`` must be the newest batch's.

        Raises
        ------
        ValueError
            If the buffer is empty or its newest batch is of another time.
        """
        if not self._batches or self._batches[-1].t != batch.t:
            held = self._batches[-1].t if self._batches else None
            raise ValueError(f"the newest batch held is of t={held}, not t={batch.t}")
        self._batches[-1] = batch

    def copy(self) -> FIFOBuffer:
        """A buffer of the same capacity holding the same batches (which never change).

        Returns
        -------
        FIFOBuffer
            Pushing into it leaves this one as it is.
        """
        other = FIFOBuffer(self.capacity)
        other._batches.extend(self._batches)
        return other

    @property
    def batches(self) -> tuple[Batch, ...]:
        """The batches held, oldest first.

        Returns
        -------
        tuple of Batch
            At most ``capacity`` batches.
        """
        return tuple(self._batches)

    @property
    def n_batches(self) -> int:
        """Number of batches held.

        Returns
        -------
        int
            Between 0 and ``capacity``.
        """
        return len(self._batches)

    def __len__(self) -> int:
        """Return the number of samples held.

        Returns
        -------
        int
            The sum of ``batch.n`` over the batches held.
        """
        return sum(b.n for b in self._batches)

    def data(self) -> BufferData:
        """Stack the batches, oldest first.

        Returns
        -------
        BufferData
            ``batch`` numbers the batches from 0 (the oldest held) upward; a batch
            with no successful sample keeps its number but contributes no row.

        Raises
        ------
        ValueError
            If the buffer holds no sample (no batch, or every solve failed).
        """
        if not self._batches:
            raise ValueError("the buffer is empty: push a Batch first")
        if len(self) == 0:
            raise ValueError(
                f"the buffer holds {self.n_batches} batch(es) but no sample: every solve failed"
            )
        bs = self._batches
        return BufferData(
            w=np.concatenate([b.w for b in bs]),
            u=np.concatenate([b.u for b in bs]),
            cost=np.concatenate([b.cost for b in bs]),
            g=np.concatenate([b.g for b in bs]),
            batch=np.concatenate([np.full(b.n, i, dtype=np.intp) for i, b in enumerate(bs)]),
            t=np.concatenate([np.full(b.n, b.t) for b in bs]),
        )

    def __repr__(self) -> str:
        return f"FIFOBuffer(capacity={self.capacity}, n_batches={self.n_batches}, n={len(self)})"
