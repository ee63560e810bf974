"""The tutorials run: each notebook executes with a small budget and renders its figures.

Each tutorial is a notebook ``tutorials/NN_name.ipynb`` paired with a plain-Python source in
jupytext's percent format ``tutorials/NN_name.py`` (edit either, then ``jupytext --sync``).
The notebooks read ``NSD_TUTORIAL_FAST=1`` to shrink their budgets.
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
    assert not any(cell.get("outputs") for cell in nb.cells if cell.cell_type == "code"), "commit notebooks without outputs"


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
