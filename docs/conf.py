"""Sphinx configuration of the torchrl_nsd documentation (``make docs``).

The build needs no network: no intersphinx inventory is fetched, so references to torch, TorchRL,
tensordict and the other libraries render as plain text (``nitpick_ignore_regex``), while every
unresolved reference to this project's own names is an error (``-W --keep-going``, ``nitpicky``).
The API pages are generated from ``torchrl_nsd.__all__`` (``_ext/nsd_api.py``); the tutorials are
the notebooks of ``tutorials/``, rendered with their committed outputs, or executed again with
``NSD_DOCS_EXECUTE=1`` (``NSD_TUTORIAL_FAST=1`` for the small budget: what CI builds).
"""
from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path[:0] = [str(ROOT), str(DOCS / "_ext")]

import nsd_api  # noqa: E402
import torchrl_nsd  # noqa: E402

project = "torchrl_nsd"
author = "torchrl_nsd contributors"
copyright = author
release = version = torchrl_nsd.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "myst_nb",
    "nsd_api",
]
html_theme = "furo"
html_title = "torchrl_nsd"
html_static_path: list[str] = []

# --- the pages -------------------------------------------------------------------------------
root_doc = "index"
exclude_patterns = [
    "_build", "_ext", "**/.ipynb_checkpoints", "jupyter_execute",
    "reproduction/table4.md", "reproduction/avx2/table4.md",  # quoted by the pages around them
    "benchmark/runs",
]
suppress_warnings = ["myst.header"]  # generated tables (results.md) start at a level-1 title and skip levels
myst_enable_extensions = ["dollarmath", "colon_fence"]
myst_heading_anchors = 3

nsd_api.write_api_pages(DOCS / "api")

# The tutorials live in tutorials/ (jupytext pairs); Sphinx reads copies of the notebooks.
TUTORIALS = DOCS / "tutorials"
for notebook in sorted((ROOT / "tutorials").glob("[0-9]*.ipynb")):
    copy = TUTORIALS / notebook.name
    if not copy.exists() or copy.read_bytes() != notebook.read_bytes():
        shutil.copyfile(notebook, copy)

# --- autodoc ---------------------------------------------------------------------------------
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_inherit_docstrings = False  # an override of a TorchRL method does not repeat TorchRL's docstring
autodoc_default_options = {"show-inheritance": False}
autosummary_generate = False
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False

nitpicky = True
_OUTSIDE = r"(torch|torchrl|tensordict|numpy|np|gymnasium|gym|river|ray|matplotlib|scipy|pathlib|collections|typing|dataclasses|concurrent)"
nitpick_ignore_regex = [
    (r"py:.*", _OUTSIDE + r"(\..*)?"),
    (r"py:.*", r"(Tensor|TensorDict|TensorDictBase|TensorDictModule|Module|Optimizer|Generator|Path|Callable|Sequence|Iterable|Iterator|Mapping|Any|Literal|NestedKey|EnvBase|Transform|Trainer|TrainerHookBase|ProbabilisticActor|TensorSpec|Composite|ArrayLike|optional|callable)"),
    (r"py:.*", r"(int|float|str|bool|dict|list|tuple|set|object|type|None|bytes|complex)"),
]

# --- notebooks -------------------------------------------------------------------------------
nb_execution_mode = "force" if os.environ.get("NSD_DOCS_EXECUTE") == "1" else "off"
nb_execution_timeout = 900
nb_execution_raise_on_error = True
nb_execution_show_tb = True
nb_merge_streams = True
nb_execution_in_temp = True  # a tutorial writes no file
