"""The documentation site builds with warnings as errors, its tutorials executed.

One build of ``docs/site`` (Sphinx, myst-nb, numpydoc; the ``docs`` extra, which the
``test`` extra includes) into a temporary folder, with the command the README gives;
then the pages are read: every tutorial holds the output its code produced, the method
page links each box of Figure 1 to its class, the API reference has a page for every
public name, and the included READMEs bring their figures and tables.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

import snmpc
import snmpc.clustering
import snmpc.experiment
import snmpc.nmpc

ROOT = Path(__file__).resolve().parents[1]
# One process builds the site (a module fixture each process would repeat).
pytestmark = pytest.mark.xdist_group("docs")
#: The build command of the README's "Documentation" section (output folder aside).
COMMAND = "python -m sphinx -W --keep-going -b html docs/site docs/site/_build/html"


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The built site's folder."""
    out = tmp_path_factory.mktemp("docs") / "html"
    args = COMMAND.split()[1:-1]  # python ... docs/site, then our own output folder
    res = subprocess.run(
        [sys.executable, *args, str(out)], cwd=ROOT, capture_output=True, text=True,
        timeout=900,
    )  # fmt: skip
    assert res.returncode == 0, (res.stdout + res.stderr)[-6000:]
    return out


def _text(page: Path) -> str:
    """The page's visible text, tags removed."""
    html = page.read_text(encoding="utf-8")
    html = re.sub(r"<(script|style)\b.*?</\1>", " ", html, flags=re.S)
    return re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", html))


def _outputs(page: Path) -> list[str]:
    """The HTML of each executed cell's output (up to the next cell)."""
    html = page.read_text(encoding="utf-8")
    chunks = html.split('<div class="cell_output')[1:]
    return [re.split(r'<div class="cell |<footer', chunk)[0] for chunk in chunks]


def test_the_readme_gives_the_build_command():
    readme = (ROOT / "README.md").read_text()
    assert COMMAND in readme
    assert 'pip install ".[docs]"' in readme
    assert "docs/site/_build/html" in readme


@pytest.mark.parametrize(
    ("page", "produced"),
    [
        # the closed loop's printed figures, the campaign's table of the two controllers
        ("tutorials/own-model", [r"final T = \d+\.\d{3} degC", r"violating steps = \d+ of 24",
                                 r"final_T_median", r"<table"]),
        ("tutorials/reproduce", [r"rho = 1e\+07, n_cl = 3", r"terminal_tumor_median",
                                 r"<table"]),
        ("tutorials/choose-n-cl", [r"recommended: None",
                                   r"runs without a violation needed to show eps_g: 36",
                                   r"sweep_tradeoff\.png"]),
        ("tutorials/dask", [r"with 2 workers", r"closed_loop_cost \(dask\)", r"<table"]),
        ("tutorials/certificate", [r"N_v needed", r"<td>459</td>",
                                   r"updates certified at eps = 0\.05",
                                   r"step_violation_rate_max_ci95"]),
    ],
)  # fmt: skip
def test_every_tutorial_holds_the_output_of_its_code(site, page, produced):
    outputs = _outputs(site / f"{page}.html")
    assert outputs, f"{page}: no executed output"
    joined = "\n".join(outputs)
    assert "Traceback" not in joined
    for pattern in produced:
        assert re.search(pattern, joined), f"{page}: no output matches {pattern!r}"


def test_the_tutorials_draw_their_figures(site):
    for page in ("tutorials/own-model", "tutorials/certificate", "method"):
        images = re.findall(r'<img[^>]+src="([^"]+\.png)"', (site / f"{page}.html").read_text())
        assert images, f"{page}: no figure"
        for src in images:
            assert (site / page).parent.joinpath(src).is_file(), src


def test_each_box_of_figure_1_links_to_its_class(site):
    html = (site / "method.html").read_text()
    for name in [
        "snmpc.GaussianSampler",
        "snmpc.nmpc.BatchSolver",
        "snmpc.clustering.FIFOBuffer",
        "snmpc.clustering.SupervisedClustering",
        "snmpc.nmpc.StochasticNMPC",
        "snmpc.Plant",
        "snmpc.simulate",
    ]:
        assert f'href="generated/{name}.html#{name}"' in html, name


def test_the_api_reference_has_a_page_for_every_public_name(site):
    generated = site / "generated"
    assert "ClusteredMPC" in _text(generated / "snmpc.html")
    for name in snmpc.__all__:
        assert (generated / f"snmpc.{name}.html").is_file(), name
    for module in (snmpc.nmpc, snmpc.clustering, snmpc.experiment):
        text = _text(generated / f"{module.__name__}.html")
        for name in module.__all__:
            page = generated / f"{module.__name__}.{name}.html"
            # a name also in snmpc has its page there; data is documented on the module page
            assert page.is_file() or name in snmpc.__all__ or name.isupper(), name
            assert name in text, f"{module.__name__}: {name}"
    cls = _text(generated / "snmpc.ClusteredMPC.html")
    assert "Parameters" in cls and "n_clusters" in cls  # from the numpydoc docstring


def test_the_included_readmes_bring_their_figures_and_tables(site):
    html = (site / "reproduction.html").read_text()
    for figure in ("terminal_tumor_histogram", "min_lymphocytes_histogram",
                   "typical_nominal", "typical_clustered"):  # fmt: skip
        assert f'src="_images/{figure}.png"' in html, figure
        assert (site / "_images" / f"{figure}.png").is_file(), figure
    assert "Claim by claim" in _text(site / "reproduction.html")
    bench = (site / "benchmarks.html").read_text()
    assert "<table" in bench and "per solve (ms)" in bench
