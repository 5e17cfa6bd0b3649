"""k-means with all its initializations in one array pass.

The clustering of every control update fits KMeans with ten initializations on about a
hundred points. scikit-learn's ``sklearn.cluster.KMeans`` runs the ten one after
the other, each a k-means++ seeding and a Lloyd loop with its own Python and thread-pool
set-up, which on so few points costs far more than the arithmetic. :class:`BatchedKMeans`
runs the same algorithm -- greedy k-means++ seeding from the same random draws in the same
order, Lloyd iterations with scikit-learn's stopping rules and empty-cluster relocation,
the best initialization by inertia -- with the initializations stacked along one array
axis, so that each step is one numpy operation for all of them.

It is not a copy of scikit-learn's arithmetic: squared distances are summed differences,
not the expansion ``|x|^2 - 2 x.c + |c|^2``, so a point almost equidistant from two
centers may go the other way. benchmarks/README.md compares the two on the buffers of a
stored study.
"""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator, ClusterMixin
from sklearn.utils import check_random_state

from ._validation import check_positive_int

__all__ = ["BatchedKMeans"]


class BatchedKMeans(ClusterMixin, BaseEstimator):
    """KMeans (Lloyd, k-means++ seeding) with the ``n_init`` runs computed together.

    With the same ``n_clusters``, ``n_init``, ``max_iter``, ``tol`` and an integer or
    ``numpy.random.RandomState`` ``random_state``, every initialization starts from
    the centers scikit-learn's ``sklearn.cluster.KMeans`` would seed, from the same
    draws of the generator; the Lloyd loop stops as scikit-learn's does (labels unchanged,
    or the centers' total squared shift at most ``tol`` times the mean feature variance),
    and the kept run is the first of lowest inertia, a later one replacing it only when
    its inertia is lower and its clustering is not the same. ``fit_predict`` is
    scikit-learn's (``ClusterMixin``): :meth:`fit`, then ``labels_``.

    Parameters
    ----------
    n_clusters : int, default 8
        Number of clusters (at most the number of samples).
    n_init : int, default 10
        Number of initializations; the one of lowest inertia is kept.
    max_iter : int, default 300
        Lloyd iterations at most, per initialization.
    tol : float, default 1e-4
        Convergence tolerance, relative to the mean variance of the features.
    random_state : int, RandomState instance or None, default None
        Source of the seeding draws.

    Attributes
    ----------
    cluster_centers_ : ndarray, shape (n_clusters, n_features)
        The kept run's centers.
    labels_ : ndarray of int, shape (n_samples,)
        Each sample's cluster.
    inertia_ : float
        Sum of the squared distances of the samples to their centers.
    n_iter_ : int
        Lloyd iterations of the kept run.
    n_features_in_ : int
        Number of features seen by :meth:`fit`.

    Examples
    --------
    >>> import numpy as np
    >>> X = np.array([[0.0, 0.0], [0.1, 0.0], [5.0, 5.0], [5.1, 5.0]])
    >>> BatchedKMeans(n_clusters=2, random_state=0).fit(X).labels_.tolist()
    [1, 1, 0, 0]
    """

    def __init__(
        self,
        n_clusters: int = 8,
        *,
        n_init: int = 10,
        max_iter: int = 300,
        tol: float = 1e-4,
        random_state: Any = None,
    ) -> None:
        self.n_clusters = n_clusters
        self.n_init = n_init
        self.max_iter = max_iter
        self.tol = tol
        self.random_state = random_state

    def fit(self, X: Any, y: Any = None) -> BatchedKMeans:
        """Cluster ``X``.

        Parameters
        ----------
        X : array_like, shape (n_samples, n_features)
            Finite samples.
        y : None
            Ignored.

        Returns
        -------
        BatchedKMeans
            ``self``, fitted.

        Raises
        ------
        TypeError
            If ``X`` is not numeric or a setting has the wrong type.
        ValueError
            If ``X`` is not 2-D and finite, has fewer samples than ``n_clusters``, or a
            setting is out of range.
        """
        k = check_positive_int("n_clusters", self.n_clusters)
        n_init = check_positive_int("n_init", self.n_init)
        max_iter = check_positive_int("max_iter", self.max_iter)
        tol = self.tol
        if isinstance(tol, bool) or not isinstance(tol, numbers.Real):
            raise TypeError(f"tol must be a real number, got {tol!r}")
        if not np.isfinite(tol) or tol < 0:
            raise ValueError(f"tol must be finite and >= 0, got {tol!r}")
        rng = check_random_state(self.random_state)
        try:
            X = np.array(X, dtype=float)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"X must be numeric, got {type(X).__name__}") from exc
        if X.ndim != 2 or X.shape[1] < 1:
            raise ValueError(f"X must be 2-D (n_samples, n_features), got shape {X.shape}")
        if not np.all(np.isfinite(X)):
            raise ValueError("X must be finite: it holds NaN or infinity")
        n = X.shape[0]
        if n < k:
            raise ValueError(f"n_samples={n} should be >= n_clusters={k}")

        mean = X.mean(axis=0)
        X = X - mean  # as scikit-learn: fewer digits lost in the distances
        seeds = _plusplus(X, k, n_init, rng)
        labels, inertia, centers, n_iter = _lloyd(
            X, seeds, max_iter, float(tol) * float(np.mean(X.var(axis=0)))
        )
        best = 0
        for r in range(1, n_init):
            if inertia[r] < inertia[best] and not _same_clustering(labels[r], labels[best], k):
                best = r
        self.cluster_centers_ = centers[best] + mean
        self.labels_ = labels[best].astype(np.int32)
        self.inertia_ = float(inertia[best])
        self.n_iter_ = int(n_iter[best])
        self.n_features_in_ = X.shape[1]
        return self


