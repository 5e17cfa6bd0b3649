"""Clustering the uncertainty set: the paper's Clustering box (Section 3.3).

The buffer ``D_b`` holds ``n_b`` uncertainty samples ``w_b^(s)`` with the solutions
``(u*, J*, g*)`` of their deterministic problems. A clustering map splits the samples
into ``n_cl`` groups, and each group gives one representative of the paper's ``D``:

* its center ``w^(i) = Mean(w_b^(s) | I_s = i)``, the mean of its members' ``w``
  (never a center computed in the clustering feature space);
* its weight ``p^(i)``, the fraction of samples in it;
* the within-cluster variances ``sigma_J^(i)`` of ``J*`` and ``sigma_g^(i)`` of each
  component of ``g*`` (population variances, ``ddof=0``).

:class:`SupervisedClustering` clusters on the labels ``(u*, J*, g*)``, as the paper
proposes; :class:`UnsupervisedClustering` clusters on ``w`` itself, the baseline the
paper argues against. :func:`all_scenarios` and :func:`random_scenarios` are the
selections of the baseline controllers that use every sample or a random subset.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np
from sklearn.base import clone

from ._buffer import BufferData
from ._kmeans import BatchedKMeans
from ._sampling import check_rng
from ._validation import check_positive_int

__all__ = [
    "ScenarioSet",
    "SupervisedClustering",
    "UnsupervisedClustering",
    "all_scenarios",
    "random_scenarios",
]

_WEIGHT_TOL = 1e-9


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, kw_only=True)
class ScenarioSet:
    """The paper's ``D``: ``n`` representatives ``(w^(i), p^(i), sigma_J^(i), sigma_g^(i))``.

    Parameters
    ----------
    w : array_like, shape (n, nw)
        Representative parameter vectors (cluster centers in ``w``-space).
    weights : array_like, shape (n,)
        Probabilities ``p^(i)``: all > 0, summing to 1 within 1e-9.
    var_cost : array_like, shape (n,)
        Within-cluster variance of ``J*`` (0 for a singleton).
    var_g : array_like, shape (n, nc)
        Within-cluster variance of each component of ``g*`` (``nc`` may be 0).
    labels : array_like of int, shape (n_b,), optional
        Representative index of each buffer sample, -1 for a sample left out.

    Raises
    ------
    ValueError
        If a shape is wrong, a value is not finite, a weight is not positive, the
        weights do not sum to 1, a variance is negative or a label is out of range.
    TypeError
        If a field is not numeric.
    """

    w: np.ndarray
    weights: np.ndarray
    var_cost: np.ndarray
    var_g: np.ndarray
    labels: np.ndarray | None = None

    def __post_init__(self) -> None:
        arrays: dict[str, np.ndarray] = {}
        for name, ndim, layout in (
            ("w", 2, "(n, nw)"),
            ("weights", 1, "(n,)"),
            ("var_cost", 1, "(n,)"),
            ("var_g", 2, "(n, nc)"),
        ):
            value = getattr(self, name)
            try:
                arr = np.array(value, dtype=float)
            except (TypeError, ValueError) as exc:
                raise TypeError(f"ScenarioSet.{name} must be numeric, got {value!r}") from exc
            if arr.ndim != ndim:
                raise ValueError(
                    f"ScenarioSet.{name} must be {ndim}-D {layout}, got shape {arr.shape}"
                )
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"ScenarioSet.{name} must be finite, got {arr.tolist()}")
            arrays[name] = arr
        w, weights = arrays["w"], arrays["weights"]
        n = w.shape[0]
        if n < 1 or w.shape[1] < 1:
            raise ValueError(f"ScenarioSet.w must have n >= 1 and nw >= 1, got shape {w.shape}")
        bad = [f"{k} {a.shape}" for k, a in arrays.items() if a.shape[0] != n]
        if bad:
            raise ValueError(f"ScenarioSet fields disagree with w {w.shape} on n: {', '.join(bad)}")
        if np.any(weights <= 0):
            raise ValueError(f"ScenarioSet.weights must all be > 0, got {weights.tolist()}")
        if abs(weights.sum() - 1.0) > _WEIGHT_TOL:
            raise ValueError(f"ScenarioSet.weights must sum to 1, got sum {weights.sum()!r}")
        for name in ("var_cost", "var_g"):
            if np.any(arrays[name] < 0):
                raise ValueError(f"ScenarioSet.{name} must be >= 0, got {arrays[name].tolist()}")
        for name, arr in arrays.items():
            object.__setattr__(self, name, _frozen(arr))
        if self.labels is not None:
            lab = np.array(self.labels)
            if lab.ndim != 1:
                raise ValueError(f"ScenarioSet.labels must be 1-D (n_b,), got shape {lab.shape}")
            if lab.size and not np.issubdtype(lab.dtype, np.integer):
                as_f = lab.astype(float)
                if not np.all(np.isfinite(as_f)) or np.any(as_f != np.round(as_f)):
                    raise ValueError(f"ScenarioSet.labels must be integers, got {lab.tolist()}")
            lab = lab.astype(np.intp)
            if np.any((lab < -1) | (lab >= n)):
                raise ValueError(
                    f"ScenarioSet.labels must lie in [-1, {n - 1}], got {lab.tolist()}"
                )
            object.__setattr__(self, "labels", _frozen(lab))

    @property
    def n(self) -> int:
        """Number of representatives.

        Returns
        -------
        int
            ``w.shape[0]``.
        """
        return int(self.w.shape[0])


def _summarize(data: BufferData, labels: np.ndarray) -> ScenarioSet:
    """Return the scenario set of the clusters ``0..k-1`` given by ``labels`` (-1 left out)."""
    k = int(labels.max()) + 1
    members = [np.flatnonzero(labels == i) for i in range(k)]
    counts = np.array([m.size for m in members], dtype=float)
    return ScenarioSet(
        w=np.array([data.w[m].mean(axis=0) for m in members]),
        weights=counts / counts.sum(),
        var_cost=np.array([_var(data.cost[m]) for m in members]),
        var_g=np.array([_var(data.g[m]) for m in members]).reshape(k, data.g.shape[1]),
        labels=labels,
    )


def _var(values: np.ndarray) -> np.ndarray:
    """Population variance along axis 0, exactly 0 where all values are equal.

    ``np.var`` of equal values can be ~1e-33 (the mean is rounded); the exact 0 keeps
    ``sqrt(sigma)`` of a constant cluster at 0.
    """
    return np.where(np.ptp(values, axis=0) > 0, values.var(axis=0), 0.0)


def _relabel(raw: np.ndarray) -> np.ndarray:
    """Renumber clusters ``0..k-1`` by their first member's position; -1 stays -1."""
    out = np.full(raw.shape, -1, dtype=np.intp)
    kept = raw != -1
    ids, first, inverse = np.unique(raw[kept], return_index=True, return_inverse=True)
    rank = np.empty(ids.size, dtype=np.intp)
    rank[np.argsort(first)] = np.arange(ids.size)  # clusters by their first member
    out[kept] = rank[inverse]
    return out


