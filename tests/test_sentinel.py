"""Sentinel episodes: the test on the rows a frozen policy acted in, the routing policy, the seed-engine observer.

Oracles: hand-built batches (the sentinel test is the plain test on the hand-selected rows, the
estimate the hand mean), the frozen and live actors evaluated directly on the collected
observations, and a Monte Carlo of the size under H0 while the policy learns (the plain test on the
learner's rows of the same runs rejects far more often, so the runs do learn).
"""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector

from torchrl_nsd import NonStationarityDetector, NSDConfig, VectorPendulumEnv, make_mlp_policy, make_policy
from torchrl_nsd.collectors import SentinelPolicy
from torchrl_nsd.detection import CHANGE_TESTS, returns_change_test, sentinel_change_test
from torchrl_nsd.detection.change_tests import sentinel_returns, sentinel_rows
from torchrl_nsd.engines import SeedBatchedRunner
from torchrl_nsd.estimators import PerDecisionISEstimator
from torchrl_nsd.experiments.benchmark import ReturnsTestObserver, SentinelObserver
from torchrl_nsd.experiments.benchmark.observers import observer_schedules


def _batch(rewards, flags):
    rewards = torch.as_tensor(rewards, dtype=torch.float32)
    n, t = rewards.shape
    done = torch.zeros(n, t, dtype=torch.bool)
    done[:, -1] = True
    return TensorDict({"next": {"reward": rewards.unsqueeze(-1), "done": done.unsqueeze(-1)},
                       "sentinel": torch.as_tensor(flags).unsqueeze(-1).expand(n, t).clone()}, batch_size=[n, t])


def test_sentinel_test_is_the_plain_test_on_the_flagged_rows():
    g = torch.Generator().manual_seed(3)
    new_r, old_r = torch.randn(12, 4, generator=g), torch.randn(10, 4, generator=g) + 0.5
    new_f = torch.tensor([True, False] * 6)
    old_f = torch.tensor([False, True, True, False, True, True, False, True, True, False])
    new, old = _batch(new_r, new_f), _batch(old_r, old_f)
    assert torch.allclose(sentinel_returns(new), new_r[new_f].sum(-1).double())
    res = sentinel_change_test(new, old, num_resamples=300, generator=torch.Generator().manual_seed(0))
    hand = returns_change_test(_batch(new_r[new_f], [True] * 6), _batch(old_r[old_f], [True] * 6),
                               num_resamples=300, generator=torch.Generator().manual_seed(0))
    assert res == hand
    assert res.ess_new == 6.0 and res.ess_old == 6.0
    assert math.isclose(res.estimate_new, float(new_r[new_f].double().sum(-1).mean()), rel_tol=1e-12)
    # behind change_test's signature, by name; the learner's rows never enter
    est = PerDecisionISEstimator()
    shifted = _batch(torch.where(new_f.unsqueeze(-1), new_r, new_r + 100.0), new_f)
    by_name = CHANGE_TESTS["sentinel"](None, shifted, None, old, None, estimator=est, num_resamples=300,
                                       generator=torch.Generator().manual_seed(0))
    assert by_name == hand


def test_too_few_sentinel_episodes_are_not_tested():
    one = _batch(torch.ones(3, 2), [True, False, False])
    res = sentinel_change_test(one, _batch(torch.zeros(3, 2), [True, True, False]))
    assert (res.reject, res.pvalue, res.ess_new, res.ess_old, res.estimate_new) == (False, 1.0, 1.0, 2.0, 2.0)
    with pytest.raises(KeyError, match="SentinelPolicy"):
        sentinel_rows(TensorDict({}, batch_size=[3, 2]))


