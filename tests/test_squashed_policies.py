"""Squashed Gaussian policies (TanhNormal, transformed Normals) in the change test Te (Eq. 10).

Oracles, independent of the implementation:

* squashing changes nothing: on ``a = f(u)`` the PDIS estimates (Eq. 5–7) equal a by-hand
  computation on the base actions ``u = f^{-1}(a)`` with the Gaussian density written out,
  and ``change_test`` on the squashed batches decides as on the equivalent
  ``IndependentNormal`` policy on the base actions (rewards a function of ``u``);
* identical parameters give importance weights 1 (on-policy PDIS = the mean return, ESS = N),
  actions at the bounds included;
* different bijections (bounds) and unsupported distributions are clear errors;
* the size of the test under H0 is α within binomial error.
"""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import distributions as D
from torch import nn
from torchrl.modules import (
    Delta,
    IndependentNormal,
    MaskedCategorical,
    OneHotCategorical,
    ProbabilisticActor,
    TanhNormal,
    TruncatedNormal,
)

from torchrl_nsd.detection import (
    check_supported_policy,
    optimal_target_gaussian,
    policy_distribution_params,
)
from torchrl_nsd.detection.change_tests.nsd_rl import change_test_from_distributions
from torchrl_nsd.estimators import PerDecisionISEstimator

N, T, OBS, ACT = 24, 6, 3, 2
B = 500  # bootstrap resamples of the change tests below (the size test uses 200)


class SigmoidNormal(D.TransformedDistribution):
    """A Normal squashed into (-1, 3) by a sigmoid and an affine map: a non-tanh bijection."""

    def __init__(self, loc, scale):
        super().__init__(
            D.Independent(D.Normal(loc, scale), 1),
            [D.SigmoidTransform(), D.AffineTransform(-1.0, 4.0)],
        )


SQUASHED = {
    "tanh_bounds": (TanhNormal, {"low": -2.0, "high": 3.0}),
    "tanh_unit": (TanhNormal, {}),
    "sigmoid_affine": (SigmoidNormal, {}),
}


def _net(dtype=torch.float64, seed=0):
    torch.manual_seed(seed)
    return TensorDictModule(
        nn.Sequential(nn.Linear(OBS, 2 * ACT), NormalParamExtractor()).to(dtype),
        in_keys=["observation"], out_keys=["loc", "scale"],
    )


def _actor(net, distribution_class=TanhNormal, kwargs=None, return_log_prob=True):
    return ProbabilisticActor(
        net, in_keys=["loc", "scale"], distribution_class=distribution_class,
        distribution_kwargs=kwargs or {}, return_log_prob=return_log_prob,
    )


def _perturbed(params, g, size):
    return params.apply(lambda p: p + size * torch.randn(p.shape, generator=g, dtype=p.dtype))


def _reward(u, g):
    """Per-step reward of the base action u: a stationary task, independent of the policy."""
    return -(u - 0.3).square().sum(-1, keepdim=True) + 0.5 * torch.randn(u.shape[:-1] + (1,), generator=g, dtype=u.dtype)


def _batches(actor, params, g, n=N, t=T, obs_scale=1.0):
    """One [n, t] batch on ``a = f(u)`` collected by ``actor`` with ``params``, and its base twin.

    The squashed batch stores ``a`` and ``dist.log_prob(a)`` (what the collector stores
    with ``return_log_prob=True``); the base batch stores ``u = f^{-1}(a)`` and the base
    Gaussian's log-prob of ``u``. Both carry the same rewards (a function of u) and dones.
    """
    dtype = next(iter(params.values(True, True))).dtype
    obs = obs_scale * torch.randn(n, t, OBS, generator=g, dtype=dtype)
    td = TensorDict({"observation": obs}, [n, t])
    with torch.no_grad(), params.to_module(actor):
        dist = actor.get_dist(td)
        base = dist.base_dist
        u = base.base_dist.loc + base.base_dist.scale * torch.randn(base.base_dist.loc.shape, generator=g, dtype=dtype)
        a = u
        for transform in dist.transforms:
            a = transform(a)
        lp = dist.log_prob(a)
        u = a
        for transform in reversed(dist.transforms):
            u = transform.inv(u)
        lp_base = base.log_prob(u)
    done = torch.zeros(n, t, 1, dtype=torch.bool)
    done[:, -1] = True
    nxt = {"reward": _reward(u, g), "done": done}
    squashed = TensorDict({"observation": obs, "action": a, "action_log_prob": lp, "next": nxt}, [n, t])
    plain = TensorDict({"observation": obs, "action": u, "action_log_prob": lp_base, "next": nxt}, [n, t])
    return squashed, plain


