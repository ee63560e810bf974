"""change_test (detection/batch_comparison.py) at the edges of its numerics.

``TestNumerics``: identical, nearly deterministic and very distant policies, episodes of
different lengths and broken (NaN/inf) rewards either work or raise a clear ValueError; the
detector reports the same cases (a logged warning, a clear error).
"""
from __future__ import annotations

import logging
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import OneHotCategorical, ProbabilisticActor

from torchrl_nsd._trajectories import valid_step_mask

N, T = 20, 5  # make_batch's default size: N trajectories of T steps


def _set(policy, log_scale=None, loc_bias=None):
    """Set the Gaussian policy's state-independent log-scale and its output bias (the mean shift)."""
    named = dict(policy.named_parameters())
    with torch.no_grad():
        if log_scale is not None:
            named["module.0.module.1.state_independent_scale"].fill_(log_scale)
        if loc_bias is not None:
            named["module.0.module.0.4.bias"].fill_(loc_bias)


@pytest.fixture
def separated_pair(make_policy_small, make_batch, clone_params):
    """``pair(log_scale, shift)``: a policy with scale exp(log_scale), its generator, a batch at
    mean 0, then one at mean ``shift``, each with the parameters that collected it."""

    def pair(log_scale: float, shift: float):
        policy = make_policy_small()
        g = torch.Generator().manual_seed(0)
        _set(policy, log_scale=log_scale, loc_bias=0.0)
        old = clone_params(policy), make_batch(policy, g)
        _set(policy, loc_bias=shift)
        return policy, g, old, (clone_params(policy), make_batch(policy, g))

    return pair


