"""A sweep killed with SIGKILL mid-way and started again keeps every finished run and
produces the same final table as an uninterrupted sweep (issue 5, reliability)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ARGS = ["reproduce", "--configs", "a", "--seeds", "3", "--workers", "0", "--no-plots", "--no-progress",
        "--seeds-per-task", "1",
        "--set", "iterations=10", "num_envs=6", "horizon=12", "drift_onset=5", "activation=0", "window=2",
        "num_resamples=30"]


def _cli(out: Path) -> list[str]:
    return [sys.executable, "-m", "torchrl_nsd.cli", *ARGS, "--out", str(out)]


def _run_files(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((out / "runs").glob("*.json"))}


@pytest.mark.slow
def test_sigkill_mid_sweep_then_resume(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    killed = tmp_path / "killed"
    proc = subprocess.Popen(_cli(killed), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        if (killed / "runs").exists() and len(_run_files(killed)) >= 2:
            break
        time.sleep(0.2)
    assert proc.poll() is None, "the sweep finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    finished = _run_files(killed)
    assert 1 <= len(finished) < 6, "the kill should land mid-sweep"

    subprocess.run(_cli(killed), env=env, check=True, capture_output=True, timeout=600)
    resumed = _run_files(killed)
    assert len(resumed) == 6
    for name, content in finished.items():  # finished runs were kept, not redone
        assert resumed[name] == content

    clean = tmp_path / "clean"
    subprocess.run(_cli(clean), env=env, check=True, capture_output=True, timeout=600)
    assert (killed / "table4.md").read_text() == (clean / "table4.md").read_text()
    assert set(_run_files(clean)) == set(resumed)