def _check_data(data: Any) -> BufferData:
    if not isinstance(data, BufferData):
        raise TypeError(f"data must be a BufferData (FIFOBuffer.data()), got {type(data).__name__}")
    if len(data) == 0:
        raise ValueError("data holds no sample: cannot select scenarios from an empty buffer")
    return data


class SupervisedClustering:
    """Supervised clustering of the buffer's uncertainties (the paper's Section 3.3).

    The samples ``w_b^(s)`` are grouped by their labels ``(u*, J*, g*)``
    (:meth:`BufferData.labels`), so that samples calling for similar optimal
    controls, costs and constraint values share a cluster however far apart they lie
    in ``w``-space. Each cluster then gives a representative: the mean ``w`` of its
    members, its share of the clustered samples and the variances of ``J*`` and of
    each component of ``g*`` over its members.

    Standardization. With ``standardize=True`` every feature column is z-scored (mean
    0, standard deviation 1, ``ddof=0``); a constant column becomes 0. A column whose
    spread is below ``1e-6`` times the magnitude of its block (all input columns, or
    ``J*``, or all ``g*`` columns) counts as constant: an input that every sample
    holds on the same bound differs between samples only by the solver's tolerance,
    and z-scoring would blow that round-off up into a feature as heavy as a real
    one. This puts ``J*`` (orders of magnitude larger than the inputs in the cancer
    example) and each ``g*`` component on the same footing as each single input value;
    without it ``J*`` alone would decide the clustering (REPRODUCTION.md, the
    ablation). Note that the ``N * nu`` input columns together then weigh
    ``N * nu`` times more than ``J*`` (and than each ``g*`` component): every
    coordinate of the paper's triplet ``(u*, J*, g*)`` counts once, which is the
    triplet read literally. Pass ``standardize=False`` and pre-scaled data to weigh
    the parts differently.

    Clustering map. By default ``BatchedKMeans(n_clusters=k, random_state=random_state,
    n_init=n_init)`` (scikit-learn's KMeans algorithm and seeding, its initializations
    computed together), where ``k`` is ``n_clusters`` capped at the number of distinct
    feature rows (so that KMeans is never asked for more clusters than points).
    Any object with ``fit_predict`` may be passed instead; it is cloned
    (:func:`sklearn.base.clone`) before each fit, so the object passed is never
    changed, and it keeps its own settings: ``n_clusters``, ``random_state`` and
    ``n_init`` are then not used, except that a clone whose own ``n_clusters``
    parameter exceeds the number of distinct rows is set to that number. Samples
    labelled ``-1`` (noise, e.g. from DBSCAN) are left out of every cluster: they get
    label -1 and the weights are shares of the clustered samples only. When every
    feature row is the same, no clusterer is called: all samples form one cluster.

    Clusters that end up empty are dropped, so at most ``n_clusters`` (default
    clusterer) representatives are returned, numbered in the order in which their
    first member appears in the buffer (oldest batch first).

    Parameters
    ----------
    n_clusters : int, default 3
        Number ``n_cl`` of clusters wanted (an upper bound, see above).
    clusterer : object with ``fit_predict``, optional
        Clustering map to use instead of KMeans.
    standardize : bool, default True
        Z-score the feature columns before clustering.
    random_state : int, RandomState instance or None, default 0
        Seed of the default KMeans.
    n_init : int, default 10
        Initializations of the default KMeans, the best of which is kept: the
        clustering's time grows about linearly with it (benchmarks/README.md).

    Attributes
    ----------
    labels_ : ndarray of int, shape (n_b,)
        Cluster of each buffer sample, -1 for samples left out.
    scenarios_ : ScenarioSet
        The representatives, with ``scenarios_.labels`` equal to ``labels_``.
    n_clusters_ : int
        Number of non-empty clusters, ``scenarios_.n``.
    clusterer_ : object or None
        The fitted clone of the clustering map (``None`` when it was not called).

    Examples
    --------
    >>> import numpy as np
    >>> from snmpc._buffer import BufferData
    >>> data = BufferData(w=[[0.0], [9.0], [0.1], [9.1]],
    ...                   u=[[[1.0]], [[1.0]], [[5.0]], [[5.0]]],
    ...                   cost=[1.0, 1.0, 2.0, 2.0], g=np.zeros((4, 0)),
    ...                   batch=[0, 0, 0, 0], t=[0.0] * 4)
    >>> SupervisedClustering(2).fit(data).labels_.tolist()
    [0, 0, 1, 1]
    >>> UnsupervisedClustering(2).fit(data).labels_.tolist()
    [0, 1, 0, 1]
    """

    def __init__(
        self,
        n_clusters: int = 3,
        *,
        clusterer: Any = None,
        standardize: bool = True,
        random_state: Any = 0,
        n_init: int = 10,
    ) -> None:
        self.n_clusters = n_clusters
        self.clusterer = clusterer
        self.standardize = standardize
        self.random_state = random_state
        self.n_init = n_init

    def _features(self, data: BufferData) -> np.ndarray:
        """Return the rows to cluster: the labels ``(u*, J*, g*)``."""
        return data.labels()

    def _blocks(self, data: BufferData) -> list[slice]:
        """Column groups sharing one scale: the inputs, ``J*``, the constraints."""
        n_u = int(np.prod(data.u.shape[1:]))
        return [slice(0, n_u), slice(n_u, n_u + 1), slice(n_u + 1, n_u + 1 + data.g.shape[1])]

    def fit(self, data: BufferData) -> SupervisedClustering:
        """Cluster the buffer's samples and build their representatives.

        Parameters
        ----------
        data : BufferData
            The buffer's contents (:meth:`FIFOBuffer.data`).

        Returns
        -------
        SupervisedClustering
            ``self``, with ``labels_``, ``scenarios_``, ``n_clusters_`` and
            ``clusterer_`` set.

        Raises
        ------
        TypeError
            If ``data`` is not a :class:`BufferData`, ``n_clusters`` or ``n_init`` is
            not an integer, ``standardize`` is not a bool or ``clusterer`` has no
            ``fit_predict``.
        ValueError
            If ``data`` is empty, ``n_clusters < 1``, ``n_init < 1``, or the clusterer
            returns labels of the wrong shape or leaves every sample out.
        """
        data = _check_data(data)
        n_clusters = check_positive_int("n_clusters", self.n_clusters)
        n_init = check_positive_int("n_init", self.n_init)
        if not isinstance(self.standardize, bool | np.bool_):
            raise TypeError(f"standardize must be a bool, got {self.standardize!r}")
        if self.clusterer is not None and not callable(
            getattr(self.clusterer, "fit_predict", None)
        ):
            raise TypeError(
                f"clusterer must have a fit_predict method, got {self.clusterer!r} "
                f"({type(self.clusterer).__name__})"
            )

        features = np.asarray(self._features(data), dtype=float)
        if self.standardize:
            features = _zscore(features, self._blocks(data))
        n_distinct = np.unique(features, axis=0).shape[0]

        if n_distinct == 1:
            raw = np.zeros(len(data), dtype=np.intp)
            fitted = None
        else:
            if self.clusterer is None:
                fitted = BatchedKMeans(
                    n_clusters=min(n_clusters, n_distinct),
                    random_state=self.random_state,
                    n_init=n_init,
                )
            else:
                fitted = clone(self.clusterer)
                own_k = (
                    fitted.get_params().get("n_clusters") if hasattr(fitted, "get_params") else None
                )
                if isinstance(own_k, numbers.Integral) and own_k > n_distinct:
                    fitted.set_params(n_clusters=n_distinct)
            raw = _check_raw_labels(fitted.fit_predict(features), len(data), fitted)

        labels = _relabel(raw)
        self.clusterer_ = fitted
        self.labels_ = _frozen(labels)
        self.scenarios_ = _summarize(data, labels)
        self.n_clusters_ = self.scenarios_.n
        return self


