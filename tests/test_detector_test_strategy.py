"""NonStationarityDetector(test=...): the change test of lines 9–10 as a strategy."""
from __future__ import annotations

import pytest
import torch
from torchrl.collectors import Collector

from torchrl_nsd import NonStationarityDetector, VectorPendulumEnv, make_mlp_policy
from torchrl_nsd.detection import change_test, returns_change_test


def _batches(n=3):
    torch.manual_seed(0)
    env = VectorPendulumEnv(num_envs=8, max_steps=15, seed=0)
    policy = make_mlp_policy(env)
    collector = Collector(env, policy, frames_per_batch=120, total_frames=120 * n, reset_at_each_iter=True,
                          auto_register_policy_transforms=False)
    batches = [b.clone() for b in collector]
    return policy, batches


def _run(policy, batches, **kw):
    det = NonStationarityDetector(policy, window=2, activation=0, num_resamples=200, seed=5, regime_lr=None,
                                  optimizer=torch.optim.Adam(policy.parameters()), **kw)
    for b in batches:
        det.step(b)
    return det


def test_returns_test_gives_the_pvalue_of_returns_change_test_by_hand():
    policy, batches = _batches()
    det = _run(policy, batches, test="returns")
    rec = det.history[2]
    assert rec.role == "test"
    by_hand = returns_change_test(batches[2], batches[0], num_resamples=200, generator=torch.Generator().manual_seed(5))
    assert rec.pvalue == by_hand.pvalue and rec.statistic == by_hand.statistic


def test_default_is_nsd_rl_and_a_callable_is_called_with_change_tests_signature():
    policy, batches = _batches()
    default = _run(policy, batches)
    named = _run(policy, batches, test="nsd_rl")
    assert default.change_test is change_test
    assert default.history[2].pvalue == named.history[2].pvalue
    calls = []

    def spy(*args, **kwargs):
        calls.append((len(args), sorted(kwargs)))
        return change_test(*args, **kwargs)

    spied = _run(policy, batches, test=spy)
    assert spied.history[2].pvalue == default.history[2].pvalue
    assert calls == [(5, ["action_key", "alpha", "estimator", "generator", "num_resamples"])]


@pytest.mark.parametrize("bad", ["plain", 3])
def test_unknown_test_is_refused(bad):
    policy, _ = _batches(1)
    with pytest.raises(ValueError, match="test must be one of"):
        NonStationarityDetector(policy, test=bad)
