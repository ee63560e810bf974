"""SentinelProbe: sentinel episodes rolled out by the detector from an env of their own.

Oracles: the frozen copy compared with the live actor's weights at the iterations the window
starts (read directly from the actor), a Monte Carlo of the size under H0 while the policy swings
far (the same probe re-taken at every rollout, which mixes two policies in one test, rejects far
more: the check can fail), a reward step the probe's env sees (power), and the PPO lockstep layout
in which the learner's own batches hold no comparable episodes (every probe test still runs).
"""
from __future__ import annotations

import copy
import math

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv

from torchrl_nsd import DriftTransform, NonStationarityDetector, Step, VectorPendulumEnv, make_mlp_policy
from torchrl_nsd.collectors import SentinelProbe


def _actor(seed=0):
    torch.manual_seed(seed)
    return make_mlp_policy(VectorPendulumEnv(num_envs=2, max_steps=10, seed=0))


def _last_bias(actor):
    return [p for name, p in actor.named_parameters() if name.endswith("bias")][-1]


def _tests(detector):
    return [r for r in detector.history if r.role == "test"]


def test_the_copy_is_retaken_at_each_windows_first_store_only():
    actor = _actor()
    probe = SentinelProbe(VectorPendulumEnv(num_envs=4, max_steps=50, seed=1), actor, horizon=5)
    det = NonStationarityDetector(actor, window=2, activation=1, num_resamples=50, probe=probe)
    learner_batch = VectorPendulumEnv(num_envs=2, max_steps=50, seed=2).rollout(3, actor)
    seen = []  # (iteration, the copy's last bias, the live last bias) at each rollout
    rollout = probe.rollout

    def spy():
        seen.append((det.iteration, _last_bias(probe.frozen).clone(), _last_bias(actor).clone()))
        return rollout()

    probe.rollout = spy
    for i in range(10):
        det.step(learner_batch)
        with torch.no_grad():
            _last_bias(actor).add_(1.0)  # the learner moves every iteration
    # idle at 0; windows [1, 5) and [5, 9): stores 1, 2 / 5, 6, tests 3, 4 / 7, 8; the next window stores at 9
    assert [it for it, _, _ in seen] == [1, 2, 3, 4, 5, 6, 7, 8, 9]
    by_it = {it: (frozen, live) for it, frozen, live in seen}
    for start, members in ((1, (2, 3, 4)), (5, (6, 7, 8))):
        assert torch.equal(by_it[start][0], by_it[start][1])  # re-taken from the live actor at the window's start
        for it in members:
            assert torch.equal(by_it[it][0], by_it[start][0]) and not torch.equal(by_it[it][0], by_it[it][1])
    assert probe.refreshes == 3
    assert all(r.skipped is None and not r.degenerate and r.ess == 4.0 for r in _tests(det))
    # the default with a probe: the sentinel test, and no regime learning rate (the learner keeps its rate)
    assert det.change_test.__name__ == "sentinel_test" and det.adaptation.regime_lr is None


def test_every_test_runs_on_ppos_lockstep_layout():
    """4 envs x 64 frames, 200-step episodes spanning batches: the learner's batches hold 0 or 4 complete
    episodes, so the default detector skips nearly every test; the probe's detector tests every one."""
    env = VectorPendulumEnv(num_envs=4, max_steps=200, seed=0)
    actor = _actor()
    probe = SentinelProbe(VectorPendulumEnv(num_envs=8, max_steps=200, seed=1), actor, horizon=10)
    with_probe = NonStationarityDetector(actor, window=3, activation=2, num_resamples=50, probe=probe)
    plain = NonStationarityDetector(actor, window=3, activation=2, num_resamples=50, regime_lr=None)
    collector = Collector(env, actor, frames_per_batch=256, total_frames=256 * 14,
                          auto_register_policy_transforms=False)
    # the default detector says, once two windows of tests have passed, that it tests under half of them, and why
    with pytest.warns(UserWarning, match=r"only \d of 6 test iterations tested .*too few complete episodes.*probe="):
        for batch in collector:
            with_probe.step(batch)
            plain.step(batch)
    collector.shutdown()
    assert len(_tests(with_probe)) == 6 and all(r.skipped is None and not r.degenerate for r in _tests(with_probe))
    assert with_probe.coverage() == {"test_iterations": 6, "tested": 6, "skipped": 0, "degenerate": 0, "share": 1.0}
    cov = plain.coverage()
    assert cov["tested"] == sum(r.skipped is None and not r.degenerate for r in _tests(plain)) <= 2  # 2 of 6 measured
    assert cov["skipped"] + cov["degenerate"] + cov["tested"] == 6


def _swing_states():
    """Two policies far apart in return (random nets scaled by 4: −279 and −246 over 40 steps, sd 45–60)."""
    states = []
    for seed in (0, 1):
        a = _actor(seed)
        with torch.no_grad():
            for p in a.parameters():
                p.mul_(4.0)
        states.append(copy.deepcopy(a.state_dict()))
    return states


