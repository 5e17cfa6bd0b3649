"""Selection strategies: how a scenario controller turns its buffer into representatives.

Every scenario controller of snmpc runs the same update (sample, solve the batch, push it
into the buffer, *select*, solve the scenario NMPC); they differ only in the selection,
which is an object with two methods (the :class:`Selector` protocol):

* ``max_scenarios(n_b)`` -- the largest number of representatives ``select`` returns for a
  buffer of ``n_b`` samples; the controller builds its scenario NLP for that many;
* ``select(data, rng)`` -- the :class:`~snmpc.clustering.ScenarioSet` of one update, from
  the buffer's contents and the controller's generator (seeded by its ``reset``).

The paper's selection is :class:`SupervisedSelector` (clustering on the labels
``(u*, J*, g*)``); :class:`UnsupervisedSelector`, :class:`RandomSelector` and
:class:`AllSamplesSelector` are the baselines. A rule of your own is any object with these
two methods; :func:`check_selector` runs the checks a controller relies on.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from ._buffer import BufferData
from ._clustering import (
    ScenarioSet,
    SupervisedClustering,
    UnsupervisedClustering,
    all_scenarios,
    random_scenarios,
)
from ._validation import check_positive_int

__all__ = [
    "Selector",
    "SupervisedSelector",
    "UnsupervisedSelector",
    "RandomSelector",
    "AllSamplesSelector",
    "check_selector",
]


# The (*args, **kwargs) signature numpydoc reads here is typing.Protocol's placeholder
# __init__: a protocol is never instantiated, so there is no parameter to document.
@runtime_checkable
class Selector(Protocol):  # numpydoc ignore=PR01
    """Chooses the representatives of the scenario NMPC from the buffer's samples."""

    def max_scenarios(self, buffer_size: int) -> int:
        """Return the largest number of representatives :meth:`select` can return.

        Parameters
        ----------
        buffer_size : int
            ``n_b``, the number of samples a full buffer holds.

        Returns
        -------
        int
            At least one; the scenario NLP is built for that many (a ``select`` that
            returns more gets a larger NLP, built on first use).
        """
        ...

    def select(self, data: BufferData, rng: np.random.Generator) -> ScenarioSet:
        """Return the representatives of one update.

        Parameters
        ----------
        data : BufferData
            The buffer's contents, oldest batch first; never empty.
        rng : numpy.random.Generator
            The controller's generator, for a rule that draws at random; a rule that
            does not must leave it alone, so that the samples of later updates do not
            change.

        Returns
        -------
        ScenarioSet
            Parameter vectors, probabilities and within-group variances of ``J*``
            and ``g*``.
        """
        ...


class SupervisedSelector:
    """The paper's selection: supervised clustering of the buffer on ``(u*, J*, g*)``.

    Parameters
    ----------
    n_clusters : int, default 3
        ``n_cl``, the number of representatives (an upper bound: fewer distinct
        labels give fewer clusters).
    clusterer : object with ``fit_predict``, optional
        Replaces KMeans (see :class:`~snmpc.clustering.SupervisedClustering`).
    random_state : int, default 0
        Seed of the default KMeans.
    standardize : bool, default True
        Z-score the label columns before clustering.
    n_init : int, default 10
        Initializations of the default KMeans.

    Raises
    ------
    TypeError
        If ``n_clusters`` or ``n_init`` is not an integer or ``clusterer`` has no
        ``fit_predict``.
    ValueError
        If ``n_clusters < 1`` or ``n_init < 1``.
    """

    _clustering = SupervisedClustering

    def __init__(
        self,
        n_clusters: int = 3,
        *,
        clusterer: Any = None,
        random_state: Any = 0,
        standardize: bool = True,
        n_init: int = 10,
    ) -> None:
        self.n_clusters = check_positive_int("n_clusters", n_clusters)
        self.n_init = check_positive_int("n_init", n_init)
        if clusterer is not None and not callable(getattr(clusterer, "fit_predict", None)):
            raise TypeError(f"clusterer must have a fit_predict method, got {clusterer!r}")
        self.clusterer = clusterer
        self.random_state = random_state
        self.standardize = standardize

    def max_scenarios(self, buffer_size: int) -> int:
        """Return ``n_clusters``.

        Parameters
        ----------
        buffer_size : int
            ``n_b`` (not used: the clustering never makes more than ``n_clusters``).

        Returns
        -------
        int
            ``n_clusters``.
        """
        return self.n_clusters

    def select(self, data: BufferData, rng: np.random.Generator) -> ScenarioSet:
        """Cluster the buffer and return one representative per cluster.

        Parameters
        ----------
        data : BufferData
            The buffer's contents.
        rng : numpy.random.Generator
            Not drawn from.

        Returns
        -------
        ScenarioSet
            The clusters' centers in ``w``-space, weights and variances.
        """
        return (
            self._clustering(
                self.n_clusters,
                clusterer=self.clusterer,
                random_state=self.random_state,
                standardize=self.standardize,
                n_init=self.n_init,
            )
            .fit(data)
            .scenarios_
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_clusters={self.n_clusters})"


