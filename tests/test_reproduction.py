"""The paper's experiment: the presets behave as REPRODUCTION.md reports, the stored study
is reproduced run for run, and `reproduce` runs."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
from click.testing import CliRunner

from snmpc.cli import main
from snmpc.examples import cancer
from snmpc.experiment import run_campaign

ROOT = Path(__file__).resolve().parents[1]
#: The 100-patient study of the `paper` preset made by `snmpc reproduce --out paper`.
STORED = ROOT / "docs" / "reproduction" / "paper" / "runs.csv"


def _pair(preset: str, days: float):
    study = cancer.experiment(preset=preset).replace(duration=days)
    return {c: study.run(c, None, seed=1) for c in ("nominal", "clustered")}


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
    literal = cancer.experiment(preset="literal")
    base = {**literal.to_dict(), **literal.parameters}
    for name, changes in cancer.PRESETS.items():
        e = cancer.experiment(preset=name)
        d = {**e.to_dict(), **e.parameters}
        changed = {k for k in d if d[k] != base[k]} - {"preset", "problem", "parameters"}
        assert changed == set(changes), name
    # an explicit value beats the preset's
    assert cancer.experiment(preset="paper", u_weights=(1.0, 1.0)).parameters["u_weights"] == [
        1.0,
        1.0,
    ]


def test_the_stored_paper_study_is_reproduced_run_for_run(tmp_path):
    # The first patients of the 100-patient study in docs/reproduction/paper, made by the
    # version before the experiment layer existed: every figure but the timings is equal,
    # to the last digit, so the restructuring changed no result.
    n = 8
    run_campaign(cancer.experiment(preset="paper"), ["nominal", "clustered"], n, tmp_path,
                 progress=False)  # fmt: skip
    new = pd.read_csv(tmp_path / "runs.csv")
    old = pd.read_csv(STORED).rename(columns={"patient": "run"})
    old = old[old.run < n].reset_index(drop=True)
    columns = [c for c in old.columns if "_ms_" not in c and c != "error"]
    assert {"violated", "max_violation", "terminal_tumor", "min_lymphocytes"} <= set(columns)
    pd.testing.assert_frame_equal(new[columns], old[columns], check_exact=True)


def test_reproduce_quick_writes_summary_runs_and_report(tmp_path):
    out = tmp_path / "rq"
    res = CliRunner().invoke(
        main, ["reproduce", "--quick", "--out", str(out), "--jobs", "1", "--no-progress"]
    )
    assert res.exit_code == 0, res.output
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["controllers"]) == {"nominal", "clustered"}
    assert summary["experiment"]["rho"] == cancer.PRESETS["paper"]["rho"]  # the default preset
    assert summary["source"] == {
        "spec": "cancer",
        "parameters": {"preset": "paper", "solver": "fast", "duration": 10.0},
    }
    for figures in summary["controllers"].values():
        assert figures["n_runs"] == 4
        assert figures["terminal_tumor_frac_below_0.01"] is not None
    assert len(list((out / "runs").glob("*/*.nc"))) == 8
    report = (out / "report" / "report.md").read_text()
    assert "| clustered |" in report and "| nominal |" in report and "4 patients" in report
    for png in (out / "report").glob("*.png"):
        assert mpimg.imread(png).size > 0
