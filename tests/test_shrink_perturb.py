"""ShrinkAndPerturb: θ ← λθ + σε on an alarm (oracle: ε drawn by hand from the same generator)."""
from __future__ import annotations

import pytest
import torch

from torchrl_nsd.adaptation import OptimizerReset, ShrinkAndPerturb


def _net_and_opt(lr=5e-3):
    torch.manual_seed(3)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Tanh(), torch.nn.Linear(4, 2))
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    for p in net.parameters():
        p.grad = torch.ones_like(p)
    opt.step()
    return net, opt


def test_alarm_gives_shrunk_and_perturbed_parameters_and_resets_the_optimizer():
    net, opt = _net_and_opt()
    before = [p.detach().clone() for p in net.parameters()]
    adapt = ShrinkAndPerturb(opt, shrink=0.8, noise=0.01, params=net.parameters(), seed=11)
    adapt.on_arm(5)
    assert opt.param_groups[0]["lr"] == 1e-5
    adapt.on_alarm(9)
    g = torch.Generator().manual_seed(11)  # the oracle: the same stream, parameter by parameter
    for p, p0 in zip(net.parameters(), before):
        expected = 0.8 * p0 + 0.01 * torch.randn(p0.shape, generator=g)
        torch.testing.assert_close(p.detach(), expected, rtol=0, atol=0)
    assert len(opt.state) == 0 and opt.param_groups[0]["lr"] == 5e-3
    assert isinstance(adapt, OptimizerReset)


def test_second_alarm_continues_the_stream_and_state_dict_round_trips():
    net, opt = _net_and_opt()
    adapt = ShrinkAndPerturb(opt, shrink=1.0, noise=0.1, params=net.parameters(), seed=0)
    adapt.on_alarm(1)
    state = adapt.state_dict()
    snap = [p.detach().clone() for p in net.parameters()]
    adapt.on_alarm(2)
    after = [p.detach().clone() for p in net.parameters()]
    with torch.no_grad():
        for p, s in zip(net.parameters(), snap):
            p.copy_(s)
    other = ShrinkAndPerturb(opt, shrink=1.0, noise=0.1, params=net.parameters(), seed=123)
    other.load_state_dict(state)
    other.on_alarm(2)
    for p, a in zip(net.parameters(), after):
        assert torch.equal(p.detach(), a)
    assert not torch.equal(after[0], snap[0])


def test_params_from_bind_and_validation():
    net, opt = _net_and_opt()
    adapt = ShrinkAndPerturb(shrink=0.0, noise=0.0)
    with pytest.raises(ValueError, match="no parameters"):
        adapt.perturb()
    adapt.bind(opt, net.parameters())
    adapt.on_alarm(0)
    assert all(torch.count_nonzero(p) == 0 for p in net.parameters())
    for bad in (dict(shrink=1.5), dict(shrink=-0.1), dict(noise=-1.0), dict(shrink="a"), dict(seed=-1)):
        with pytest.raises(ValueError):
            ShrinkAndPerturb(**bad)


def test_detector_hook_uses_it_on_an_alarm():
    from torchrl_nsd import NonStationarityDetector, VectorPendulumEnv, make_mlp_policy

    torch.manual_seed(0)
    env = VectorPendulumEnv(num_envs=4, max_steps=5, seed=0)
    policy = make_mlp_policy(env)
    opt = torch.optim.Adam(policy.parameters(), lr=5e-3)
    adapt = ShrinkAndPerturb(shrink=0.5, noise=0.0)
    det = NonStationarityDetector(policy, window=2, activation=0, num_resamples=20, optimizer=opt, adaptation=adapt)
    before = [p.detach().clone() for p in policy.parameters()]
    det.schedule.on_alarm[0](3)  # what the schedule calls on an alarm
    for p, p0 in zip(policy.parameters(), before):
        assert torch.equal(p.detach(), 0.5 * p0)
    assert "generator" in det.state_dict()["adaptation"]
