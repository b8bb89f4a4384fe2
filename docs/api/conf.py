"""Sphinx configuration of the greedygp API reference (``make docs``).

Sphinx with numpydoc, because every docstring in greedygp is written in the
numpydoc format (the format of NumPy, SciPy and scikit-learn, whose references
users of this library already read): numpydoc renders the Parameters / Returns /
Attributes sections as they are written, and autodoc reads them from the
installed package, so the reference cannot drift from the code. The build runs
with warnings as errors (``-W``), so a malformed docstring fails CI.
"""

from __future__ import annotations

import greedygp

project = "greedygp"
author = "the greedygp authors"
release = greedygp.__version__
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "numpydoc",
]

# the reference is built offline: no intersphinx inventories are fetched
autosummary_generate = False
autodoc_default_options = {"member-order": "bysource"}
autodoc_typehints = "none"  # numpydoc's Parameters sections carry the types
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_attributes_as_param_list = True
# sections numpydoc checks in every documented object (unknown sections, a
# missing blank line, parameters documented twice); see numpydoc's validation docs
numpydoc_validation_checks = {"GL06", "GL07", "PR03", "PR10"}

exclude_patterns = ["_build"]
html_theme = "alabaster"
html_static_path: list[str] = []
html_title = f"greedygp {release} API reference"
