"""Sphinx configuration for the torchrl_goalplan documentation."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

project = "torchrl_goalplan"
author = "torchrl_goalplan developers"
release = "0.1.0"

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.viewcode",
    "sphinx.ext.intersphinx",
    "myst_parser",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build"]
html_theme = "furo"
html_title = "torchrl_goalplan"

autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
napoleon_google_docstring = True
napoleon_numpy_docstring = False
myst_heading_anchors = 3
nitpicky = False
# Stored objects.inv files are unreachable offline: cross-links to torch/torchrl stay plain text.
intersphinx_mapping = {}
suppress_warnings = ["myst.header"]
napoleon_use_ivar = True
