"""Sphinx configuration of the osp-pyro docs: Markdown pages (MyST), the rendered notebooks (myst-nb, never
executed here) and the API reference from the public packages' docstrings (autodoc / autosummary).

Build with warnings as errors (about a minute):  .venv/bin/python -m sphinx -W --keep-going -q -b html docs docs/_build
"""
import io
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OSP_DATA_DIR", str(ROOT.parent / "shared" / "data"))

project = "osp-pyro"
author = "the osp-pyro developers"
copyright = "2026, the osp-pyro developers"

extensions = ["myst_nb", "sphinx.ext.autodoc", "sphinx.ext.autosummary", "sphinx.ext.mathjax",
              "sphinx.ext.viewcode"]
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3
nb_execution_mode = "off"            # docs/notebooks/ are full runs stored with their outputs: render, never run
exclude_patterns = ["_build", "**.ipynb_checkpoints"]
source_suffix = {".md": "myst-nb", ".ipynb": "myst-nb", ".rst": "restructuredtext"}

autosummary_generate = True
autosummary_generate_overwrite = True
autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": False}
autodoc_typehints = "signature"
autodoc_member_order = "bysource"
autodoc_inherit_docstrings = False
add_module_names = False

html_theme = "alabaster"
html_theme_options = {"description": "OSP pedestrian prediction as a Pyro model", "fixed_sidebar": True,
                      "page_width": "1180px", "sidebar_width": "230px"}
html_static_path = []
html_title = "osp-pyro"


def _is_clean_rst(text: str) -> bool:
    """True if docutils parses the docstring without a warning. Sphinx-only roles (``:func:`x```) are read as
    plain interpreted text first, since bare docutils does not know them."""
    import re

    from docutils.core import publish_doctree
    from docutils.utils import Reporter
    text = re.sub(r":(?:py:)?(?:func|class|meth|mod|attr|data|obj|exc):`", "`", text)
    stream = io.StringIO()
    try:
        publish_doctree(text, settings_overrides={"report_level": Reporter.WARNING_LEVEL, "halt_level": 5,
                                                  "warning_stream": stream})
    except Exception:
        return False
    return not stream.getvalue()


def _literal_if_not_rst(app, what, name, obj, options, lines):
    """Docstrings are plain prose with shapes and equations (``sum_k w_k |x_k - x|``), not all of it valid
    reStructuredText: a docstring docutils cannot read cleanly is shown as written, in a literal block, so the
    build (warnings as errors) never fails on a docstring's typography and never hides its text."""
    if lines and not _is_clean_rst("\n".join(lines)):
        lines[:] = ["::", ""] + ["    " + line for line in lines] + [""]


API_PACKAGES = {"osp_pyro": "The model package: data, geometry, parameters, the Pyro model, simulated scenes.",
                "inference": "The inference package: predict, forecast, decision posteriors, fitting, evaluation."}


def write_api_pages(app=None):
    """One page per public package listing every name of its ``__all__`` (so a name added there is documented
    without editing the docs): the package docstring, then an autosummary table whose entries get their own
    pages under ``api/generated/``. The pages are build products (git-ignored)."""
    import importlib
    for package, summary in API_PACKAGES.items():
        names = sorted(importlib.import_module(package).__all__, key=str.lower)
        lines = [f"``{package}``", "=" * (len(package) + 4), "", summary, "",
                 f".. automodule:: {package}", "   :no-members:", "", f".. currentmodule:: {package}", "",
                 ".. autosummary::", "   :toctree: generated", "", *[f"   {name}" for name in names], ""]
        path = Path(__file__).parent / "api" / f"{package}.rst"
        text = "\n".join(lines)
        if not path.exists() or path.read_text() != text:
            path.write_text(text)


write_api_pages()


def setup(app):
    app.connect("autodoc-process-docstring", _literal_if_not_rst)
