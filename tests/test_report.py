"""The campaign report of any experiment: figures that decode, tables that match the summary.

Two models of different fields: the cancer study (shortened) and the bioreactor study
file. The report reads only the campaign folder: it works after the study file is gone.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import matplotlib
import matplotlib.image as mpimg
import numpy as np
import pytest

from snmpc import plot_run, write_report
from snmpc.examples import cancer
from snmpc.experiment import load_experiment, run_campaign
from snmpc.experiment._report import typical_run
from snmpc.experiment._storage import read_run, run_path

ROOT = Path(__file__).resolve().parents[1]
CONTROLLERS = ["nominal", "clustered"]
N = 3


def _decodes(path: Path) -> None:
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200, path.name
    assert np.ptp(img[..., :3]) > 0, f"{path.name} is blank"


@pytest.fixture(scope="module", params=["cancer", "bioreactor"])
def campaign_dir(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"report_{request.param}")
    if request.param == "cancer":
        study = cancer.experiment().replace(
            duration=2.0, n_samples=4, buffer_batches=2, n_clusters=2
        )
    else:
        # from a copy of the study file, deleted before the report is written
        src = root / "my_bioreactor.py"
        shutil.copyfile(ROOT / "tests" / "studies" / "bioreactor.py", src)
        study = load_experiment(f"{src}:experiment")
    out = root / "campaign"
    run_campaign(study, CONTROLLERS, N, out, progress=False)
    if request.param == "bioreactor":
        (root / "my_bioreactor.py").unlink()
        (out / "experiment_source.py").unlink()
    return study, out


def test_report_files_and_tables(campaign_dir):
    study, out = campaign_dir
    (out / "summary.json").unlink()  # the report rebuilds what it reports from
    md_path = write_report(out)
    folder = out / "report"
    assert md_path == folder / "report.md"
    md = md_path.read_text()
    # a metric is drawn, or told in words when it takes one value (nearly) everywhere
    names = [f"margin_{c}.png" for c in study.problem.constraint_names] + ["run_typical.png"]
    for m in ("closed_loop_cost", *(m.name for m in study.metrics)):
        section = md.split(f"### {_metric_label(study, m)}\n")[1].split("###")[0]
        assert f"metric_{m}.png" in section or "no figure" in section, m
        names += [f"metric_{m}.png"] if f"metric_{m}.png" in section else []
    if (folder / "run_worst.png").exists():  # a run violates, and it is not the typical one
        names.append("run_worst.png")
    assert sorted(p.name for p in folder.glob("*.png")) == sorted(names)
    for name in names:
        _decodes(folder / name)

    summary = json.loads((out / "summary.json").read_text())
    header = next(line for line in md.splitlines() if line.startswith("| Controller | Runs"))
    head = [x.strip() for x in header.strip("|").split("|")]
    assert head[:8] == [
        "Controller", "Runs", "Failed runs", "Failed solves", "Solve mean (ms)",
        "Solve std (ms)", "Update mean (ms)", "Violation rate",
    ]  # fmt: skip
    for c in CONTROLLERS:
        s = summary["controllers"][c]
        row = next(line for line in md.splitlines() if line.startswith(f"| {c} | {N} |"))
        cells = dict(zip(head, [x.strip() for x in row.strip("|").split("|")], strict=True))
        assert cells["Solve mean (ms)"] == f"{s['solve_ms_mean']:.1f}"
        assert cells["Update mean (ms)"] == f"{s['update_ms_mean']:.1f}"
        lo, hi = s["violation_rate_ci95"]
        assert cells["Violation rate"] == (
            f"{100 * s['violation_rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"
        )
        lo, hi = s["closed_loop_cost_median_ci95"]
        assert cells["Closed-loop cost median"] == (
            f"{s['closed_loop_cost_median']:.4g} [{lo:.3g}, {hi:.3g}]"
        )
        assert cells["Updates relaxed"] == str(s["slack_updates"])
        for m in study.metrics:
            label = m.label or m.name
            unit = f" ({m.unit})" if m.unit else ""
            lo, hi = s[f"{m.name}_median_ci95"]
            assert (
                cells[f"{label} median{unit}"]
                == f"{s[f'{m.name}_median']:.4g} [{lo:.3g}, {hi:.3g}]"
            )
            for t in m.thresholds:
                expected = f"{100 * s[f'{m.name}_frac_below_{t:g}']:.1f} %"
                assert cells[f"{label} < {t:g}{unit}"] == expected
        for con in study.problem.constraint_names:
            label = study.labels.get(con, con)
            unit = study.units.get(con, "") or "—"
            line = next(x for x in md.splitlines() if x.startswith(f"| {c} | {label} | {unit} |"))
            rate = s[f"violation_rate_{con}"]
            assert f"| {100 * rate:.1f} % |" in line
    for name in names:
        assert f"]({name})" in md, f"no link to {name}"

    # the typical runs are one run, the same for every controller, and the runs are
    # paired: the same true plant under every controller
    by = study.typical_by
    values = {
        c: {i: study.metrics_of(read_run(run_path(out, c, i)))[by] for i in range(N)}
        for c in CONTROLLERS
    }
    k = typical_run(values)
    assert re.search(rf"Typical closed loops \({study.run_label} {k}\)", md)
    for i in range(N):
        w = [read_run(run_path(out, c, i))["w_true"].values for c in CONTROLLERS]
        np.testing.assert_array_equal(w[0], w[1])


def _metric_label(study, name: str) -> str:
    if name == "closed_loop_cost":
        return "Closed-loop cost"
    m = next(m for m in study.metrics if m.name == name)
    return m.label or m.name


def test_typical_run():
    # one controller: the median run
    assert typical_run({"nominal": {0: 0.5, 1: 0.1, 2: 0.3}}) == 2
    assert typical_run({"nominal": {4: 9.0, 7: 1.0, 9: 5.0, 11: 7.0, 12: 3.0}}) == 9
    # two controllers: the run nearest the median of both, shared by both
    a = {0: 1.0, 1: 2.0, 2: 3.0, 3: 4.0, 4: 5.0}  # distance to the median rank: 2 1 0 1 2
    b = {0: 2.0, 1: 3.0, 2: 5.0, 3: 1.0, 4: 4.0}  # distance to the median rank: 1 0 2 2 1
    assert typical_run({"a": a, "b": b}) == 1  # sums 3 1 2 3 3
    # runs missing under a controller are not candidates; empty controllers are ignored
    # (a alone would give run 1; among 0 and 2 the tie goes to the lower index)
    assert typical_run({"a": {0: 1.0, 1: 2.0, 2: 3.0}, "b": {0: 1.0, 2: 5.0}, "c": {}}) == 0
    with pytest.raises(ValueError):
        typical_run({"a": {}})


def test_report_needs_a_campaign(tmp_path):
    with pytest.raises(FileNotFoundError):
        write_report(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError):
        write_report(tmp_path / "empty")


def test_plot_run_leaves_the_users_backend_alone(campaign_dir, tmp_path):
    study, out = campaign_dir
    before = matplotlib.get_backend()
    run = read_run(run_path(out, "clustered", 0))
    fig = plot_run(run, tmp_path / "run.png", labels=study.labels, units=study.units)
    assert matplotlib.get_backend() == before
    _decodes(tmp_path / "run.png")
    # one panel for the inputs, one per state, one for the constraints
    assert len(fig.axes) == 1 + study.problem.nx + 1
