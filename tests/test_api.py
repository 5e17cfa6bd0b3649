"""The shape of the package: one layer above the other, a curated public API, keywords.

* the modules form the layers of Figure 1 -- core, NLP forms, solvers, the NMPC
  problems, controllers, experiments, then the command line and the examples -- and
  import only downwards, with no cycle; the NLP forms build no solver; ``import
  snmpc`` loads neither the examples nor the command line;
* the top-level API is about twenty names, the internals are exported nowhere, and
  nothing outside ``examples/`` names the cancer example;
* every public function and method rejects an unknown keyword (the python-control rule):
  Python does it for signatures without ``**kwargs``; the few that take ``**kwargs``
  check the names themselves.
"""

from __future__ import annotations

import ast
import inspect
import re
import subprocess
import sys
from pathlib import Path

import pytest
from api_walk import MODULES_OF_THE_API, own_members

import snmpc
import snmpc.clustering
import snmpc.experiment
import snmpc.interop
import snmpc.nmpc
import snmpc.realtime

SRC = Path(snmpc.__file__).resolve().parent

#: Layer of every module, bottom first; a module may import its own layer and below.
LAYERS = {
    "core": {
        "_validation", "_interrupt", "_problem", "_sampling", "_buffer", "_clustering",
        "_selection", "_plant", "_controller", "_simulate", "_schedule", "_plotting",
        "_certificate", "_realtime", "_adaptive", "_estimation", "_jit", "_compiled", "_kmeans",
    },
    "nlp": {"_nlp"},
    "solvers": {"_hessian", "_solvers", "_transcription"},
    "nmpc": {"_deterministic", "_stochastic", "_batch", "_settings", "_calibration"},
    "controllers": {"_controllers"},
    "facades": {"nmpc", "clustering", "realtime", "settings", "estimation"},
    "interop": {"interop", "interop._dompc", "interop._fmu"},
    "experiment": {"experiment", "experiment._experiment", "experiment._loader",
                   "experiment._storage", "experiment._task", "experiment._backends",
                   "experiment._folder", "experiment._summary", "experiment._campaign",
                   "experiment._report", "experiment._stats", "experiment._sweep"},
    "package": {"__init__"},
    "cli": {"cli", "__main__"},
    "plugins": {"examples", "examples.cancer", "examples.tanks", "examples._reproduce",
                "examples.cstr", "examples.cartpole", "examples.bioreactor",
                "examples.building"},
}  # fmt: skip
ORDER = list(LAYERS)


def _module_name(path: Path) -> str:
    rel = path.relative_to(SRC).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__" and len(parts) > 1:
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """The snmpc modules a module imports (module names relative to the package)."""
    tree = ast.parse(path.read_text())
    own = _module_name(path).split(".")
    package = own if path.name == "__init__.py" else own[:-1]
    if path.name == "__init__.py" and own == ["__init__"]:
        package = []
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)] if node.level > 1 else package
                target = [*base, *(node.module.split(".") if node.module else [])]
            elif node.module and node.module.split(".")[0] == "snmpc":
                target = node.module.split(".")[1:]
            else:
                continue
            names = [a.name for a in node.names]
            mod = ".".join(target) or "__init__"
            for n in names:  # "from . import _jit" imports a module
                sub = f"{mod}.{n}" if mod != "__init__" else n
                found.add(sub if (SRC / (sub.replace(".", "/") + ".py")).exists() else mod)
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "snmpc":
                    found.add(".".join(a.name.split(".")[1:]) or "__init__")
    return found


MODULES = {_module_name(p): p for p in SRC.rglob("*.py")}


def _layer(name: str) -> str:
    for layer, names in LAYERS.items():
        if name in names:
            return layer
    raise AssertionError(f"module {name} has no layer in tests/test_api.py")


def test_every_module_has_a_layer():
    for name in MODULES:
        _layer(name)


@pytest.mark.parametrize("name", sorted(MODULES))
def test_modules_import_only_their_layer_and_below(name):
    mine = ORDER.index(_layer(name))
    for target in _imports(MODULES[name]):
        assert ORDER.index(_layer(target)) <= mine, f"{name} ({_layer(name)}) imports {target}"


def test_the_nlp_forms_build_no_solver():
    # The problem description apart from the solver (acados' split): _nlp makes CasADi
    # expressions and Functions, never an nlpsol, qpsol or conic.
    text = MODULES["_nlp"].read_text()
    assert not re.search(r"\b(nlpsol|qpsol|conic)\(", text)
    assert _imports(MODULES["_nlp"]) <= LAYERS["core"]


def test_no_import_cycle():
    graph = {name: _imports(path) - {name} for name, path in MODULES.items()}
    state: dict[str, int] = {}

    def visit(node: str, trail: list[str]) -> None:
        if state.get(node) == 1:
            raise AssertionError("import cycle: " + " -> ".join([*trail, node]))
        if state.get(node) == 2:
            return
        state[node] = 1
        for nxt in graph.get(node, ()):
            # a package's __init__ importing its own submodules is not a cycle
            if nxt.startswith(f"{node}.") or node == "__init__":
                continue
            visit(nxt, [*trail, node])
        state[node] = 2

    for name in graph:
        visit(name, [])


