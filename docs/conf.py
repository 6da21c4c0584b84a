"""Sphinx configuration of BalArm's documentation.

``make docs`` runs ``sphinx -W --keep-going -b html docs docs/_build/html``.

Sphinx with MyST Markdown: the pages are Markdown, as the README is, so text moves between the two as it
is, and GitHub renders every page (its links and images work from the repository too); Sphinx's autodoc
reads ``balarm_env``'s docstrings for the API reference, and its ``-W`` turns every broken cross-reference
into an error. Gymnasium's documentation is built the same way.
"""
from __future__ import annotations

import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(DOCS / "_ext"))

project = "BalArm"
author = "the BalArm authors"
copyright = "BalArm authors, MIT licence"
release = version = "0.1.0"

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "balarm_docs",          # docs/_ext/balarm_docs.py: the env pages and tables generated from the code
]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
# docs/_generated/*.md are read by {include} only (the env pages, in _generated/envs/, are pages of their own)
exclude_patterns = ["_build", "README.md", "Thumbs.db", ".DS_Store", "_generated/*.md"]

myst_enable_extensions = ["dollarmath", "colon_fence", "deflist"]
myst_heading_anchors = 4          # [text](page.md#a-heading) links, checked at build time
suppress_warnings = []

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_mock_imports = []
napoleon_google_docstring = True
napoleon_numpy_docstring = False

html_theme = "furo"
html_title = "BalArm"
html_static_path = []
nitpicky = False
autodoc_inherit_docstrings = False   # gymnasium.Env.step's own docstring is not this project's (nor valid reST)