class UnsupervisedClustering(SupervisedClustering):
    """Clustering of the buffer's uncertainties on ``w`` itself.

    The baseline the paper argues against: samples are grouped by their distance in
    ``w``-space, whatever their optimal controls, costs and constraint values.
    Everything else (standardization of the ``w`` columns, clustering map, centers,
    weights, variances, noise and degenerate cases) is as in
    :class:`SupervisedClustering`.

    Parameters
    ----------
    n_clusters : int, default 3
        Number ``n_cl`` of clusters wanted (an upper bound).
    clusterer : object with ``fit_predict``, optional
        Clustering map to use instead of KMeans.
    standardize : bool, default True
        Z-score the columns of ``w`` before clustering.
    random_state : int, RandomState instance or None, default 0
        Seed of the default KMeans.
    n_init : int, default 10
        Initializations of the default KMeans.

    Attributes
    ----------
    labels_ : ndarray of int, shape (n_b,)
        Cluster of each buffer sample, -1 for samples left out.
    scenarios_ : ScenarioSet
        The representatives.
    n_clusters_ : int
        Number of non-empty clusters.
    clusterer_ : object or None
        The fitted clone of the clustering map (``None`` when it was not called).
    """

    def _features(self, data: BufferData) -> np.ndarray:
        """Return the rows to cluster: the samples ``w``."""
        return np.array(data.w, dtype=float)

    def _blocks(self, data: BufferData) -> list[slice]:
        """Each parameter is its own scale (they span many orders of magnitude)."""
        return [slice(j, j + 1) for j in range(data.w.shape[1])]