class UnsupervisedSelector(SupervisedSelector):
    """Baseline: clustering of the buffer on the samples ``w`` themselves.

    Parameters
    ----------
    n_clusters : int, default 3
        ``n_cl``, the number of clusters of the samples ``w``.
    clusterer : object with ``fit_predict``, optional
        Replaces KMeans (see :class:`~snmpc.clustering.UnsupervisedClustering`).
    random_state : int, default 0
        Seed of the default KMeans.
    standardize : bool, default True
        Z-score each parameter before clustering.
    n_init : int, default 10
        Initializations of the default KMeans.

    Raises
    ------
    TypeError
        If ``n_clusters`` or ``n_init`` is not an integer or ``clusterer`` has no
        ``fit_predict``.
    ValueError
        If ``n_clusters < 1`` or ``n_init < 1``.
    """

    _clustering = UnsupervisedClustering


class RandomSelector:
    """Baseline: ``n`` buffer samples drawn at random, equal weights, no variance terms.

    Parameters
    ----------
    n : int, default 3
        Samples drawn without replacement at each update (every sample while the
        buffer holds fewer).

    Raises
    ------
    TypeError
        If ``n`` is not an integer.
    ValueError
        If ``n < 1``.
    """

    def __init__(self, n: int = 3) -> None:
        self.n = check_positive_int("n", n)

    def max_scenarios(self, buffer_size: int) -> int:
        """Return ``n``.

        Parameters
        ----------
        buffer_size : int
            ``n_b`` (not used).

        Returns
        -------
        int
            ``n``.
        """
        return self.n

    def select(self, data: BufferData, rng: np.random.Generator) -> ScenarioSet:
        """Draw ``n`` distinct samples as equally weighted representatives.

        Parameters
        ----------
        data : BufferData
            The buffer's contents.
        rng : numpy.random.Generator
            Source of the draw.

        Returns
        -------
        ScenarioSet
            The drawn samples, in buffer order.
        """
        return random_scenarios(data, self.n, rng)

    def __repr__(self) -> str:
        return f"RandomSelector(n={self.n})"


class AllSamplesSelector:
    """Baseline: every buffer sample is a representative with weight ``1/n_b``.

    The costly method the paper avoids: the scenario NLP has ``n_b`` predictions.
    """

    def max_scenarios(self, buffer_size: int) -> int:
        """Return ``buffer_size``.

        Parameters
        ----------
        buffer_size : int
            ``n_b``.

        Returns
        -------
        int
            ``n_b``: one prediction per sample of a full buffer.
        """
        return check_positive_int("buffer_size", buffer_size)

    def select(self, data: BufferData, rng: np.random.Generator) -> ScenarioSet:
        """Return every sample, with equal weights and no variance terms.

        Parameters
        ----------
        data : BufferData
            The buffer's contents.
        rng : numpy.random.Generator
            Not drawn from.

        Returns
        -------
        ScenarioSet
            The samples in buffer order.
        """
        return all_scenarios(data)

    def __repr__(self) -> str:
        return "AllSamplesSelector()"


