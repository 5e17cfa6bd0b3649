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
import pandas as pd
import pytest

from snmpc import plot_run, write_report
from snmpc.examples import cancer
from snmpc.experiment import load_experiment, run_campaign
from snmpc.experiment._report import typical_run
from snmpc.experiment._storage import read_run, run_path

ROOT = Path(__file__).resolve().parents[1]
# One process runs the module: each campaign below is then run once, not once per process.
pytestmark = pytest.mark.xdist_group("report")
CONTROLLERS = ["nominal", "clustered"]
N = 3


def _decodes(path: Path) -> None:
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200, path.name
    assert np.ptp(img[..., :3]) > 0, f"{path.name} is blank"


@pytest.fixture(scope="module", params=["cancer", "bioreactor"])
def campaign_dir(request, tmp_path_factory, once):
    return once(("campaign_dir", request.param), lambda: _campaign(request.param, tmp_path_factory))


def _campaign(name, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"report_{name}")
    if name == "cancer":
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
    if name == "bioreactor":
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


# --------------------------------------------------------------------- what violated


def _violating_study(name: str):
    """A short study of a model whose nominal runs violate: the tanks overflow, the cart
    swings its pendulum too far (two constraints)."""
    if name == "tanks":
        return load_experiment("tanks", {"duration": 60.0})
    return load_experiment("cartpole").replace(duration=1.0)


@pytest.fixture(scope="module", params=["tanks", "cartpole"])
def violating(request, tmp_path_factory, once):
    def build():
        study = _violating_study(request.param)
        out = tmp_path_factory.mktemp(f"violating_{request.param}") / "campaign"
        run_campaign(study, ["nominal", "backoff"], 4, out, progress=False)
        write_report(out)
        return study, out

    return once(("violating", request.param), build)


def _table(md: str, heading: str) -> list[dict[str, str]]:
    """The rows of the first Markdown table after ``heading``, by column."""
    part = md.split(heading)[1]
    lines = [x for x in part.splitlines() if x.startswith("|")]
    head = [x.strip() for x in lines[0].strip("|").split("|")]
    end = next((k for k, x in enumerate(part.splitlines()) if x.startswith("#")), None)
    body = part.splitlines()[:end]
    rows = [x for x in body if x.startswith("|")][2:]
    return [
        dict(zip(head, [c.strip() for c in r.strip("|").split("|")], strict=True)) for r in rows
    ]


def test_runs_csv_carries_each_runs_true_parameters(violating):
    study, out = violating
    table = pd.read_csv(out / "runs.csv")
    columns = [f"w_true_{p}" for p in study.problem.parameters]
    assert columns == [c for c in table.columns if c.startswith("w_true_")]
    assert table.columns[-1] == "error"
    for _, row in table.iterrows():
        w = read_run(run_path(out, row["controller"], int(row["run"])))["w_true"].values
        np.testing.assert_array_equal(row[columns].to_numpy(float), w)


def test_the_report_lists_the_violating_runs_by_how_much_with_their_plants(violating):
    study, out = violating
    md = (out / "report" / "report.md").read_text()
    table = pd.read_csv(out / "runs.csv")
    cons = list(study.problem.constraint_names)
    bad = table[table["violated"] > 0].copy()
    assert len(bad) > 0, "the study was chosen for its violations"
    bad["largest"] = bad[[f"violation_max_{c}" for c in cons]].max(axis=1)
    rows = _table(md, "### Runs that violate a constraint")
    assert len(rows) == len(bad)
    largest = []
    for r in rows:
        index = int(r[study.run_label.capitalize()])
        line = bad[(bad.controller == r["Controller"]) & (bad.run == index)].iloc[0]
        for c in cons:
            label = study.labels.get(c, c)
            unit = study.units.get(c, "")
            cell = r[f"Largest violation of {label}" + (f" ({unit})" if unit else "")]
            assert cell == f"{line[f'violation_max_{c}']:.4g}"
        for p in study.problem.parameters:
            assert r[f"`{p}`"] == f"{line[f'w_true_{p}']:.4g}"
        largest.append(line["largest"])
    assert largest == sorted(largest, reverse=True)


