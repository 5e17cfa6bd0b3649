"""The documentation site builds with warnings as errors, its tutorials executed.

One build of ``docs/site`` (Sphinx, myst-nb, numpydoc; the ``docs`` extra, which the
``test`` extra includes) into a temporary folder, with the command the README gives;
then the pages are read: every tutorial holds the output its code produced, the method
page links each box of Figure 1 to its class, the API reference has a page for every
public name, and the included READMEs bring their figures and tables.
"""

from __future__ import annotations

import builtins
import html
import re
import subprocess
import sys
import typing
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
        ("tutorials/choose-n-cl", [r"no point shows eps_g = 0\.1 with 3 plants a point",
                                   r"runs without a violation needed to show eps_g: 36",
                                   r"sweep_tradeoff\.png", r"<img"]),
        ("tutorials/dask", [r"with 2 workers", r"closed_loop_cost \(dask\)", r"<table"]),
        ("tutorials/interop", [r"Problem\(name='room', nx=1, nu=1, nw=2, nc=1",
                               r"\(9, 2\) scenarios", r"<table", r"<img"]),
        ("guide", [r"recommended: n_clusters=\d+,n_samples=\d+", r"<table"]),
        ("realtime", [r"t = 10\.0 s  q = "]),
        ("index", [r"<img"]),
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
    # the printed text as a reader sees it: Pygments escapes quotes in some versions only
    text = html.unescape(joined)
    for pattern in produced:
        assert re.search(pattern, joined) or re.search(pattern, text), (
            f"{page}: no output matches {pattern!r}"
        )


#: The gallery's pages, one per shipped model (src/snmpc/examples).
MODELS = sorted(
    m.stem for m in (ROOT / "src" / "snmpc" / "examples").glob("*.py") if not m.stem.startswith("_")
)


@pytest.mark.parametrize("model", MODELS)
def test_the_gallery_shows_every_model_in_closed_loop(site, model):
    page = site / "gallery" / f"{model}.html"
    assert page.is_file(), f"no gallery page for {model}"
    html = page.read_text(encoding="utf-8")
    assert re.search(rf"def {model}_problem \(", _text(page)), model  # its source
    outputs = "\n".join(_outputs(page))
    assert "Traceback" not in outputs
    assert outputs.count("<table") >= 2, model  # its plants, its campaign
    for controller in ("nominal", "backoff", "clustered"):  # the campaign's rows
        assert re.search(rf"<th>{controller}</th>", outputs), (model, controller)
    images = re.findall(r'<img[^>]+src="([^"]+\.png)"', outputs)
    assert images, f"{model}: no closed-loop figure"
    assert all((page.parent / src).is_file() for src in images)
    assert f"snmpc.examples.{model}" in html  # its API page linked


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


def _xrefs(html: str) -> tuple[list[str], list[str]]:
    """The Python cross-references of a page: those that link, and those left as text."""
    linked, dead = [], []
    for m in re.finditer(
        r'(<a class="reference internal"[^>]*>)?<code class="xref py[^"]*">(.*?)</code>', html
    ):
        text = re.sub(r"<[^>]+>", "", m.group(2))
        (linked if m.group(1) else dead).append(text)
    return linked, dead


def _conf():
    """docs/site/conf.py's settings, read without running it (it rebuilds the API pages)."""
    import ast

    tree = ast.parse((ROOT / "docs" / "site" / "conf.py").read_text())
    out = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1:
            name = getattr(node.targets[0], "id", None)
            if name in ("nitpicky", "nitpick_ignore", "PENDING"):
                out[name] = ast.literal_eval(node.value)
    return out


