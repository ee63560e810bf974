"""Tests of the per-decision importance-sampling estimator (paper Eq. 5-7, notes §5)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_nsd.estimators import PerDecisionISEstimator

LOG = math.log


def make_td(log_ratio, reward, done, behaviour=None, mask=None, dtype=torch.float64):
    log_ratio = torch.as_tensor(log_ratio, dtype=dtype)
    behaviour = (torch.full_like(log_ratio, -1.3) if behaviour is None
                 else torch.as_tensor(behaviour, dtype=dtype))
    data = {
        "target_log_prob": behaviour + log_ratio,
        "action_log_prob": behaviour,
        "next": {"reward": torch.as_tensor(reward, dtype=dtype).unsqueeze(-1),
                 "done": torch.as_tensor(done, dtype=torch.bool).unsqueeze(-1)},
    }
    if mask is not None:
        data["collector"] = {"mask": torch.as_tensor(mask, dtype=torch.bool)}
    return TensorDict(data, batch_size=log_ratio.shape)


def hand_example(**kwargs):
    # row 0 ends at t = 1 (t = 2 is padding); row 1 runs to the horizon
    return make_td(
        log_ratio=[[LOG(2.0), LOG(0.5), LOG(3.0)], [LOG(0.5), LOG(4.0), 0.0]],
        reward=[[1.0, 2.0, 5.0], [1.0, 1.0, 1.0]],
        done=[[False, True, False], [False, False, False]],
        behaviour=[[-0.2, -1.0, -3.0], [-2.0, -0.7, -1.1]],
        **kwargs,
    )


class TestHandComputed:
    def test_values(self):
        out = PerDecisionISEstimator()(hand_example())
        assert out.batch_size == torch.Size([2])
        # row 0: 2·1 + (2·0.5)·2 = 4; row 1: 0.5·1 + (0.5·4)·1 + (0.5·4·1)·1 = 4.5
        torch.testing.assert_close(out["pdis_return"], torch.tensor([4.0, 4.5], dtype=torch.float64))
        torch.testing.assert_close(out["log_weight"], torch.tensor([0.0, LOG(2.0)], dtype=torch.float64))

    def test_estimate_is_mean(self):
        assert float(PerDecisionISEstimator().estimate(hand_example())) == pytest.approx(4.25)

    def test_collector_mask(self):
        td = hand_example(mask=[[True, True, True], [True, True, False]])
        out = PerDecisionISEstimator()(td)
        torch.testing.assert_close(out["pdis_return"], torch.tensor([4.0, 2.5], dtype=torch.float64))

    def test_padding_content_is_ignored(self):
        td = hand_example()
        td["target_log_prob"][0, 2] = float("nan")
        td["action_log_prob"][0, 2] = float("-inf")
        td["next", "reward"][0, 2] = float("inf")
        out = PerDecisionISEstimator()(td)
        torch.testing.assert_close(out["pdis_return"], torch.tensor([4.0, 4.5], dtype=torch.float64))

    def test_returns_new_tensordict(self):
        td = hand_example()
        out = PerDecisionISEstimator()(td)
        assert out is not td and "pdis_return" not in td.keys()


class TestOnPolicy:
    @pytest.mark.parametrize("seed", [0, 1])
    def test_target_equals_behaviour_gives_undiscounted_return(self, seed):
        g = torch.Generator().manual_seed(seed)
        n, horizon = 16, 7
        reward = torch.randn(n, horizon, generator=g, dtype=torch.float64)
        done = torch.rand(n, horizon, generator=g) < 0.15
        td = make_td(torch.zeros(n, horizon), reward, done,
                     behaviour=torch.randn(n, horizon, generator=g))
        out = PerDecisionISEstimator()(td)
        # first-episode return, computed with an explicit loop
        expected = []
        for j in range(n):
            total = 0.0
            for t in range(horizon):
                total += float(reward[j, t])
                if bool(done[j, t]):
                    break
            expected.append(total)
        torch.testing.assert_close(out["pdis_return"], torch.tensor(expected, dtype=torch.float64))
        torch.testing.assert_close(out["log_weight"], torch.zeros(n, dtype=torch.float64))


def _gauss_logpdf(x, mean, sd):
    return -0.5 * ((x - mean) / sd) ** 2 - np.log(sd) - 0.5 * np.log(2 * np.pi)


def simulate(rng, n, policy, horizon=3, threshold=None):
    """Linear-Gaussian chain: s_{t+1} = s_t + a_t, r_t = s_t + a_t, a_t ~ N(k s_t + b, σ²).

    With ``threshold`` the episode terminates after any action above it.
    """
    k, b, sd = policy
    s = rng.normal(0.5, 1.0, size=n)
    actions, states = np.zeros((n, horizon)), np.zeros((n, horizon))
    rewards, done = np.zeros((n, horizon)), np.zeros((n, horizon), dtype=bool)
    for t in range(horizon):
        a = rng.normal(k * s + b, sd)
        states[:, t], actions[:, t] = s, a
        rewards[:, t] = s + a
        if threshold is not None:
            done[:, t] = a > threshold
        s = s + a
    return states, actions, rewards, done


class TestUnbiasedness:
    TARGET = (0.2, 0.3, 0.8)
    BEHAVIOUR = (0.0, 0.0, 1.0)

    def _pdis_sample(self, rng, n, threshold=None):
        states, actions, rewards, done = simulate(rng, n, self.BEHAVIOUR, threshold=threshold)
        k, b, sd = self.TARGET
        kb, bb, sdb = self.BEHAVIOUR
        td = make_td(
            _gauss_logpdf(actions, k * states + b, sd) - _gauss_logpdf(actions, kb * states + bb, sdb),
            rewards, done, behaviour=_gauss_logpdf(actions, kb * states + bb, sdb),
        )
        return PerDecisionISEstimator()(td)["pdis_return"].numpy()

    def test_matches_analytic_value(self):
        # E[s_{t+1}] = (1 + k) E[s_t] + b and r_t = s_{t+1}: J = Σ_{t<3} E[s_{t+1}]
        k, b, _ = self.TARGET
        mean, truth = 0.5, 0.0
        for _ in range(3):
            mean = (1 + k) * mean + b
            truth += mean
        values = self._pdis_sample(np.random.default_rng(0), 200_000)
        se = values.std() / math.sqrt(len(values))
        assert abs(values.mean() - truth) < 4 * se
        assert se < 0.05  # the test has power: a 5% bias (~0.2) would be caught

    def test_with_action_dependent_termination(self):
        rng = np.random.default_rng(1)
        _, _, rewards, done = simulate(rng, 400_000, self.TARGET, threshold=1.0)
        first = (np.cumsum(done, axis=1) - done) == 0
        on_policy = (rewards * first).sum(1)
        values = self._pdis_sample(rng, 200_000, threshold=1.0)
        se = math.sqrt(values.var() / len(values) + on_policy.var() / len(on_policy))
        assert abs(values.mean() - on_policy.mean()) < 4 * se

    def test_design_has_power(self):
        # the unweighted behaviour return is far from J(target): the Monte Carlo
        # comparisons above would catch an estimator that ignored the weights
        states, actions, rewards, done = simulate(np.random.default_rng(2), 200_000, self.BEHAVIOUR)
        k, b, _ = self.TARGET
        mean, truth = 0.5, 0.0
        for _ in range(3):
            mean = (1 + k) * mean + b
            truth += mean
        plain = rewards.sum(1)
        assert abs(plain.mean() - truth) > 10 * plain.std() / math.sqrt(len(plain))


class TestKeys:
    def test_renamed_and_nested_keys(self):
        base = hand_example(mask=[[True, True, True], [True, True, False]])
        td = TensorDict({
            "agent": {"target_lp": base["target_log_prob"]},
            "blp": base["action_log_prob"],
            "next": {"r": base["next", "reward"].squeeze(-1), "agent": {"d": base["next", "done"]}},
            "m": {"ask": base["collector", "mask"]},
        }, batch_size=[2, 3])
        est = PerDecisionISEstimator()
        # TorchRL's leaf-name semantics: reward and done are read under "next"
        est.set_keys(target_log_prob=("agent", "target_lp"), sample_log_prob="blp", reward="r",
                     done=("agent", "d"), mask=("m", "ask"), pdis_return=("stats", "pdis"), log_weight="lw")
        assert est.in_keys == [("agent", "target_lp"), "blp", ("next", "r"), ("next", "agent", "d")]
        assert est.out_keys == [("stats", "pdis"), "lw"]
        assert (est.reward_key, est.done_key, est.mask_key) == (("next", "r"), ("next", "agent", "d"), ("m", "ask"))
        out = est(td)
        torch.testing.assert_close(out["stats", "pdis"], torch.tensor([4.0, 2.5], dtype=torch.float64))
        assert "lw" in out.keys()
        # the full-key constructor arguments are the same keys
        old_style = PerDecisionISEstimator(
            target_log_prob_key=("agent", "target_lp"), behaviour_log_prob_key="blp",
            reward_key=("next", "r"), done_key=("next", "agent", "d"), mask_key=("m", "ask"),
            out_key=("stats", "pdis"), log_weight_key="lw",
        )
        assert old_style.tensor_keys == est.tensor_keys
        est.set_keys(reward=None)  # back to the default
        assert est.reward_key == ("next", "reward")

    def test_set_keys_refuses_unknown_names_and_clashes(self):
        est = PerDecisionISEstimator()
        with pytest.raises(ValueError, match="not an accepted"):
            est.set_keys(advantage="adv")
        with pytest.raises(ValueError, match="clash"):
            est.set_keys(mask=("next", "reward", "x"))
        assert est.mask_key == ("collector", "mask")  # a refused set_keys changes nothing
        with pytest.raises(ValueError, match="under 'next'"):
            PerDecisionISEstimator(reward_key="r")  # a root key cannot be a next-step entry

    def test_default_keys(self):
        est = PerDecisionISEstimator()
        assert est.in_keys == ["target_log_prob", "action_log_prob", ("next", "reward"), ("next", "done")]
        assert est.out_keys == ["pdis_return", "log_weight"]

    @pytest.mark.parametrize("missing", ["target_log_prob", "action_log_prob", ("next", "reward"),
                                         ("next", "done")])
    def test_missing_key(self, missing):
        td = hand_example()
        del td[missing]
        name = missing if isinstance(missing, str) else missing[-1]
        with pytest.raises(KeyError, match=name):
            PerDecisionISEstimator()(td)

    def test_bad_key_and_clashing_outputs(self):
        with pytest.raises(ValueError, match="reward_key"):
            PerDecisionISEstimator(reward_key=3)
        with pytest.raises(ValueError, match="differ"):
            PerDecisionISEstimator(out_key="x", log_weight_key="x")


class TestNumerics:
    def test_float32_input(self):
        td64 = hand_example()
        td32 = td64.apply(lambda x: x.float() if x.is_floating_point() else x)
        out = PerDecisionISEstimator()(td32)
        assert out["pdis_return"].dtype == torch.float32
        torch.testing.assert_close(out["pdis_return"], torch.tensor([4.0, 4.5]))

    def test_float32_large_ratio_small_reward(self):
        # e^100 overflows float32, but e^100 · 1e-10 ≈ 2.7e33 does not
        td = make_td([[100.0, 0.0]], [[1e-10, 0.0]], [[False, False]], dtype=torch.float32)
        out = PerDecisionISEstimator()(td)["pdis_return"]
        assert out.dtype == torch.float32 and torch.isfinite(out).all()
        assert float(out) == pytest.approx(math.exp(100) * 1e-10, rel=1e-5)

    def test_huge_ratios_cancel_without_nan(self):
        # e^800 overflows float64; the two terms cancel exactly
        td = make_td([[800.0, 0.0], [800.0, -800.0]], [[1.0, -1.0], [0.0, 1.0]],
                     [[False, False], [False, False]])
        out = PerDecisionISEstimator()(td)["pdis_return"]
        torch.testing.assert_close(out, torch.tensor([0.0, 1.0], dtype=torch.float64))

    def test_true_overflow_is_inf_not_nan(self):
        td = make_td([[800.0, 5.0]], [[1.0, 2.0]], [[False, False]])
        out = PerDecisionISEstimator()(td)["pdis_return"]
        assert torch.isinf(out).all() and (out > 0).all()

    def test_zero_target_probability(self):
        # the closed-form categorical target gives p = 0 to some actions: weight 0 after
        lp_t = torch.tensor([[-1.0, float("-inf"), -1.0]], dtype=torch.float64)
        td = make_td(torch.zeros(1, 3), [[1.0, 1.0, 1.0]], [[False, False, False]])
        td["target_log_prob"] = lp_t
        td["action_log_prob"] = torch.full((1, 3), -0.5, dtype=torch.float64)
        out = PerDecisionISEstimator()(td)
        assert float(out["pdis_return"]) == pytest.approx(math.exp(-0.5))
        assert float(out["log_weight"]) == float("-inf")

    @pytest.mark.parametrize(
        "key, value",
        [("target_log_prob", float("nan")), ("target_log_prob", float("inf")),
         ("action_log_prob", float("-inf")), ("action_log_prob", float("nan")),
         (("next", "reward"), float("nan")), (("next", "reward"), float("-inf"))],
    )
    def test_non_finite_in_valid_steps(self, key, value):
        td = hand_example()
        td[key][1, 1] = value
        name = key if isinstance(key, str) else key[-1]
        with pytest.raises(ValueError, match=name):
            PerDecisionISEstimator()(td)

    def test_non_singleton_trailing_dim(self):
        td = hand_example()
        td["action_log_prob"] = torch.zeros(2, 3, 2, dtype=torch.float64)
        with pytest.raises(ValueError, match="action_log_prob"):
            PerDecisionISEstimator()(td)

    def test_needs_time_dimension(self):
        with pytest.raises(ValueError, match="time"):
            PerDecisionISEstimator()(hand_example()[0, 0])

    def test_extra_batch_dims(self):
        td = torch.stack([hand_example(), hand_example()], 0)  # [2, 2, 3]
        est = PerDecisionISEstimator()
        assert est(td).batch_size == torch.Size([2, 2])
        torch.testing.assert_close(est.estimate(td), torch.tensor([4.25, 4.25], dtype=torch.float64))


class TestEffectiveSampleSize:
    ess = staticmethod(PerDecisionISEstimator.effective_sample_size)

    @pytest.mark.parametrize("n", [1, 5, 100])
    def test_equal_weights(self, n):
        assert float(self.ess(torch.zeros(n, dtype=torch.float64))) == pytest.approx(n)

    def test_single_nonzero_weight(self):
        assert float(self.ess(torch.tensor([3.0, float("-inf"), float("-inf")]))) == pytest.approx(1.0)

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_matches_direct_formula_and_shift_invariance(self, seed):
        rng = np.random.default_rng(seed)
        lw = rng.normal(0, 2, size=(4, 50))
        w = np.exp(lw)
        expected = w.sum(-1) ** 2 / (w**2).sum(-1)
        torch.testing.assert_close(self.ess(torch.tensor(lw)), torch.tensor(expected))
        # log weights beyond float64's exp range give the same ESS
        torch.testing.assert_close(self.ess(torch.tensor(lw + 2000.0)), torch.tensor(expected))

    def test_all_zero_weights_and_validation(self):
        assert float(self.ess(torch.full((3,), float("-inf")))) == 0.0
        with pytest.raises(ValueError, match="log_weight"):
            self.ess(torch.tensor([0.0, float("nan")]))
        with pytest.raises(ValueError, match="log_weight"):
            self.ess(torch.tensor(0.0))


class TestTorchRLRollout:
    def test_probabilistic_actor_rollouts(self):
        from tensordict.nn import NormalParamExtractor, TensorDictModule
        from torchrl.modules import IndependentNormal, ProbabilisticActor
        from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv

        torch.manual_seed(0)
        env = ContinuousActionVecMockEnv()
        env.set_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(7, 2 * env.action_spec.shape[-1]),
                                  NormalParamExtractor())
        actor = ProbabilisticActor(
            TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
            in_keys=["loc", "scale"], distribution_class=IndependentNormal,
            return_log_prob=True, spec=env.action_spec,
        )
        with torch.no_grad():
            td = torch.stack([env.rollout(6, actor, break_when_any_done=False) for _ in range(3)], 0)
            target = IndependentNormal(td["loc"] + 0.05, td["scale"])
            td["target_log_prob"] = target.log_prob(td["action"])
        out = PerDecisionISEstimator()(td)  # default keys fit TorchRL's rollout layout
        ratio = (td["target_log_prob"] - td["action_log_prob"]).double()
        valid = (td["next", "done"].squeeze(-1).long().cumsum(-1)
                 - td["next", "done"].squeeze(-1).long()) == 0
        weights = (ratio * valid).cumsum(-1).exp()
        expected = (weights * td["next", "reward"].squeeze(-1).double() * valid).sum(-1)
        torch.testing.assert_close(out["pdis_return"].double(), expected, rtol=1e-5, atol=1e-5)