#: Relative spread below which a feature column counts as constant.
CONSTANT_RTOL = 1e-6


def _zscore(features: np.ndarray, blocks: list[slice]) -> np.ndarray:
    """Z-score each column (``ddof=0``); a (numerically) constant column becomes 0."""
    out = np.zeros_like(features)
    scale = np.zeros(features.shape[1])
    for block in blocks:
        if features[:, block].size:
            scale[block] = np.max(np.abs(features[:, block]))
    varying = np.ptp(features, axis=0) > CONSTANT_RTOL * scale
    cols = features[:, varying]
    out[:, varying] = (cols - cols.mean(axis=0)) / cols.std(axis=0)
    return out


def _check_raw_labels(raw: Any, n_b: int, fitted: Any) -> np.ndarray:
    """Return a clusterer's ``fit_predict`` output as ints >= -1 or raise."""
    arr = np.asarray(raw)
    name = type(fitted).__name__
    if arr.shape != (n_b,):
        raise ValueError(f"{name}.fit_predict returned shape {arr.shape}, expected ({n_b},)")
    if not np.issubdtype(arr.dtype, np.integer):
        as_f = arr.astype(float)
        if not np.all(np.isfinite(as_f)) or np.any(as_f != np.round(as_f)):
            raise ValueError(f"{name}.fit_predict returned non-integer labels {arr.tolist()}")
    arr = arr.astype(np.intp)
    if np.any(arr < -1):
        raise ValueError(f"{name}.fit_predict returned labels below -1: {arr.tolist()}")
    if np.all(arr == -1):
        raise ValueError(f"{name} left every sample out as noise (label -1): no cluster")
    return arr