def test_every_cross_reference_of_the_site_resolves(site):
    conf = _conf()
    assert conf["nitpicky"] is True  # with -W, an unresolved reference fails the build
    # what may stay plain text: the other projects' types and the references still pending
    targets = [t.lstrip("~") for _, t in conf["nitpick_ignore"]]
    targets += [t.lstrip("~") for _, t, _ in conf["PENDING"]]
    allowed = {*targets, *(t.rsplit(".", 1)[-1] for t in targets), *dir(builtins), *dir(typing)}
    n_linked = 0
    for page in site.rglob("*.html"):
        linked, dead = _xrefs(page.read_text(encoding="utf-8"))
        n_linked += len(linked)
        unexpected = sorted({d for d in dead if d.rstrip("()") not in allowed})
        assert not unexpected, f"{page.relative_to(site)}: not linked: {unexpected}"
    assert n_linked > 500


def test_the_ignored_references_are_other_projects_or_pending_fixes():
    conf = _conf()
    for _, target in conf["nitpick_ignore"]:
        assert not target.startswith("snmpc"), target  # snmpc's own names must resolve
    for role, target, path in conf["PENDING"]:
        text = (ROOT / path).read_text(encoding="utf-8")
        ref = f":{role.split(':')[1]}:`{target}`"
        assert ref in text, f"{ref} is gone from {path}: remove it from PENDING"


def test_the_values_docstrings_spell_out_are_the_codes():
    """Where a docstring gives a private constant's value instead of a reference to it."""
    import snmpc
    from snmpc._controller import TIMING_PARTS
    from snmpc._simulate import VIOLATION_TOL

    plan = " ".join(snmpc.Plan.__doc__.split())
    for part in TIMING_PARTS:
        assert f"``{part}``" in plan, part
    summary = " ".join(snmpc.run_summary.__doc__.split())
    given = re.search(r"``violation_tol``, (\S+) by default", summary)
    assert given and float(given.group(1)) == VIOLATION_TOL


def test_the_loop_api_is_on_every_controller_page(site):
    for name in ("ClusteredMPC", "NominalMPC", "ScenarioMPC", "BackoffMPC", "ConstantInputs"):
        html = (site / "generated" / f"snmpc.{name}.html").read_text(encoding="utf-8")
        for method in ("start", "update", "close", "plan", "reset"):
            assert f'id="snmpc.{name}.{method}"' in html, (name, method)
        assert "_Loop" not in _text(site / "generated" / f"snmpc.{name}.html"), name
    for page in ("snmpc.nmpc.FastGate", "snmpc.examples", "snmpc.examples.tanks"):
        assert (site / "generated" / f"{page}.html").is_file(), page


def test_the_maths_renders_without_a_network(site):
    html = (site / "method.html").read_text(encoding="utf-8")
    scripts = re.findall(r'<script[^>]+src="([^"]+)"', html)
    mathjax = [s for s in scripts if "mathjax" in s.lower()]
    assert mathjax and all(not s.startswith(("http:", "https:", "//")) for s in mathjax)
    assert (site / mathjax[0].split("?")[0]).is_file()
    assert r"\min_{u" in html  # the scenario problem, typeset by it
    for page in site.rglob("*.html"):
        remote = [
            s
            for s in re.findall(r'<script[^>]+src="([^"]+)"', page.read_text("utf-8"))
            if s.startswith(("http:", "https:", "//"))
        ]
        assert not remote, (page, remote)


def test_wide_content_wraps_and_the_docs_carry_no_private_import_or_history(site):
    assert 'href="_static/snmpc.css' in (site / "index.html").read_text(encoding="utf-8")
    css = (site / "_static" / "snmpc.css").read_text(encoding="utf-8")
    assert "pre-wrap" in css and "overflow-x: auto" in css
    for source in (ROOT / "docs" / "site").rglob("*.md"):
        text = source.read_text(encoding="utf-8")
        assert not re.search(r"\bsnmpc\._[a-z]|from \._", text), source  # private modules
        history = (
            r"\(issue \d+\)|the issue's|\bcommit [0-9a-f]{7,40}\b|\b[0-9a-f]{7} to [0-9a-f]{7}\b"
        )
        assert not re.search(history, text), source


def test_the_command_line_page_is_generated_from_the_commands(site):
    from snmpc.cli import main

    text = _text(site / "cli.html")
    for name in main.list_commands(None):
        assert f"snmpc {name}" in text, name
    assert "--runs" in text and "--controllers" in text
