"""OptimizerReset: regime learning rate on the policy's groups, state erased on an alarm."""
from __future__ import annotations

import pytest
import torch

from torchrl_nsd.adaptation import OptimizerReset, reset_optimizer


def _stepped(opt, params):
    for p in params:
        p.grad = torch.ones_like(p)
    opt.step()


@pytest.mark.parametrize("make", [
    lambda p: torch.optim.Adam(p, lr=0.01), lambda p: torch.optim.AdamW(p, lr=0.01),
    lambda p: torch.optim.RMSprop(p, lr=0.01), lambda p: torch.optim.SGD(p, lr=0.01, momentum=0.9),
])
def test_reset_gives_the_trajectory_of_a_fresh_optimizer(make):
    # oracle: after the reset, the updates equal those of a newly built optimizer
    w = torch.nn.Parameter(torch.tensor([1.0, -2.0]))
    opt = make([w])
    for _ in range(3):
        _stepped(opt, [w])
    reset_optimizer(opt)
    w_fresh = torch.nn.Parameter(w.detach().clone())
    fresh = make([w_fresh])
    for _ in range(3):
        _stepped(opt, [w])
        _stepped(fresh, [w_fresh])
    torch.testing.assert_close(w.detach(), w_fresh.detach(), rtol=0, atol=0)


def test_policy_groups_only_and_users_own_lr():
    actor, critic = torch.nn.Linear(2, 1), torch.nn.Linear(2, 1)
    a_opt = torch.optim.Adam(actor.parameters(), lr=0.01)
    c_opt = torch.optim.Adam(critic.parameters(), lr=0.002)
    adapt = OptimizerReset([a_opt, c_opt], regime_lr=1e-5, params=actor.parameters())
    _stepped(a_opt, actor.parameters())
    _stepped(c_opt, critic.parameters())
    adapt.on_arm(0)
    assert a_opt.param_groups[0]["lr"] == 1e-5 and c_opt.param_groups[0]["lr"] == 0.002
    adapt.on_alarm(5)
    assert a_opt.param_groups[0]["lr"] == 0.01  # the user's own learning rate, not a default
    assert not a_opt.state and not c_opt.state  # both optimizers forget the old environment


def test_tensor_lr_is_filled_in_place():
    w = torch.nn.Parameter(torch.ones(1))
    lr = torch.tensor(0.01)
    opt = torch.optim.Adam([w], lr=lr)
    OptimizerReset(opt, regime_lr=1e-5).on_arm(0)
    assert opt.param_groups[0]["lr"] is lr and float(lr) == pytest.approx(1e-5)


def test_refusals():
    w = torch.nn.Parameter(torch.ones(1))
    with pytest.raises(ValueError, match="Adagrad"):
        OptimizerReset(torch.optim.Adagrad([w]))
    other = torch.nn.Parameter(torch.ones(1))
    with pytest.raises(ValueError, match="none of the optimizers"):
        OptimizerReset(torch.optim.Adam([w]), params=[other])
    with pytest.raises(ValueError, match="regime_lr"):
        OptimizerReset(regime_lr=-1.0)
