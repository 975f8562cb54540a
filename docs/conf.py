"""Sphinx configuration: MyST Markdown pages, API reference from the docstrings."""

from pathlib import Path

project = "sb3-kreg"
author = "sb3-kreg developers"
release = (Path(__file__).resolve().parent.parent / "sb3_kreg" / "version.txt").read_text().strip()
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.viewcode",
]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
myst_enable_extensions = ["colon_fence", "dollarmath"]
myst_heading_anchors = 3
exclude_patterns = ["_build"]

autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_inherit_docstrings = False
napoleon_google_docstring = False
napoleon_numpy_docstring = False
# SB3's and torch's own docstrings and types are not ours to fix; a link to a missing page or heading is a
# warning, so the -W build fails on it.
suppress_warnings = ["ref.python"]
nitpicky = False

html_theme = "sphinx_rtd_theme"
html_static_path = ["_static"]
html_title = f"sb3-kreg {release}"
