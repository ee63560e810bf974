"""The learning family of benchmark scenarios: ``pendulum-learning-fast``'s run with other changes at i*.

Oracles: the values the issue names (i* = 100, ī = 20, Adam at 0.005 throughout, a
step of 1 rad/s, g 10 → 12.5, max torque 2 → 1), gymnasium's Pendulum-v1 (its default ``g`` and
``max_torque``, its observation ``[cos θ, sin θ, θ̇]``), and runs that differ only by the change.
"""
from __future__ import annotations

import copy
import dataclasses

import gymnasium as gym
import pytest
import torch

from torchrl_nsd.engines import SeedBatchedRunner
from torchrl_nsd.envs import VectorPendulumEnv
from torchrl_nsd.experiments.benchmark import NoAdaptation, SentinelObserver, benchmark_scenarios
from torchrl_nsd.experiments.benchmark.run import install_scenario_drift, scenario_env_observers

FAMILY = ("pendulum-learning-step", "pendulum-learning-gravity", "pendulum-learning-actuator")
DRIFT_FIELDS = {"drift_slope"}  # what a step's config says differently from the ramp's (the ramp is the config's)


def _gym_pendulum():
    return gym.make("Pendulum-v1").unwrapped


@pytest.mark.parametrize("name", FAMILY)
def test_the_family_is_learning_fasts_run_up_to_the_change(name):
    sc, fast = benchmark_scenarios()[name], benchmark_scenarios()["pendulum-learning-fast"]
    cfg, ref = sc.nsd_config(), fast.nsd_config()
    # 200 iterations as pendulum-learning-fast (docs/benchmark/sentinel.py runs the first 160)
    assert (cfg.iterations, cfg.activation, cfg.drift_onset, sc.changes) == (200, 20, 100, (100,))
    assert cfg.lr == cfg.regime_lr == 0.005 and (cfg.num_envs, cfg.horizon) == (100, 200)
    differ = {f.name for f in dataclasses.fields(cfg) if getattr(cfg, f.name) != getattr(ref, f.name)}
    assert differ == DRIFT_FIELDS
    # nothing before i*, the whole change from i* on
    values = sc.schedule()(torch.tensor([0, 99, 100, 159]))
    assert values[:2].tolist() == [0.0, 0.0] and values[2] == values[3] != 0


@pytest.mark.parametrize("name, attr, before, after", [
    ("pendulum-learning-gravity", "g", "g", 12.5),
    ("pendulum-learning-actuator", "max_torque", "max_torque", 1.0),
])
def test_dynamics_changes_take_gymnasiums_value_to_the_issues_at_i_star(name, attr, before, after):
    sc = benchmark_scenarios()[name]
    (obs,) = scenario_env_observers(sc)
    env = VectorPendulumEnv(num_envs=2)
    assert getattr(env, attr) == getattr(_gym_pendulum(), before)  # 10.0 / 2.0, gymnasium's defaults
    for clock, want in ((0, getattr(_gym_pendulum(), before)), (99, getattr(_gym_pendulum(), before)),
                        (100, after), (159, after)):
        obs.drift.set_clock(env, clock)
        assert getattr(env, attr) == pytest.approx(want, abs=0.0)


def test_observation_step_adds_one_rad_per_s_to_the_observed_velocity_from_i_star():
    sc = benchmark_scenarios()["pendulum-learning-step"]
    assert scenario_env_observers(sc) == []
    cfg = sc.nsd_config(num_envs=4, horizon=5, detector=False)
    plain = SeedBatchedRunner(cfg, seeds=[0, 1])  # the config's own drift: none (a step is not a ramp)
    stepped = copy.deepcopy(plain)
    install_scenario_drift(stepped, sc)
    for it, offset in ((0, 0.0), (99, 0.0), (100, 1.0), (130, 1.0)):
        a, b = copy.deepcopy(plain), copy.deepcopy(stepped)
        a.iteration = b.iteration = it
        oa, ob = a.collect()["observation"][..., 0, :], b.collect()["observation"][..., 0, :]
        # the reset's observation, same states in both runs (later ones differ: the policy acts on
        # what it sees); gymnasium's observation is [cos θ, sin θ, θ̇]: only θ̇ moves, by the step
        assert torch.equal(oa[..., :2], ob[..., :2])
        assert torch.allclose(ob[..., 2] - oa[..., 2], torch.full_like(oa[..., 2], offset), atol=1e-6)


def test_sentinels_run_under_the_learners_dynamics_change_and_the_control_does_not():
    sc = benchmark_scenarios()["pendulum-learning-gravity"]
    sc = sc.replaced(terms=(("step", 4, 2.5),), changes=(4,))  # the same change, early
    cfg = sc.nsd_config(iterations=7, num_envs=6, horizon=8, activation=1, num_resamples=50, threshold=10**6)
    trunk = SeedBatchedRunner(cfg, seeds=[0, 1], observers=[NoAdaptation(), SentinelObserver(num_sentinels=4)])
    for _ in range(3):
        trunk.step()
    # forked one iteration before the change: the change's schedule is the first observer, so the
    # learner's env already holds iteration 4's g when the sentinels collect iteration 3
    runs = {}
    for branch, env in (("drift", scenario_env_observers(sc)), ("control", [])):
        run = trunk.fork(cfg, observers=[NoAdaptation(), *env])
        (sentinel,) = copy.deepcopy([o for o in trunk.observers if isinstance(o, SentinelObserver)])
        run.observers.append(sentinel)
        seen = []
        collect = sentinel.sentinel.collect

        def spy(collect=collect, sentinel=sentinel, seen=seen):
            seen.append(sentinel.sentinel.base.g)
            return collect()

        sentinel.sentinel.collect = spy
        while run.iteration < cfg.iterations:
            run.step()
        runs[branch] = (run, sentinel, seen)
    g0, g1 = _gym_pendulum().g, 12.5
    assert runs["drift"][2] == [g0, g1, g1, g1] and runs["control"][2] == [g0] * 4  # iterations 3..6
    assert runs["drift"][0].base.g == g1 and runs["control"][0].base.g == g0
    drift, control = runs["drift"][1].returns, runs["control"][1].returns
    assert torch.equal(drift[3], control[3])  # same policy, same streams, same g
    assert not torch.equal(drift[4], control[4])  # same policy and streams, g changed
