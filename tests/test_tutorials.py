"""The tutorials run: each notebook executes with a small budget and renders its figures.

Each tutorial is a notebook ``tutorials/NN_name.ipynb`` paired with a plain-Python source in
jupytext's percent format ``tutorials/NN_name.py`` (edit either, then ``jupytext --sync``).
The notebooks read ``NSD_TUTORIAL_FAST=1`` to shrink their budgets; the committed notebooks carry
the outputs of a full run (``make notebooks``), which the docs render.
"""
from __future__ import annotations

from pathlib import Path

import pytest

jupytext = pytest.importorskip("jupytext")
nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

TUTORIALS = Path(__file__).resolve().parents[1] / "tutorials"
NOTEBOOKS = sorted(TUTORIALS.glob("[0-9]*.ipynb"))
# figures each tutorial must render (plt.show() -> image/png display data)
MIN_FIGURES = {"01_drift_on_any_env": 4, "02_nsd_in_your_trainer": 1, "03_reproduce_the_paper": 1,
               "04_ppo_with_nsd": 3}


def _cells(nb):
    return [(cell.cell_type, cell.source.strip()) for cell in nb.cells]


def test_every_tutorial_is_found():
    assert {p.stem for p in NOTEBOOKS} >= set(MIN_FIGURES)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_and_source_are_paired_and_in_sync(path):
    source = path.with_suffix(".py")
    assert source.exists(), f"{path.name} has no paired {source.name}"
    nb, py = jupytext.read(path), jupytext.read(source)
    assert _cells(nb) == _cells(py), f"{path.name} and {source.name} differ: run `jupytext --sync {path.name}`"
    for doc in (nb, py):
        assert doc.metadata["jupytext"]["formats"] == "ipynb,py:percent"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_notebook_carries_its_full_run(path):
    """A code host and ``make docs`` show the committed outputs: every code cell ran, without error,
    top to bottom in one kernel, and the figures are there (``make notebooks`` writes them)."""
    nb = nbformat.read(path, as_version=4)
    code = [cell for cell in nb.cells if cell.cell_type == "code" and cell.source.strip()]  # an empty cell gets no count
    counts = [cell.get("execution_count") for cell in code]
    assert counts == list(range(1, len(code) + 1)), f"{path.name}: run `make notebooks` (execution counts {counts})"
    outputs = [out for cell in code for out in cell.get("outputs", [])]
    assert not [out for out in outputs if out.get("output_type") == "error"]
    figures = [out for out in outputs if "image/png" in out.get("data", {})]
    assert len(figures) >= MIN_FIGURES.get(path.stem, 1), f"{path.name} holds {len(figures)} figures"


def test_the_sync_check_sees_an_edit_on_one_side(tmp_path):
    """Editing the .py alone (or the notebook alone) breaks the pairing check above."""
    path = NOTEBOOKS[0]
    py = jupytext.read(path.with_suffix(".py"))
    edited = next(cell for cell in py.cells if cell.cell_type == "code")
    edited.source += "\nprint('edited on one side')"
    assert _cells(jupytext.read(path)) != _cells(py)


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes_and_renders_figures(path, tmp_path, monkeypatch):
    monkeypatch.setenv("NSD_TUTORIAL_FAST", "1")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend renders PNGs
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=240, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})  # run in a scratch dir
    client.execute()
    outputs = [out for cell in nb.cells if cell.cell_type == "code" for out in cell.get("outputs", [])]
    errors = [out for out in outputs if out.get("output_type") == "error"]
    assert not errors, errors
    figures = [out for out in outputs if "image/png" in out.get("data", {})]
    assert len(figures) >= MIN_FIGURES.get(path.stem, 1), f"{path.name} rendered {len(figures)} figures"
    assert not list(tmp_path.iterdir()), "tutorials must not write files"
