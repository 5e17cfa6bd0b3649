"""BatchedKMeans: scikit-learn's KMeans, its initializations computed together."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.cluster import KMeans, kmeans_plusplus

from snmpc import ClusteredMPC
from snmpc._kmeans import _means, _plusplus, _same_clustering
from snmpc.clustering import BatchedKMeans
from snmpc.examples import cancer as cancer_example
from snmpc.examples import tanks as tanks_example


def _data(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n, d = int(rng.integers(20, 150)), int(rng.integers(1, 25))
    X = rng.normal(size=(n, d)) * rng.uniform(0.1, 10.0, size=d)
    X[rng.random(n) < 0.3, 0] += 4.0
    if seed % 4 == 0:  # duplicated rows, as samples holding the same inputs give
        X[: n // 3] = X[0]
    return X


@pytest.mark.parametrize("seed", range(40))
def test_same_clustering_as_scikit_learns_kmeans(seed):
    X = _data(seed)
    k = 2 + seed % 5
    n_init = 1 + seed % 10
    ours = BatchedKMeans(n_clusters=k, n_init=n_init, random_state=seed).fit(X)
    theirs = KMeans(n_clusters=k, n_init=n_init, random_state=seed).fit(X)
    np.testing.assert_array_equal(ours.labels_, theirs.labels_)
    assert ours.inertia_ == pytest.approx(theirs.inertia_, rel=1e-9)
    np.testing.assert_allclose(ours.cluster_centers_, theirs.cluster_centers_, atol=1e-9)
    assert ours.n_iter_ == theirs.n_iter_
    assert ours.n_features_in_ == X.shape[1]


def test_every_run_is_seeded_as_scikit_learn_seeds_it_from_the_same_generator():
    X = _data(1)
    X = X - X.mean(axis=0)
    ours = _plusplus(X, 4, 6, np.random.RandomState(3))
    stream = np.random.RandomState(3)
    for run in range(6):
        theirs, _ = kmeans_plusplus(X, 4, random_state=stream)
        np.testing.assert_array_equal(ours[run], theirs)


def test_a_generator_instance_is_drawn_from_and_advances():
    X = _data(2)
    state = np.random.RandomState(5)
    a = BatchedKMeans(n_clusters=3, random_state=state).fit(X).labels_
    b = KMeans(n_clusters=3, random_state=np.random.RandomState(5)).fit(X).labels_
    np.testing.assert_array_equal(a, b)
    fresh = np.random.RandomState(5)
    assert state.random_sample() != fresh.random_sample()


def test_an_empty_cluster_takes_the_farthest_sample():
    X = np.array([[0.0], [1.0], [2.0], [10.0]])
    labels = np.array([[0, 0, 0, 0]])
    old = np.array([[[1.0], [50.0]]])
    means = _means(X, labels, old)
    np.testing.assert_allclose(means[0], [[1.0], [10.0]])  # 10 moved, mean of 0, 1, 2


def test_a_renamed_clustering_is_the_same_and_a_moved_sample_is_not():
    a = np.array([0, 0, 1, 2, 2])
    assert _same_clustering(a, np.array([2, 2, 0, 1, 1]), 3)
    assert not _same_clustering(a, np.array([2, 0, 0, 1, 1]), 3)
    assert not _same_clustering(np.array([0, 0, 0, 1]), np.array([0, 1, 1, 1]), 2)


def test_clone_keeps_the_settings():
    est = BatchedKMeans(n_clusters=4, n_init=3, max_iter=7, tol=0.5, random_state=2)
    assert clone(est).get_params() == est.get_params()


@pytest.mark.parametrize(
    ("params", "X", "match"),
    [
        ({"n_clusters": 0}, np.ones((3, 1)), "n_clusters"),
        ({"n_clusters": 2.5}, np.ones((3, 1)), "n_clusters"),
        ({"n_init": 0}, np.ones((3, 1)), "n_init"),
        ({"max_iter": -1}, np.ones((3, 1)), "max_iter"),
        ({"tol": -1.0}, np.ones((3, 1)), "tol must be finite and >= 0, got -1.0"),
        ({"tol": "small"}, np.ones((3, 1)), "tol must be a real number, got 'small'"),
        ({"n_clusters": 4}, np.ones((3, 1)), "n_samples=3 should be >= n_clusters=4"),
        ({}, np.ones(3), r"2-D \(n_samples, n_features\), got shape \(3,\)"),
        ({}, np.array([[0.0], [np.nan]]), "finite"),
        ({}, [["a"], ["b"]], "numeric"),
    ],
)
def test_bad_settings_and_data_are_refused_in_one_line(params, X, match):
    params = {"n_clusters": 2, **params}
    with pytest.raises((TypeError, ValueError), match=match) as info:
        BatchedKMeans(**params).fit(X)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("example", [tanks_example, cancer_example], ids=["tanks", "cancer"])
def test_a_clustered_controller_plans_as_with_scikit_learns_kmeans(example):
    """Two fields' models: the default clustering gives the plans KMeans gives."""
    e = example.experiment()
    x0 = e.initial_state(None)

    def plans(**kw):
        ctrl = ClusteredMPC(
            e.problem, sampler=e.sampler, n_samples=8, buffer_batches=2, n_clusters=3, **kw
        )
        ctrl.reset(4)
        out = [ctrl.plan(x0, float(t)) for t in range(3)]
        assert all(p.report.n_scenarios == 3 for p in out[1:])
        return np.array([p.u for p in out])

    sklearn_kmeans = KMeans(n_clusters=3, random_state=0, n_init=10)
    np.testing.assert_array_equal(plans(), plans(clusterer=sklearn_kmeans))