def _run(seed, *, broken=False, iterations=80, drift=None):
    """A learner that swings between two far-apart policies every 2 iterations; optionally a reward step."""
    actor = _actor(seed)
    states = _swing_states()
    actor.load_state_dict(states[0])
    probe_env = VectorPendulumEnv(num_envs=32, max_steps=50, seed=100 + seed)
    if drift is not None:
        probe_env = TransformedEnv(probe_env, drift)
    probe = SentinelProbe(probe_env, actor, horizon=40)
    det = NonStationarityDetector(actor, window=2, activation=1, num_resamples=200, threshold=10**6,
                                  probe=probe, seed=seed)
    if broken:  # re-taken at every rollout: the two batches of a test come from two policies
        rollout = probe.rollout
        probe.rollout = lambda: (probe.refresh(), rollout())[1]
    learner_batch = VectorPendulumEnv(num_envs=2, max_steps=50, seed=2).rollout(3, actor)
    for i in range(iterations):
        det.step(learner_batch)
        actor.load_state_dict(states[((i + 1) // 2) % 2])  # the stores and tests of a window see both
        if drift is not None:
            drift.step_clock()
    return det


@pytest.mark.slow
def test_size_under_h0_while_the_policy_swings():
    sizes = {}
    for broken, seeds in ((False, range(4)), (True, range(2))):
        rejects = [r.reject for seed in seeds for r in _tests(_run(seed, broken=broken, iterations=50))]
        sizes[broken] = (sum(rejects) / len(rejects), len(rejects))
    p, n = sizes[False]  # measured 4 of 96; re-taken at every rollout: 27 of 48
    assert n >= 90 and p <= 0.05 + 2 * math.sqrt(0.05 * 0.95 / n), sizes
    assert sizes[True][0] > 0.3, sizes  # the swing is large enough to be seen when the copy is not held


def test_a_reward_step_in_the_probes_env_is_detected():
    """−2 per step (−80 per 40-step episode) from iteration 11 (the store half of the window [9, 13) is before it, its tests after)."""
    drift = DriftTransform(Step(onset=11, magnitude=-2.0), in_keys=[("next", "reward")])
    det = _run(0, iterations=14, drift=drift)
    by_it = {r.iteration: r for r in det.history}
    assert all(by_it[i].reject for i in (11, 12)) and not any(by_it[i].reject for i in (3, 4, 7, 8))


def test_checkpoint_round_trip_keeps_the_frozen_copy():
    actor = _actor()
    probe = SentinelProbe(VectorPendulumEnv(num_envs=4, max_steps=50, seed=1), actor, horizon=5)
    det = NonStationarityDetector(actor, window=2, activation=1, num_resamples=50, probe=probe)
    batch = VectorPendulumEnv(num_envs=2, max_steps=50, seed=2).rollout(3, actor)
    for _ in range(2):
        det.step(batch)
    state = copy.deepcopy(det.state_dict())
    with torch.no_grad():
        _last_bias(probe.frozen).add_(5.0)
    det.load_state_dict(state)
    assert torch.equal(_last_bias(probe.frozen), _last_bias(actor)) and probe.refreshes == 1
    plain = NonStationarityDetector(actor, window=2, activation=1, num_resamples=50)
    plain_state = plain.state_dict()
    with pytest.raises(ValueError, match="has a probe"):
        det.load_state_dict(plain_state)


def test_refusals():
    actor = _actor()
    probe = SentinelProbe(VectorPendulumEnv(num_envs=4, max_steps=50, seed=1), actor, horizon=5)
    with pytest.raises(ValueError, match="test='sentinel'"):
        NonStationarityDetector(actor, probe=probe, test="nsd_rl")
    with pytest.raises(ValueError, match="reference='previous'"):
        NonStationarityDetector(actor, probe=probe, reference="fixed")
    with pytest.raises(ValueError, match="SentinelProbe"):
        NonStationarityDetector(actor, probe=object())
    with pytest.raises(ValueError, match="batch_size"):
        SentinelProbe(VectorPendulumEnv(num_envs=1, max_steps=50, seed=1), actor, horizon=5)
    with pytest.raises(ValueError, match="horizon"):
        SentinelProbe(VectorPendulumEnv(num_envs=4, max_steps=50, seed=1), actor, horizon=1)
    with pytest.raises(ValueError, match="regime_lr"):
        NonStationarityDetector(actor, regime_lr="paper")


def test_a_probe_whose_returns_are_all_equal_says_so():
    """A probe whose every episode returns the same (here a reward of 1 per step, as CartPole once it survives
    the probe's horizon) cannot see a change: the detector warns instead of testing silently."""
    actor = _actor()
    probe = SentinelProbe(VectorPendulumEnv(num_envs=4, max_steps=50, seed=1), actor, horizon=5)
    rollout = probe.rollout
    probe.rollout = lambda: rollout().set(("next", "reward"), torch.ones(4, 5, 1))  # 1 per step, as CartPole
    det = NonStationarityDetector(actor, window=2, activation=1, num_resamples=50, probe=probe)
    batch = VectorPendulumEnv(num_envs=2, max_steps=50, seed=2).rollout(3, actor)
    with pytest.warns(UserWarning, match="returned 5 .*longer horizon"):
        for _ in range(4):
            det.step(batch)
