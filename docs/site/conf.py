"""Sphinx configuration of the snmpc documentation site.

Build it with ``python -m sphinx -W --keep-going -b html docs/site docs/site/_build/html``
from the repository root (``pip install ".[docs]"`` first). The tutorials are MyST
notebooks executed at every build; a failing cell fails the build.
"""

from __future__ import annotations

import importlib
import inspect
import os
import pkgutil
import re
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# Document and execute this checkout's code, even where another snmpc is installed: the
# notebooks' kernels are separate processes and take the path from the environment.
SRC = str(ROOT / "src")
sys.path.insert(0, SRC)
# The gallery's pages import their helper, gallery/gallery_tools.py, the same way.
GALLERY = str(Path(__file__).parent / "gallery")
os.environ["PYTHONPATH"] = os.pathsep.join(
    [SRC, GALLERY, *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
)

import snmpc  # noqa: E402

project = "snmpc"
author = "snmpc developers"
copyright = "snmpc developers"
version = release = snmpc.__version__

extensions = [
    "myst_nb",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "sphinx-mathjax-offline",  # MathJax from the package into _static: no network needed
    "sphinx_click",  # the command line's pages, from its click commands
    "numpydoc",
]

exclude_patterns = ["_build", "jupyter_execute", "**.ipynb_checkpoints"]
templates_path = ["_templates"]
html_static_path = ["_static"]
html_css_files = ["snmpc.css"]  # wide tables, code and equations wrap or fit the column

# Every cross-reference must resolve (the build runs with -W): a dead link fails it.
nitpicky = True
# The build has no network, so no intersphinx inventory: the few types of other projects
# that the docstrings name are left as plain text, and only they.
nitpick_ignore = [
    ("py:class", "enum.Enum"),  # the base of snmpc.nmpc.Refusal
    ("py:class", "numpy.random.Generator"),
    ("py:func", "sklearn.base.clone"),
    ("py:class", "sklearn.base.BaseEstimator"),  # the bases of snmpc.clustering.BatchedKMeans
    ("py:class", "sklearn.base.ClusterMixin"),
]
#: References to names no page documents, in docstrings of modules that this site does
#: not edit: each entry goes with the docstring's fix (tests/test_docs.py fails on an
#: entry whose reference is gone from the source, so the list only shrinks).
PENDING = []
nitpick_ignore += [(role, target.lstrip("~")) for role, target, _ in PENDING]

# --- the API reference: one page per public name, from the numpydoc docstrings
# (made anew at every build, so that no page of a name since removed is left behind)
shutil.rmtree(Path(__file__).parent / "generated", ignore_errors=True)
autosummary_generate = True
autosummary_imported_members = True  # the public names live in private modules
autosummary_ignore_module_all = False  # a module's public names are its __all__
autodoc_typehints = "none"  # the docstrings give the types
autodoc_member_order = "bysource"
# The modules of the API reference (api.md lists the same).
API_MODULES = [
    "snmpc",
    "snmpc.nmpc",
    "snmpc.clustering",
    "snmpc.experiment",
    "snmpc.realtime",
    "snmpc.interop",
    "snmpc.settings",
    "snmpc.examples",
]


def _external_bases() -> dict[str, str]:
    """For every public class: the classes of its MRO from other packages, by name.

    A class page lists the members it inherits from snmpc's classes (the loop API of
    the controllers lives on a private base) and none of those of ``object``, ``tuple``,
    ``Enum``, ...: the value of autodoc's ``:inherited-members:``.
    """
    out = {}
    for modname in API_MODULES:
        module = importlib.import_module(modname)
        for name in getattr(module, "__all__", []):
            obj = getattr(module, name)
            if inspect.isclass(obj):
                other = [
                    c.__name__ for c in obj.__mro__[1:] if c.__module__.split(".")[0] != "snmpc"
                ]
                out[f"{modname}.{name}"] = ",".join(dict.fromkeys(other)) or "object"
    return out


# a name of snmpc.__all__ gets its page there, and its module's page links to it
autosummary_context = {
    "top_level": list(snmpc.__all__),
    "external_bases": _external_bases(),
    # the shipped models: the modules of snmpc.examples, each a page of its own
    "example_modules": [
        f"snmpc.examples.{m.name}"
        for m in pkgutil.iter_modules(importlib.import_module("snmpc.examples").__path__)
        if not m.name.startswith("_")
    ],
}
numpydoc_show_class_members = False  # the class template lists the members
numpydoc_class_members_toctree = False

# --- the tutorials: MyST notebooks, executed at every build, an error fails it
nb_execution_mode = "force"
nb_execution_raise_on_error = True
nb_execution_show_tb = True
nb_execution_timeout = 300
nb_execution_in_temp = True  # the studies' folders go to a temporary directory
nb_merge_streams = True
myst_enable_extensions = ["dollarmath", "colon_fence"]
myst_heading_anchors = 3  # the included READMEs link to their own sections

html_theme = "furo"
html_title = f"snmpc {release}"


# --- names in docstrings resolve as the code that holds them would resolve them
def _documented(env) -> dict[int, str]:
    """The documented Python objects (modules, classes, functions), by identity."""
    cache = getattr(env, "_snmpc_documented", None)
    if cache is None:
        cache = {}
        for fullname, entry in env.get_domain("py").objects.items():
            if entry.objtype not in ("module", "class", "function", "exception"):
                continue
            obj = _import(fullname)
            if obj is not None:  # the shortest documented name of an object wins
                key = id(obj)
                if key not in cache or len(fullname) < len(cache[key]):
                    cache[key] = fullname
        env._snmpc_documented = cache
    return cache


def _import(dotted: str):
    """The object named ``dotted`` (module, then attributes), or None."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        try:
            for part in parts[i:]:
                obj = getattr(obj, part)
        except AttributeError:
            return None
        return obj
    return None


def _scope(node) -> list:
    """Where a reference's name is looked up: the documented object whose docstring
    holds it (its class, then its module's globals), else the page's class and module."""
    scopes = []
    source = node.source or ""
    match = re.search(r"docstring of ([\w.]+)", source)
    holder = None
    if match:  # a property or an attribute: the class that holds it
        dotted = match.group(1)
        while dotted and holder is None:
            holder = _import(dotted)
            if not (
                inspect.isclass(holder) or inspect.isfunction(holder) or inspect.ismodule(holder)
            ):
                holder, dotted = None, dotted.rpartition(".")[0]
    if holder is None:
        modname, clsname = node.get("py:module"), node.get("py:class")
        holder = _import(f"{modname}.{clsname}" if clsname else modname or "")
    while holder is not None and not inspect.ismodule(holder):
        if inspect.isclass(holder):
            scopes.append(holder)
        owner = getattr(holder, "__module__", None)
        qual = getattr(holder, "__qualname__", "")
        if "." in qual and inspect.isfunction(holder):  # a method: its class first
            cls = _import(f"{owner}.{qual.rsplit('.', 1)[0]}")
            if inspect.isclass(cls):
                scopes.append(cls)
        holder = sys.modules.get(owner) if owner else None
    if holder is not None:
        scopes.append(holder)
    return scopes


def _resolve_in_source(app, env, node, contnode):
    """Resolve a Python reference that Sphinx did not: its first name looked up where the
    docstring's code lives (``ScenarioSet`` in ``snmpc._stochastic`` is the class
    imported there), then the documented name of that object (``snmpc.clustering.
    ScenarioSet``) with the rest of the reference. Nothing is guessed: a name that is not
    bound there, or whose object has no page, stays unresolved (and fails the build)."""
    if node.get("refdomain") != "py":
        return None
    target = node["reftarget"].lstrip(".~")
    head, _, rest = target.partition(".")
    documented = _documented(env)
    obj = _import(target) if rest else None  # a full dotted name: its documented alias
    found, bound = None, False
    if obj is not None and id(obj) in documented:
        found = documented[id(obj)]
    else:
        for scope in _scope(node):
            value = getattr(scope, head, None)
            bound = bound or value is not None
            if value is not None and id(value) in documented:
                found = documented[id(value)] + (f".{rest}" if rest else "")
                break
            if inspect.isclass(scope) and value is not None and id(scope) in documented:
                found = f"{documented[id(scope)]}.{target}"  # a member of the class
                break
    domain = env.get_domain("py")
    if found is None and not bound:  # not bound where the docstring is: one documented
        # object of that name (Sphinx's own search of a ".name" reference), else none
        matches = domain.find_obj(env, None, None, target, node["reftype"], 1)
        if len(matches) == 1:
            found = matches[0][0]
    if found is None or found == target:
        return None
    return domain.resolve_xref(
        env, node["refdoc"], app.builder, node["reftype"], found, node, contnode
    )


def _public_bases(app, name, obj, options, bases) -> None:
    """A class shows the bases a reader can look up: private ones (``_Loop``) dropped."""
    bases[:] = [
        b
        for b in bases
        if not b.__name__.startswith("_")
        and (b.__module__.split(".")[0] != "snmpc" or _public_name(b) is not None)
    ]


def _public_name(cls) -> str | None:
    for modname in API_MODULES:
        module = importlib.import_module(modname)
        for name in getattr(module, "__all__", []):
            if getattr(module, name, None) is cls:
                return f"{modname}.{name}"
    return None


def _no_type_docstring(app, what, name, obj, options, lines) -> None:
    """A constant without a doc comment shows its value, not its type's docstring
    (autodoc gives an ``ndarray`` constant the docstring of ``numpy.ndarray``)."""

    def text(doc: str) -> list[str]:
        return [line.strip() for line in doc.splitlines() if line.strip()]

    if what in ("data", "attribute") and not callable(obj) and lines:
        own = text(type(obj).__doc__ or "")[:2]
        if own and set(own) <= set(text("\n".join(lines))):
            lines.clear()


def setup(app) -> None:
    app.connect("autodoc-process-docstring", _no_type_docstring, priority=100)  # before numpydoc
    app.connect("missing-reference", _resolve_in_source)
    app.connect("autodoc-process-bases", _public_bases)