def test_sentinel_policy_routes_by_env_and_writes_the_acting_log_prob():
    torch.manual_seed(0)
    env = VectorPendulumEnv(num_envs=6, max_steps=8, seed=1)
    actor = make_policy(env)
    policy = SentinelPolicy(actor, torch.tensor([True, False, False, True, False, False]))
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.3)  # the learner moved since the arming
    collector = Collector(env, policy, frames_per_batch=48, total_frames=96, reset_at_each_iter=True,
                          auto_register_policy_transforms=False)
    batches = list(collector)
    for batch in batches:
        rows = sentinel_rows(batch)
        assert rows.tolist() == [True, False, False, True, False, False]
        assert bool(batch["sentinel"][rows].all()) and not bool(batch["sentinel"][~rows].any())
        obs = batch.select("observation", "action").clone()
        for module, sel in ((policy.frozen, rows), (actor, ~rows)):
            dist = module.get_dist(obs[sel].clone())
            assert torch.allclose(batch["action_log_prob"][sel], dist.log_prob(batch["action"][sel]), atol=1e-5)
            assert torch.allclose(batch["loc"][sel], dist.mean, atol=1e-6)
    policy.refresh(7)
    assert all(torch.equal(a, b) for a, b in zip(policy.frozen.parameters(), actor.parameters()))
    assert not any(p.requires_grad for p in policy.frozen.parameters())
    with pytest.raises(ValueError, match="sentinel_envs"):
        policy(TensorDict({"observation": torch.zeros(5, 3)}, batch_size=[5]))
    assert SentinelPolicy.with_share(actor, 20, 0.1).sentinel_envs.tolist() == [False] * 18 + [True] * 2


def test_detector_runs_the_sentinel_test_on_a_collectors_batches():
    """NonStationarityDetector(test="sentinel") with a SentinelPolicy prepared after each update: every
    test runs on the sentinel episodes only (ess = their number), and the frozen copy is re-taken
    exactly before the first batch of the arming (ī = 1) and of each window (5, 9)."""
    torch.manual_seed(0)
    env = VectorPendulumEnv(num_envs=8, max_steps=10, seed=0)
    actor = make_policy(env)
    policy = SentinelPolicy.with_share(actor, num_envs=8, share=0.25)
    opt = torch.optim.Adam(actor.parameters(), lr=0.05)
    detector = NonStationarityDetector(actor, window=2, activation=1, num_resamples=100, optimizer=opt,
                                       regime_lr=None, test="sentinel")
    collector = Collector(env, policy, frames_per_batch=80, total_frames=80 * 10, reset_at_each_iter=True,
                          auto_register_policy_transforms=False)
    refreshed, frozen_locs = [], []
    probe = TensorDict({"observation": torch.randn(4, 3, generator=torch.Generator().manual_seed(1))}, [4])
    for i, batch in enumerate(collector):
        rows = sentinel_rows(batch)
        # the sentinel rows were collected by the copy as it stood before this batch
        assert torch.allclose(batch["loc"][rows], policy.frozen(batch[rows].select("observation").clone())["loc"])
        detector.step(batch)
        learner = batch[~rows]
        log_prob = actor.get_dist(learner.select("observation").clone()).log_prob(learner["action"])
        loss = -(log_prob * learner["next", "reward"].squeeze(-1)).mean()  # on the learner's rows only
        opt.zero_grad()
        loss.backward()
        opt.step()
        if policy.prepare(detector.schedule):
            refreshed.append(i + 1)
            assert all(torch.equal(a, b) for a, b in zip(policy.frozen.parameters(), actor.parameters()))
        frozen_locs.append(policy.frozen(probe.clone())["loc"])
    assert refreshed == [1, 5, 9]
    # between refreshes the copy does not move while the actor learns
    assert torch.equal(frozen_locs[1], frozen_locs[3]) and not torch.equal(frozen_locs[3], frozen_locs[4])
    tests = [r for r in detector.history if r.role == "test"]
    assert len(tests) == 4 and all(r.skipped is None and not r.degenerate and r.ess == 2.0 for r in tests)


class _NeverPlain(ReturnsTestObserver):
    def bind(self, runner):
        super().bind(runner)
        self.schedules = observer_schedules(runner, threshold=10**6)


