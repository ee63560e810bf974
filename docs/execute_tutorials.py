"""Execute tutorial notebooks in full mode and store their outputs in place (``make notebooks``).

The committed ``tutorials/*.ipynb`` carry the outputs and figures of a full run, so a code host and
``make docs`` show them without running anything. Each notebook runs in a scratch directory (a
tutorial writes no file), with one thread per op and the inline backend's PNG figures.
"""
from __future__ import annotations

import os
import re
import sys
import tempfile
import time
from pathlib import Path

import nbclient
import nbformat


# what importing torchrl/ray prints in a kernel without ipywidgets: noise, and it names local paths
_IMPORT_NOISE = re.compile(r"^(.*TqdmWarning: IProgress not found.*|\s+from \.autonotebook import .*|.*Missing packages: \['ipywidgets'\].*)\n?",
                           flags=re.M)


def drop_import_noise(nb) -> None:
    """Remove the import-time warnings above from ``nb``'s stderr outputs (other stderr stays)."""
    for cell in nb.cells:
        outputs = []
        for out in cell.get("outputs", []):
            if out.get("name") == "stderr":
                out["text"] = _IMPORT_NOISE.sub("", out["text"])
                if not out["text"].strip():
                    continue
            outputs.append(out)
        if cell.cell_type == "code":
            cell.outputs = outputs


def execute(path: Path, timeout: int = 3600) -> float:
    """Run ``path`` top to bottom and write it back with its outputs; returns the seconds it took."""
    nb = nbformat.read(path, as_version=4)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as scratch:
        nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3",
                                resources={"metadata": {"path": scratch}}).execute()
    for cell in nb.cells:  # no per-run timestamps in the committed file
        cell.metadata.pop("execution", None)
    drop_import_noise(nb)
    nbformat.write(nb, path)
    return time.perf_counter() - start


if __name__ == "__main__":
    os.environ.pop("NSD_TUTORIAL_FAST", None)  # full mode
    os.environ.pop("MPLBACKEND", None)  # the kernel's inline backend renders PNGs
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    for arg in sys.argv[1:]:
        print(f"{arg}: {execute(Path(arg)):.0f} s", flush=True)