def test_the_worst_run_is_drawn_beside_the_typical_one(violating):
    study, out = violating
    md = (out / "report" / "report.md").read_text()
    table = pd.read_csv(out / "runs.csv")
    cons = list(study.problem.constraint_names)
    table["largest"] = table[[f"violation_max_{c}" for c in cons]].max(axis=1)
    worst = int(table.sort_values(["largest", "run"], ascending=[False, True]).iloc[0]["run"])
    label = study.run_label
    typical = int(md.split(f"### Typical closed loops ({label} ")[1].split(")")[0])
    if worst == typical:
        assert "It is also the worst" in md and not (out / "report" / "run_worst.png").exists()
    else:
        assert f"### Worst closed loops ({label} {worst})" in md
        _decodes(out / "report" / "run_worst.png")
    # the plants drawn: run files verified, named in the checks
    for c in ("nominal", "backoff"):
        assert f"`{run_path(out, c, worst).name}` of {c}" in md


def test_a_report_of_runs_without_violation_draws_no_worst_one(unusual):
    study, out, md = unusual
    table = pd.read_csv(out / "runs.csv")
    assert not (table["violated"] > 0).any()  # the short runs stay far from the bounds
    assert "No finished run violates a constraint" in md
    assert "### Worst closed loops" not in md
    assert not (out / "report" / "run_worst.png").exists()


def test_the_controllers_are_overlaid_on_one_plant(violating):
    from matplotlib.figure import Figure

    from snmpc._plotting import draw_runs

    study, out = violating
    p = study.problem
    runs = {c: read_run(run_path(out, c, 0)) for c in ("nominal", "backoff")}
    fig = Figure()
    axes = draw_runs(fig, runs, labels=study.labels, units=study.units)
    assert len(axes) == p.nu + p.nx + p.nc  # one axis per input, state and constraint
    for ax in axes:
        assert len([ln for ln in ax.get_lines() if ln.get_label() in ("nominal", "backoff")]) == 2
    for ax, name in zip(axes[p.nu : p.nu + p.nx], p.states, strict=True):
        unit = study.units.get(name, "")
        assert ax.get_ylabel() == study.labels.get(name, name) + (f" ({unit})" if unit else "")
    # a run equal to another says so: both lines stay, the second one narrower
    fig = Figure()
    axes = draw_runs(fig, {"a": runs["nominal"], "b": runs["nominal"]})
    a, b = axes[0].get_lines()[:2]
    assert b.get_label() == "b (the same as a)" and b.get_linewidth() < a.get_linewidth()


def test_margins_are_zoomed_around_the_bound_only_when_some_runs_come_near(
    violating, campaign_dir, monkeypatch
):
    import snmpc.experiment._report as report

    axes = {}
    real = report.save_figure

    def counted(fig, path):
        axes[Path(path).name] = len(fig.axes)
        return real(fig, path)

    monkeypatch.setattr(report, "save_figure", counted)
    for study, out in (violating, campaign_dir):
        md = write_report(out).read_text()
        table = pd.read_csv(out / "runs.csv")
        for c in study.problem.constraint_names:
            margin = table[f"min_margin_{c}"].to_numpy(float)
            half = 0.1 * np.ptp(np.append(margin, 0.0)) / 2
            near = int(np.sum(np.abs(margin) <= half))
            zoomed = 0 < near < margin.size
            assert axes[f"margin_{c}.png"] == (2 if zoomed else 1), c
            label = study.labels.get(c, c)
            section = md.split(f"### Smallest margin of {label}\n")[1].split("###")[0]
            assert ("No run comes within" in section) == (near == 0)


@pytest.mark.parametrize(
    "values, scale",
    [
        (np.logspace(-12, -2, 30), "log"),  # tumor sizes: a linear axis shows one bar
        (np.linspace(0.3, 0.45, 30), "linear"),
        (np.append(np.logspace(-12, -2, 30), 0.0), "linear"),  # zero has no log
        (np.array([-1.0, 2.0, 300.0]), "linear"),
        (np.array([5.0]), "linear"),
    ],
)
def test_an_axis_is_logarithmic_where_its_values_span_decades(values, scale):
    from snmpc._plotting import axis_scale

    assert axis_scale(values) == scale


# --------------------------------------------------------------------- told in words


def _rare(run) -> float:
    return 1.0 if int(run.attrs["run"]) == 1 else 0.0


def _flat(run) -> float:
    return 2.5


@pytest.fixture(scope="module", params=["cancer", "tanks"])
def unusual(request, tmp_path_factory, once):
    """Studies with a metric that is 0 but in one run, one that is constant, and two
    controllers whose runs may coincide."""
    return once(("unusual", request.param), lambda: _unusual(request.param, tmp_path_factory))


