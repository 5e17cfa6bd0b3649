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
    shared = json.loads(ds.attrs["sweep"])["shared"]
    for point in Grid(GRID).points():
        folder = tmp_path / "points" / Grid.folder(point)
        for name in ("clustered", "nominal"):
            # a controller the grid does not touch ran once: its figures stand everywhere
            source = shared.get(Grid.folder(point), {}).get(name, Grid.folder(point))
            at = tmp_path / "points" / source
            s = json.loads((at / "summary.json").read_text())["controllers"][name]
            here = ds.sel(point).sel(controller=name)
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


# --------------------------------------------------------------------- shared runs


@pytest.mark.parametrize("name", sorted(STUDIES))
def test_a_controller_runs_once_where_the_grid_does_not_touch_its_settings(name):
    from snmpc.experiment._sweep import _plan, settings_apart

    study = STUDIES[name]
    # full has no clusters; random draws n_clusters samples; nominal samples nothing
    assert "n_clusters" in settings_apart(study, "full")
    assert "n_clusters" not in settings_apart(study, "random")
    assert {"n_clusters", "n_samples"} <= settings_apart(study, "nominal")
    for setting in ("duration", "horizon", "eps_g", "violation_tol", "certify_samples"):
        assert setting not in settings_apart(study, "nominal"), setting
    # a variant of a class, or a controller of one's own, may read any setting
    assert settings_apart(study, "nominal_linear") == frozenset()
    runs_at, shared = _plan(study, Grid(GRID), ["full", "clustered", "nominal"])
    assert runs_at == {
        "n_clusters=1,n_samples=3": ["full", "clustered", "nominal"],
        "n_clusters=1,n_samples=4": ["full", "clustered"],
        "n_clusters=2,n_samples=3": ["clustered"],
        "n_clusters=2,n_samples=4": ["clustered"],
    }
    assert shared["n_clusters=2,n_samples=4"] == {
        "full": "n_clusters=1,n_samples=4",
        "nominal": "n_clusters=1,n_samples=3",
    }


def test_a_controller_of_ones_own_runs_at_every_point():
    from snmpc.experiment._sweep import _plan, settings_apart

    study = cancer.experiment()  # its 'constant' policy is the experiment's own
    assert "constant" in study.controllers and settings_apart(study, "constant") == frozenset()
    runs_at, shared = _plan(study, Grid({"n_clusters": (1, 2)}), ["constant"])
    assert runs_at == {"n_clusters=1": ["constant"], "n_clusters=2": ["constant"]}
    assert shared == {}


def test_a_shared_controller_has_the_runs_it_would_have_had(tmp_path, study, monkeypatch):
    import pandas as pd

    from snmpc.experiment import run_campaign

    ran = []
    real = Experiment.run

    def counted(self, controller, index=None, **kw):
        ran.append((getattr(controller, "name", controller), self.n_samples))
        return real(self, controller, index, **kw)

    monkeypatch.setattr(Experiment, "run", counted)
    grid = {"n_samples": (3, 4)}
    ds = run_sweep(study, grid, ["nominal"], 2, tmp_path / "s", progress=False)
    assert ran == [("nominal", 3), ("nominal", 3)]  # once, at the first point
    assert not (tmp_path / "s" / "points" / "n_samples=4").exists()
    assert json.loads(ds.attrs["sweep"])["shared"] == {"n_samples=4": {"nominal": "n_samples=3"}}
    # run at the second point on its own, it gives the runs the sweep shared
    run_campaign(study.replace(n_samples=4), ["nominal"], 2, tmp_path / "alone", progress=False)
    timing = lambda t: t.drop(columns=[c for c in t.columns if "_ms_" in c or "startup" in c])  # noqa: E731
    pd.testing.assert_frame_equal(
        timing(pd.read_csv(tmp_path / "alone" / "runs.csv")),
        timing(pd.read_csv(tmp_path / "s" / "points" / "n_samples=3" / "runs.csv")),
    )
    figures = ds.sel(controller="nominal")
    assert float(figures["closed_loop_cost_median"].sel(n_samples=4)) == float(
        figures["closed_loop_cost_median"].sel(n_samples=3)
    )


# --------------------------------------------------------------------- the rule in words


