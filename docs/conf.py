"""Sphinx configuration of vform's docs site (``make docs``: warnings are errors)."""

from __future__ import annotations

from vform_cli.main import version as installed_version

project = "vform"
author = "vform developers"
copyright = "2026, vform developers (MIT license)"
release = version = installed_version()

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "vform_cli.docs_pages",  # the env options and CLI pages, generated at every build
]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
myst_enable_extensions = ["colon_fence"]
myst_heading_anchors = 3
exclude_patterns = ["_build", "results/data"]
autodoc_member_order = "bysource"
autodoc_typehints = "description"
napoleon_google_docstring = True
napoleon_numpy_docstring = False
html_theme = "furo"
html_title = f"vform {release}"
