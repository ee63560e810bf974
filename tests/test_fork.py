"""Shared prefixes trained once: a forked run equals the run trained from iteration 0, bitwise."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from torchrl_nsd import NSDConfig
from torchrl_nsd.engines import SeedBatchedRunner
from torchrl_nsd.engines.branching import branch_point, run_branched
from torchrl_nsd.experiments.benchmark import BenchmarkScenario, BenchmarkSpec
from torchrl_nsd.experiments.benchmark import run as run_module
from torchrl_nsd.experiments.benchmark.run import execute_task, run_tasks
from torchrl_nsd.detection import PageHinkleyDetector
from torchrl_nsd.experiments.benchmark.observers import ReturnsTestObserver, StreamingObserver

SEEDS = [0, 1]


def _cfg(**kw):
    base = dict(iterations=24, num_envs=10, horizon=15, drift_onset=12, drift_slope=1.0, drift_duration=4,
                activation=8, window=2, threshold=1, alpha=0.2, rearm_after=5, num_resamples=60, progress_bar=False)
    base.update(kw)
    return NSDConfig(**base)


def _trunk(cfg, steps):
    trunk = SeedBatchedRunner(dataclasses.replace(cfg, drift=False), SEEDS)
    for _ in range(steps):
        trunk.step()
    return trunk


def _summary(runner, results, observer):
    return ([r.returns for r in results], [r.detections for r in results], observer.alarms(),
            [dict(runner.policies[j].named_parameters())["module.0.module.0.0.weight"].detach().clone() for j in range(2)])


@pytest.mark.parametrize("branch", [dict(), dict(drift_onset=9, drift_slope=-2.0, iterations=20)])
def test_forked_branches_equal_unshared_runs(branch):
    """Two branches of one trunk, each with its own observer, against the same runs from scratch."""
    trunk = _trunk(_cfg(), 7)
    cfg = _cfg(**branch)
    alone_obs, fork_obs = ReturnsTestObserver(), ReturnsTestObserver()
    alone = SeedBatchedRunner(cfg, SEEDS, observers=[alone_obs])
    want = _summary(alone, alone.run(), alone_obs)
    forked = trunk.fork(cfg, observers=[fork_obs])
    got = _summary(forked, forked.run(), fork_obs)
    assert got[:3] == want[:3]
    assert all(torch.equal(a, b) for a, b in zip(got[3], want[3]))
    assert any(want[1]) or any(want[2])  # the branches do alarm: the comparison covers the detectors
    assert trunk.iteration == 7 and len(trunk.returns[0]) == 7  # the trunk itself is untouched


def test_a_streaming_observer_bound_to_a_fork_sees_the_iterations_from_the_fork_on():
    """Bound at ī − 1 (as the benchmark binds its detectors), a streaming detector's records equal those
    of the same detector bound at iteration 0 of the unshared run, from the fork on: it arms at ī."""
    cfg, params = _cfg(), dict(threshold=1.0, min_instances=2, delta=0.0, mode="both")
    alone_obs, fork_obs = (StreamingObserver(PageHinkleyDetector, params, name="ph") for _ in range(2))
    SeedBatchedRunner(cfg, SEEDS, observers=[alone_obs]).run()
    trunk = _trunk(cfg, cfg.activation - 1)
    trunk.fork(cfg, observers=[fork_obs]).run()
    for alone, forked in zip(alone_obs.schedules, fork_obs.schedules):
        assert forked.history == alone.history[cfg.activation - 1 :]
        assert forked.history[1].iteration == cfg.activation and forked.history[1].role == "feed"
    assert fork_obs.alarms() == alone_obs.alarms() and any(fork_obs.alarms())  # it alarms: a real comparison


def test_fork_refuses_what_would_change_the_past():
    trunk = _trunk(_cfg(), 7)
    with pytest.raises(ValueError, match="lr"):
        trunk.fork(_cfg(lr=0.01))
    with pytest.raises(ValueError, match="past an activation"):
        _trunk(_cfg(), 9).fork(_cfg(window=3))  # armed at 8: its window has acted
    with pytest.raises(ValueError, match="before iteration 7"):
        trunk.fork(_cfg(drift_onset=5))
    with pytest.raises(ValueError, match="past the fork"):
        trunk.fork(_cfg(iterations=5))
    with pytest.raises(ValueError, match="NSDConfig"):
        trunk.fork({"iterations": 3})


def test_benchmark_with_shared_prefixes_equals_the_unshared_tasks(tmp_path, monkeypatch):
    """``run_tasks`` trains the prefix shared by an observation step, a reward step (two arms) and
    an actuator fault once; every task's record equals ``execute_task`` from iteration 0."""
    tiny = dict(num_envs=6, horizon=8)
    common = dict(env="pendulum", iterations=30, activation=10, threshold=2, alpha=0.2, config=tiny)
    scenarios = [
        BenchmarkScenario("obs-step", "", terms=(("step", 12, 1.0),), changes=(12,), **common),
        BenchmarkScenario("reward-step", "", terms=(("step", 10, -0.5),), changes=(10,), target="reward",
                          arms=("none", "oracle_reset"), **common),
        BenchmarkScenario("fault", "", terms=(("step", 15, -1.0),), changes=(15,), target="max_torque", **common),
    ]
    monkeypatch.setattr(run_module, "benchmark_scenarios", lambda quick: {s.name: s for s in scenarios})
    spec = BenchmarkSpec(seeds=2, overrides=dict(num_resamples=30))
    tasks, results, errors, computed = run_tasks(spec, tmp_path, workers=0, progress=False)
    assert not errors and computed == len(tasks) == 4
    assert {t.fork_iteration for t in tasks} == {9}  # ī − 1
    assert len({t.trunk_key for t in tasks}) == 1 and all(t.trunk is not None for t in tasks)
    assert not list((tmp_path / "trunks").glob("*.pt"))  # removed once every branch is done
    for task, stored in zip(tasks, results):
        task.trunk = None
        assert execute_task(task)["records"] == stored["records"], (task.scenario.name, task.arm)


