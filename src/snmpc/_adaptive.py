"""An adaptive sample size: ``N_n`` grown while the clustering is unstable, shrunk when not.

The paper fixes ``N_n``. Too few samples and the clusters of one update are not those of
the next (the representatives and the variance margins jump with the draws); too many
and the update costs more than it buys. :class:`AdaptiveSampleSize` watches the one thing
the buffer shows for free: the batches two consecutive updates share (``q - 1`` of the
``q``) are clustered twice, and the adjusted Rand index of the two labellings of those
same samples says how stable the clustering is. Below ``unstable`` the next batch is
``grow`` times larger; at or above ``stable`` it is ``grow`` times smaller; always inside
the bounds and, with a budget, inside the modelled cost of the batch.
"""

from __future__ import annotations

import math

import numpy as np
from sklearn.metrics import adjusted_rand_score

from ._buffer import BatchStats, BufferData
from ._clustering import ScenarioSet
from ._validation import check_clock, check_positive_int, check_positive_real

__all__ = ["AdaptiveSampleSize"]


class AdaptiveSampleSize:
    """``n_samples="auto"``: the batch size of each update, from the clustering's stability.

    Parameters
    ----------
    low, high : int, default 10, 50
        Bounds of ``N_n``.
    start : int, optional
        ``N_n`` of the first update; ``low`` when omitted.
    grow : float, default 1.5
        Factor by which ``N_n`` grows (or shrinks) at an update.
    unstable, stable : float, default 0.8, 0.95
        Adjusted Rand index below which ``N_n`` grows, and at or above which it
        shrinks (in between it stays).
    budget_ms : float, optional
        The batch may cost at most this much: ``N_n`` is capped at the budget divided
        by the cost of a sample at the last update.
    iteration_ms : float, optional
        The modelled cost of a solver iteration, so that the budget is deterministic
        (a sample costs its mean iterations times this); needed with ``budget_ms``
        unless ``clock="wall"``.
    clock : {"simulated", "wall"}, default "simulated"
        ``"wall"``: a sample costs its measured solve time (runs then depend on the
        machine).

    Raises
    ------
    TypeError
        If a count is not an integer.
    ValueError
        If a bound is below one or ``low > high``, ``start`` is outside them, ``grow``
        is not above 1, the thresholds are not ``0 < unstable <= stable <= 1``, or
        ``budget_ms`` on the simulated clock lacks ``iteration_ms``.

    Notes
    -----
    The stability needs a selector that labels the buffer (the clustered and
    unsupervised controllers) and a buffer of two batches or more; otherwise ``N_n``
    stays at ``start`` (except for the budget).
    """

    def __init__(
        self,
        low: int = 10,
        high: int = 50,
        *,
        start: int | None = None,
        grow: float = 1.5,
        unstable: float = 0.8,
        stable: float = 0.95,
        budget_ms: float | None = None,
        iteration_ms: float | None = None,
        clock: str = "simulated",
    ) -> None:
        self.low = check_positive_int("low", low)
        self.high = check_positive_int("high", high)
        if self.low > self.high:
            raise ValueError(f"low={low} exceeds high={high}")
        self.start = self.low if start is None else check_positive_int("start", start)
        if not self.low <= self.start <= self.high:
            raise ValueError(f"start={start} is outside [low={low}, high={high}]")
        self.grow = check_positive_real("grow", grow)
        if self.grow <= 1:
            raise ValueError(f"grow must be > 1, got {grow}")
        self.unstable = check_positive_real("unstable", unstable)
        self.stable = check_positive_real("stable", stable)
        if not self.unstable <= self.stable <= 1:
            raise ValueError(
                f"need 0 < unstable <= stable <= 1, got unstable={unstable}, stable={stable}"
            )
        self.budget_ms, self.iteration_ms, self.clock = check_clock(
            "budget_ms", budget_ms, iteration_ms, clock
        )
        self.reset()

    def reset(self) -> None:
        """Start again from ``start``, with no clustering seen."""
        self.n = self.start
        self.stability = math.nan
        self._previous: tuple[np.ndarray, np.ndarray] | None = None

    def update(self, data: BufferData | None, scenarios: ScenarioSet, stats: BatchStats) -> int:
        """Return ``N_n`` of the next update, from this update's buffer and selection.

        Parameters
        ----------
        data : BufferData or None
            The buffer the selection saw (``None`` when it was empty).
        scenarios : ScenarioSet
            The selection; its ``labels`` give the stability.
        stats : BatchStats
            The batch's figures (:meth:`~snmpc.nmpc.BatchSolver.solve`): its
            ``iterations_mean`` or ``solve_time_sum`` give a sample's cost.

        Returns
        -------
        int
            The next ``N_n``, also in the attribute ``n``; the attribute ``stability``
            holds the index (NaN when no sample was clustered twice).
        """
        labels = scenarios.labels
        current = None if data is None or labels is None else (data.t, np.asarray(labels))
        self.stability = self._stability(self._previous, current)
        self._previous = current
        n = self.n
        if self.stability < self.unstable:
            n = math.ceil(n * self.grow)
        elif self.stability >= self.stable:
            n = math.floor(n / self.grow)
        n = min(max(n, self.low), self.high)
        cost = self._sample_ms(stats)
        if self.budget_ms is not None and cost > 0:
            n = max(self.low, min(n, int(self.budget_ms // cost)))
        self.n = n
        return n

    def _sample_ms(self, stats: BatchStats) -> float:
        if self.clock == "simulated":
            return float(self.iteration_ms or 0.0) * max(1.0, stats.iterations_mean)
        solved = max(1.0, self.n - stats.n_missed)
        return 1e3 * stats.solve_time_sum / solved

    @staticmethod
    def _stability(
        previous: tuple[np.ndarray, np.ndarray] | None,
        current: tuple[np.ndarray, np.ndarray] | None,
    ) -> float:
        """Adjusted Rand index of two labellings of the samples two buffers share."""
        if previous is None or current is None:
            return math.nan
        (t0, l0), (t1, l1) = previous, current
        shared = np.intersect1d(t0, t1)
        a, b = l0[np.isin(t0, shared)], l1[np.isin(t1, shared)]
        if a.size < 2 or a.size != b.size:  # nothing shared (a batch of one time only)
            return math.nan
        return float(adjusted_rand_score(a, b))

    def __repr__(self) -> str:
        return (
            f"AdaptiveSampleSize(low={self.low}, high={self.high}, start={self.start}, "
            f"grow={self.grow}, unstable={self.unstable}, stable={self.stable}, "
            f"budget_ms={self.budget_ms}, iteration_ms={self.iteration_ms}, clock={self.clock!r})"
        )