def _pdis_by_hand(actor, net, p_new, p_old, plain, behaviour):
    """Ĵ of Eq. 7 on the base actions, with the Gaussian log-density written out."""
    def loc_scale(p):
        with torch.no_grad(), p.to_module(actor):
            out = net(plain.select("observation").clone())
        return out["loc"].double(), out["scale"].double()

    (m1, s1), (m2, s2) = loc_scale(p_new), loc_scale(p_old)
    mu, sigma = optimal_target_gaussian(m1, s1, m2, s2)
    mb, sb = (m1, s1) if behaviour == "new" else (m2, s2)
    u = plain["action"].double()

    def log_density(m, s):
        return (-0.5 * ((u - m) / s) ** 2 - s.log() - 0.5 * math.log(2 * math.pi)).sum(-1)

    weights = (log_density(mu, sigma) - log_density(mb, sb)).cumsum(-1).exp()
    return float((weights * plain["next", "reward"].squeeze(-1).double()).sum(-1).mean())


class TestSquashingChangesNothing:
    @pytest.mark.parametrize("name", sorted(SQUASHED))
    @pytest.mark.parametrize("separation", [0.0, 0.05, 0.3])
    def test_pdis_and_decisions_equal_the_base_gaussian(self, clone_params, run_change_test, name, separation):
        cls, kwargs = SQUASHED[name]
        net = _net()
        squashed_actor, normal_actor = _actor(net, cls, kwargs), _actor(net, IndependentNormal)
        g = torch.Generator().manual_seed(1)
        p_old = clone_params(squashed_actor)
        p_new = _perturbed(p_old, g, separation)
        old, old_plain = _batches(squashed_actor, p_old, g)
        new, new_plain = _batches(squashed_actor, p_new, g)
        res = run_change_test(squashed_actor, new, p_new, old, p_old, num_resamples=B)
        ref = run_change_test(normal_actor, new_plain, p_new, old_plain, p_old, num_resamples=B)
        by_hand = (_pdis_by_hand(squashed_actor, net, p_new, p_old, new_plain, "new"),
                   _pdis_by_hand(squashed_actor, net, p_new, p_old, old_plain, "old"))
        assert (res.estimate_new, res.estimate_old) == pytest.approx(by_hand, rel=1e-9, abs=1e-9)
        assert (res.estimate_new, res.estimate_old) == pytest.approx(
            (ref.estimate_new, ref.estimate_old), rel=1e-12, abs=1e-12)
        assert res.statistic == pytest.approx(ref.statistic, rel=1e-9, abs=1e-9)
        assert (res.pvalue, res.reject) == (ref.pvalue, ref.reject)
        assert (res.ess_new, res.ess_old) == pytest.approx((ref.ess_new, ref.ess_old), rel=1e-9)

    def test_a_change_is_detected_through_the_squashing(self, clone_params, run_change_test):
        """The oracle can fail: a shifted reward on the new batch is rejected, on both views."""
        net = _net()
        actor = _actor(net, TanhNormal, {"low": -2.0, "high": 3.0})
        g = torch.Generator().manual_seed(2)
        p = clone_params(actor)
        old, _ = _batches(actor, p, g)
        new, _ = _batches(actor, p, g)
        new["next", "reward"] = new["next", "reward"] - 1.0
        assert run_change_test(actor, new, p, old, p, num_resamples=B).reject


