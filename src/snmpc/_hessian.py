"""Which Hessian the condensed SQP solves with, chosen by counting its work.

The limited-memory BFGS Hessian suits most of these problems; on some scenario problems
the exact Hessian (eigenvalues clipped to keep the QPs convex) converges in far fewer
iterations, each dearer. Which one pays shows only by solving, so ``hessian="auto"``
solves its first few problems with both and keeps the cheaper. Work is counted as
iterations times the instructions an iteration evaluates, never timed: the choice, and
so every result, depends on the problems alone, not on the machine's load.

Building the exact-Hessian SQP of a problem of many scenarios can take longer than the
rest of a controller's construction, so a choice may count it late: its trials are kept
until the last one, and only then is the exact SQP built (its instruction count is then
known) and solved on each of them in turn. Its own memory sees the same problems in the
same order as when each trial solves it at once, so the choice, and every result, is the
same.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

#: The exact-Hessian variant of the condensed SQP (eigenvalues clipped to keep its QPs
#: convex), tried beside the limited-memory one by ``hessian="auto"``.
EXACT_HESSIAN: dict[str, Any] = {
    "hessian_approximation": "exact",
    "convexify_strategy": "eigen-clip",
    "convexify_margin": 1e-6,
    # where it pays it converges in a few iterations; a refusal then costs little
    "max_iter": 20,
}
#: Attempts on which ``hessian="auto"`` solves both variants before it chooses.
HESSIAN_CALIBRATION = 3
#: How much cheaper the exact Hessian's work must be counted to be chosen: its
#: iterations also pay an eigendecomposition and, where the counts were compared with
#: times, more than their instructions (benchmarks/README.md).
HESSIAN_MARGIN = 2.0

__all__ = ["EXACT_HESSIAN", "HESSIAN_CALIBRATION", "HESSIAN_MARGIN", "HessianChoice"]


class HessianChoice:
    """The Hessian one condensed SQP solves with, and the trials that choose it.

    A choice that does not count (``work=None``) keeps ``own`` for good. One that counts
    starts undecided (:attr:`hessian` is ``None``): each of the first
    :data:`HESSIAN_CALIBRATION` problems is solved with the limited-memory Hessian and
    counted by :meth:`trial`, which also solves it with the exact Hessian where that can
    still win. The exact Hessian is chosen if it was accepted on every trial and its work
    was at most 1 / :data:`HESSIAN_MARGIN` of the limited-memory SQP's (a refusal counting
    ``max_iter`` iterations); :meth:`reset` chooses again.

    Parameters
    ----------
    own : {"limited-memory", "exact"}, default "limited-memory"
        The Hessian of the SQP's own options: the one used where nothing is counted.
    work : tuple of (int, int), optional
        Instructions an iteration evaluates with the limited-memory and with the exact
        Hessian (:meth:`counted`); ``None``: no choosing.
    max_iter : int, default 0
        The limited-memory SQP's iteration limit, what a refused trial counts.
    """

    def __init__(
        self,
        own: str = "limited-memory",
        work: tuple[int, int] | None = None,
        max_iter: int = 0,
    ) -> None:
        self.own = own
        self.work = work
        self.max_iter = max_iter
        #: Counts the exact Hessian's instructions per iteration (building its SQP),
        #: for a choice that counts late (:meth:`counted` with a builder).
        self._exact_count: Callable[[], int] | None = None
        self.reset()

    @classmethod
    def counted(
        cls,
        limited_memory: ca.Function,
        exact: ca.Function | Callable[[], ca.Function],
        max_iter: int,
    ) -> HessianChoice:
        """A choice between two ``sqpmethod`` Functions of the same NLP, by their work.

        Parameters
        ----------
        limited_memory : casadi.Function
            The limited-memory SQP.
        exact : casadi.Function or callable
            The exact-Hessian SQP; or what builds it (called once, when the last trial
            is counted): then every trial is counted at the last one.
        max_iter : int
            The limited-memory SQP's iteration limit.

        Returns
        -------
        HessianChoice
            Undecided; an iteration counts the instructions of the functions the SQP
            evaluates in it (the exact one: its Hessian's too).
        """
        lbfgs = sum(
            limited_memory.get_function(k).n_instructions()
            for k in ("nlp_fg", "nlp_grad", "nlp_jac_fg")
        )
        if isinstance(exact, ca.Function):
            hess = exact.get_function("nlp_hess_l").n_instructions()
            return cls("limited-memory", (lbfgs, lbfgs + hess), max_iter)
        late = cls("limited-memory", (lbfgs, -1), max_iter)
        build = exact
        late._exact_count = lambda: build().get_function("nlp_hess_l").n_instructions()
        return late

    @property
    def late(self) -> bool:
        """Whether the exact Hessian's work is not counted yet: its SQP is not built, and
        the trials wait for the last one."""
        return self._exact_count is not None and self.work is not None and self.work[1] < 0

    def reset(self) -> None:
        """Forget the trials: a counting choice is undecided again."""
        #: ``"limited-memory"``, ``"exact"``, or ``None`` while undecided.
        self.hessian: str | None = self.own if self.work is None else None
        self._trials: list[tuple[float, float]] = []
        self._waiting: list[tuple[int | None, Callable[[], int | None]]] = []

    def trial(self, iterations: int | None, exact: Callable[[], int | None]) -> bool | None:
        """Count one undecided attempt; after the last, choose.

        The exact Hessian is solved only when it can win: when the limited-memory SQP's
        work on this problem buys at least one of its iterations. A trial it cannot win
        (or where it is refused) decides for the limited-memory SQP at once. A choice
        that counts late (:attr:`late`) keeps the trials, ``exact`` with them, until the
        last: then it builds the exact SQP and counts them in their order, as they would
        have been counted one by one (``exact`` must still solve its problem then).

        Parameters
        ----------
        iterations : int or None
            The limited-memory SQP's iterations on this problem, ``None`` if refused.
        exact : callable
            Solves this problem with the exact Hessian: its iterations, ``None`` if
            refused.

        Returns
        -------
        bool or None
            When this trial completed the count: whether the exact Hessian was chosen;
            otherwise ``None`` (still undecided, or decided for the limited-memory SQP
            without counting).
        """
        if self.work is None:
            raise RuntimeError("a choice that does not count takes no trials")
        self._waiting.append((iterations, exact))
        if self.late and len(self._waiting) < HESSIAN_CALIBRATION:
            return None
        if self.late:
            assert self._exact_count is not None
            lbfgs = self.work[0]
            self.work = (lbfgs, lbfgs + self._exact_count())
        verdict = None
        waiting, self._waiting = self._waiting, []
        for one in waiting:
            verdict = self._count(*one)
            if self.hessian is not None:
                break
        return verdict

    def _count(self, iterations: int | None, exact: Callable[[], int | None]) -> bool | None:
        """One trial counted: :meth:`trial` once the exact Hessian's work is known."""
        assert self.work is not None
        lbfgs_work = self.work[0] * float(self.max_iter if iterations is None else iterations)
        exact_work = np.inf
        if lbfgs_work >= HESSIAN_MARGIN * self.work[1]:
            n = exact()
            if n is not None:
                exact_work = self.work[1] * float(n)
        self._trials.append((lbfgs_work, exact_work))
        if not np.isfinite(exact_work):  # the exact Hessian must pay on every trial
            self.hessian = "limited-memory"
            return None
        if len(self._trials) < HESSIAN_CALIBRATION:
            return None
        lbfgs_total, exact_total = np.sum(self._trials, axis=0)
        cheaper = bool(HESSIAN_MARGIN * exact_total <= lbfgs_total)
        self.hessian = "exact" if cheaper else "limited-memory"
        return cheaper
