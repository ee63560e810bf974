"""The tutorials run: each notebook executes with a small budget and renders its figures.

Each tutorial is a notebook ``tutorials/NN_name.ipynb`` paired with a plain-Python source in
jupytext's percent format ``tutorials/NN_name.py`` (edit either, then ``jupytext --sync``).
The notebooks read ``NSD_TUTORIAL_FAST=1`` to shrink their budgets; the committed notebooks carry
the outputs of a full run (``make notebooks``), which the docs render.
"""
from __future__ import annotations

import ast
import copy
import os
import re
import shutil
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

jupytext = pytest.importorskip("jupytext")
nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

TUTORIALS = Path(__file__).resolve().parents[1] / "tutorials"
NOTEBOOKS = sorted(TUTORIALS.glob("[0-9]*.ipynb"))
# figures each tutorial must render (plt.show() -> image/png display data)
MIN_FIGURES = {"01_drift_on_any_env": 4, "02_nsd_in_your_trainer": 1, "03_reproduce_the_paper": 1,
               "04_ppo_with_nsd": 2}


def _stdout(nb) -> str:
    return "".join(out.get("text", "") for cell in nb.cells if cell.cell_type == "code"
                   for out in cell.get("outputs", []) if out.get("name") == "stdout")


def _printed_list(text: str, label: str) -> list:
    match = re.search(re.escape(label) + r"\s*(\[[^\]]*\])", text)
    assert match, f"the notebook printed no {label!r}"
    return ast.literal_eval(match.group(1))


def check_ppo_tutorial(nb, full: bool) -> None:
    """What tutorial 4 shows (issue 18, item 9): PPO at its own rate (Adam 3e-4 throughout, no regime
    rate), the usual layout (fixed 200-step episodes in lockstep, spanning batches: complete episodes
    in few batches, no random horizons), a SentinelProbe's test; the full run detects the ramp."""
    text = _stdout(nb)
    code = "\n".join(cell.source for cell in nb.cells if cell.cell_type == "code")
    assert "actor learning rate over the run: 3.0e-04 to 3.0e-04" in text
    assert "test sentinel_test, regime learning rate None" in text
    assert "SentinelProbe(" in code and "RandomHorizon" not in code and "regime_lr=" not in code
    episodes = _printed_list(text, "complete episodes in the learner's batches, first 12 iterations:")
    n_envs = int(re.search(r"(\d+) envs x \d+ steps per batch", text).group(1))
    ends = [e for e in episodes if e]
    assert ends and set(ends) == {n_envs} and len(ends) <= len(episodes) // 3, episodes  # lockstep episodes
    if full:
        detections = _printed_list(text, "detections at iterations")
        onset = int(re.search(r"\(onset i\* = (\d+)\)", text).group(1))
        assert detections and onset <= detections[0] <= onset + 20, (detections, onset)


CHECKS = {"04_ppo_with_nsd": check_ppo_tutorial}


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
    if path.stem in CHECKS:
        CHECKS[path.stem](nb, full=True)


def test_the_ppo_checks_see_a_regime_rate_and_a_missed_change():
    """The checks above fail on tutorial 4's committed run edited to show a regime rate, or no detection."""
    nb = nbformat.read(TUTORIALS / "04_ppo_with_nsd.ipynb", as_version=4)
    check_ppo_tutorial(nb, full=True)
    for old, new in [("learning rate over the run: 3.0e-04", "learning rate over the run: 1.0e-05"),
                     ("detections at iterations [", "detections at iterations [], was [")]:
        edited = copy.deepcopy(nb)
        for cell in edited.cells:
            for out in cell.get("outputs", []) if cell.cell_type == "code" else []:
                if out.get("name") == "stdout":
                    out["text"] = out["text"].replace(old, new)
        with pytest.raises(AssertionError):
            check_ppo_tutorial(edited, full=True)


def test_the_sync_check_sees_an_edit_on_one_side(tmp_path):
    """Editing the .py alone (or the notebook alone) breaks the pairing check above."""
    path = NOTEBOOKS[0]
    py = jupytext.read(path.with_suffix(".py"))
    edited = next(cell for cell in py.cells if cell.cell_type == "code")
    edited.source += "\nprint('edited on one side')"
    assert _cells(jupytext.read(path)) != _cells(py)


def _execute(path: Path) -> tuple:
    """Execute ``path`` with the small budget in a fresh kernel whose working directory is a new
    scratch folder; returns the executed notebook and that folder."""
    scratch = Path(tempfile.mkdtemp(prefix=f"tutorial_{path.stem}_"))
    env = dict(os.environ, NSD_TUTORIAL_FAST="1", OMP_NUM_THREADS="1")
    env.pop("MPLBACKEND", None)  # the kernel's inline backend renders PNGs
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=240, kernel_name="python3",
                                     resources={"metadata": {"path": str(scratch)}})  # run in the scratch dir
    client.execute(env=env)
    return nb, scratch


_RUNS: dict = {}


def start_in_background(paths) -> None:
    """Start executing the tutorials one after the other in a background thread (called by
    ``conftest.pytest_collection_finish`` when their test is selected): each runs in its own kernel
    process, on the core the single-threaded suite leaves idle, so the suite waits for them at most
    at the end instead of running them in line."""
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tutorials")
    for path in paths:
        _RUNS.setdefault(Path(path), pool.submit(_execute, Path(path)))
    pool.shutdown(wait=False)


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes_and_renders_figures(path):
    run = _RUNS.get(path)
    nb, scratch = run.result() if run is not None else _execute(path)
    try:
        outputs = [out for cell in nb.cells if cell.cell_type == "code" for out in cell.get("outputs", [])]
        errors = [out for out in outputs if out.get("output_type") == "error"]
        assert not errors, errors
        figures = [out for out in outputs if "image/png" in out.get("data", {})]
        assert len(figures) >= MIN_FIGURES.get(path.stem, 1), f"{path.name} rendered {len(figures)} figures"
        assert not list(scratch.iterdir()), "tutorials must not write files"
        if path.stem in CHECKS:
            CHECKS[path.stem](nb, full=False)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