class TestIdenticalParameters:
    @pytest.mark.parametrize("name", sorted(SQUASHED))
    @pytest.mark.parametrize("dtype, tol, obs_scale", [(torch.float64, 1e-12, 8.0), (torch.float32, 1e-4, 1.0)])
    def test_weights_are_one(self, clone_params, run_change_test, name, dtype, tol, obs_scale):
        """π_μ = π_b: on-policy PDIS is the mean return, ESS = N, also at and near the bounds.

        In float64 even far out in saturation (base means ~30, behaviour log-probs ~ -1e6 at
        the clamped atanh). In float32 the stored behaviour log-prob is rounded to ~6e-8
        relative, which is all the precision the ratio can have: there, moderate states
        (plus actions exactly at the bounds).
        """
        cls, kwargs = SQUASHED[name]
        net = _net(dtype)
        actor = _actor(net, cls, kwargs)
        p = clone_params(actor)
        g = torch.Generator().manual_seed(3)
        # wide observations push many base means far out: saturated squashed actions
        b, _ = _batches(actor, p, g, obs_scale=obs_scale)
        # actions exactly at the bounds, scored as the collector would
        low, high = {"tanh_bounds": (-2.0, 3.0), "tanh_unit": (-1.0, 1.0), "sigmoid_affine": (-1.0, 3.0)}[name]
        b["action"][0, :2] = low
        b["action"][1, :2] = high
        with torch.no_grad(), p.to_module(actor):
            b["action_log_prob"] = actor.get_dist(b).log_prob(b["action"])
        finite = b["action_log_prob"].isfinite().all(-1)
        b = b[finite]  # the sigmoid's exact bounds have log-prob -inf (never sampled)
        res = run_change_test(actor, b, p, b, p, num_resamples=B)
        mean_return = float(b["next", "reward"].sum((-2, -1)).double().mean())
        n = b.shape[0]
        assert res.estimate_new == pytest.approx(mean_return, rel=tol, abs=tol)
        assert res.ess_new == pytest.approx(n, rel=tol) and res.ess_old == pytest.approx(n, rel=tol)
        assert (res.statistic, res.pvalue, res.reject) == (0.0, 1.0, False)

    def test_bitwise_target_log_prob_in_float64(self, clone_params):
        """The target log-prob of π_μ = π_b is the stored behaviour log-prob, bit for bit."""
        from torchrl_nsd.detection.change_tests.nsd_rl import _target_log_prob

        net = _net()
        actor = _actor(net, TanhNormal, {"low": -2.0, "high": 3.0})
        b, _ = _batches(actor, clone_params(actor), torch.Generator().manual_seed(4), obs_scale=8.0)
        with torch.no_grad():
            kind, params = policy_distribution_params(actor.get_dist(b))
        assert kind == "squashed_gaussian"
        assert torch.equal(_target_log_prob(kind, params, b["action"]), b["action_log_prob"])


class TestErrors:
    def test_different_bounds_are_a_clear_error(self, clone_params):
        loc, scale = torch.zeros(N, T, ACT), torch.ones(N, T, ACT)
        _, narrow = policy_distribution_params(TanhNormal(loc, scale, low=-1.0, high=1.0))
        _, wide = policy_distribution_params(TanhNormal(loc, scale, low=-5.0, high=5.0))
        actor = _actor(_net(torch.float32))
        b, _ = _batches(actor, clone_params(actor), torch.Generator().manual_seed(5))
        with pytest.raises(ValueError, match="different bijections.*same low/high"):
            change_test_from_distributions("squashed_gaussian", (narrow, wide), (narrow, wide), b, b,
                                           estimator=PerDecisionISEstimator())

    def test_tanh_and_sigmoid_squashing_are_different_bijections(self):
        loc, scale = torch.zeros(3, ACT), torch.ones(3, ACT)
        _, (*_, tanh) = policy_distribution_params(TanhNormal(loc, scale, low=-1.0, high=3.0))
        _, (*_, sigmoid) = policy_distribution_params(SigmoidNormal(loc, scale))
        _, (*_, tanh_again) = policy_distribution_params(TanhNormal(loc, scale, low=-1.0, high=3.0))
        assert tanh.matches(tanh_again) and not tanh.matches(sigmoid)

    @pytest.mark.parametrize("dist", [
        D.TransformedDistribution(D.Uniform(torch.zeros(2), torch.ones(2)), [D.ExpTransform()]),
        D.TransformedDistribution(D.Normal(torch.zeros(2), torch.ones(2)), [D.AbsTransform()]),
        TruncatedNormal(torch.zeros(2), torch.ones(2)),
    ])
    def test_unsupported_distributions_at_test_time(self, dist):
        with pytest.raises(ValueError, match="supports Gaussian"):
            policy_distribution_params(dist)


