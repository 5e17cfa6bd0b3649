"""The paper's experiment: the presets behave as REPRODUCTION.md reports, and `reproduce` runs."""

from __future__ import annotations

import json

import matplotlib.image as mpimg
import numpy as np
from click.testing import CliRunner

from snmpc._experiment import (
    PRESETS,
    make_problem,
    patient_parameters,
    preset_settings,
    run_closed_loop,
)
from snmpc.cli import main


def _pair(preset: str, days: float):
    settings = preset_settings(preset, days=days)
    w = patient_parameters(make_problem(settings), None, settings.sigma)
    return {c: run_closed_loop(settings, c, w, seed=1) for c in ("nominal", "clustered")}


def test_paper_preset_makes_the_clustered_mpc_cautious_and_the_nominal_one_not():
    runs = _pair("paper", days=6.0)
    nominal, clustered = runs["nominal"], runs["clustered"]
    # the nominal MPC drives x2 onto its bound with chemotherapy from the start ...
    assert nominal["x"].values[:, 1].min() < 0.06
    assert nominal["u"].values[:5, 1].min() > 0.9
    # ... the stochastic one keeps a margin and gives (much) less chemotherapy
    assert clustered["x"].values[:, 1].min() > 0.1
    assert clustered["u"].values[:, 1].sum() < 0.2 * nominal["u"].values[:, 1].sum()
    assert clustered["info_max_margin"].values.max() > 0.0
    assert bool(clustered["success"].all()) and bool(nominal["success"].all())


def test_literal_preset_lets_both_controllers_ignore_the_bound():
    runs = _pair("literal", days=4.0)
    for run in runs.values():
        assert run["x"].values[:, 1].min() < 0.05  # already below the bound by day 4
        assert run["u"].values[:, 1].min() > 0.99  # full chemotherapy throughout
    np.testing.assert_allclose(
        runs["nominal"]["u"].values, runs["clustered"]["u"].values, atol=1e-3
    )


def test_presets_only_change_what_they_name():
    literal = preset_settings("literal").to_dict()
    for name, changes in PRESETS.items():
        d = preset_settings(name).to_dict()
        changed = {k for k in d if d[k] != literal[k]}
        assert changed == set(changes), name


def test_reproduce_quick_writes_summary_runs_and_report(tmp_path):
    out = tmp_path / "rq"
    res = CliRunner().invoke(
        main, ["reproduce", "--quick", "--out", str(out), "--jobs", "1", "--no-progress"]
    )
    assert res.exit_code == 0, res.output
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["controllers"]) == {"nominal", "clustered"}
    assert summary["settings"]["rho"] == PRESETS["paper"]["rho"]  # the default preset
    for figures in summary["controllers"].values():
        assert figures["n_runs"] == 4
    assert len(list((out / "runs").glob("*/*.nc"))) == 8
    report = (out / "report" / "report.md").read_text()
    assert "| clustered |" in report and "| nominal |" in report
    for png in (out / "report").glob("*.png"):
        assert mpimg.imread(png).size > 0
