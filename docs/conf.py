"""Sphinx configuration for the koopctl documentation (``python -m sphinx -W -b html docs build``).

Sphinx with numpydoc and MyST, the python-control and do-mpc convention: the docstrings are
numpydoc already, the pages are Markdown, and ``-W`` turns every warning into an error.
"""
from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import koopctl  # noqa: E402

project = "koopctl"
author = "the koopctl developers"
release = version = koopctl.__version__
extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "numpydoc",
    "myst_parser",
]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
exclude_patterns = ["_build", "build", "figures/**/README.md"]
myst_enable_extensions = ["dollarmath", "colon_fence"]
myst_heading_anchors = 3
autosummary_generate = True
autodoc_default_options = {"members": True, "inherited-members": False}
autodoc_typehints = "none"            # numpydoc's Parameters sections carry the types
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False
suppress_warnings = ["myst.xref_missing"]  # links to CSV files and folders under figures/
html_theme = "pydata_sphinx_theme"
html_title = "koopctl"
html_static_path: list[str] = []
