"""Sweeps: a campaign per grid point, paired plants, one dataset, a selection rule.

On the cancer example and the tanks: the dataset holds each point's campaign summary,
run k has the same plant at every point, a resumed sweep computes nothing again, bad
grids are refused before anything is written, and the selection rule picks the first
point that meets all three of its conditions (and says why the others do not).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import xarray as xr
from click.testing import CliRunner

from snmpc import Experiment
from snmpc.cli import main
from snmpc.examples import cancer, tanks
from snmpc.experiment._stats import rate_interval
from snmpc.experiment._storage import read_run, run_path
from snmpc.experiment._sweep import (
    SWEEP_FILE,
    Grid,
    _pareto,
    load_sweep,
    plot_sweep,
    recommend,
    run_sweep,
    runs_to_show,
)

STUDIES = {
    "cancer": cancer.experiment().replace(duration=2.0, buffer_batches=1, certify_samples=10),
    "tanks": tanks.experiment().replace(duration=8.0, buffer_batches=1, certify_samples=10),
}
GRID = {"n_clusters": (1, 2), "n_samples": (3, 4)}


@pytest.fixture(params=sorted(STUDIES))
def study(request) -> Experiment:
    return STUDIES[request.param]


def test_a_sweep_is_one_paired_campaign_per_point(tmp_path, study):
    ds = run_sweep(study, GRID, ["clustered", "nominal"], 2, tmp_path, progress=False)
    assert ds["violation_rate"].dims == ("n_clusters", "n_samples", "controller")
    assert ds["n_clusters"].values.tolist() == [1, 2]
    assert ds["controller"].values.tolist() == ["clustered", "nominal"]
    assert xr.testing.assert_identical(load_sweep(tmp_path), ds) is None
    for point in Grid(GRID).points():
        folder = tmp_path / "points" / Grid.folder(point)
        summary = json.loads((folder / "summary.json").read_text())["controllers"]
        for name in ("clustered", "nominal"):
            here = ds.sel(point).sel(controller=name)
            s = summary[name]
            assert float(here["closed_loop_cost_median"]) == pytest.approx(
                s["closed_loop_cost_median"]
            )
            assert float(here["violation_rate_ci95_high"]) == s["violation_rate_ci95"][1]
            assert float(here["n_runs"]) == 2
        # the same plant for run k at every point
        for k in range(2):
            w = read_run(run_path(folder, "clustered", k))["w_true"].values
            first = tmp_path / "points" / Grid.folder(Grid(GRID).points()[0])
            np.testing.assert_array_equal(w, read_run(run_path(first, "nominal", k))["w_true"])
    # the nominal controller does not depend on n_clusters or n_samples
    cost = ds["closed_loop_cost_median"].sel(controller="nominal").values
    np.testing.assert_allclose(cost, cost.flat[0])


def test_a_resumed_sweep_computes_nothing_again(tmp_path, monkeypatch):
    study = STUDIES["tanks"]
    first = run_sweep(study, GRID, ["nominal"], 1, tmp_path, progress=False)

    def boom(*args, **kwargs):
        raise AssertionError("a stored run was computed again")

    monkeypatch.setattr(Experiment, "run", boom)
    again = run_sweep(study, GRID, ["nominal"], 1, tmp_path, resume=True, progress=False)
    xr.testing.assert_identical(first.drop_vars("startup_s_total", errors="ignore"),
                                again.drop_vars("startup_s_total", errors="ignore"))  # fmt: skip


@pytest.mark.parametrize(
    "grid, match",
    [
        ({}, "at least one setting"),
        ({"problem": (1,)}, "cannot sweep 'problem'"),
        ({"n_clusters": ()}, "has no value"),
        ({"n_clusters": (2, 2)}, "repeats a value"),
        ({"n_clusters": (1, 0)}, "n_clusters=0"),
    ],
)
def test_bad_grids_are_refused_before_anything_is_written(tmp_path, grid, match):
    out = tmp_path / "sweep"
    with pytest.raises(ValueError, match=match):
        run_sweep(STUDIES["tanks"], grid, ["nominal"], 1, out, progress=False)
    assert not out.exists()


def test_another_sweep_in_the_same_folder_is_refused(tmp_path):
    run_sweep(STUDIES["tanks"], {"n_clusters": (1,)}, ["nominal"], 1, tmp_path, progress=False)
    with pytest.raises(ValueError, match="holds another sweep"):
        run_sweep(STUDIES["tanks"], {"n_clusters": (2,)}, ["nominal"], 1, tmp_path,
                  progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="another seed"):
        run_sweep(STUDIES["tanks"], {"n_clusters": (1,)}, ["nominal"], 1, tmp_path, seed=3,
                  progress=False)  # fmt: skip


def _synthetic(upper, cost, ms, ref_cost=None):
    """A sweep dataset over n_clusters = 1, 2, 3 (clustered, and full when ref_cost)."""
    names = ["clustered"] + (["full"] if ref_cost is not None else [])
    cols = [np.array(x, float) for x in (upper, cost, ms)]
    if ref_cost is not None:
        ref = [np.zeros(3), np.array(ref_cost, float), np.full(3, 50.0)]
        cols = [np.stack([a, b], axis=1) for a, b in zip(cols, ref, strict=True)]
    else:
        cols = [a[:, None] for a in cols]
    dims = ("n_clusters", "controller")
    return xr.Dataset(
        {
            "step_violation_rate_max_ci95_high": (dims, cols[0]),
            "violation_rate_ci95_high": (dims, cols[0]),
            "closed_loop_cost_median": (dims, cols[1]),
            "update_ms_mean": (dims, cols[2]),
        },
        coords={"n_clusters": [1, 2, 3], "controller": names},
    )


def test_the_rule_picks_the_first_point_meeting_all_three_conditions():
    ds = _synthetic(
        upper=[0.3, 0.08, 0.05], cost=[1.0, 1.2, 1.04], ms=[5, 10, 20], ref_cost=[1.0] * 3
    )
    pick = recommend(ds, eps=0.1)
    assert pick["point"] == {"n_clusters": 3}  # 1 violates too often, 2 costs too much
    ev = pick["evidence"]
    assert not ev["n_clusters=1"]["violations_ok"] and ev["n_clusters=1"]["cost_ok"]
    assert ev["n_clusters=2"]["violations_ok"] and not ev["n_clusters=2"]["cost_ok"]
    assert ev["n_clusters=3"]["passes"]
    assert recommend(ds, eps=0.1, cost_within=0.25)["point"] == {"n_clusters": 2}
    assert recommend(ds, eps=0.1, budget_ms=15)["point"] is None
    assert recommend(ds, eps=0.04)["point"] is None
    # without the full controller the yardstick is the best point passing rule 1
    alone = _synthetic(upper=[0.3, 0.08, 0.05], cost=[1.0, 1.2, 1.04], ms=[5, 10, 20])
    pick = recommend(alone, eps=0.1)
    assert pick["point"] == {"n_clusters": 3} and "best passing point" in pick["rule"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"eps": 0}, "eps"),
        ({"eps": 0.1, "cost_within": -1}, "cost_within"),
        ({"eps": 0.1, "budget_ms": 0}, "budget_ms"),
        ({"eps": 0.1, "criterion": "mean"}, "criterion"),
        ({"eps": 0.1, "controller": "nominal"}, "no controller 'nominal'"),
    ],
)
def test_the_rule_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        recommend(_synthetic([0.1] * 3, [1] * 3, [1] * 3), **kwargs)


@pytest.mark.parametrize("eps", [0.2, 0.1, 0.05])
def test_runs_to_show_is_where_no_violation_first_passes(eps):
    n = runs_to_show(eps)
    assert rate_interval(0, n)[1] <= eps < rate_interval(0, n - 1)[1]


def test_pareto_keeps_the_points_no_other_beats():
    v = np.array([[0.0, 2.0, 1.0], [0.1, 1.0, 1.0], [0.1, 2.0, 1.0], [np.nan, 0.0, 0.0]])
    assert _pareto(v).tolist() == [True, True, False, False]


def test_the_command_line_sweeps_plots_and_recommends(tmp_path):
    out = tmp_path / "sw"
    res = CliRunner().invoke(main, [
        "sweep", "tanks", "--grid", "n_clusters=1,2", "--controllers", "clustered,full",
        "--runs", "2", "--duration", "6", "--buffer-batches", "1", "--set", "n_samples=3",
        "--set", "certify_samples=10", "--out", str(out), "--recommend", "--no-progress",
    ])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "recommended: none of the points meets the rule" in res.output
    assert f"{runs_to_show(0.1)} runs are needed" in res.output
    assert (out / SWEEP_FILE).is_file()
    assert (out / "figures" / "sweep_tradeoff.png").stat().st_size > 1000
    bad = CliRunner().invoke(main, ["sweep", "tanks", "--grid", "horizon_x=1", "--out",
                                    str(tmp_path / "b")])  # fmt: skip
    assert bad.exit_code == 1 and "cannot sweep 'horizon_x'" in bad.output
    assert not (tmp_path / "b").exists()


def test_plot_sweep_draws_every_figure_against_every_parameter(tmp_path):
    ds = _synthetic([0.1, 0.2, 0.3], [1, 2, 3], [1, 2, 3], ref_cost=[1, 1, 1])
    ds["violation_rate"] = ds["violation_rate_ci95_high"] / 2
    files = plot_sweep(ds, tmp_path)
    names = sorted(p.name for p in files)
    assert "sweep_tradeoff.png" in names
    assert "sweep_closed_loop_cost_median_vs_n_clusters.png" in names


def test_the_smallest_point_is_picked_whatever_the_listed_order():
    ds = _synthetic(upper=[0.05] * 3, cost=[1.0] * 3, ms=[1, 2, 3], ref_cost=[1.0] * 3)
    ds = ds.assign_coords(n_clusters=[3, 1, 2])
    assert recommend(ds, eps=0.1)["point"] == {"n_clusters": 1}


def test_a_point_without_a_cost_does_not_block_the_others():
    ds = _synthetic(upper=[0.05] * 3, cost=[np.nan, 1.0, 1.0], ms=[1, 2, 3])
    assert recommend(ds, eps=0.1)["point"] == {"n_clusters": 2}


@pytest.mark.parametrize("values", [((0.0, 1.0),), ({"a": 1},)])
def test_a_grid_takes_scalar_values_only(values):
    with pytest.raises(ValueError, match="not a number or a string"):
        Grid({"u_prev": values})


def test_grid_values_from_numpy_and_distinct_floats_get_distinct_folders():
    grid = Grid({"eps_g": np.array([0.1234567, 0.1234568])})
    assert grid.axes["eps_g"] == (0.1234567, 0.1234568)
    assert len({Grid.folder(p) for p in grid.points()}) == 2


def test_an_interrupted_sweep_leaves_no_dataset_behind(tmp_path, monkeypatch):
    import snmpc.experiment._sweep as sweep_module

    run_sweep(STUDIES["tanks"], {"n_clusters": (1,)}, ["nominal"], 1, tmp_path, progress=False)
    assert (tmp_path / SWEEP_FILE).is_file()
    calls = []

    def interrupted(*args, **kwargs):
        calls.append(1)
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep_module, "run_campaign", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(STUDIES["tanks"], {"n_clusters": (1, 2)}, ["nominal"], 1, tmp_path,
                  resume=True, progress=False)  # fmt: skip
    assert calls and not (tmp_path / SWEEP_FILE).exists()


def test_the_command_line_splits_text_values():
    from snmpc.cli import _grid

    assert _grid(("margin=paper,cantelli", "n_clusters=3")) == {
        "margin": ("paper", "cantelli"),
        "n_clusters": (3,),
    }


def test_bad_rule_arguments_stop_the_command_before_the_sweep(tmp_path):
    out = tmp_path / "sw"
    res = CliRunner().invoke(main, ["sweep", "tanks", "--grid", "n_clusters=1", "--out",
                                    str(out), "--recommend", "--eps", "2"])  # fmt: skip
    assert res.exit_code == 1 and "eps must be in (0, 1), got 2.0" in res.output
    assert not out.exists()