def test_a_point_without_a_yardstick_says_so_in_words():
    # full failed at every point, and no point meets the violation bound
    ds = _synthetic(upper=[0.3, 0.4, 0.5], cost=[794.4, 800, 810], ms=[1, 2, 3],
                    ref_cost=[np.nan] * 3)  # fmt: skip
    ev = recommend(ds, eps=0.1)["evidence"]["n_clusters=1"]
    assert "no full-scenario reference at this point" in ev["text"]
    assert "nan" not in ev["text"].lower() and "794.4" in ev["text"]
    # no full in the sweep at all
    alone = _synthetic(upper=[0.3, 0.4, 0.5], cost=[794.4, 800, 810], ms=[1, 2, 3])
    text = recommend(alone, eps=0.1)["evidence"]["n_clusters=1"]["text"]
    assert "no full-scenario reference in the sweep" in text and "nan" not in text.lower()
    # with a reference the comparison is given, with whose cost it is
    ds = _synthetic(upper=[0.05] * 3, cost=[1.0, 1.2, 1.04], ms=[1, 2, 3], ref_cost=[1.0] * 3)
    text = recommend(ds, eps=0.1)["evidence"]["n_clusters=2"]["text"]
    assert "cost 1.2 vs 1 (full's: too high)" in text
    # a reference missing at one point only: the best passing point is the yardstick there
    ds = _synthetic(upper=[0.05] * 3, cost=[1.0, 1.2, 1.04], ms=[1, 2, 3],
                    ref_cost=[1.0, np.nan, 1.0])  # fmt: skip
    text = recommend(ds, eps=0.1)["evidence"]["n_clusters=2"]["text"]
    assert "the best passing point's; no full-scenario reference at this point" in text
    # without full in the sweep the rule says whose cost it is; each point does too
    alone = _synthetic(upper=[0.05] * 3, cost=[1.0, 1.2, 1.04], ms=[1, 2, 3])
    text = recommend(alone, eps=0.1)["evidence"]["n_clusters=2"]["text"]
    assert "cost 1.2 vs 1 (the best passing point's: too high)" in text


def test_the_tradeoff_labels_every_point_with_its_swept_values(tmp_path, monkeypatch):
    import matplotlib.axes

    ds = _synthetic([0.1, 0.2, 0.3], [1, 2, 3], [1, 2, 3], ref_cost=[5, 5, 5])
    ds["violation_rate"] = ds["violation_rate_ci95_high"] / 2
    texts = []
    annotate = matplotlib.axes.Axes.annotate

    def record(self, text, *args, **kwargs):
        texts.append(text)
        return annotate(self, text, *args, **kwargs)

    monkeypatch.setattr(matplotlib.axes.Axes, "annotate", record)
    plot_sweep(ds, tmp_path)
    assert "clustered, n_clusters=2" in texts
    # the full controller at the same place for every point: one label for them all
    assert "full, n_clusters=1\nfull, n_clusters=2\nfull, n_clusters=3" in texts


# --------------------------------------------------------------------- a folder in use

#: The small tanks study of the sweeps above, on the command line.
TANKS = ["tanks", "--duration", "8", "--buffer-batches", "1", "--set", "certify_samples=10"]


def _snapshot(folder):
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != ".snmpc.lock"
    }


def _campaign_in_point(out):
    """A campaign holds the folder of a point, as one run into it directly would."""
    from contextlib import ExitStack

    from snmpc.experiment._storage import folder_lock

    stack = ExitStack()
    stack.enter_context(folder_lock(out / "points" / "n_clusters=1", "snmpc campaign"))
    return stack, "grid point n_clusters=1: ", "is in use by snmpc campaign"


def _other_study_in_new_point(out):
    """The grid's new point already holds a campaign of another study."""
    from contextlib import ExitStack

    res = CliRunner().invoke(main, [
        "campaign", *TANKS, "--duration", "4", "--controllers", "clustered", "--runs", "1",
        "--no-progress", "--set", "n_clusters=3", "--out", str(out / "points" / "n_clusters=3"),
    ])  # fmt: skip
    assert res.exit_code == 0, res.output
    return ExitStack(), "grid point n_clusters=3: ", "differs from the given one in duration"


@pytest.mark.parametrize(
    "fault",
    [_campaign_in_point, _other_study_in_new_point],
    ids=["point in use", "point of another study"],
)
def test_a_larger_sweep_refused_at_a_point_leaves_the_sweep_as_it_was(tmp_path, fault):
    out = tmp_path / "s"

    def sweep(values: str, *more: str):
        return CliRunner().invoke(main, [
            "sweep", *TANKS, "--grid", f"n_clusters={values}", "--controllers", "clustered",
            "--runs", "1", "--no-progress", "--out", str(out), *more,
        ])  # fmt: skip

    assert sweep("1,2").exit_code == 0
    held, where, message = fault(out)
    before = _snapshot(out)
    with held:
        res = sweep("1,2,3", "--resume")
    assert res.exit_code != 0 and where in res.output and message in res.output, res.output
    assert "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1
    assert _snapshot(out) == before
    # the description and the dataset still agree: the sweep of before
    assert json.loads((out / "sweep.json").read_text())["grid"] == {"n_clusters": [1, 2]}
    assert load_sweep(out)["n_clusters"].values.tolist() == [1, 2]


@pytest.mark.parametrize(
    "backend, match",
    [
        ({"jobs": 0}, "jobs must be >= 1"),
        ({"scheduler": "tcp://127.0.0.1:1", "dask_local": 2}, "at most one"),
        ({"dask_local": 2, "jobs": 2}, "jobs applies to the joblib backend only"),
    ],
    ids=["jobs 0", "two backends", "jobs with dask"],
)
def test_a_bad_backend_is_refused_before_the_sweep_is_described(tmp_path, backend, match):
    out = tmp_path / "s"
    run_sweep(STUDIES["tanks"], {"n_clusters": [1]}, ["nominal"], 1, out, progress=False)
    before = _snapshot(out)
    with pytest.raises(ValueError, match=match):
        run_sweep(STUDIES["tanks"], {"n_clusters": [1, 2]}, ["nominal"], 1, out, resume=True,
                  progress=False, **backend)  # fmt: skip
    assert _snapshot(out) == before
