"""The summaries say what they leave out: runs whose cost or metric is not a finite number.

The study of ``tests/studies/cost_overflow.py`` has a cost that is finite for the
controllers' nominal parameters and overflows on the plants above them: its runs finish,
and their closed-loop cost is ``inf`` on some plants only.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from snmpc.cli import main
from snmpc.experiment import run_campaign, summarize

ROOT = Path(__file__).resolve().parents[1]
STUDY = f"{ROOT / 'tests' / 'studies' / 'cost_overflow.py'}:experiment"
sys.path.insert(0, str(ROOT / "tests" / "studies"))

import cost_overflow  # noqa: E402


@pytest.mark.parametrize("model", ["tanks", "bioreactor"])
def test_runs_whose_cost_is_not_finite_are_counted_in_the_summary(tmp_path, model):
    study = cost_overflow.experiment(model)
    summary = run_campaign(study, ["nominal"], 4, tmp_path, progress=False)
    s = summary["controllers"]["nominal"]
    # which plants overflow: those above the nominal w_0, by the threshold of the study
    w0 = np.array([study.plant_parameters(i)[0] for i in range(4)])
    above = int(np.sum(w0 - study.problem.w_nominal[0] > 1e-4))
    assert 0 < above < 4  # the seed's plants give both kinds of run
    assert s["n_runs"] == 4 and s["failed_runs"] == 0
    assert s["closed_loop_cost_not_finite"] == above
    table = pd.read_csv(tmp_path / "runs.csv")
    assert int(table["closed_loop_cost"].isna().sum()) == above
    finite = table["closed_loop_cost"].dropna().to_numpy()
    assert s["closed_loop_cost_median"] == pytest.approx(np.median(finite), rel=1e-12)
    # every other metric stays finite on these runs, and is said to
    others = [k for k in s if k.endswith("_not_finite") and k != "closed_loop_cost_not_finite"]
    assert others and all(s[k] == 0 for k in others)
    # summarize rebuilds the same count from the records
    assert summarize(tmp_path, write=False)["controllers"]["nominal"] == s


@pytest.mark.parametrize("model", ["tanks", "bioreactor"])
def test_the_command_line_says_how_many_costs_are_not_finite(tmp_path, model):
    out = tmp_path / "c"
    args = ["campaign", STUDY, "--set", f"model={model}", "--controllers", "nominal",
            "--runs", "4", "--no-progress", "--out", str(out)]  # fmt: skip
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    n = json.loads((out / "summary.json").read_text())["controllers"]["nominal"]
    n = n["closed_loop_cost_not_finite"]
    assert n > 0
    said = [line for line in result.output.splitlines() if "not a finite number" in line]
    assert said == [
        f"nominal: of its 4 run(s), not a finite number: {n} closed_loop_cost "
        "(null in runs.csv, left out of the medians)"
    ]
    # one simulation of a plant above the nominal: the same word, for its summary.json
    study = cost_overflow.experiment(model)
    k = next(i for i in range(4) if study.plant_parameters(i)[0] > study.problem.w_nominal[0])
    sim = tmp_path / "s"
    result = CliRunner().invoke(
        main, ["simulate", STUDY, "--set", f"model={model}", "--run", str(k), "--out", str(sim)]
    )
    assert result.exit_code == 0, result.output
    assert "not a finite number (null in summary.json): closed_loop_cost" in result.output
    assert json.loads((sim / "summary.json").read_text())["closed_loop_cost"] is None


def test_a_campaign_with_finite_costs_says_nothing_of_them(tmp_path):
    out = tmp_path / "c"
    args = ["campaign", "tanks", "--duration", "4", "--controllers", "nominal", "--runs", "2",
            "--no-progress", "--out", str(out)]  # fmt: skip
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "not a finite number" not in result.output
    s = json.loads((out / "summary.json").read_text())["controllers"]["nominal"]
    assert s["closed_loop_cost_not_finite"] == 0 and math.isfinite(s["closed_loop_cost_median"])


@pytest.mark.parametrize("model", ["tanks", "bioreactor"])
def test_every_row_has_its_plant_and_derived_settings_from_the_records(
    tmp_path, monkeypatch, model
):
    """A study built in Python: runs.csv takes the plants and the back-off's delta from
    the records alone (no study is loaded again)."""
    import importlib

    import snmpc.experiment._summary as summary_module
    from snmpc._controller import derived_settings
    from snmpc.experiment._storage import read_run, run_path

    study = importlib.import_module(f"snmpc.examples.{model}").experiment(duration=4.0)
    study = study.replace(n_samples=4)
    run_campaign(study, ["nominal", "backoff"], 2, tmp_path, progress=False)

    def never(campaign):
        raise AssertionError("the records hold the plants: no study to load")

    monkeypatch.setattr(summary_module, "stored_plants", never)
    summary = summarize(tmp_path)
    table = pd.read_csv(tmp_path / "runs.csv")
    for c in ("nominal", "backoff"):
        rows = table[table.controller == c].sort_values("run")
        for p, k in zip(study.problem.parameters, range(study.problem.nw), strict=True):
            w = [read_run(run_path(tmp_path, c, i))["w_true"].values[k] for i in range(2)]
            np.testing.assert_array_equal(rows[f"w_true_{p}"].to_numpy(float), w)
    delta = derived_settings(study.controller("backoff"))["delta"]
    cons = list(study.problem.constraint_names)
    columns = ["derived_delta"] if len(cons) == 1 else [f"derived_delta_{c}" for c in cons]
    back = table[table.controller == "backoff"][columns].to_numpy(float)
    np.testing.assert_allclose(back, np.tile(delta, (2, 1)), rtol=1e-12)
    assert table[table.controller == "nominal"][columns].isna().all().all()
    assert summary["controllers"]["backoff"]["derived"]["delta"]["min"] == pytest.approx(delta)