def _plusplus(X: np.ndarray, k: int, n_init: int, rng: np.random.RandomState) -> np.ndarray:
    """Greedy k-means++ seeds of ``n_init`` runs, shape (n_init, k, d).

    scikit-learn draws, per run, one uniform for the first center (``choice`` with equal
    weights) and ``2 + log(k)`` per further center; the draws do not depend on the data,
    so they are taken up front in that order and every run's seeding proceeds at once.
    """
    n = X.shape[0]
    trials = 2 + int(np.log(k))
    draws = rng.random_sample(n_init * (1 + (k - 1) * trials)).reshape(n_init, -1)
    cdf = np.cumsum(np.full(n, 1.0 / n))
    cdf /= cdf[-1]
    first = cdf.searchsorted(draws[:, 0], side="right")
    runs = np.arange(n_init)
    centers = np.empty((n_init, k, X.shape[1]))
    centers[:, 0] = X[first]
    sq = np.einsum("ij,ij->i", X, X)
    closest = _squared(X[first], X, sq)  # (r, n)
    potential = closest.sum(axis=1)
    for c in range(1, k):
        u = draws[:, 1 + (c - 1) * trials : 1 + c * trials] * potential[:, None]
        cumulative = np.cumsum(closest, axis=1)
        ids = np.minimum(
            np.array([cumulative[r].searchsorted(u[r]) for r in runs]), n - 1
        )  # (r, trials)
        cand = _squared(X[ids].reshape(-1, X.shape[1]), X, sq).reshape(n_init, trials, n)
        cand = np.minimum(closest[:, None, :], cand)  # (r, trials, n)
        pots = cand.sum(axis=2)
        pick = pots.argmin(axis=1)
        potential = pots[runs, pick]
        closest = cand[runs, pick]
        centers[:, c] = X[ids[runs, pick]]
    return centers