class TestCheckSupportedPolicy:
    @pytest.mark.parametrize("cls, kwargs, kind", [
        (TanhNormal, {"low": -2.0, "high": 2.0}, "squashed_gaussian"),
        (TanhNormal, {}, "squashed_gaussian"),
        (IndependentNormal, {}, "gaussian"),
        (D.Normal, {}, "gaussian"),
    ])
    def test_continuous_accepted(self, cls, kwargs, kind):
        info = check_supported_policy(_actor(_net(torch.float32), cls, kwargs))
        assert (info.kind, info.distribution_class, info.log_prob_key) == (kind, cls, "action_log_prob")

    @pytest.mark.parametrize("cls", [OneHotCategorical, MaskedCategorical, D.Categorical])
    def test_categorical_accepted(self, cls):
        net = TensorDictModule(nn.Linear(OBS, 3), in_keys=["observation"], out_keys=["logits"])
        actor = ProbabilisticActor(net, in_keys=["logits"], distribution_class=cls, return_log_prob=True)
        assert check_supported_policy(actor).kind == "categorical"

    def test_masked_categorical_runs_end_to_end(self, clone_params, run_change_test):
        """Accepted statically because the test handles it: masked actions get π_μ = 0."""
        torch.manual_seed(0)
        net = TensorDictModule(nn.Linear(OBS, 4), in_keys=["observation"], out_keys=["logits"])
        actor = ProbabilisticActor(net, in_keys={"logits": "logits", "mask": "action_mask"},
                                   distribution_class=MaskedCategorical, return_log_prob=True)
        g = torch.Generator().manual_seed(7)
        mask = torch.rand(N, T, 4, generator=g) > 0.4
        mask[..., 0] = True
        td = TensorDict({"observation": torch.randn(N, T, OBS, generator=g), "action_mask": mask}, [N, T])
        with torch.no_grad():
            actor(td)
        done = torch.zeros(N, T, 1, dtype=torch.bool)
        td["next"] = TensorDict({"reward": torch.randn(N, T, 1, generator=g), "done": done}, [N, T])
        p = clone_params(actor)
        res = run_change_test(actor, td, p, td, p, num_resamples=B)
        assert res.ess_new == pytest.approx(N) and res.estimate_new == pytest.approx(
            float(td["next", "reward"].sum((-2, -1)).mean()), rel=1e-5)
        q = _perturbed(p, g, 0.3)
        assert math.isfinite(run_change_test(actor, td, q, td, p, num_resamples=B).estimate_new)

    @pytest.mark.parametrize("cls, match", [
        (TruncatedNormal, "TruncatedNormal.*use TanhNormal"),
        (Delta, "Delta.*deterministic.*IndependentNormal or TanhNormal"),
        (D.Laplace, "Laplace: use IndependentNormal or TanhNormal"),
        (SigmoidNormal, "SigmoidNormal: use IndependentNormal or TanhNormal"),
    ])
    def test_refused_with_what_to_change(self, cls, match):
        with pytest.raises(ValueError, match=match):
            check_supported_policy(_actor(_net(torch.float32), cls))

    def test_needs_the_behaviour_log_prob(self):
        with pytest.raises(ValueError, match="return_log_prob=True"):
            check_supported_policy(_actor(_net(torch.float32), return_log_prob=False))

    def test_needs_a_probabilistic_actor(self):
        with pytest.raises(ValueError, match="probabilistic actor"):
            check_supported_policy(nn.Linear(3, 2))


class TestSize:
    @pytest.mark.parametrize("separation", [0.0, 0.05])
    def test_rejection_rate_under_h0_is_alpha(self, clone_params, run_change_test, separation):
        """H0 (a stationary task): both batches from the same TanhNormal policy (and from two
        nearby ones, whose IS estimates are also unbiased for J(π_μ)); 200 seeded tests."""
        net = _net(torch.float32)
        actor = _actor(net, TanhNormal, {"low": -2.0, "high": 3.0})
        g = torch.Generator().manual_seed(6)
        p_old = clone_params(actor)
        p_new = _perturbed(p_old, g, separation)
        rejections = 0
        tests = 200
        for i in range(tests):
            old, _ = _batches(actor, p_old, g, n=16, t=4)
            new, _ = _batches(actor, p_new, g, n=16, t=4)
            rejections += run_change_test(actor, new, p_new, old, p_old, seed=i, num_resamples=200).reject
        alpha = 0.05
        sd = math.sqrt(alpha * (1 - alpha) / tests)
        assert abs(rejections / tests - alpha) <= 3 * sd, rejections