def _unusual(name, tmp_path_factory):
    from snmpc import Metric
    from snmpc.examples import tanks

    if name == "cancer":
        study = cancer.experiment().replace(duration=2.0, n_samples=4, buffer_batches=2)
    else:
        study = tanks.experiment().replace(duration=8.0)
    study = study.replace(
        metrics=(*study.metrics, Metric("rare", _rare, label="Rare event"),
                 Metric("flat", _flat, label="Flat figure", unit="kg"))
    )  # fmt: skip
    out = tmp_path_factory.mktemp(f"unusual_{name}") / "campaign"
    run_campaign(study, ["nominal", "backoff"], 3, out, progress=False)
    return study, out, write_report(out).read_text()


def test_a_metric_of_one_value_nearly_everywhere_is_told_in_words(unusual):
    study, out, md = unusual
    label = study.run_label
    rare = md.split("### Rare event\n")[1].split("###")[0]
    assert "metric_rare.png" not in rare and not (out / "report" / "metric_rare.png").exists()
    assert f"is 0 in every {label} but nominal {label} 1 (1), backoff {label} 1 (1)" in rare
    flat = md.split("### Flat figure\n")[1].split("###")[0]
    assert f"is 2.5 kg in every {label} of every controller: no figure." in flat
    assert (out / "report" / "metric_closed_loop_cost.png").is_file()


def test_controllers_with_the_same_values_are_named_in_words(unusual):
    study, out, md = unusual
    table = pd.read_csv(out / "runs.csv")
    cost = {
        c: table[table.controller == c]["closed_loop_cost"].to_numpy()
        for c in ("nominal", "backoff")
    }
    same = np.array_equal(cost["nominal"], cost["backoff"])
    section = md.split("### Closed-loop cost\n")[1].split("###")[0]
    assert ("nominal and backoff have the same Closed-loop cost" in section) == same


# --------------------------------------------------------------------- derived settings


def test_the_settings_the_controllers_derived_are_in_runs_csv_and_the_report(
    violating, tmp_path, monkeypatch
):
    """Records that carry the plant and the controller's derived settings (the back-off's
    delta): runs.csv and the report take them from there, and no study is loaded."""
    import snmpc.experiment._summary as summary_module
    from snmpc._controller import derived_settings
    from snmpc.experiment import summarize
    from snmpc.experiment._storage import atomic_write, record_path, seal

    study, finished = violating
    out = tmp_path / "c"
    shutil.copytree(finished, out)
    delta = {}
    for c in ("nominal", "backoff"):
        ctrl = study.controller(c)
        delta[c] = derived_settings(ctrl)
        for i in range(4):
            path = record_path(out, c, i)
            record = json.loads(path.read_text())
            record.pop("checksum")
            record["w_true"] = read_run(run_path(out, c, i))["w_true"].values.tolist()
            record["derived"] = delta[c]
            atomic_write(path, json.dumps(seal(record)))

    def never(campaign):
        raise AssertionError("the records hold the plants: no study to load")

    monkeypatch.setattr(summary_module, "stored_plants", never)
    summary = summarize(out)
    assert delta["nominal"] == {} and len(delta["backoff"]["delta"]) == study.problem.nc
    got = summary["controllers"]["backoff"]["derived"]["delta"]
    assert got["min"] == got["max"] == delta["backoff"]["delta"]
    assert "derived" not in summary["controllers"]["nominal"]
    table = pd.read_csv(out / "runs.csv")
    cons = list(study.problem.constraint_names)
    columns = ["derived_delta"] if len(cons) == 1 else [f"derived_delta_{c}" for c in cons]
    assert [c for c in table.columns if c.startswith("derived_")] == columns
    back = table[table.controller == "backoff"]
    np.testing.assert_array_equal(back[columns].to_numpy(float)[0], delta["backoff"]["delta"])
    assert table[table.controller == "nominal"][columns].isna().all().all()
    for p, k in zip(study.problem.parameters, range(study.problem.nw), strict=True):
        w = [read_run(run_path(out, "backoff", i))["w_true"].values[k] for i in range(4)]
        np.testing.assert_array_equal(back[f"w_true_{p}"].to_numpy(float), w)
    md = write_report(out).read_text()
    row = _table(md, "### Settings the controllers derived")
    assert [r["Controller"] for r in row] == ["backoff"] and row[0]["Setting"] == "`delta`"
    for v in delta["backoff"]["delta"]:
        assert f"{v:.4g}" in row[0]["Value"]