def _lloyd(
    X: np.ndarray, centers: np.ndarray, max_iter: int, tol: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Lloyd iterations of every run together, each stopping by scikit-learn's rules.

    Returns each run's labels (r, n), inertia (r,), centers (r, k, d) and iterations (r,).
    """
    n_runs, k, _ = centers.shape
    n = X.shape[0]
    centers = centers.copy()
    labels = np.full((n_runs, n), -1, dtype=np.intp)
    n_iter = np.zeros(n_runs, dtype=np.intp)
    strict = np.zeros(n_runs, dtype=bool)
    active = np.arange(n_runs)
    for i in range(max_iter):
        old = centers[active]
        new_labels = _nearest(X, old)
        new = _means(X, new_labels, old)
        shift = ((new - old) ** 2).sum(axis=(1, 2))
        same = (new_labels == labels[active]).all(axis=1)
        centers[active] = new
        labels[active] = new_labels
        n_iter[active] = i + 1
        strict[active[same]] = True
        active = active[~(same | (shift <= tol))]
        if active.size == 0:
            break
    loose = np.flatnonzero(~strict)  # labels made to match the final centers
    if loose.size:
        labels[loose] = _nearest(X, centers[loose])
    d2 = _distances(X, centers)
    inertia = np.take_along_axis(d2, labels[:, :, None], axis=2)[:, :, 0].sum(axis=1)
    return labels, inertia, centers, n_iter


def _squared(A: np.ndarray, X: np.ndarray, x_sq: np.ndarray) -> np.ndarray:
    """Squared distances of the rows of ``A`` to the samples, (len(A), n), by the
    expansion scikit-learn's seeding uses (so that its draws pick the same samples)."""
    d = -2.0 * (A @ X.T)
    d += np.einsum("ij,ij->i", A, A)[:, None]
    d += x_sq[None, :]
    return np.maximum(d, 0.0, out=d)


def _nearest(X: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Each run's nearest center of every sample, (r, n): the argmin of
    ``|c|^2 - 2 x.c``, as scikit-learn's Lloyd step computes it."""
    scores = np.einsum("rkd,rkd->rk", centers, centers)[:, None, :] - 2.0 * np.matmul(
        X, centers.transpose(0, 2, 1)
    )
    return scores.argmin(axis=2)


def _distances(X: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Squared distances of every sample to every center of every run, (r, n, k)."""
    return ((X[None, :, None, :] - centers[:, None, :, :]) ** 2).sum(axis=3)


def _means(X: np.ndarray, labels: np.ndarray, old: np.ndarray) -> np.ndarray:
    """Each run's cluster means; an empty cluster takes the sample farthest from its
    center (scikit-learn's relocation), which leaves the cluster it came from."""
    k = old.shape[1]
    member = labels[:, None, :] == np.arange(k)[None, :, None]  # (r, k, n)
    counts = member.sum(axis=2)
    sums = member.astype(float) @ X  # (r, k, d)
    for r in np.flatnonzero((counts == 0).any(axis=1)):
        empty = np.flatnonzero(counts[r] == 0)
        far = ((X - old[r][labels[r]]) ** 2).sum(axis=1)
        if far.max() == 0:
            continue
        for j, idx in zip(empty, np.argsort(-far, kind="stable")[: empty.size], strict=True):
            sums[r, labels[r, idx]] -= X[idx]
            counts[r, labels[r, idx]] -= 1
            sums[r, j] = X[idx]
            counts[r, j] = 1
    filled = counts > 0
    means = sums / np.where(filled, counts, 1)[:, :, None]
    return np.where(filled[:, :, None], means, old)


def _same_clustering(a: np.ndarray, b: np.ndarray, k: int) -> bool:
    """Whether labeling ``a`` maps onto ``b`` by renaming its clusters (scikit-learn's
    test): each cluster of ``a`` lies within one cluster of ``b``."""
    pairs = np.count_nonzero(np.bincount(a * k + b, minlength=k * k))
    return bool(pairs == np.count_nonzero(np.bincount(a, minlength=k)))
