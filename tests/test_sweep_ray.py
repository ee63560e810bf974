"""The Ray backend of the sweep, against a local Ray instance (``ray.init(num_cpus=2)``)."""
from __future__ import annotations

import dataclasses

import pytest

from torchrl_nsd.experiments.sweep import SweepSpec, run_sweep

ray = pytest.importorskip("ray")

TINY = dict(iterations=4, num_envs=4, horizon=10, drift_onset=2, activation=0, num_resamples=20)


@pytest.mark.slow
def test_ray_backend_runs_and_resumes_like_the_local_one(tmp_path):
    spec = SweepSpec(scenarios=["pendulum-e0.2-c20-i300"], seeds=1, overrides=TINY)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        out = run_sweep(spec, tmp_path / "ray", backend="ray", progress=False)
        again = run_sweep(spec, tmp_path / "ray", backend="ray", progress=False)
    finally:
        ray.shutdown()
    assert (out.executed, out.skipped, out.errors) == (2, 0, {})
    assert (again.executed, again.skipped) == (0, 2)
    local = run_sweep(spec, tmp_path / "local", workers=0, progress=False)

    def strip(res):
        return {k: v for k, v in dataclasses.asdict(res).items() if k != "seconds"}

    assert [strip(r) for r in out.results] == [strip(r) for r in local.results]
    assert sorted(p.name for p in (tmp_path / "ray" / "runs").iterdir()) == sorted(
        p.name for p in (tmp_path / "local" / "runs").iterdir())