def _synthetic_buffer(n_b: int, rng: np.random.Generator) -> BufferData:
    """A buffer of ``n_b`` samples in two groups of labels, with a constraint."""
    N, nu, nw = 4, 2, 3
    group = np.arange(n_b) % 2
    w = rng.normal(size=(n_b, nw)) + 3.0 * group[:, None]
    u = np.repeat((1.0 + group)[:, None, None], N, axis=1) * np.ones((n_b, N, nu))
    u = u + 0.01 * rng.normal(size=u.shape)
    return BufferData(
        w=w,
        u=u,
        cost=10.0 * group + rng.normal(size=n_b),
        g=np.column_stack([group - 0.5 + 0.1 * rng.normal(size=n_b)]),
        batch=np.arange(n_b) // max(1, n_b // 2),
        t=(np.arange(n_b) // max(1, n_b // 2)).astype(float),
    )


def check_selector(selector: Any, *, buffer_sizes: tuple[int, ...] = (1, 2, 7, 40)) -> None:
    """Check that ``selector`` meets what a scenario controller relies on.

    For each buffer size, on a synthetic buffer of two groups of samples:

    * ``max_scenarios(n_b)`` is an integer >= 1;
    * ``select(data, rng)`` returns a :class:`~snmpc.clustering.ScenarioSet` of the
      buffer's parameter width and constraint count (its own checks hold: weights
      positive and summing to one, variances non-negative, everything finite) with at
      most ``max_scenarios(n_b)`` representatives;
    * it leaves ``data`` unchanged, and is reproducible: two generators with the same
      seed give the same representatives and end in the same state (so the samples of
      the following updates do not depend on how often it ran).

    Parameters
    ----------
    selector : object
        The selection rule to check.
    buffer_sizes : tuple of int, default (1, 2, 7, 40)
        Buffer sizes ``n_b`` to try.

    Raises
    ------
    TypeError
        If ``selector`` lacks a method, or a method returns the wrong type.
    ValueError
        If a returned value breaks one of the rules above (the message names it).
    """
    for method in ("max_scenarios", "select"):
        if not callable(getattr(selector, method, None)):
            raise TypeError(f"selector must have a {method} method, got {selector!r}")
    name = type(selector).__name__
    for n_b in buffer_sizes:
        k = selector.max_scenarios(n_b)
        if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
            raise ValueError(f"{name}.max_scenarios({n_b}) must be an integer >= 1, got {k!r}")
        data = _synthetic_buffer(n_b, np.random.default_rng(n_b))
        before = {f: np.array(getattr(data, f), copy=True) for f in ("w", "u", "cost", "g")}
        rng_a, rng_b = np.random.default_rng(7), np.random.default_rng(7)
        a = selector.select(data, rng_a)
        b = selector.select(data, rng_b)
        if not isinstance(a, ScenarioSet):
            raise TypeError(f"{name}.select must return a ScenarioSet, got {type(a).__name__}")
        if a.w.shape[1] != data.w.shape[1] or a.var_g.shape[1] != data.g.shape[1]:
            raise ValueError(
                f"{name}.select returned nw={a.w.shape[1]}, nc={a.var_g.shape[1]} for a "
                f"buffer with nw={data.w.shape[1]}, nc={data.g.shape[1]}"
            )
        if a.n > k:
            raise ValueError(
                f"{name}.select returned {a.n} representatives for n_b={n_b}, more than "
                f"max_scenarios({n_b}) = {k}"
            )
        for field, arr in before.items():
            if not np.array_equal(arr, getattr(data, field)):
                raise ValueError(f"{name}.select changed the buffer's {field}")
        same = all(
            np.array_equal(getattr(a, f), getattr(b, f))
            for f in ("w", "weights", "var_cost", "var_g")
        )
        if not same or rng_a.bit_generator.state != rng_b.bit_generator.state:
            raise ValueError(
                f"{name}.select is not reproducible: the same generator state gave other "
                "representatives or another generator state after the call"
            )
