"""The plain test on the returns (torchrl_nsd/detection/change_tests/returns.py) against hand-summed returns."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_nsd.detection.change_tests.nsd_rl import BatchedChangeTestResult, ChangeTestResult
from torchrl_nsd.detection.bootstrap import bootstrap_mean_test
from torchrl_nsd.detection import episode_returns, returns_change_test

stats = pytest.importorskip("scipy.stats")


def _batch(n: int, t: int, seed: int, mean: float = 0.0, *, padded: bool = True, lead=()) -> TensorDict:
    """``[*lead, n, t]`` batch: Gaussian rewards, random early dones, later dones and masked-out tails.

    Padding (after the first done, or where the collector mask is False) holds garbage rewards
    (1e6), so any leak into a return shows.
    """
    g = torch.Generator().manual_seed(seed)
    shape = (*lead, n, t)
    reward = mean / t + torch.randn(shape, generator=g, dtype=torch.float64)
    done = torch.zeros(shape, dtype=torch.bool)
    mask = torch.ones(shape, dtype=torch.bool)
    if padded:
        done = torch.rand(shape, generator=g) < 0.08  # several dones per row: only the first counts
        cut = torch.randint(t // 2, t + 1, (*lead, n, 1), generator=g)
        mask = torch.arange(t) < cut  # collector padding at the end of some rows
        valid = mask & ((done.long().cumsum(-1) - done.long()) == 0)
        reward = torch.where(valid, reward, torch.full_like(reward, 1e6))
    return TensorDict(
        {"next": {"reward": reward.unsqueeze(-1), "done": done.unsqueeze(-1)}, "collector": {"mask": mask}},
        batch_size=shape,
    )


def _hand_returns(td: TensorDict) -> torch.Tensor:
    """Oracle: explicit loops, sum the rewards of a row until its first done, skipping masked steps."""
    reward = td["next", "reward"].squeeze(-1)
    done = td["next", "done"].squeeze(-1)
    mask = td["collector", "mask"]
    out = []
    for j in range(reward.shape[0]):
        total = 0.0
        for t in range(reward.shape[1]):
            if bool(mask[j, t]):
                total += float(reward[j, t])
            if bool(done[j, t]):
                break
        out.append(total)
    return torch.tensor(out, dtype=torch.float64)


def test_episode_returns_match_hand_sums():
    td = _batch(40, 25, seed=0)
    torch.testing.assert_close(episode_returns(td), _hand_returns(td), rtol=0, atol=1e-9)
    assert bool((episode_returns(td).abs() < 1e3).all())  # the 1e6 garbage never leaks in


def test_bootstrap_pvalue_equals_bootstrap_on_hand_returns():
    new, old = _batch(40, 25, seed=1, mean=1.0), _batch(35, 30, seed=2)
    res = returns_change_test(new, old, num_resamples=2000, generator=torch.Generator().manual_seed(3))
    ref = bootstrap_mean_test(_hand_returns(new), _hand_returns(old), num_resamples=2000,
                              generator=torch.Generator().manual_seed(3))
    assert isinstance(res, ChangeTestResult)
    assert res.pvalue == float(ref.pvalue) and res.statistic == pytest.approx(float(ref.statistic), rel=1e-12)
    assert res.reject == ref.reject and res.outcome == ref.outcome
    assert res.ess_new == 40.0 and res.ess_old == 35.0
    assert res.estimate_new == pytest.approx(float(_hand_returns(new).mean()), rel=1e-12)
    assert res.estimate_old == pytest.approx(float(_hand_returns(old).mean()), rel=1e-12)


def test_padding_is_ignored():
    td = _batch(30, 20, seed=4)
    other = td.clone()
    valid = td["collector", "mask"] & (
        (td["next", "done"].squeeze(-1).long().cumsum(-1) - td["next", "done"].squeeze(-1).long()) == 0
    )
    other["next", "reward"] = torch.where(valid.unsqueeze(-1), td["next", "reward"], torch.tensor(-7.0))
    old = _batch(30, 20, seed=5)
    a = returns_change_test(td, old, generator=torch.Generator().manual_seed(0))
    b = returns_change_test(other, old, generator=torch.Generator().manual_seed(0))
    assert a == b
    no_mask = _batch(30, 20, seed=6, padded=False).exclude(("collector", "mask"))  # the mask is optional
    assert isinstance(returns_change_test(no_mask, old).pvalue, float)


def test_leading_dims_are_independent_tests():
    new, old = _batch(20, 15, seed=7, lead=(4,)), _batch(25, 15, seed=8, lead=(4,))
    gens = [torch.Generator().manual_seed(s) for s in range(4)]
    res = returns_change_test(new, old, generator=gens)
    assert isinstance(res, BatchedChangeTestResult) and res.pvalue.shape == (4,)
    for s in range(4):
        one = returns_change_test(new[s], old[s], generator=torch.Generator().manual_seed(s))
        assert res[s] == one
    assert bool((res.ess_old == 25.0).all())
    with pytest.raises(ValueError, match="leading dimensions"):
        returns_change_test(new, old[:3])


@pytest.mark.parametrize("method", ["bootstrap", "welch"])
def test_size_under_h0_within_binomial_error(method):
    trials, alpha = 300, 0.05
    new, old = _batch(30, 10, seed=9, lead=(trials,)), _batch(30, 10, seed=10, lead=(trials,))
    res = returns_change_test(new, old, alpha=alpha, method=method, generator=torch.Generator().manual_seed(11))
    rate = float(res.reject.double().mean())
    sd = math.sqrt(alpha * (1 - alpha) / trials)
    assert abs(rate - alpha) < 3 * sd, rate  # [0.012, 0.088]


@pytest.mark.parametrize("method", ["bootstrap", "welch"])
def test_power_against_a_mean_shift(method):
    trials = 100
    # return sd = sqrt(10) ≈ 3.2 before padding; a shift of 4 is ~1.3 sd with 30 rows per batch
    new = _batch(30, 10, seed=12, mean=4.0, padded=False, lead=(trials,))
    old = _batch(30, 10, seed=13, padded=False, lead=(trials,))
    res = returns_change_test(new, old, method=method, generator=torch.Generator().manual_seed(14))
    assert float(res.reject.double().mean()) > 0.9
    assert bool((res.estimate_new > res.estimate_old).float().mean() > 0.95)


def test_welch_equals_scipy():
    new, old = _batch(40, 25, seed=15, mean=0.5), _batch(30, 20, seed=16)
    res = returns_change_test(new, old, method="welch")
    ref = stats.ttest_ind(_hand_returns(new).numpy(), _hand_returns(old).numpy(), equal_var=False)
    assert res.pvalue == pytest.approx(float(ref.pvalue), rel=1e-10)
    assert res.statistic == pytest.approx(float(ref.statistic), rel=1e-10)
    assert res.reject == (float(ref.pvalue) <= 0.05)


def test_degenerate_returns_follow_the_bootstrap_convention():
    def const(value, n=5):
        reward = torch.full((n, 4, 1), value / 4, dtype=torch.float64)
        return TensorDict({"next": {"reward": reward, "done": torch.zeros(n, 4, 1, dtype=torch.bool)}}, [n, 4])

    for method in ("bootstrap", "welch"):
        same = returns_change_test(const(1.0), const(1.0), method=method)
        assert (same.statistic, same.pvalue, same.reject) == (0.0, 1.0, False)
        diff = returns_change_test(const(2.0), const(1.0), method=method)
        assert (diff.statistic, diff.pvalue, diff.reject) == (math.inf, 0.0, True)


def test_invalid_inputs():
    td = _batch(10, 5, seed=17)
    with pytest.raises(ValueError, match="method"):
        returns_change_test(td, td, method="mann-whitney")
    with pytest.raises(ValueError, match="alpha"):
        returns_change_test(td, td, alpha=1.5)
    with pytest.raises(KeyError, match="reward"):
        returns_change_test(td.exclude(("next", "reward")), td)
    with pytest.raises(ValueError, match="N, T"):
        returns_change_test(td[0], td[0])
    bad = td.clone()
    bad["next", "reward"][0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        returns_change_test(bad, td)