def test_import_snmpc_loads_neither_the_examples_nor_the_cli_nor_pyplot():
    code = (
        "import sys, snmpc; "
        "bad = [m for m in sys.modules if m.startswith(('snmpc.examples', 'snmpc.cli')) "
        "or m == 'matplotlib.pyplot']; print(bad)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_examples_are_written_with_the_public_api():
    for name in sorted(m for m in LAYERS["plugins"] if m.startswith("examples.")):
        if name == "examples._reproduce":  # the cancer plug-in's command, on the CLI
            continue
        used = _imports(MODULES[name])
        assert used <= {"__init__", "experiment"}, (name, used)


# --------------------------------------------------------------------------- the API

INTERNALS = {
    "ScenarioTranscription", "Guess", "TIMING_PARTS", "VIOLATION_TOL", "SolverStats_",
    "make_controller", "PRESETS", "close_controller",
}  # fmt: skip


def test_the_top_level_api_is_curated():
    names = set(snmpc.__all__)
    assert 18 <= len(names) <= 28, sorted(names)
    assert {"Problem", "ClusteredMPC", "Experiment", "simulate", "run_campaign"} <= names
    for module in MODULES_OF_THE_API:
        assert not INTERNALS & set(module.__all__), module.__name__
        for name in module.__all__:
            assert hasattr(module, name), (module.__name__, name)


def test_nothing_outside_the_examples_names_the_cancer_example():
    pattern = re.compile(r"tumou?r|lymph|patient|chemo", re.I)
    offenders = [
        str(p.relative_to(SRC))
        for p in SRC.rglob("*.py")
        if "examples" not in p.parts and pattern.search(p.read_text())
    ]
    assert offenders == []


def _public_callables():
    seen = set()
    for module in MODULES_OF_THE_API:
        for name in module.__all__:
            obj = getattr(module, name)
            if id(obj) in seen or not callable(obj):
                continue
            seen.add(id(obj))
            if inspect.isclass(obj):
                if obj.__module__ == "typing" or getattr(obj, "_is_protocol", False):
                    continue
                yield f"{name}", obj
                for meth, member in own_members(obj):
                    if not meth.startswith("_") and inspect.isfunction(member):
                        yield f"{name}.{meth}", member
            elif inspect.isfunction(obj):
                yield name, obj


#: Public callables that take ``**kwargs`` and must check the names themselves.
VAR_KEYWORD = {"Experiment.replace"}


@pytest.mark.parametrize(
    ("qualname", "obj"), [pytest.param(q, o, id=q) for q, o in _public_callables()]
)
def test_unknown_keywords_are_refused(qualname, obj):
    sig = inspect.signature(obj)
    takes_any = any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values())
    if qualname in VAR_KEYWORD:
        assert takes_any
    else:
        assert not takes_any, f"{qualname} accepts any keyword: list its parameters"


def test_experiment_replace_refuses_unknown_names():
    from snmpc.examples.tanks import experiment

    with pytest.raises(TypeError, match="unknown experiment setting 'n_clustres'"):
        experiment().replace(n_clustres=3)


def _private_members(tree: ast.AST) -> set[str]:
    """The private names a module defines inside its classes: methods and attributes."""
    found: set[str] = set()
    for cls in (n for n in ast.walk(tree) if isinstance(n, ast.ClassDef)):
        for node in ast.walk(cls):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                found.add(node.name)
            elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
                found.add(node.attr)
            elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                found.add(node.target.id)
    return {n for n in found if n.startswith("_") and not n.startswith("__")}


def _private_reads(name: str) -> list[str]:
    """Where module ``name`` reads a private name of another snmpc module."""
    path = MODULES[name]
    tree = ast.parse(path.read_text())
    own = _private_members(tree)
    others = set().union(
        *(_private_members(ast.parse(p.read_text())) for m, p in MODULES.items() if m != name)
    )
    modules: set[str] = set()  # names bound to snmpc modules
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (
            node.level or (node.module or "").startswith("snmpc")
        ):
            for a in node.names:
                if not a.name.startswith("_") or a.name.startswith("__"):
                    continue
                if any(a.name == m.rsplit(".", 1)[-1] for m in MODULES):
                    modules.add(a.asname or a.name)
                else:
                    bad.append(f"line {node.lineno}: imports {a.name}")
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Attribute) and node.attr.startswith("_")):
            continue
        if node.attr.startswith("__") or (
            isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")
        ):
            continue
        if isinstance(node.value, ast.Name) and node.value.id in modules:
            bad.append(f"line {node.lineno}: {ast.unparse(node)}")
        elif node.attr in others and node.attr not in own:
            bad.append(f"line {node.lineno}: {ast.unparse(node)}")
    return bad


#: Objects of other packages whose attributes a module reads, pinned in pyproject.toml:
#: the do-mpc model and MPC the conversion reads (do-mpc has no accessor for them).
FOREIGN = {"interop._dompc": {"model", "mpc"}}


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_module_reads_another_modules_private_names(name):
    """What modules share has a public name; a leading underscore stays in its module."""
    foreign = FOREIGN.get(name, set())
    bad = [b for b in _private_reads(name) if b.split(": ", 1)[1].split(".")[0] not in foreign]
    assert bad == []
