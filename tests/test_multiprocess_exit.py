"""A script that collects from this package's env and policy in torchrl's ``MultiSyncCollector``
exits once it is done (issue 18, item 10).

With torchrl 0.14.1 on Python 3.11 such a script hung at interpreter finalisation: the collector
(a module global of ``__main__``) still held its default ``SharedMemWeightSyncScheme``, whose
``__del__`` puts a "stop" on a ``multiprocessing.Queue`` that had never started its feeder thread;
starting a thread while the interpreter finalises never returns (CPython issue #87950).
"""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# The script: 2 workers, the ``__main__`` guard, ``collector.shutdown()`` called, the
# collector left a module global. Once it has shut down, a watchdog gives finalisation
# FINALISE_S seconds: past that it prints every thread's stack and exits with code 1.
FINALISE_S = 20
SCRIPT = textwrap.dedent(
    f"""
    import faulthandler
    import sys

    import torch
    from torchrl.collectors import MultiSyncCollector

    from torchrl_nsd import VectorPendulumEnv, make_mlp_policy


    def make_env():
        return VectorPendulumEnv(num_envs=2, max_steps=10, seed=0)


    if __name__ == "__main__":
        torch.set_num_threads(1)
        policy = make_mlp_policy(make_env())
        collector = MultiSyncCollector([make_env, make_env], policy, frames_per_batch=40, total_frames=40)
        for data in collector:
            print("batch", tuple(data.shape), flush=True)
        collector.shutdown()
        print("shut down", flush=True)
        faulthandler.dump_traceback_later({FINALISE_S}, exit=True)
    """
)


@pytest.mark.slow
def test_multisync_collector_script_exits(tmp_path):
    script = tmp_path / "collect.py"
    script.write_text(SCRIPT)
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env = dict(os.environ, PYTHONPATH=path, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=300)
    out = proc.stdout + proc.stderr
    assert "batch (2, 2, 10)" in proc.stdout, out  # 2 workers x 2 envs x 10 steps: the data came
    assert "shut down" in proc.stdout, out
    assert proc.returncode == 0, f"the script did not exit within {FINALISE_S} s of its shutdown:\n{out}"


def test_scheme_finalizer_skips_only_while_the_interpreter_finalizes(monkeypatch):
    import torchrl_nsd  # noqa: F401  (importing the package guards the finalizer)
    from torchrl.weight_update import SharedMemWeightSyncScheme

    calls = []
    monkeypatch.setattr(SharedMemWeightSyncScheme, "shutdown", lambda self: calls.append(sys.is_finalizing()))
    scheme = SharedMemWeightSyncScheme()
    scheme.__del__()  # an ordinary collection: the scheme shuts down
    monkeypatch.setattr(sys, "is_finalizing", lambda: True)
    scheme.__del__()  # at interpreter finalisation: skipped (its queue thread could never start)
    monkeypatch.undo()
    assert calls == [False]