class _Swinger:
    """A learner that moves far: each seed's mean action offset by 0 and 1.5 in turn, 2 iterations each."""

    def __init__(self):
        self.offset = 0.0

    def on_iteration(self, runner, batch):
        nxt = 1.5 * (((runner.iteration + 1) // 2) % 2)  # the offset of the next batch
        with torch.no_grad():
            for policy in runner.policies:
                bias = [p for name, p in policy.named_parameters() if name.endswith("bias")][-1]
                bias.add_(nxt - self.offset)
        self.offset = nxt


@pytest.mark.slow
def test_size_under_h0_while_the_policy_moves():
    """No drift; G(PO)MDP at 0.05 plus a mean action that moves by 1.5 and back: the sentinel test keeps its size."""
    cfg = NSDConfig(iterations=26, num_envs=24, horizon=60, drift=False, detector=False, activation=2, window=2,
                    lr=0.05, num_resamples=200, progress_bar=False)
    sentinel, plain = SentinelObserver(num_sentinels=12, threshold=10**6), _NeverPlain()
    SeedBatchedRunner(cfg, seeds=list(range(32)), observers=[sentinel, plain, _Swinger()]).run()

    def rejections(scheds):
        return [h.reject for s in scheds for h in s.history if h.role == "test"]

    sent, base = rejections(sentinel.schedules), rejections(plain.schedules)
    n = len(sent)
    p = sum(sent) / n
    assert n >= 380 and p <= 0.05 + 2 * math.sqrt(0.05 * 0.95 / n), (p, n)
    assert sum(base) / len(base) > 0.10  # the learner's returns move: the plain test rejects (18.5 % measured)


def _probe_env(seed=1):
    from torchrl.envs import TransformedEnv

    from torchrl_nsd import ClampedRamp, DriftTransform

    drift = DriftTransform(ClampedRamp(onset=0, slope=-0.2, duration=20), in_keys=[("next", "reward")])
    return TransformedEnv(VectorPendulumEnv(num_envs=6, max_steps=200, seed=seed), drift), drift


def test_probe_rolls_out_as_torchrls_collector_does_on_a_vector_env():
    """On a VectorPendulumEnv the probe's rollout is the library's tensor program; it gives the batch
    torchrl's own Collector (reset at each batch) gives with the same seeds, the drift included."""
    from torchrl_nsd.collectors import SentinelProbe

    torch.manual_seed(0)
    actor = make_mlp_policy(VectorPendulumEnv(num_envs=6, seed=0))
    env, drift = _probe_env()
    probe = SentinelProbe(env, actor, horizon=30)
    assert probe._tensor_rollouts is not None
    oracle_env, oracle_drift = _probe_env()
    oracle = Collector(oracle_env, probe.frozen, frames_per_batch=6 * 30, total_frames=-1, reset_at_each_iter=True,
                       auto_register_policy_transforms=False)
    batches = iter(oracle)
    for _ in range(2):
        drift.step_clock(3), oracle_drift.step_clock(3)
        torch.manual_seed(7)
        got = probe.rollout()
        torch.manual_seed(7)
        want = next(batches)
        assert got.batch_size == torch.Size([6, 30]) and bool(got["sentinel"].all())
        for key in [("next", "reward"), ("next", "done"), "action", "observation", ("next", "drift")]:
            torch.testing.assert_close(got[key], want[key], rtol=0, atol=1e-5)
    assert float(got["next", "drift"][0, 0]) == pytest.approx(-1.2)  # clock 6: the ramp's -0.2 x 6
    oracle.shutdown()


def test_probe_on_other_envs_uses_env_rollout():
    from torchrl_nsd.collectors import SentinelProbe
    from torchrl_nsd.experiments.ppo import gym_pendulum

    torch.manual_seed(0)
    actor = make_mlp_policy(VectorPendulumEnv(num_envs=2, seed=0))
    env = gym_pendulum(2)  # gymnasium envs in a SerialEnv: not the tensor program's
    probe = SentinelProbe(env, actor, horizon=5)
    assert probe._tensor_rollouts is None
    assert probe.rollout().batch_size == torch.Size([2, 5])
    env.close()