class TestNumerics:
    def test_identical_policies_and_batches(self, make_policy_small, make_batch, clone_params, run_change_test):
        policy = make_policy_small()
        b = make_batch(policy, torch.Generator().manual_seed(0))
        res = run_change_test(policy, b, clone_params(policy), b, clone_params(policy))
        assert (res.statistic, res.pvalue, res.reject) == (0.0, 1.0, False)
        assert res.ess_new == pytest.approx(N) and res.ess_old == pytest.approx(N)

    @pytest.mark.parametrize("log_scale", [0.0, math.log(1e-2), math.log(1e-4)])
    def test_identical_policies_any_scale(self, make_policy_small, make_batch, clone_params, run_change_test, log_scale):
        """π_μ = π_b: every weight is 1 even for a nearly deterministic policy."""
        policy = make_policy_small()
        _set(policy, log_scale=log_scale)
        g = torch.Generator().manual_seed(0)
        b_old, b_new = make_batch(policy, g), make_batch(policy, g)
        res = run_change_test(policy, b_new, clone_params(policy), b_old, clone_params(policy))
        assert 0.0 <= res.pvalue <= 1.0 and math.isfinite(res.statistic)
        assert res.ess_new == pytest.approx(N) and res.ess_old == pytest.approx(N)

    @pytest.mark.parametrize(
        "log_scale, shift",
        [(math.log(1e-4), 0.1), (0.0, 1e3)],  # nearly deterministic (the actor floors σ at 1e-4); very distant (log d2 ~ 1e6)
        ids=["nearly_deterministic", "very_distant"],
    )
    def test_degenerate_weights_are_finite_and_reported(self, make_batch, run_change_test, make_detector, separated_pair, log_scale, shift, caplog):
        """Policies too far apart for IS: the weights underflow to (nearly) one trajectory.
        The test is finite, does not reject, reports ESS ≈ 1, and the detector warns."""
        policy, g, (p_old, b_old), (p_new, b_new) = separated_pair(log_scale, shift)
        res = run_change_test(policy, b_new, p_new, b_old, p_old)
        values = (res.statistic, res.pvalue, res.estimate_new, res.estimate_old, res.ess_new, res.ess_old)
        assert all(math.isfinite(v) for v in values)
        assert not res.reject and min(res.ess_new, res.ess_old) < 2
        # the same pair through the detector: a logged warning, a finite record
        det = make_detector(policy, regime_lr=None, activation=0, window=2)
        _set(policy, loc_bias=0.0)
        det(make_batch(policy, g))
        det(make_batch(policy, g))
        _set(policy, loc_bias=shift)
        with caplog.at_level(logging.WARNING, logger="torchrl_nsd.hooks.detector"):
            det(make_batch(policy, g))
        assert "degenerate change test" in caplog.text
        rec = det.history[-1]
        assert rec.role == "test" and math.isfinite(rec.pvalue) and rec.ess < 2

    @pytest.mark.parametrize("log_scale, shift", [(math.log(1e-4), 1e3), (0.0, 1e7), (math.log(1e-4), 1e30)],
                             ids=["tiny_scale_far", "ratio_1e7", "beyond_float32"])
    def test_extreme_separation_works_or_is_a_clear_error(self, run_change_test, separated_pair, log_scale, shift):
        """Means 1e7 to 1e34 scales apart: the target scale may underflow. Either the test is
        finite and uninformative (ESS < 2, no rejection) or it stops with a ValueError that names
        the cause; never NaN, never another exception."""
        policy, g, (p_old, b_old), (p_new, b_new) = separated_pair(log_scale, shift)
        b_new["next", "reward"] = torch.randn(b_new["next", "reward"].shape, generator=g)  # -a² overflows
        try:
            res = run_change_test(policy, b_new, p_new, b_old, p_old)
        except ValueError as err:
            assert "importance sampling" in str(err) or "NaN or inf" in str(err), err
        else:
            values = (res.statistic, res.pvalue, res.estimate_new, res.estimate_old, res.ess_new, res.ess_old)
            assert all(math.isfinite(v) for v in values)
            assert not res.reject and min(res.ess_new, res.ess_old) < 2

    def test_episodes_of_different_lengths(self, make_policy_small, make_batch, clone_params, run_change_test):
        """Rows ending at different steps, garbage (NaN) after the end, batches of different shapes."""
        policy = make_policy_small()
        g = torch.Generator().manual_seed(0)
        lengths = torch.randint(1, 9, (N,), generator=g).tolist()
        clean = make_batch(policy, g, t=8, lengths=lengths)
        dirty = clean.clone()
        after_end = ~valid_step_mask(clean)
        dirty["next", "reward"][after_end] = float("nan")
        dirty["action_log_prob"][after_end] = float("inf")
        p_old = clone_params(policy)
        _set(policy, loc_bias=0.05)
        other = make_batch(policy, g, n=12, t=5)  # another shape [N', T']
        p_new = clone_params(policy)
        a = run_change_test(policy, other, p_new, clean, p_old)
        b = run_change_test(policy, other, p_new, dirty, p_old)
        assert a == b and math.isfinite(a.statistic) and 0 <= a.pvalue <= 1

    @pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
    def test_broken_rewards_stop_with_a_clear_error(self, make_policy_small, make_batch, clone_params, run_change_test, make_detector, bad):
        policy = make_policy_small()
        g = torch.Generator().manual_seed(0)
        broken = make_batch(policy, g)
        broken["next", "reward"][3, 2] = bad
        good = make_batch(policy, g)
        with pytest.raises(ValueError, match="NaN or inf"):
            run_change_test(policy, broken, clone_params(policy), good, clone_params(policy))
        det = make_detector(policy, regime_lr=None, activation=0)
        det(good)
        with pytest.raises(ValueError, match="NaN or inf"):  # at once, in a store iteration
            det(broken)
        assert len(det.history) == 1 and all(math.isfinite(r.mean_return) for r in det.history)
        idle = make_detector(policy, regime_lr=None, activation=100)
        with pytest.raises(ValueError, match="NaN or inf"):  # and before the detector is armed
            idle(broken)

    def test_broken_behaviour_log_prob_is_a_clear_error(self, make_policy_small, make_batch, clone_params, run_change_test):
        policy = make_policy_small()
        g = torch.Generator().manual_seed(0)
        broken, good = make_batch(policy, g), make_batch(policy, g)
        broken["action_log_prob"][0, 0] = float("nan")
        with pytest.raises(ValueError, match="NaN or inf"):
            run_change_test(policy, broken, clone_params(policy), good, clone_params(policy))

    def test_categorical_policies(self, clone_params, run_change_test):
        """Nearly deterministic categorical policies work; disjoint supports are a clear error."""
        torch.manual_seed(0)
        net = nn.Linear(3, 3)
        actor = ProbabilisticActor(TensorDictModule(net, in_keys=["observation"], out_keys=["logits"]),
                                   in_keys=["logits"], distribution_class=OneHotCategorical, return_log_prob=True)
        g = torch.Generator().manual_seed(0)

        def batch():
            td = TensorDict({"observation": torch.randn(N, T, 3, generator=g)}, [N, T])
            with torch.no_grad():
                td = actor(td)
            done = torch.zeros(N, T, 1, dtype=torch.bool)
            done[:, -1] = True
            reward = td["action"].argmax(-1, keepdim=True).float() + 0.1 * torch.randn(N, T, 1, generator=g)
            td.set("next", TensorDict({"reward": reward, "done": done}, [N, T]))
            return td

        with torch.no_grad():
            net.weight.mul_(30.0)  # logits of tens: probabilities down to ~1e-30
        p_old, b_old = clone_params(actor), batch()
        with torch.no_grad():
            net.bias.add_(torch.tensor([0.5, 0.0, -0.5]))
        p_new, b_new = clone_params(actor), batch()
        res = run_change_test(actor, b_new, p_new, b_old, p_old)
        assert all(math.isfinite(v) for v in (res.statistic, res.pvalue, res.ess_new, res.ess_old))
        with torch.no_grad():  # one-hot policies on different actions: disjoint supports
            net.weight.zero_()
            net.bias.copy_(torch.tensor([1e4, 0.0, 0.0]))
        p_a, b_a = clone_params(actor), batch()
        with torch.no_grad():
            net.bias.copy_(torch.tensor([0.0, 1e4, 0.0]))
        p_b, b_b = clone_params(actor), batch()
        with pytest.raises(ValueError, match="disjoint supports"):
            run_change_test(actor, b_b, p_b, b_a, p_a)
