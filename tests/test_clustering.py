"""Tests of the clustering of the uncertainty set (the paper's Section 3.3)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from sklearn.cluster import DBSCAN, AgglomerativeClustering, KMeans
from sklearn.metrics import adjusted_rand_score

from snmpc._buffer import Batch, BufferData, FIFOBuffer
from snmpc._clustering import (
    ScenarioSet,
    SupervisedClustering,
    UnsupervisedClustering,
    all_scenarios,
    random_scenarios,
)
from snmpc.clustering import BatchedKMeans

N, NU = 4, 1


def make_data(w, u, cost, g=None) -> BufferData:
    """A BufferData from rows (one batch)."""
    w = np.asarray(w, dtype=float)
    n = w.shape[0]
    g = np.zeros((n, 0)) if g is None else g
    return BufferData(w=w, u=u, cost=cost, g=g, batch=np.zeros(n, int), t=np.zeros(n))


def crossed_buffer(seed: int = 0, per_group: int = 10):
    """Four groups of samples; the w-partition and the label-partition cross.

    * groups 0 and 1 have the same labels (u*, J*, g*) ``A`` but lie far apart in w
      (left and right);
    * group 2 lies among group 0 in w, group 3 among group 1, and both have the very
      different labels ``B``.

    So clustering by labels gives {0, 1} | {2, 3} and clustering by w gives
    {0, 2} | {1, 3}. The samples are shuffled and split over two batches.
    """
    rng = np.random.default_rng(seed)
    groups = np.repeat(np.arange(4), per_group)
    rng.shuffle(groups)
    n = groups.size
    side = np.where(np.isin(groups, [0, 2]), -10.0, 10.0)
    w = np.column_stack([side + rng.normal(0, 0.5, n), rng.normal(0, 1.0, n)])
    is_b = groups >= 2
    u_a, u_b = np.array([1.0, 1.0, 1.0, 1.0]), np.array([5.0, 4.0, 3.0, 2.0])
    u = np.where(is_b[:, None], u_b, u_a) + rng.normal(0, 0.01, (n, N))
    cost = np.where(is_b, 800.0, 100.0) + rng.normal(0, 1.0, n)
    g = np.where(is_b, 0.5, -1.0)[:, None] + rng.normal(0, 0.01, (n, 1))
    buf = FIFOBuffer(2)
    half = n // 2
    for k, sl in enumerate((slice(0, half), slice(half, n))):
        buf.push(
            Batch(t=float(k), x=np.zeros(2), w=w[sl], u=u[sl, :, None], cost=cost[sl], g=g[sl])
        )
    return buf.data(), groups


def partitions(groups):
    by_labels = np.where(np.isin(groups, [0, 1]), 0, 1)
    by_w = np.where(np.isin(groups, [0, 2]), 0, 1)
    return by_labels, by_w


# --------------------------------------------------------------------------- the key test


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_supervised_groups_by_labels_unsupervised_by_w(seed):
    data, groups = crossed_buffer(seed)
    by_labels, by_w = partitions(groups)
    sup = SupervisedClustering(n_clusters=2).fit(data)
    uns = UnsupervisedClustering(n_clusters=2).fit(data)
    assert adjusted_rand_score(by_labels, sup.labels_) == 1.0
    assert adjusted_rand_score(by_w, uns.labels_) == 1.0
    # the two partitions really differ (the test could not pass with either one alone)
    assert adjusted_rand_score(sup.labels_, uns.labels_) < 0.1
    assert sup.n_clusters_ == uns.n_clusters_ == 2
    # supervised: each center averages far-apart w, so its first coordinate is near 0;
    # unsupervised: the centers sit at the two sides, near -10 and +10
    assert np.all(np.abs(sup.scenarios_.w[:, 0]) < 3.0)
    np.testing.assert_allclose(np.sort(uns.scenarios_.w[:, 0]), [-10.0, 10.0], atol=0.5)
    # supervised: the within-cluster J* spread is the noise (var ~ 1), not the A/B gap
    assert np.all(sup.scenarios_.var_cost < 5.0)
    assert np.all(uns.scenarios_.var_cost > 1e4)


def test_supervised_with_agglomerative_clusterer():
    data, groups = crossed_buffer(3)
    by_labels, by_w = partitions(groups)
    sup = SupervisedClustering(clusterer=AgglomerativeClustering(n_clusters=2)).fit(data)
    uns = UnsupervisedClustering(clusterer=AgglomerativeClustering(n_clusters=2)).fit(data)
    assert adjusted_rand_score(by_labels, sup.labels_) == 1.0
    assert adjusted_rand_score(by_w, uns.labels_) == 1.0


# --------------------------------------------------------------------------- representatives


@pytest.mark.parametrize("cls", [SupervisedClustering, UnsupervisedClustering])
@pytest.mark.parametrize("k", [1, 2, 3, 5])
def test_representatives_from_members(cls, k):
    rng = np.random.default_rng(k)
    n = 37
    data = make_data(
        w=rng.normal(size=(n, 3)),
        u=rng.normal(size=(n, N, NU)),
        cost=rng.uniform(100, 1000, n),
        g=rng.normal(size=(n, 2)),
    )
    est = cls(n_clusters=k, random_state=1).fit(data)
    sc = est.scenarios_
    lab = est.labels_
    assert lab.shape == (n,) and est.n_clusters_ == sc.n == k
    np.testing.assert_array_equal(sc.labels, lab)
    assert set(lab.tolist()) == set(range(k))
    for i in range(k):
        members = lab == i
        np.testing.assert_allclose(sc.w[i], data.w[members].mean(axis=0), rtol=1e-12)
        assert sc.weights[i] == pytest.approx(members.sum() / n, abs=1e-15)
        assert sc.var_cost[i] == pytest.approx(np.var(data.cost[members]), rel=1e-12)
        np.testing.assert_allclose(sc.var_g[i], np.var(data.g[members], axis=0), rtol=1e-12)
    assert sc.weights.sum() == pytest.approx(1.0, abs=1e-12)
    # deterministic order: cluster i first appears before cluster i + 1
    first = [int(np.flatnonzero(lab == i)[0]) for i in range(k)]
    assert first == sorted(first) and first[0] == 0


def test_centers_are_in_w_space_not_the_kmeans_centers():
    data, _ = crossed_buffer(0)
    sup = SupervisedClustering(n_clusters=2).fit(data)
    assert isinstance(sup.clusterer_, BatchedKMeans)
    assert sup.clusterer_.cluster_centers_.shape[1] == N * NU + 1 + 1  # label space
    assert sup.scenarios_.w.shape == (2, 2)  # w space


def test_reproducible_with_same_random_state():
    rng = np.random.default_rng(7)
    data = make_data(rng.normal(size=(50, 2)), rng.normal(size=(50, N, NU)), rng.normal(size=50))
    a = SupervisedClustering(4, random_state=3).fit(data)
    b = SupervisedClustering(4, random_state=3).fit(data)
    np.testing.assert_array_equal(a.labels_, b.labels_)
    np.testing.assert_array_equal(a.scenarios_.w, b.scenarios_.w)


# --------------------------------------------------------------------------- standardization


def standardization_data():
    """u* splits the samples one way, J* (large) the crossing way; no constraints."""
    rng = np.random.default_rng(0)
    n = 40
    split_u = np.arange(n) % 2
    split_j = (np.arange(n) // 2) % 2
    u = np.repeat(split_u[:, None], N, axis=1)[:, :, None] + rng.normal(0, 0.01, (n, N, NU))
    cost = np.where(split_j == 1, 1000.0, 100.0) + rng.normal(0, 1.0, n)
    return make_data(rng.normal(size=(n, 1)), u, cost), split_u, split_j


def test_standardize_gives_every_column_equal_footing():
    data, split_u, split_j = standardization_data()
    std = SupervisedClustering(2, standardize=True).fit(data)
    raw = SupervisedClustering(2, standardize=False).fit(data)
    # z-scored: the N*nu input columns outweigh the single J* column
    assert adjusted_rand_score(split_u, std.labels_) == 1.0
    # raw: J* (O(1e3)) dominates the O(1) inputs
    assert adjusted_rand_score(split_j, raw.labels_) == 1.0


def test_zero_variance_features_are_harmless():
    rng = np.random.default_rng(1)
    n = 20
    split = np.arange(n) % 2
    u = np.full((n, N, NU), 3.0)  # every input column constant
    g = np.column_stack([np.full(n, 1e6), np.where(split == 1, 1.0, -1.0)])  # one constant
    cost = np.full(n, 0.1 + 0.2)  # constant J*
    data = make_data(rng.normal(size=(n, 2)), u, cost, g)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        est = SupervisedClustering(2).fit(data)
    assert adjusted_rand_score(split, est.labels_) == 1.0
    np.testing.assert_array_equal(est.scenarios_.var_cost, [0.0, 0.0])
    np.testing.assert_array_equal(est.scenarios_.var_g, np.zeros((2, 2)))


def test_nearly_constant_column_in_float_arithmetic_is_constant():
    # values exactly equal: the column must become 0, not noise blown up to O(1)
    n = 6
    split = np.array([0, 0, 0, 1, 1, 1])
    u = np.where(split[:, None, None] == 1, 2.0, 1.0) * np.ones((n, N, NU))
    data = make_data(np.zeros((n, 1)), u, np.full(n, 1 / 3))
    est = SupervisedClustering(2).fit(data)
    assert adjusted_rand_score(split, est.labels_) == 1.0


# --------------------------------------------------------------------------- degenerate cases


def no_warnings_fit(est, data):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return est.fit(data)


@pytest.mark.parametrize("cls", [SupervisedClustering, UnsupervisedClustering])
def test_fewer_distinct_rows_than_clusters(cls):
    # 7 samples, only 2 distinct feature rows (labels and w alike), 5 clusters asked for
    rows = np.array([0, 1, 0, 0, 1, 1, 0])
    w = np.column_stack([rows * 3.0, rows * 0.0 + 1.0])
    u = np.repeat(rows[:, None, None] * 2.0, N, axis=1)
    data = make_data(w, u, rows * 10.0 + 5.0)
    est = no_warnings_fit(cls(n_clusters=5), data)
    assert est.n_clusters_ == 2
    np.testing.assert_array_equal(est.labels_, rows)  # first member first
    np.testing.assert_allclose(est.scenarios_.weights, [4 / 7, 3 / 7])
    np.testing.assert_array_equal(est.scenarios_.var_cost, [0.0, 0.0])
    assert est.clusterer_.n_clusters == 5 - 3


@pytest.mark.parametrize("cls", [SupervisedClustering, UnsupervisedClustering])
def test_single_sample(cls):
    data = make_data([[1.5, -2.0]], np.ones((1, N, NU)), [42.0], np.array([[0.3]]))
    est = no_warnings_fit(cls(n_clusters=3), data)
    sc = est.scenarios_
    assert est.n_clusters_ == sc.n == 1
    np.testing.assert_array_equal(sc.w, [[1.5, -2.0]])
    np.testing.assert_array_equal(sc.weights, [1.0])
    np.testing.assert_array_equal(sc.var_cost, [0.0])
    np.testing.assert_array_equal(sc.var_g, [[0.0]])
    np.testing.assert_array_equal(est.labels_, [0])


def test_singleton_clusters_have_zero_variance():
    w = np.array([[0.0], [1.0], [2.0]])
    u = np.array([1.0, 5.0, 9.0])[:, None, None] * np.ones((3, N, NU))
    data = make_data(w, u, [10.0, 50.0, 90.0], np.array([[1.0], [2.0], [3.0]]))
    est = no_warnings_fit(SupervisedClustering(n_clusters=3), data)
    np.testing.assert_array_equal(est.labels_, [0, 1, 2])
    np.testing.assert_array_equal(est.scenarios_.w, w)
    np.testing.assert_allclose(est.scenarios_.weights, [1 / 3] * 3)
    np.testing.assert_array_equal(est.scenarios_.var_cost, np.zeros(3))
    np.testing.assert_array_equal(est.scenarios_.var_g, np.zeros((3, 1)))


def test_identical_labels_make_one_cluster_centered_on_the_mean_w():
    rng = np.random.default_rng(4)
    w = rng.normal(size=(9, 2))  # the w differ ...
    data = make_data(w, np.ones((9, N, NU)), np.full(9, 7.0), np.zeros((9, 1)))  # ... labels not
    est = no_warnings_fit(SupervisedClustering(n_clusters=3), data)
    assert est.n_clusters_ == 1 and est.clusterer_ is None
    np.testing.assert_array_equal(est.labels_, np.zeros(9))
    np.testing.assert_allclose(est.scenarios_.w[0], w.mean(axis=0))
    np.testing.assert_array_equal(est.scenarios_.weights, [1.0])
    # whereas the unsupervised clustering still splits the distinct w
    assert no_warnings_fit(UnsupervisedClustering(n_clusters=3), data).n_clusters_ == 3


@pytest.mark.parametrize("cls", [SupervisedClustering, UnsupervisedClustering])
def test_all_samples_identical(cls):
    data = make_data(np.ones((5, 2)), np.ones((5, N, NU)), np.full(5, 3.0), np.ones((5, 2)))
    est = no_warnings_fit(cls(n_clusters=2), data)
    assert est.n_clusters_ == 1
    np.testing.assert_array_equal(est.scenarios_.w, [[1.0, 1.0]])
    np.testing.assert_array_equal(est.scenarios_.var_g, [[0.0, 0.0]])


def test_identical_samples_with_a_user_clusterer():
    data = make_data(np.ones((3, 1)), np.ones((3, N, NU)), np.full(3, 3.0))
    est = SupervisedClustering(clusterer=DBSCAN(min_samples=10)).fit(data)
    assert est.n_clusters_ == 1 and est.clusterer_ is None


def test_empty_data_is_refused():
    data = BufferData(
        w=np.zeros((0, 2)),
        u=np.zeros((0, N, NU)),
        cost=np.zeros(0),
        g=np.zeros((0, 1)),
        batch=np.zeros(0, int),
        t=np.zeros(0),
    )
    for est in (SupervisedClustering(), UnsupervisedClustering()):
        with pytest.raises(ValueError, match="empty"):
            est.fit(data)
    with pytest.raises(ValueError, match="empty"):
        all_scenarios(data)
    with pytest.raises(ValueError, match="empty"):
        random_scenarios(data, 2, np.random.default_rng(0))


def test_fit_refuses_what_is_not_buffer_data():
    with pytest.raises(TypeError, match="BufferData"):
        SupervisedClustering().fit(np.zeros((3, 2)))


@pytest.mark.parametrize(
    ("n_clusters", "exc"), [(0, ValueError), (-2, ValueError), (2.5, TypeError), ("3", TypeError)]
)
def test_bad_n_clusters_fails_at_fit_time(n_clusters, exc):
    data, _ = crossed_buffer(0)
    est = SupervisedClustering(n_clusters=n_clusters)  # stored unchanged, no check yet
    assert est.n_clusters == n_clusters
    with pytest.raises(exc, match="n_clusters"):
        est.fit(data)


@pytest.mark.parametrize(("n_init", "exc"), [(0, ValueError), (1.5, TypeError), (None, TypeError)])
def test_bad_n_init_fails_at_fit_time(n_init, exc):
    data, _ = crossed_buffer(0)
    est = SupervisedClustering(2, n_init=n_init)
    assert est.n_init is n_init
    with pytest.raises(exc, match="n_init"):
        est.fit(data)


@pytest.mark.parametrize("cls", [SupervisedClustering, UnsupervisedClustering])
def test_n_init_is_the_default_kmeans_own_and_leaves_a_users_clusterer_alone(cls):
    data, _ = crossed_buffer(0)
    assert cls(2).fit(data).clusterer_.n_init == 10
    assert cls(2, n_init=1).fit(data).clusterer_.n_init == 1
    mine = KMeans(2, n_init=4, random_state=0)
    assert cls(2, clusterer=mine, n_init=1).fit(data).clusterer_.n_init == 4


def test_bad_standardize_fails_at_fit_time():
    data, _ = crossed_buffer(0)
    with pytest.raises(TypeError, match="standardize"):
        SupervisedClustering(standardize="yes").fit(data)


def test_parameters_are_stored_unchanged():
    clu = AgglomerativeClustering(3)
    est = SupervisedClustering(5, clusterer=clu, standardize=False, random_state=None)
    assert est.n_clusters == 5 and est.clusterer is clu
    assert est.standardize is False and est.random_state is None
    assert not hasattr(est, "labels_")
    assert est.fit(crossed_buffer(0)[0]) is est


# --------------------------------------------------------------------------- user clusterers


def test_dbscan_noise_is_left_out():
    # two tight groups in label space and one far outlier (sample 3)
    cost = np.array([1.0, 1.1, 1.05, 50.0, 10.0, 10.1, 10.05, 9.95])
    w = np.arange(8, dtype=float)[:, None]
    data = make_data(w, np.zeros((8, N, NU)), cost, cost[:, None] * 0.1)
    est = SupervisedClustering(clusterer=DBSCAN(eps=1.0, min_samples=2), standardize=False)
    est.fit(data)
    np.testing.assert_array_equal(est.labels_, [0, 0, 0, -1, 1, 1, 1, 1])
    sc = est.scenarios_
    assert sc.n == est.n_clusters_ == 2
    np.testing.assert_array_equal(sc.labels, est.labels_)
    np.testing.assert_allclose(sc.weights, [3 / 7, 4 / 7])  # shares of the clustered samples
    np.testing.assert_allclose(sc.w[:, 0], [1.0, 5.5])  # the outlier (w = 3) is not averaged
    np.testing.assert_allclose(sc.var_cost, [np.var(cost[:3]), np.var(cost[4:])])


def test_all_noise_is_refused():
    data, _ = crossed_buffer(0)
    with pytest.raises(ValueError, match="noise"):
        SupervisedClustering(clusterer=DBSCAN(eps=1e-9, min_samples=2)).fit(data)


def test_user_clusterer_is_not_mutated():
    data, groups = crossed_buffer(0)
    user = KMeans(n_clusters=2, n_init=3, random_state=5)
    before = user.get_params()
    est = SupervisedClustering(n_clusters=7, clusterer=user).fit(data)
    assert not hasattr(user, "labels_") and not hasattr(user, "cluster_centers_")
    assert user.get_params() == before
    assert est.clusterer_ is not user and hasattr(est.clusterer_, "labels_")
    assert est.n_clusters_ == 2  # the user's clusterer keeps its own n_clusters
    assert adjusted_rand_score(partitions(groups)[0], est.labels_) == 1.0


def test_user_clusterer_asking_too_many_clusters_is_capped_on_the_clone():
    rows = np.array([0, 1, 1, 0])
    data = make_data(rows[:, None] * 1.0, np.repeat(rows[:, None, None], N, axis=1), rows + 1.0)
    user = AgglomerativeClustering(n_clusters=4)
    est = SupervisedClustering(clusterer=user).fit(data)
    assert user.n_clusters == 4 and not hasattr(user, "labels_")
    np.testing.assert_array_equal(est.labels_, rows)


class _NoFitPredict:
    def fit(self, x):
        return self


def test_clusterer_without_fit_predict_is_refused():
    data, _ = crossed_buffer(0)
    with pytest.raises(TypeError, match="_NoFitPredict"):
        SupervisedClustering(clusterer=_NoFitPredict()).fit(data)


class _FixedLabels:
    """A minimal clusterer (no get_params): returns preset labels."""

    def __init__(self, labels):
        self.labels = labels

    def get_params(self, deep=True):
        return {"labels": self.labels}

    def set_params(self, **params):
        self.labels = params.get("labels", self.labels)
        return self

    def fit_predict(self, x):
        return np.asarray(self.labels)


def test_arbitrary_cluster_ids_are_renumbered_by_first_member():
    data = make_data(
        np.arange(6.0)[:, None],
        np.arange(6.0)[:, None, None] * np.ones((6, N, NU)),
        np.arange(6.0),
    )
    est = SupervisedClustering(clusterer=_FixedLabels([7, 3, 7, -1, 9, 3])).fit(data)
    np.testing.assert_array_equal(est.labels_, [0, 1, 0, -1, 2, 1])
    np.testing.assert_allclose(est.scenarios_.w[:, 0], [1.0, 3.0, 4.0])
    np.testing.assert_allclose(est.scenarios_.weights, [0.4, 0.4, 0.2])


@pytest.mark.parametrize("bad", [[0, 1, 0], [0, 1, 0, 1, 0, 0.5], [0, -2, 0, 1, 1, 1]])
def test_bad_clusterer_output_is_refused(bad):
    data = make_data(
        np.arange(6.0)[:, None],
        np.arange(6.0)[:, None, None] * np.ones((6, N, NU)),
        np.arange(6.0),
    )
    with pytest.raises(ValueError, match="fit_predict"):
        SupervisedClustering(clusterer=_FixedLabels(bad)).fit(data)


# --------------------------------------------------------------------------- ScenarioSet


def test_scenario_set_validation():
    ok = dict(w=[[1.0], [2.0]], weights=[0.25, 0.75], var_cost=[0.0, 1.0], var_g=np.zeros((2, 0)))
    sc = ScenarioSet(**ok)
    assert sc.n == 2 and sc.labels is None
    for field, value, match in [
        ("weights", [0.5, 0.6], "sum to 1"),
        ("weights", [1.0, 0.0], "> 0"),
        ("var_cost", [0.0, -1e-3], ">= 0"),
        ("var_g", [[0.0], [-1.0]], ">= 0"),
        ("var_g", np.zeros((3, 1)), "disagree"),
        ("weights", [1.0], "disagree"),
        ("w", [[np.nan], [1.0]], "finite"),
        ("w", [1.0, 2.0], "2-D"),
        ("labels", [0, 2, 1], r"\[-1, 1\]"),
        ("labels", [0, 0.5], "integers"),
    ]:
        with pytest.raises(ValueError, match=match):
            ScenarioSet(**{**ok, field: value})
    with pytest.raises(ValueError, match="n >= 1"):
        ScenarioSet(w=np.zeros((0, 1)), weights=[], var_cost=[], var_g=np.zeros((0, 0)))
    assert ScenarioSet(**ok, labels=[-1, 1, 0]).labels.tolist() == [-1, 1, 0]


# --------------------------------------------------------------------------- baselines


def ten_samples():
    rng = np.random.default_rng(11)
    return make_data(rng.normal(size=(20, 3)), rng.normal(size=(20, N, NU)), rng.normal(size=20))


def test_all_scenarios():
    data = ten_samples()
    sc = all_scenarios(data)
    assert sc.n == 20
    np.testing.assert_array_equal(sc.w, data.w)
    np.testing.assert_allclose(sc.weights, np.full(20, 1 / 20))
    np.testing.assert_array_equal(sc.var_cost, np.zeros(20))
    assert sc.var_g.shape == (20, 0)
    np.testing.assert_array_equal(sc.labels, np.arange(20))


def test_random_scenarios_draws_distinct_samples():
    data = ten_samples()
    sc = random_scenarios(data, 5, np.random.default_rng(0))
    assert sc.n == 5
    np.testing.assert_allclose(sc.weights, np.full(5, 0.2))
    np.testing.assert_array_equal(sc.var_cost, np.zeros(5))
    chosen = np.flatnonzero(sc.labels >= 0)
    assert chosen.size == 5  # distinct samples
    np.testing.assert_array_equal(sc.w, data.w[chosen])
    np.testing.assert_array_equal(sc.labels[chosen], np.arange(5))
    assert np.unique(sc.w, axis=0).shape[0] == 5


def test_random_scenarios_reproducible_and_seed_dependent():
    data = ten_samples()
    a = random_scenarios(data, 5, np.random.default_rng(123))
    b = random_scenarios(data, 5, np.random.default_rng(123))
    c = random_scenarios(data, 5, np.random.default_rng(124))
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.w, b.w)
    assert not np.array_equal(a.labels, c.labels)


def test_random_scenarios_uses_all_when_asked_for_more():
    data = ten_samples()
    sc = random_scenarios(data, 50, np.random.default_rng(0))
    assert sc.n == 20
    np.testing.assert_array_equal(sc.w, data.w)


@pytest.mark.parametrize("rng", [0, np.random.RandomState(0), None])
def test_random_scenarios_needs_a_generator(rng):
    with pytest.raises(TypeError, match="Generator"):
        random_scenarios(ten_samples(), 3, rng)


@pytest.mark.parametrize(("n", "exc"), [(0, ValueError), (1.5, TypeError)])
def test_random_scenarios_bad_n(n, exc):
    with pytest.raises(exc, match="n "):
        random_scenarios(ten_samples(), n, np.random.default_rng(0))


def test_solver_round_off_on_a_bound_is_not_a_feature():
    """An input every sample holds on its bound (up to ~1e-7 of solver tolerance) must
    not split the clusters: only the input that really differs may."""
    rng = np.random.default_rng(0)
    n = 40
    group = np.repeat([0, 1], n // 2)
    u = np.zeros((n, 10, 2))
    u[:, :, 0] = 5.0 - rng.uniform(0, 5e-7, (n, 10))  # on its upper bound, solver noise
    u[:, 0, 1] = np.where(group == 1, 0.9, 0.1) + rng.uniform(0, 1e-3, n)
    data = BufferData(
        w=rng.normal(size=(n, 2)),
        u=u,
        cost=np.full(n, 3.0),
        g=np.zeros((n, 0)),
        batch=np.zeros(n, dtype=int),
        t=np.zeros(n),
    )
    labels = SupervisedClustering(2).fit(data).labels_
    assert adjusted_rand_score(group, labels) == 1.0
