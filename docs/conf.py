"""Sphinx configuration of qguide's documentation (``make docs`` -> docs/_build/html).

The pages of this folder are Markdown (MyST); the API reference is generated from the packages'
``__all__`` and the numpydoc docstrings by ``_ext/apigen.py`` at every build.
"""

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "_ext"))
sys.path.insert(0, str(HERE.parent / "src"))  # the checkout's package, installed or not

import qguide  # noqa: E402

project = "qguide"
author = "the qguide authors"
copyright = "the qguide authors, MIT licence"  # noqa: A001
release = version = qguide.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "numpydoc",
    "apigen",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
# models/*_validity.md: sections that scripts/make_pretrained.py --validity writes into the cards,
# which the site shows whole (models/indoor.md, models/street.md)
exclude_patterns = ["_build", "_ext", "**/*.txt", "models/*_validity.md", "models/*_about.md"]
myst_heading_anchors = 3
myst_enable_extensions = ["dollarmath"]

autodoc_default_options = {"member-order": "bysource"}
autodoc_typehints = "none"  # numpydoc's Parameters section carries the types
autosummary_generate = False  # apigen writes the pages; autosummary only draws the tables
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False

html_theme = "alabaster"
html_title = f"qguide {release}"
html_static_path: list[str] = []
