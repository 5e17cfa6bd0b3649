"""n_samples="auto": the batch size of each update, from how stable the clustering is.

The policy is checked on its own (the stability index, the steps, the bounds, the
budget) and in closed loop on the drug-delivery and the tanks studies.
"""

from __future__ import annotations

import numpy as np
import pytest

import snmpc
from snmpc import ClusteredMPC, simulate
from snmpc.clustering import AdaptiveSampleSize, BatchStats, BufferData, ScenarioSet
from snmpc.examples import cancer, tanks


def _buffer(times, sizes):
    t = np.concatenate([np.full(n, ti, dtype=float) for ti, n in zip(times, sizes, strict=True)])
    n = t.size
    return BufferData(
        w=np.zeros((n, 1)), u=np.zeros((n, 2, 1)), cost=np.zeros(n), g=np.zeros((n, 0)),
        batch=np.concatenate([np.full(k, i) for i, k in enumerate(sizes)]), t=t,
    )  # fmt: skip


def _labelled(labels):
    labels = np.asarray(labels)
    k = labels.max() + 1
    return ScenarioSet(
        w=np.zeros((k, 1)), weights=np.full(k, 1 / k), var_cost=np.zeros(k),
        var_g=np.zeros((k, 0)), labels=labels,
    )  # fmt: skip


STATS = BatchStats(iterations_mean=10.0, solve_time_sum=0.01, n_missed=0.0)


def test_stable_clusterings_shrink_the_batch_and_unstable_ones_grow_it():
    policy = AdaptiveSampleSize(10, 50, start=20)
    first = _buffer([0.0, 1.0], [4, 4])
    assert policy.update(first, _labelled([0, 0, 1, 1, 0, 0, 1, 1]), STATS) == 20
    assert np.isnan(policy.stability)  # nothing seen twice yet
    # the batch of t=1 is shared; labelled alike (up to renaming): stable
    second = _buffer([1.0, 2.0], [4, 4])
    assert policy.update(second, _labelled([1, 1, 0, 0, 0, 1, 0, 1]), STATS) == 13
    assert policy.stability == pytest.approx(1.0)
    # the batch of t=2 regrouped: unstable
    third = _buffer([2.0, 3.0], [4, 4])
    assert policy.update(third, _labelled([0, 0, 1, 1, 0, 1, 0, 1]), STATS) == 20
    assert policy.stability < 0.8
    policy.reset()
    assert policy.n == 20 and np.isnan(policy.stability)


def test_the_batch_stays_inside_its_bounds_and_its_budget():
    policy = AdaptiveSampleSize(10, 30, start=30, grow=4.0)
    unstable = [_labelled([0, 1, 0, 1]), _labelled([0, 0, 1, 1])]
    for k in range(4):
        data = _buffer([float(k), float(k + 1)], [2, 2])
        policy.update(data, unstable[k % 2], STATS)
        assert 10 <= policy.n <= 30
    assert policy.n == 30
    # 10 iterations a sample at 0.1 ms: 1 ms a sample, 15 fit in 15 ms
    budget = AdaptiveSampleSize(10, 50, start=40, budget_ms=15.0, iteration_ms=0.1)
    assert budget.update(None, _labelled([0, 1]), STATS) == 15
    tight = AdaptiveSampleSize(10, 50, start=40, budget_ms=1.0, iteration_ms=0.1)
    assert tight.update(None, _labelled([0, 1]), STATS) == 10  # never below low


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"low": 20, "high": 10}, "low=20 exceeds high=10"),
        ({"start": 60}, r"start=60 is outside \[low=10, high=50\]"),
        ({"grow": 1.0}, "grow must be > 1"),
        ({"unstable": 0.9, "stable": 0.5}, "need 0 < unstable <= stable <= 1"),
        ({"budget_ms": 5.0}, "budget_ms=5.0 on the simulated clock needs iteration_ms"),
    ],
)
def test_bad_settings_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        AdaptiveSampleSize(**kwargs)