@pytest.mark.parametrize("changes", [dict(detector=False), dict(detector=False, baseline_regime_lr=True),
                                     dict(window=3, threshold=2), dict(activation=9)])
def test_forked_detection_equals_unshared_runs(changes):
    """A fork before ī may change the detection (NSD-RL or the baseline, k, K, ī): rebuilt as of the fork."""
    cfg = _cfg(**changes)
    forked = _trunk(_cfg(), 8).fork(cfg).run()
    alone = SeedBatchedRunner(cfg, SEEDS).run()
    assert [r.returns for r in forked] == [r.returns for r in alone]
    assert [r.detections for r in forked] == [r.detections for r in alone]


def test_run_branched_equals_each_run_alone():
    """A tree: NSD-RL and the baseline part at ī = 8, two ramps of one onset at 13 (and the c = 2 ramp
    from the c = 4 one at 15), a later onset at 16; every leaf equals its run alone."""
    configs = [_cfg(), _cfg(detector=False), _cfg(drift_duration=2), _cfg(drift_onset=15), _cfg(drift_slope=0.5)]
    assert [branch_point(configs[0], c) for c in configs[1:]] == [8, 15, 13, 13]
    got = run_branched(configs, SEEDS)
    for cfg, results in zip(configs, got):
        alone = SeedBatchedRunner(cfg, SEEDS).run()
        assert [r.returns for r in results] == [r.returns for r in alone]
        assert [r.detections for r in results] == [r.detections for r in alone]
    assert any(r.detections for rs in got for r in rs)


def test_sweep_trains_a_family_as_one_tree_with_the_unshared_results(tmp_path):
    """The reproduction's Pendulum rows × both algorithms share prefixes; each run equals its run alone."""
    from torchrl_nsd.experiments.sweep import SweepSpec, _tasks, run_sweep

    spec = SweepSpec(scenarios=["pendulum-e0.2-c20-i300", "pendulum-e0.2-c10-i300", "pendulum-e0.2-c20-i200"],
                     seeds=2, quick=True, overrides=dict(num_envs=4, horizon=5, num_resamples=30, iterations=100))
    runs = spec.runs()
    assert len(_tasks(runs, list(range(len(runs))), 50)) == 1  # one family, one task
    outcome = run_sweep(spec, tmp_path, workers=0, progress=False)
    assert outcome.executed == len(runs) == 12 and not outcome.errors
    alone = {}
    for run, result in zip(runs, outcome.results):
        if run.seed == 0:
            alone[run.scenario, run.algorithm] = SeedBatchedRunner(run.config, [0, 1]).run()
        want = alone[run.scenario, run.algorithm][run.seed]
        assert result.returns == want.returns and result.detections == want.detections, run.key


def test_a_detection_change_parts_the_runs_at_the_earliest_activation():
    # before ī nothing of the detection has acted; "auto" may arm at any iteration (ī counts as 0)
    base = _cfg(activation=7, iterations=20)
    assert base.earliest_activation == 7 and dataclasses.replace(base, activation="auto").earliest_activation == 0
    assert branch_point(base, dataclasses.replace(base, alpha=0.1)) == 7
    assert branch_point(base, dataclasses.replace(base, alpha=0.1, activation=4)) == 4
    assert branch_point(base, dataclasses.replace(base, alpha=0.1, activation="auto")) == 0
