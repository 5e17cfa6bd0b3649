"""The campaign report: figures that decode and a Markdown table with every controller.

Only the nominal controller exists in every build, so the second controller of the test
campaign ("clustered") is stood in for, in-process, by a nominal MPC that knows the
patient's true parameters: the report code does not depend on what a controller is.
"""

from __future__ import annotations

import json
import re

import matplotlib.image as mpimg
import numpy as np
import pytest

import snmpc._campaign as campaign
from snmpc import NominalMPC
from snmpc._experiment import Settings, make_problem
from snmpc._report import typical_patient, write_report
from snmpc._storage import read_run, run_path

SETTINGS = Settings().replace(days=2)
CONTROLLERS = ["nominal", "clustered"]
N = 3


@pytest.fixture(scope="module")
def campaign_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "campaign"
    real = campaign.run_closed_loop

    def stand_in(settings, name, w, *, seed=None):
        if name == "clustered":
            oracle = NominalMPC(make_problem(settings), rho=settings.rho, w=w)
            return real(settings, oracle, w, seed=seed)
        return real(settings, name, w, seed=seed)

    mp = pytest.MonkeyPatch()
    mp.setattr(campaign, "run_closed_loop", stand_in)
    try:
        campaign.run_campaign(SETTINGS, CONTROLLERS, N, out, progress=False)
    finally:
        mp.undo()
    return out


def test_report_files(campaign_dir):
    md_path = write_report(campaign_dir)
    folder = campaign_dir / "report"
    assert md_path == folder / "report.md"
    names = ["terminal_tumor_histogram.png", "min_lymphocytes_histogram.png"]
    names += [f"typical_{c}.png" for c in CONTROLLERS]
    for name in names:
        img = mpimg.imread(folder / name)
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200, name
        assert np.ptp(img[..., :3]) > 0, f"{name} is blank"

    md = md_path.read_text()
    summary = json.loads((campaign_dir / "summary.json").read_text())
    for c in CONTROLLERS:
        s = summary["controllers"][c]
        row = next(line for line in md.splitlines() if line.startswith(f"| {c} |"))
        cells = [x.strip() for x in row.strip("|").split("|")]
        assert cells[1] == str(N) == str(s["n_runs"])
        assert cells[4] == f"{s['solve_ms_mean']:.1f}" and cells[5] == f"{s['solve_ms_std']:.1f}"
        assert cells[6] == f"{s['update_ms_mean']:.1f}"
        assert cells[7] == f"{100 * s['violation_rate']:.1f} %"
        assert cells[8] == f"{s['terminal_tumor_median']:.4f}"
        assert cells[9] == f"{100 * s['terminal_tumor_frac_below_0.01']:.1f} %"
    for name in names:
        assert f"]({name})" in md, f"no link to {name}"
    header = next(line for line in md.splitlines() if line.startswith("| Controller"))
    assert "Solve mean (ms)" in header and "Solve std (ms)" in header
    assert "Update mean (ms)" in header and "Violation rate" in header

    # the typical runs are one patient, the same for every controller
    tumor = {
        c: {i: float(read_run(run_path(campaign_dir, c, i))["x"].values[-1, 0]) for i in range(N)}
        for c in CONTROLLERS
    }
    k = typical_patient(tumor)
    # patients are paired: the same true parameters under every controller
    for i in range(N):
        w = [read_run(run_path(campaign_dir, c, i))["w_true"].values for c in CONTROLLERS]
        np.testing.assert_array_equal(w[0], w[1])
    assert re.search(rf"Typical closed loops \(patient {k}\)", md)


def test_typical_patient():
    # one controller: the median patient
    assert typical_patient({"nominal": {0: 0.5, 1: 0.1, 2: 0.3}}) == 2
    assert typical_patient({"nominal": {4: 9.0, 7: 1.0, 9: 5.0, 11: 7.0, 12: 3.0}}) == 9
    # two controllers: the patient nearest the median of both, shared by both
    a = {0: 1.0, 1: 2.0, 2: 3.0, 3: 4.0, 4: 5.0}  # distance to the median rank: 2 1 0 1 2
    b = {0: 2.0, 1: 3.0, 2: 5.0, 3: 1.0, 4: 4.0}  # distance to the median rank: 1 0 2 2 1
    assert typical_patient({"a": a, "b": b}) == 1  # sums 3 1 2 3 3
    # patients missing under a controller are not candidates; empty controllers are ignored
    # (a alone would give patient 1; among 0 and 2 the tie goes to the lower index)
    assert typical_patient({"a": {0: 1.0, 1: 2.0, 2: 3.0}, "b": {0: 1.0, 2: 5.0}, "c": {}}) == 0
    with pytest.raises(ValueError):
        typical_patient({"a": {}})


def test_report_needs_a_campaign(tmp_path):
    with pytest.raises(FileNotFoundError):
        write_report(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError):
        write_report(tmp_path / "empty")
