"""Tests of :class:`torchrl_nsd.objectives.GPOMDPLoss` against hand-computed G(PO)MDP estimates."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.modules import MLP, NormalParamExtractor, OneHotCategorical, ProbabilisticActor, TanhNormal
from torchrl.objectives.value.functional import reward2go

from torchrl_nsd.objectives import GPOMDPLoss, gpomdp_surrogate, gpomdp_weights, reverse_cumsum

SIGMA = 0.7


class _LinearGaussian(torch.nn.Module):
    """pi(a|s) = N(a; w.s, SIGMA^2): the score is (a - w.s) s / SIGMA^2."""

    def __init__(self, weight: torch.Tensor):
        super().__init__()
        self.weight = torch.nn.Parameter(weight.clone())

    def forward(self, obs):
        loc = (obs * self.weight).sum(-1, keepdim=True)
        return loc, torch.full_like(loc, SIGMA)


def _linear_gaussian_actor(weight: torch.Tensor) -> tuple[ProbabilisticActor, _LinearGaussian]:
    net = _LinearGaussian(weight)
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    actor = ProbabilisticActor(
        module, in_keys=["loc", "scale"], distribution_class=torch.distributions.Normal
    )
    return actor, net


def _batch(obs, action, reward, done, mask=None) -> TensorDict:
    n, t = reward.shape[:2]
    data = TensorDict(
        {
            "observation": obs,
            "action": action,
            "next": {"reward": reward, "done": done, "terminated": done.clone()},
        },
        [n, t],
    )
    if mask is not None:
        data["collector", "mask"] = mask
    return data


def _random_batch(n=3, t=4, d=2, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, t, d, generator=g, dtype=dtype)
    action = torch.randn(n, t, 1, generator=g, dtype=dtype)
    reward = torch.randn(n, t, 1, generator=g, dtype=dtype)
    done = torch.zeros(n, t, 1, dtype=torch.bool)
    done[1, 1] = True  # row 1 ends at t=1: steps 2, 3 are padding
    done[:, -1] = True
    return obs, action, reward, done


def _hand_valid(done, mask=None):
    """valid[j, t]: step t of row j lies in its first episode and is not collector padding."""
    n, t_max = done.shape[:2]
    valid = torch.ones(n, t_max, dtype=torch.bool)
    for j in range(n):
        ended = False
        for t in range(t_max):
            valid[j, t] = not ended and (mask is None or bool(mask[j, t]))
            ended = ended or bool(done[j, t])
    return valid


def _hand_centred(reward, valid, gamma, baseline):
    """x_{j,t} - b_{j,t} in the absorbing-state G(PO)MDP, with explicit loops.

    A finished row stays in an absorbing state paying 0 until the horizon: x = 0 there, it
    counts among the N trajectories of the baseline, and its -b_t keeps counting. Rows
    without a valid step are not trajectories (all zeros).
    """
    n, t_max = valid.shape
    rows = [j for j in range(n) if bool(valid[j].any())]
    x = torch.zeros(n, t_max, dtype=reward.dtype)
    for j in rows:
        for t in range(t_max):
            if valid[j, t]:
                x[j, t] = gamma**t * reward[j, t].reshape(())
    centred = torch.zeros(n, t_max, dtype=reward.dtype)
    for j in rows:
        for t in range(t_max):
            if baseline is None:
                b = 0.0
            elif baseline == "average":
                b = sum(x[k, t] for k in rows) / len(rows)
            else:  # leave_one_out
                others = [k for k in rows if k != j]
                b = sum(x[k, t] for k in others) / len(others) if others else 0.0
            centred[j, t] = x[j, t] - b
    return centred


def _hand_gpomdp(weight, obs, action, reward, done, gamma, baseline, mask=None):
    """Eq. 2 with the G(PO)MDP g(tau_j), written with explicit loops and analytic scores.

    g(tau_j) = sum_{t<T} S_{j,t} (x_{j,t} - b_t), S_{j,t} the score summed over the valid
    steps up to t (it stops growing once the row has ended).
    """
    valid = _hand_valid(done, mask)
    centred = _hand_centred(reward, valid, gamma, baseline)
    n, t_max = valid.shape
    grad = torch.zeros_like(weight)
    n_traj = 0
    for j in range(n):
        n_traj += bool(valid[j].any())
        cum_score = torch.zeros_like(weight)
        for t in range(t_max):
            if valid[j, t]:
                s = obs[j, t]
                cum_score = cum_score + (action[j, t, 0] - weight @ s) * s / SIGMA**2
            grad = grad + cum_score * centred[j, t]
    return grad / n_traj


def _loss_grad(loss, data, net):
    net.zero_grad()
    out = loss(data)
    out["loss_objective"].backward()
    return -net.weight.grad.clone(), out


class TestAnalyticGradient:
    @pytest.mark.parametrize("baseline", [None, "average", "leave_one_out"])
    @pytest.mark.parametrize("gamma", [0.9, 1.0, 0.0])
    def test_matches_hand_computed_gpomdp(self, baseline, gamma):
        weight = torch.tensor([0.3, -0.5], dtype=torch.float64)
        obs, action, reward, done = _random_batch()
        actor, net = _linear_gaussian_actor(weight)
        loss = GPOMDPLoss(actor, gamma=gamma, baseline=baseline)
        got, _ = _loss_grad(loss, _batch(obs, action, reward, done), net)
        want = _hand_gpomdp(weight, obs, action, reward, done, gamma, baseline)
        torch.testing.assert_close(got, want)

    def test_collector_mask_and_padding_are_ignored(self):
        weight = torch.tensor([0.3, -0.5], dtype=torch.float64)
        obs, action, reward, done = _random_batch(n=4, t=5)
        mask = torch.ones(4, 5, 1, dtype=torch.bool)
        mask[2, 3:] = False
        actor, net = _linear_gaussian_actor(weight)
        loss = GPOMDPLoss(actor, gamma=0.95)
        got, out = _loss_grad(loss, _batch(obs, action, reward, done, mask), net)
        want = _hand_gpomdp(weight, obs, action, reward, done, 0.95, "average", mask=mask)
        torch.testing.assert_close(got, want)
        # garbage rewards and actions in padded steps change nothing
        reward2, action2 = reward.clone(), action.clone()
        reward2[1, 2:] = float("nan")
        reward2[2, 3:] = 1e6
        action2[1, 2:] = 1e3
        got2, out2 = _loss_grad(loss, _batch(obs, action2, reward2, done, mask), net)
        torch.testing.assert_close(got2, got)
        torch.testing.assert_close(out2["loss_objective"], out["loss_objective"])
        assert out["mean_episode_length"] == (5 + 2 + 3 + 5) / 4

    def test_loss_mask_key_is_honoured(self):
        # TorchRL's LossModule.loss_mask_key picks the padding mask; oracle: the hand-written G(PO)MDP
        weight = torch.tensor([0.3, -0.5], dtype=torch.float64)
        obs, action, reward, done = _random_batch(n=4, t=5)
        mask = torch.ones(4, 5, 1, dtype=torch.bool)
        mask[2, 3:] = False
        mask[0, 4:] = False
        actor, net = _linear_gaussian_actor(weight)
        masked = _hand_gpomdp(weight, obs, action, reward, done, 0.95, "average", mask=mask)
        unmasked = _hand_gpomdp(weight, obs, action, reward, done, 0.95, "average")
        assert not torch.allclose(masked, unmasked)  # the mask matters
        own = _batch(obs, action, reward, done)
        own["my", "valid"] = mask
        loss = GPOMDPLoss(actor, gamma=0.95)
        torch.testing.assert_close(_loss_grad(loss, own, net)[0], unmasked)  # "auto" does not look there
        loss.loss_mask_key = ("my", "valid")
        torch.testing.assert_close(_loss_grad(loss, own, net)[0], masked)
        loss.loss_mask_key = None  # no mask at all, even TorchRL's own
        torch.testing.assert_close(_loss_grad(loss, _batch(obs, action, reward, done, mask), net)[0], unmasked)

    def test_non_functional_and_scheduled_gamma(self):
        weight = torch.tensor([0.3, -0.5], dtype=torch.float64)
        obs, action, reward, done = _random_batch()
        actor, net = _linear_gaussian_actor(weight)
        loss = GPOMDPLoss(actor, gamma=0.5, functional=False)
        loss.gamma = 0.9  # schedulable buffer, updated in place
        got, _ = _loss_grad(loss, _batch(obs, action, reward, done), net)
        want = _hand_gpomdp(weight, obs, action, reward, done, 0.9, "average")
        torch.testing.assert_close(got, want)

    def test_reward_without_trailing_dim(self):
        weight = torch.tensor([0.3, -0.5], dtype=torch.float64)
        obs, action, reward, done = _random_batch()
        actor, _ = _linear_gaussian_actor(weight)
        loss = GPOMDPLoss(actor)
        a = loss(_batch(obs, action, reward, done))
        b = loss(_batch(obs, action, reward.squeeze(-1), done.squeeze(-1)))
        torch.testing.assert_close(a["loss_objective"], b["loss_objective"])

    def test_reductions(self):
        weight = torch.tensor([0.3, -0.5], dtype=torch.float64)
        data = _batch(*_random_batch())
        actor, _ = _linear_gaussian_actor(weight)
        mean = GPOMDPLoss(actor)(data)["loss_objective"]
        total = GPOMDPLoss(actor, reduction="sum")(data)["loss_objective"]
        per_traj = GPOMDPLoss(actor, reduction="none")(data)["loss_objective"]
        assert per_traj.shape == (3,)
        torch.testing.assert_close(total, per_traj.sum())
        torch.testing.assert_close(mean, per_traj.mean())


class TestDiscounting:
    def test_gamma_t_from_trajectory_start(self):
        # one-hot time features: dw_t isolates the weight of log pi(a_t | s_t)
        gamma, t_max = 0.5, 4
        weight = torch.zeros(t_max, dtype=torch.float64)
        obs = torch.eye(t_max, dtype=torch.float64).unsqueeze(0)
        action = torch.ones(1, t_max, 1, dtype=torch.float64)
        reward = torch.zeros(1, t_max, 1, dtype=torch.float64)
        reward[0, 2] = 1.0  # single reward at t=2
        done = torch.zeros(1, t_max, 1, dtype=torch.bool)
        actor, net = _linear_gaussian_actor(weight)
        loss = GPOMDPLoss(actor, gamma=gamma, baseline=None)
        grad, out = _loss_grad(loss, _batch(obs, action, reward, done), net)
        step_weight = grad * SIGMA**2  # score_t = (1 - 0) e_t / SIGMA^2
        # G(PO)MDP: every action up to t=2 is credited gamma^2 r_2; later actions 0
        want = torch.tensor([gamma**2, gamma**2, gamma**2, 0.0], dtype=torch.float64)
        torch.testing.assert_close(step_weight, want)
        # the gamma^(t'-t) reward-to-go (Reward2GoTransform) would give [g^2, g, 1, 0]
        r2go = reward2go(reward, done, gamma, time_dim=-2).flatten()
        assert not torch.allclose(step_weight, r2go)
        assert out["mean_discounted_return"] == gamma**2
        assert out["mean_return"] == 1.0

    def test_reverse_cumsum_matches_torchrl_reward2go_at_gamma_one(self):
        x = torch.randn(5, 7, dtype=torch.float64)
        done = torch.zeros(5, 7, dtype=torch.bool)
        done[:, -1] = True
        torch.testing.assert_close(
            reverse_cumsum(x), reward2go(x, done, 1.0, time_dim=-1), atol=1e-5, rtol=1e-5
        )


class TestBaseline:
    def test_explicit_baseline_term(self):
        # g_avg = g_none - 1/N sum_j sum_t S_{j,t} b_t, with S the cumulative score
        weight = torch.tensor([0.3, -0.5], dtype=torch.float64)
        obs, action, reward, done = _random_batch(n=4, t=5, seed=3)
        done[:] = False
        actor, net = _linear_gaussian_actor(weight)
        data = _batch(obs, action, reward, done)
        g_none, _ = _loss_grad(GPOMDPLoss(actor, gamma=0.9, baseline=None), data, net)
        g_avg, _ = _loss_grad(GPOMDPLoss(actor, gamma=0.9, baseline="average"), data, net)
        g_loo, _ = _loss_grad(GPOMDPLoss(actor, gamma=0.9, baseline="leave_one_out"), data, net)
        score = (action - (obs * weight).sum(-1, keepdim=True)) * obs / SIGMA**2  # [N, T, d]
        cum_score = score.cumsum(1)
        x = 0.9 ** torch.arange(5, dtype=torch.float64) * reward[..., 0]
        b = x.mean(0)
        torch.testing.assert_close(g_avg, g_none - (cum_score * b[None, :, None]).sum((0, 1)) / 4)
        loo = (x.sum(0, keepdim=True) - x) / 3
        want_loo = (cum_score * (x - loo)[..., None]).sum((0, 1)) / 4
        torch.testing.assert_close(g_loo, want_loo)
        assert not torch.allclose(g_avg, g_none)


@pytest.mark.slow
class TestUnbiased:
    """One-step bandit, r = -(a - c)^2, a ~ N(mu, SIGMA^2): grad_mu E[r] = -2 (mu - c)."""

    @pytest.mark.parametrize(
        "baseline, shrink", [(None, 1.0), ("leave_one_out", 1.0), ("average", 0.5)]
    )
    def test_monte_carlo(self, baseline, shrink):
        torch.manual_seed(0)
        mu, c, n, n_batches = 0.5, 1.5, 2, 800
        actor, net = _linear_gaussian_actor(torch.tensor([mu], dtype=torch.float64))
        loss = GPOMDPLoss(actor, gamma=0.99, baseline=baseline)
        # T = 2: the bandit step, then a padding step after done
        obs = torch.ones(n_batches, n, 2, 1, dtype=torch.float64)
        action = mu + SIGMA * torch.randn(n_batches, n, 2, 1, dtype=torch.float64)
        reward = -((action - c) ** 2)
        done = torch.ones(n, 2, 1, dtype=torch.bool)
        grads = torch.stack(
            [
                _loss_grad(loss, _batch(obs[i], action[i], reward[i], done), net)[0][0]
                for i in range(n_batches)
            ]
        )
        true_grad = -2 * (mu - c)
        se = grads.std() / math.sqrt(n_batches)
        # the batch-mean baseline contains the sample itself: E = (1 - 1/N) grad J
        assert abs(grads.mean() - shrink * true_grad) < 4 * se
        if shrink != 1.0:
            assert abs(grads.mean() - true_grad) > 4 * se

    @pytest.mark.parametrize(
        "baseline, shrink", [(None, 1.0), ("leave_one_out", 1.0), ("average", 0.75)]
    )
    def test_monte_carlo_early_termination(self, baseline, shrink):
        """Alive reward: r_t = 1 - K (a_t - C2)^2, and the episode ends after a_t > C.

        With p = P(a <= C) and m = E[r_t], J = sum_{t<T} gamma^t p^t m, so
        dJ/dmu = sum_t gamma^t (t p^(t-1) p' m + p^t m').
        """
        torch.manual_seed(0)
        mu, c, c2, k, gamma, n, t_max, n_batches = 0.0, 0.3, -0.5, 0.5, 0.9, 4, 3, 800
        actor, net = _linear_gaussian_actor(torch.tensor([mu], dtype=torch.float64))
        loss = GPOMDPLoss(actor, gamma=gamma, baseline=baseline)
        obs = torch.ones(n_batches, n, t_max, 1, dtype=torch.float64)
        action = mu + SIGMA * torch.randn(n_batches, n, t_max, 1, dtype=torch.float64)
        reward = 1 - k * (action - c2) ** 2
        done = action > c
        done[..., -1, :] = True  # the horizon
        grads = torch.stack(
            [
                _loss_grad(loss, _batch(obs[i], action[i], reward[i], done[i]), net)[0][0]
                for i in range(n_batches)
            ]
        )
        assert (done[..., :-1, :].sum() > 0.5 * n_batches * n).all()  # many early ends
        normal = torch.distributions.Normal(0.0, 1.0)
        z = torch.tensor((c - mu) / SIGMA)
        p, dp = normal.cdf(z), -normal.log_prob(z).exp() / SIGMA
        m, dm = 1 - k * (SIGMA**2 + (mu - c2) ** 2), -2 * k * (mu - c2)
        true_grad = sum(gamma**t * (t * p ** (t - 1) * dp * m + p**t * dm) for t in range(t_max))
        se = grads.std() / math.sqrt(n_batches)
        assert abs(grads.mean() - shrink * true_grad) < 4 * se
        assert abs(true_grad) > 10 * se  # the check has power against a zero gradient
        if shrink != 1.0:
            assert abs(grads.mean() - true_grad) > 4 * se

    def test_single_step_batch(self):
        actor, net = _linear_gaussian_actor(torch.tensor([0.5], dtype=torch.float64))
        obs = torch.ones(3, 1, 1, dtype=torch.float64)
        action = torch.tensor([[[0.0]], [[1.0]], [[2.0]]], dtype=torch.float64)
        reward = -((action - 1.5) ** 2)
        done = torch.ones(3, 1, 1, dtype=torch.bool)
        got, _ = _loss_grad(GPOMDPLoss(actor), _batch(obs, action, reward, done), net)
        weight = torch.tensor([0.5], dtype=torch.float64)
        want = _hand_gpomdp(weight, obs, action, reward, done, 0.99, "average")
        torch.testing.assert_close(got, want)


class TestKeysAndErrors:
    def test_set_keys(self):
        weight = torch.tensor([0.3, -0.5], dtype=torch.float64)
        data = _batch(*_random_batch())
        actor, _ = _linear_gaussian_actor(weight)
        ref = GPOMDPLoss(actor)(data)
        renamed = data.clone()
        renamed["next", "my_reward"] = renamed.pop(("next", "reward"))
        renamed["next", "my_done"] = renamed.pop(("next", "done"))
        renamed["my_action"] = renamed.pop("action")
        loss = GPOMDPLoss(actor)
        # TorchRL's leaf-name semantics (ReinforceLoss): reward and done are read under "next"
        loss.set_keys(reward="my_reward", done="my_done", action="my_action")
        assert {("next", "my_reward"), ("next", "my_done"), "my_action"} <= set(loss.in_keys)
        out = loss(renamed)
        torch.testing.assert_close(out["loss_objective"], ref["loss_objective"])
        with pytest.raises(ValueError, match="not an accepted"):
            loss.set_keys(advantage="adv")

    def test_actor_without_distribution(self):
        module = TensorDictModule(
            torch.nn.Linear(2, 1), in_keys=["observation"], out_keys=["action"]
        )
        with pytest.raises(ValueError, match="get_dist"):
            GPOMDPLoss(module)

    @pytest.mark.parametrize("gamma", [-0.1, 1.5, float("nan"), True])
    def test_bad_gamma(self, gamma):
        actor, _ = _linear_gaussian_actor(torch.zeros(2))
        with pytest.raises(ValueError, match="gamma"):
            GPOMDPLoss(actor, gamma=gamma)

    @pytest.mark.parametrize("kwargs", [{"baseline": "mean"}, {"reduction": "max"}])
    def test_bad_choices(self, kwargs):
        actor, _ = _linear_gaussian_actor(torch.zeros(2))
        with pytest.raises(ValueError):
            GPOMDPLoss(actor, **kwargs)

    @pytest.mark.parametrize("batch_size", [[], [6]])
    def test_no_time_dim(self, batch_size):
        actor, _ = _linear_gaussian_actor(torch.zeros(2))
        data = TensorDict(
            {
                "observation": torch.randn(*batch_size, 2),
                "action": torch.randn(*batch_size, 1),
                "next": {
                    "reward": torch.randn(*batch_size, 1),
                    "done": torch.zeros(*batch_size, 1, dtype=torch.bool),
                },
            },
            batch_size,
        )
        with pytest.raises(ValueError, match=r"\[N, T\]"):
            GPOMDPLoss(actor)(data)


def _mlp_actor(obs_dim, distribution_class, spec=None):
    net = torch.nn.Sequential(
        MLP(in_features=obs_dim, out_features=2, num_cells=[8, 8], activation_class=torch.nn.Tanh),
        NormalParamExtractor(),
    )
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        distribution_class=distribution_class,
        return_log_prob=True,
        spec=spec,
    )


def _check_output(loss, data):
    out = loss(data)
    assert out.batch_size == torch.Size([])
    assert torch.isfinite(out["loss_objective"])
    out["loss_objective"].backward()
    grads = [p.grad for p in loss.actor_network_params.values(True, True)]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)
    for key in ("mean_return", "mean_discounted_return", "mean_episode_length", "entropy"):
        assert not out[key].requires_grad
        assert torch.isfinite(out[key])
    assert [k for k in out.keys() if k.startswith("loss")] == ["loss_objective"]
    return out


class TestTorchRLActors:
    @pytest.mark.parametrize("distribution_class", [torch.distributions.Normal, TanhNormal])
    def test_mock_env_batch(self, distribution_class):
        from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv

        torch.manual_seed(0)
        env = ContinuousActionVecMockEnv()
        obs_dim = env.observation_spec["observation"].shape[-1]
        act_dim = env.action_spec.shape[-1]  # 7: the log-prob sums the factorised components
        net = torch.nn.Sequential(
            MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=[8]),
            NormalParamExtractor(),
        )
        actor = ProbabilisticActor(
            TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
            in_keys=["loc", "scale"],
            distribution_class=distribution_class,
            return_log_prob=True,
            spec=env.action_spec,
        )
        data = torch.stack([env.rollout(6, actor, break_when_any_done=False) for _ in range(3)])
        data["next", "done"][1, 3] = True  # row 1 ends at t=3
        data["next", "reward"] = torch.randn_like(data["next", "reward"])  # the mock pays 0
        assert data.batch_size == torch.Size([3, 6])
        out = _check_output(GPOMDPLoss(actor), data)
        assert out["mean_episode_length"] == (6 + 4 + 6) / 3

    @pytest.mark.parametrize("distribution_class", [torch.distributions.Normal, TanhNormal])
    def test_pendulum_rollouts(self, distribution_class):
        pytest.importorskip("gymnasium")
        from torchrl.envs import GymEnv

        env = GymEnv("Pendulum-v1")
        env.set_seed(0)
        actor = _mlp_actor(3, distribution_class, spec=env.action_spec)
        data = torch.stack([env.rollout(10, actor) for _ in range(3)])  # [N, T], rows from reset
        env.close()
        assert data.batch_size == torch.Size([3, 10])
        out = _check_output(GPOMDPLoss(actor, gamma=0.99), data)
        torch.testing.assert_close(out["mean_return"], data["next", "reward"].sum() / 3)
        assert out["mean_episode_length"] == 10


def _old_gpomdp_weights(reward, mask, gamma, baseline="average"):
    """gpomdp_weights as of f2ad1e9: b_t over the N_t rows still running, zeroed at padding."""
    reward = torch.where(mask, reward, torch.zeros_like(reward))
    t = torch.arange(reward.shape[-1], device=reward.device, dtype=reward.dtype)
    x = reward * torch.as_tensor(gamma).to(reward) ** t
    if baseline is not None:
        n_valid = mask.sum(-2, keepdim=True)
        b = x.sum(-2, keepdim=True) / n_valid.clamp_min(1)
        centred = torch.where(mask, x - b, torch.zeros_like(x))
        if baseline == "leave_one_out":
            scale = n_valid / (n_valid - 1).clamp_min(1)
            centred = centred * torch.where(n_valid > 1, scale, torch.ones_like(scale))
        x = centred
    return x.flip(-1).cumsum(-1).flip(-1)


class _LinearSoftmax(torch.nn.Module):
    """pi(a|s) = softmax(W s)_a: the score of W is (onehot(a) - softmax(W s)) s^T."""

    def __init__(self, weight: torch.Tensor):
        super().__init__()
        self.weight = torch.nn.Parameter(weight.clone())

    def forward(self, obs):
        return obs @ self.weight.T


def _linear_softmax_actor(weight):
    net = _LinearSoftmax(weight)
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["logits"])
    actor = ProbabilisticActor(module, in_keys=["logits"], distribution_class=OneHotCategorical)
    return actor, net


class TestEarlyTermination:
    """Rows ending before T sit in an absorbing state (reward 0) up to the horizon T."""

    # N=3, T=4, constant alive reward, rows of lengths 4, 2, 1 (CartPole-like)
    ALIVE = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [1, 0, 0, 0]], dtype=torch.bool)
    # by hand, gamma=1: x = ALIVE; b = [1, 2/3, 1/3, 1/3];
    # w_{j,t} = sum_{t'>=t} (x_{j,t'} - b_t'), read at the valid steps only
    HAND = {
        "average": [[5 / 3, 5 / 3, 4 / 3, 2 / 3], [-1 / 3, -1 / 3], [-4 / 3]],
        "leave_one_out": [[5 / 2, 5 / 2, 2, 1], [-1 / 2, -1 / 2], [-2]],
        None: [[4, 3, 2, 1], [2, 1], [1]],
    }

    @pytest.mark.parametrize("baseline", ["average", "leave_one_out", None])
    def test_constant_alive_reward_by_hand(self, baseline):
        w = gpomdp_weights(torch.ones(3, 4, dtype=torch.float64), self.ALIVE, 1.0, baseline)
        got = [w[j][self.ALIVE[j]].tolist() for j in range(3)]
        for row, want in zip(got, self.HAND[baseline]):
            assert row == pytest.approx(want)

    @pytest.mark.parametrize("baseline", ["average", "leave_one_out", None])
    @pytest.mark.parametrize("gamma", [0.9, 1.0])
    def test_weights_match_loops(self, baseline, gamma):
        # rows end at t = 3, 1, 0; row 3 is collector padding only (not a trajectory)
        reward = torch.randn(4, 4, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
        done = torch.zeros(4, 4, dtype=torch.bool)
        done[1, 1] = done[2, 0] = True
        mask = torch.ones(4, 4, dtype=torch.bool)
        mask[3] = False
        valid = _hand_valid(done, mask)
        centred = _hand_centred(reward, valid, gamma, baseline)
        want = torch.zeros_like(centred)
        for j in range(4):
            for t in range(4):
                want[j, t] = sum(centred[j, u] for u in range(t, 4))
        got = gpomdp_weights(torch.where(valid, reward, float("nan")), valid, gamma, baseline)
        torch.testing.assert_close(got, want)
        assert (got[3] == 0).all()

    def test_padding_rows_are_not_trajectories(self):
        weight = torch.tensor([0.3, -0.5], dtype=torch.float64)
        obs, action, reward, done = _random_batch(n=3, t=4)
        actor, _ = _linear_gaussian_actor(weight)
        pad = lambda x, v: torch.cat([x, torch.full_like(x[:1], v)])  # noqa: E731
        mask = pad(torch.ones(3, 4, 1, dtype=torch.bool), False)
        data = _batch(pad(obs, 1.0), pad(action, 0.0), pad(reward, 5.0), pad(done, False), mask)
        for baseline in ("average", "leave_one_out"):
            ref = GPOMDPLoss(actor, baseline=baseline)(_batch(obs, action, reward, done))
            out = GPOMDPLoss(actor, baseline=baseline)(data)
            torch.testing.assert_close(out["loss_objective"], ref["loss_objective"])

    @pytest.mark.parametrize("baseline", ["average", "leave_one_out", None])
    def test_linear_softmax_gradient(self, baseline):
        g = torch.Generator().manual_seed(4)
        n, t_max, d, n_act, gamma = 3, 4, 2, 3, 0.95
        weight = torch.randn(n_act, d, generator=g, dtype=torch.float64)
        obs = torch.randn(n, t_max, d, generator=g, dtype=torch.float64)
        idx = torch.randint(n_act, (n, t_max), generator=g)
        action = torch.nn.functional.one_hot(idx, n_act).to(torch.float64)
        reward = torch.ones(n, t_max, 1, dtype=torch.float64)  # alive reward
        done = torch.zeros(n, t_max, 1, dtype=torch.bool)
        done[1, 1] = done[2, 2] = True
        actor, net = _linear_softmax_actor(weight)
        loss = GPOMDPLoss(actor, gamma=gamma, baseline=baseline)
        got, _ = _loss_grad(loss, _batch(obs, action, reward, done), net)
        valid = _hand_valid(done)
        centred = _hand_centred(reward, valid, gamma, baseline)
        want = torch.zeros_like(weight)
        for j in range(n):
            cum_score = torch.zeros_like(weight)
            for t in range(t_max):
                if valid[j, t]:
                    probs = torch.softmax(weight @ obs[j, t], -1)
                    cum_score = cum_score + torch.outer(action[j, t] - probs, obs[j, t])
                want = want + cum_score * centred[j, t]
        torch.testing.assert_close(got, want / n)
        if baseline is not None:
            assert want.abs().max() > 1e-2  # the alive reward is not cancelled


class TestFixedHorizonUnchanged:
    """Without early ends (Pendulum: done only at t = T-1) the results are bitwise those of f2ad1e9."""

    @pytest.mark.parametrize("baseline", ["average", "leave_one_out", None])
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_weights_bitwise(self, baseline, dtype):
        g = torch.Generator().manual_seed(2)
        reward = torch.randn(3, 7, 11, generator=g, dtype=dtype) - 5  # [seeds, N, T]
        mask = torch.ones(3, 7, 11, dtype=torch.bool)
        for gamma in (0.99, torch.tensor(0.9, dtype=torch.float64)):
            new = gpomdp_weights(reward, mask, gamma, baseline)
            assert torch.equal(new, _old_gpomdp_weights(reward, mask, gamma, baseline))

    @pytest.mark.parametrize("baseline", ["average", "leave_one_out"])
    def test_loss_bitwise(self, baseline):
        g = torch.Generator().manual_seed(3)
        n, t_max = 6, 9
        obs = torch.randn(n, t_max, 3, generator=g)
        action = torch.randn(n, t_max, 1, generator=g)
        reward = torch.randn(n, t_max, 1, generator=g)
        done = torch.zeros(n, t_max, 1, dtype=torch.bool)
        done[:, -1] = True
        actor = _mlp_actor(3, torch.distributions.Normal)
        loss = GPOMDPLoss(actor, baseline=baseline, reduction="none")
        per_traj = loss(_batch(obs, action, reward, done))["loss_objective"]
        grad = torch.autograd.grad(per_traj.sum(), list(loss.actor_network_params.values(True, True)))
        with loss.actor_network_params.to_module(loss.actor_network):
            log_prob = loss.actor_network.get_dist(_batch(obs, action, reward, done)).log_prob(action)
        log_prob = log_prob.sum(-1)
        mask = torch.ones(n, t_max, dtype=torch.bool)
        old_w = _old_gpomdp_weights(reward[..., 0], mask, loss.gamma, baseline)
        old = torch.where(mask, -log_prob * old_w, torch.zeros_like(log_prob)).sum(-1)
        old_grad = torch.autograd.grad(old.sum(), list(loss.actor_network_params.values(True, True)))
        assert torch.equal(per_traj, old)
        assert all(torch.equal(a, b) for a, b in zip(grad, old_grad))


class TestSurrogate:
    def test_leading_dims_are_independent(self):
        g = torch.Generator().manual_seed(5)
        log_prob = torch.randn(2, 4, 5, generator=g, requires_grad=True)
        reward = torch.randn(2, 4, 5, generator=g)
        mask = torch.ones(2, 4, 5, dtype=torch.bool)
        mask[0, 1, 2:] = False
        mask[1, :, 4:] = False
        batched = gpomdp_surrogate(log_prob, reward, mask, 0.9)
        assert batched.shape == (2, 4)
        for s in range(2):
            torch.testing.assert_close(batched[s], gpomdp_surrogate(log_prob[s], reward[s], mask[s], 0.9))

    def test_non_finite_padding_and_detached_weights(self):
        log_prob = torch.tensor([[0.0, -float("inf")]], requires_grad=True)
        mask = torch.tensor([[True, False]])
        out = gpomdp_surrogate(log_prob, torch.tensor([[2.0, float("nan")]]), mask, 1.0, baseline=None)
        out.sum().backward()
        assert torch.equal(out, torch.tensor([-0.0]))
        assert torch.equal(log_prob.grad, torch.tensor([[-2.0, 0.0]]))


def test_rows_that_start_mid_episode_are_refused():
    # a collector whose episodes span batches (no reset_at_each_iter) yields rows that start
    # mid-episode: G(PO)MDP's γ^t from the row start would be silently wrong
    from torchrl.collectors import Collector
    from torchrl.envs import StepCounter, TransformedEnv

    from torchrl_nsd import VectorPendulumEnv, make_mlp_policy

    env = TransformedEnv(VectorPendulumEnv(num_envs=4, max_steps=20, seed=0), StepCounter())
    policy = make_mlp_policy(env)
    loss = GPOMDPLoss(policy)
    spanning = Collector(env, policy, frames_per_batch=4 * 8, total_frames=4 * 16, auto_register_policy_transforms=False)
    first, second = list(spanning)
    loss(first)  # rows start at step 0: fine
    with pytest.raises(ValueError, match="start mid-episode"):
        loss(second)
