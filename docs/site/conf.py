"""Sphinx configuration of the snmpc documentation site.

Build it with ``python -m sphinx -W --keep-going -b html docs/site docs/site/_build/html``
from the repository root (``pip install ".[docs]"`` first). The tutorials are MyST
notebooks executed at every build; a failing cell fails the build.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# Document and execute this checkout's code, even where another snmpc is installed: the
# notebooks' kernels are separate processes and take the path from the environment.
SRC = str(ROOT / "src")
sys.path.insert(0, SRC)
os.environ["PYTHONPATH"] = os.pathsep.join(
    [SRC, *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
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
    "numpydoc",
]

exclude_patterns = ["_build", "jupyter_execute", "**.ipynb_checkpoints"]
templates_path = ["_templates"]

# --- the API reference: one page per public name, from the numpydoc docstrings
# (made anew at every build, so that no page of a name since removed is left behind)
shutil.rmtree(Path(__file__).parent / "generated", ignore_errors=True)
autosummary_generate = True
autosummary_imported_members = True  # the public names live in private modules
autosummary_ignore_module_all = False  # a module's public names are its __all__
autodoc_typehints = "none"  # the docstrings give the types
autodoc_member_order = "bysource"
# a name of snmpc.__all__ gets its page there, and its module's page links to it
autosummary_context = {"top_level": list(snmpc.__all__)}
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
