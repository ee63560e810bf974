"""End-to-end: the default :class:`~torchrl_nsd.objectives.GPOMDPLoss` learns CartPole-v1.

CartPole pays a constant alive reward and its episodes end early. A baseline averaged over
the trajectories still running cancels that reward exactly (a zero gradient and a flat
return); the absorbing-state baseline of Eq. 2 does not.
"""
from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule

from torchrl_nsd.objectives import GPOMDPLoss

pytest.importorskip("gymnasium")

N_ENVS, HORIZON, ITERATIONS = 8, 100, 25


@pytest.mark.slow
def test_default_loss_learns_cartpole():
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv, SerialEnv
    from torchrl.modules import OneHotCategorical, ProbabilisticActor

    torch.manual_seed(0)
    env = SerialEnv(N_ENVS, lambda: GymEnv("CartPole-v1"))
    env.set_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2))
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["logits"]),
        in_keys=["logits"],
        distribution_class=OneHotCategorical,
        return_log_prob=True,
        spec=env.action_spec,
    )
    loss = GPOMDPLoss(actor, gamma=0.99)  # default baseline: "average"
    optim = torch.optim.Adam(loss.parameters(), lr=0.02)
    frames = N_ENVS * HORIZON
    collector = Collector(
        env, actor, frames_per_batch=frames, total_frames=frames * ITERATIONS,
        reset_at_each_iter=True, auto_register_policy_transforms=False,
    )
    returns, grad_norms = [], []
    for batch in collector:
        batch = batch.reshape(N_ENVS, HORIZON)  # one episode per row, from t = 0
        out = loss(batch)
        optim.zero_grad()
        out["loss_objective"].backward()
        grad_norms.append(torch.cat([p.grad.flatten() for p in loss.parameters()]).norm().item())
        optim.step()
        returns.append(out["mean_return"].item())
    collector.shutdown()

    first, last = sum(returns[:3]) / 3, sum(returns[-3:]) / 3
    assert first < 30  # a random policy balances ~20 steps
    assert grad_norms[0] > 1e-2  # the alive reward is not cancelled by the baseline
    assert last > 2 * first and last > 60, returns