def _study(name):
    if name == "cancer":
        return cancer.experiment(preset="paper").replace(
            duration=16.0, solver="fast", certify_samples=0, buffer_batches=3
        )
    return tanks.experiment(duration=40.0).replace(
        solver="fast", certify_samples=0, buffer_batches=3
    )


@pytest.mark.parametrize("model", ["cancer", "tanks"])
def test_auto_records_its_choice_and_does_not_depend_on_the_workers(model):
    e = _study(model).replace(n_samples="auto", n_samples_bounds=(6, 24))
    runs = [e.run("clustered", 0, n_jobs=n) for n in (1, 2)]
    n = runs[0]["info_n_samples"].values
    assert n[0] == 6 and np.all((n >= 6) & (n <= 24))
    assert len(np.unique(n)) > 1  # it moved
    stability = runs[0]["info_cluster_stability"].values
    assert np.isnan(stability[0]) and np.all(np.isfinite(stability[1:]))
    for key in ("x", "u", "info_n_samples", "info_cluster_stability"):
        np.testing.assert_array_equal(runs[0][key].values, runs[1][key].values)


def test_auto_in_async_mode_is_the_synchronous_controller(predictor_plant):
    e = _study("tanks").replace(n_samples="auto", n_samples_bounds=(6, 24))
    out = {}
    for mode in ("sync", "async"):
        ctrl = e.replace(mode=mode).controller("clustered", n_jobs=2)
        try:
            run = simulate(ctrl, predictor_plant(e.problem), e.initial_state(0), n_steps=12, seed=1)
        finally:
            ctrl.close()
        out[mode] = run
    for key in ("info_n_samples", "info_cluster_stability"):
        np.testing.assert_array_equal(out["sync"][key].values, out["async"][key].values)
    np.testing.assert_allclose(out["async"]["x"].values, out["sync"]["x"].values, rtol=1e-9)


def test_auto_is_a_setting_of_the_experiment_and_the_command_line():
    e = _study("tanks")
    with pytest.raises(ValueError, match="n_samples must be an integer or 'auto', got 'many'"):
        ClusteredMPC(e.problem, sampler=e.sampler, n_samples="many")
    with pytest.raises(ValueError, match="n_clusters=8 exceeds the buffer size"):
        e.replace(n_samples="auto", n_samples_bounds=(2, 20), buffer_batches=1, n_clusters=8)
    with pytest.raises(TypeError, match="n_samples_bounds must be a pair"):
        e.replace(n_samples="auto", n_samples_bounds=5)
    with pytest.raises(ValueError, match="budget_ms=3.0 on the simulated clock"):
        e.replace(n_samples="auto", sample_budget_ms=3.0)
    ctrl = e.replace(n_samples="auto", n_samples_bounds=(5, 9)).controller("clustered")
    assert (ctrl.sample_size.low, ctrl.sample_size.high, ctrl.n_samples) == (5, 9, 5)
    assert "n_samples_bounds" not in e.to_dict()
    from click.testing import CliRunner

    from snmpc.cli import main

    res = CliRunner().invoke(main, ["campaign", "tanks", "--n-samples", "some", "--out", "x"])
    assert res.exit_code != 0 and "expected an integer or 'auto', got 'some'" in res.output
    assert isinstance(snmpc.clustering.AdaptiveSampleSize(), AdaptiveSampleSize)


def test_a_sweep_compares_auto_with_fixed_sample_sizes(tmp_path):
    import xarray as xr
    from click.testing import CliRunner

    from snmpc.cli import main

    out = tmp_path / "sweep"
    args = ["sweep", "tanks", "--duration", "6", "--controllers", "clustered",
            "--grid", "n_samples=4,auto", "--set", "n_samples_bounds=(4,8)", "--runs", "2",
            "--no-progress", "--out", str(out)]  # fmt: skip
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    assert "n_samples=auto clustered: violation_rate" in res.output
    with xr.open_dataset(out / "sweep.nc") as ds:
        assert [str(v) for v in ds["n_samples"].values] == ["4", "auto"]
        assert np.all(np.isfinite(ds["closed_loop_cost_median"].values))