def all_scenarios(data: BufferData) -> ScenarioSet:
    """Use every buffer sample as a representative.

    Parameters
    ----------
    data : BufferData
        The buffer's contents.

    Returns
    -------
    ScenarioSet
        ``n_b`` representatives, the samples themselves in buffer order, with equal
        weights ``1 / n_b``, zero variances and ``labels = arange(n_b)``.

    Raises
    ------
    TypeError
        If ``data`` is not a :class:`BufferData`.
    ValueError
        If ``data`` is empty.
    """
    data = _check_data(data)
    return _equal_weights(data, np.arange(len(data)))


def random_scenarios(data: BufferData, n: int, rng: np.random.Generator) -> ScenarioSet:
    """Use ``n`` distinct buffer samples, drawn at random, as representatives.

    Parameters
    ----------
    data : BufferData
        The buffer's contents.
    n : int
        Number of samples to draw without replacement; every sample is used when
        ``n >= n_b`` (and ``rng`` is then not drawn from).
    rng : numpy.random.Generator
        Source of the draw.

    Returns
    -------
    ScenarioSet
        ``min(n, n_b)`` representatives in buffer order, with equal weights, zero
        variances and ``labels`` giving each drawn sample its representative and -1
        to the others.

    Raises
    ------
    TypeError
        If ``data`` is not a :class:`BufferData`, ``n`` is not an integer or ``rng``
        is not a :class:`numpy.random.Generator`.
    ValueError
        If ``data`` is empty or ``n < 1``.
    """
    data = _check_data(data)
    n = check_positive_int("n", n)
    rng = check_rng(rng)
    n_b = len(data)
    if n >= n_b:
        idx = np.arange(n_b)
    else:
        idx = np.sort(rng.choice(n_b, size=n, replace=False))
    return _equal_weights(data, idx)


def _equal_weights(data: BufferData, idx: np.ndarray) -> ScenarioSet:
    """Return the samples ``idx`` (sorted) as equally weighted, zero-variance scenarios."""
    k = idx.size
    labels = np.full(len(data), -1, dtype=np.intp)
    labels[idx] = np.arange(k)
    return ScenarioSet(
        w=data.w[idx],
        weights=np.full(k, 1.0 / k),
        var_cost=np.zeros(k),
        var_g=np.zeros((k, data.g.shape[1])),
        labels=labels,
    )
