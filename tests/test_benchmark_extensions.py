"""Benchmark stage 2: reward and dynamics changes, the shrink-and-perturb arm, the fixed-reference detector."""
from __future__ import annotations

import pytest
import torch

from torchrl_nsd import NSDConfig
from torchrl_nsd.adaptation import ShrinkAndPerturb
from torchrl_nsd.engines import SeedBatchedRunner
from torchrl_nsd.envs import DriftTransform, Step
from torchrl_nsd.envs.parameter_drift import EnvParameterDrift
from torchrl_nsd.experiments.benchmark import BenchmarkSpec, execute_task
from torchrl_nsd.experiments.benchmark.observers import EnvParameterSchedule, NoAdaptation, ShrinkPerturbArm
from torchrl_nsd.experiments.benchmark.reference import FixedReferenceObserver


def _cfg(**kw):
    base = dict(iterations=12, num_envs=16, horizon=10, drift=True, drift_slope=0.0, activation=4, window=2,
                threshold=1, num_resamples=100, progress_bar=False)
    base.update(kw)
    return NSDConfig(**base)


def test_seed_engine_perturbs_the_reward_a_drift_transform_names():
    plain = SeedBatchedRunner(_cfg(), seeds=[0, 1])
    shifted = SeedBatchedRunner(_cfg(), seeds=[0, 1])
    shifted.drift = [DriftTransform(Step(onset=0, magnitude=-0.5), in_keys=["reward"])]
    a, b = plain.collect(), shifted.collect()
    assert torch.equal(a["observation"], b["observation"]) and torch.equal(a["action"], b["action"])
    assert torch.equal(b["next", "reward"], a["next", "reward"] + torch.tensor(-0.5))


def test_actuator_fault_changes_the_dynamics_from_its_onset_only():
    cfg = _cfg(iterations=6, detector=False)
    plain = SeedBatchedRunner(cfg, seeds=[0, 1])
    faulty = SeedBatchedRunner(cfg, seeds=[0, 1], observers=[EnvParameterSchedule(EnvParameterDrift("max_torque", Step(3, -1.5)))])
    plain.run(), faulty.run()
    assert faulty.base.max_torque == 0.5
    for r0, r1 in zip(plain.returns, faulty.returns):
        assert r0[:3] == r1[:3] and r0[3:] != r1[3:]


def test_fixed_reference_catches_a_step_at_activation_that_nsd_rl_cannot_see():
    # a reward step of -5 per step at ī = 4: NSD-RL's first stored batches (4, 5) are post-change,
    # the fixed reference (batch 3) is not
    fixed = FixedReferenceObserver()
    runner = SeedBatchedRunner(_cfg(), seeds=[0, 1], observers=[NoAdaptation(), fixed])
    runner.drift = [DriftTransform(Step(onset=4, magnitude=-5.0), in_keys=["reward"])]
    runner.run()
    assert fixed.reference_iterations == [[3], [3]] and fixed.alarms() == [[6], [6]]
    assert all(not any(d in (6, 7) for d in s.detections) for s in runner.schedules)


def test_fixed_reference_observes_only_and_renews_its_reference_after_rearming():
    cfg = _cfg(iterations=20, rearm_after=6, drift=False, alpha=0.9)  # α = 0.9: alarms on a stationary run
    ref = SeedBatchedRunner(cfg, seeds=[0, 1], observers=[NoAdaptation()])
    ref.run()
    fixed = FixedReferenceObserver()
    runner = SeedBatchedRunner(cfg, seeds=[0, 1], observers=[NoAdaptation(), fixed])
    runner.run()
    assert runner.returns == ref.returns  # observing leaves training bitwise unchanged
    assert all(fixed.alarms())
    for alarms, refs in zip(fixed.alarms(), fixed.reference_iterations):
        rearmed = [a for a in alarms if a + cfg.rearm_after < cfg.iterations]
        assert refs[0] == 3 and len(refs) == 1 + len(rearmed) >= 2
        for a, r in zip(alarms, refs[1:]):  # the first store iteration of the new arming
            assert r == a + cfg.rearm_after


def test_shrink_perturb_arm_perturbs_at_nsd_rls_alarms():
    arm = ShrinkPerturbArm(shrink=0.5, noise=0.0)
    runner = SeedBatchedRunner(_cfg(iterations=6), seeds=[0, 1], observers=[arm])
    assert all(isinstance(a, ShrinkAndPerturb) for a in runner.adaptations)
    before = [p.detach().clone() for p in runner.policies[0].parameters()]
    runner.schedules[0].on_alarm[0](3)
    assert all(torch.equal(p.detach(), 0.5 * b) for p, b in zip(runner.policies[0].parameters(), before))


@pytest.mark.parametrize("name, arm", [("pendulum-reward-step", "none"), ("pendulum-actuator-fault", "shrink_perturb")])
def test_new_scenarios_run_as_tasks(name, arm):
    spec = BenchmarkSpec(scenarios=[name], seeds=2, quick=True,
                         overrides=dict(num_envs=4, horizon=5, num_resamples=20, iterations=90))
    (task,) = [t for t in spec.tasks(calibrations={}) if t.arm == arm]
    out = execute_task(task)
    alarms = out["records"][0]["alarms"]
    assert set(alarms) == ({"nsd_rl", "returns_test", "nsd_fixed_ref"} if arm == "none" else {"nsd_rl", "returns_test"})


def test_fixed_reference_lag_zero_takes_the_batch_of_activation_and_misses_a_step_there():
    lag0, lag1 = FixedReferenceObserver(name="a", lag=0), FixedReferenceObserver(name="b", lag=1)
    runner = SeedBatchedRunner(_cfg(), seeds=[0, 1], observers=[NoAdaptation(), lag0, lag1])
    runner.drift = [DriftTransform(Step(onset=4, magnitude=-5.0), in_keys=["reward"])]
    runner.run()
    assert lag0.reference_iterations == [[4], [4]] and lag1.reference_iterations == [[3], [3]]
    assert all(6 not in a and 7 not in a for a in lag0.alarms()) and lag1.alarms() == [[6], [6]]
    with pytest.raises(ValueError):
        FixedReferenceObserver(lag=-1)
