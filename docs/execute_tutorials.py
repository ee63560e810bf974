"""Execute tutorial notebooks in full mode and store their outputs in place (``make notebooks``).

The committed ``tutorials/*.ipynb`` carry the outputs and figures of a full run, so a code host and
``make docs`` show them without running anything. Each notebook runs in a scratch directory (a
tutorial writes no file), with one thread per op and the inline backend's PNG figures.
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import nbclient
import nbformat


def execute(path: Path, timeout: int = 3600) -> float:
    """Run ``path`` top to bottom and write it back with its outputs; returns the seconds it took."""
    nb = nbformat.read(path, as_version=4)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as scratch:
        nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3",
                                resources={"metadata": {"path": scratch}}).execute()
    for cell in nb.cells:  # no per-run timestamps in the committed file
        cell.metadata.pop("execution", None)
    nbformat.write(nb, path)
    return time.perf_counter() - start


if __name__ == "__main__":
    os.environ.pop("NSD_TUTORIAL_FAST", None)  # full mode
    os.environ.pop("MPLBACKEND", None)  # the kernel's inline backend renders PNGs
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    for arg in sys.argv[1:]:
        print(f"{arg}: {execute(Path(arg)):.0f} s", flush=True)
