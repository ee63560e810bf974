"""The TensorRolloutCollector's plain-tensor policy calls are bitwise the modules' calls."""
from __future__ import annotations

import pytest
import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor

from torchrl_nsd import make_mlp_policy
from torchrl_nsd.collectors import TensorRolloutCollector
from torchrl_nsd.collectors._policy import _kernel
from torchrl_nsd.envs import DriftTransform, Step, VectorPendulumEnv
from torchrl.envs import TransformedEnv

N, T = 5, 12


def _env(seed=0):
    return TransformedEnv(VectorPendulumEnv(N, max_steps=T, seed=seed), DriftTransform(Step(1, 0.5), index=2))


def _actor(net, env):
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=IndependentNormal,
                              return_log_prob=True, spec=env.full_action_spec[env.action_key])


NETS = {
    "make_mlp_policy": lambda: make_mlp_policy(_env()).module[0].module,
    "relu_mlp": lambda: nn.Sequential(MLP(in_features=3, out_features=1, num_cells=[8, 8], activation_class=nn.ReLU),
                                      AddStateIndependentNormalScale(1, scale_mapping="softplus")),
    "fallback_layer": lambda: nn.Sequential(nn.Linear(3, 8), nn.LayerNorm(8), nn.Tanh(), nn.Linear(8, 1),
                                            AddStateIndependentNormalScale(1, scale_mapping="biased_softplus_1.0")),
}


@pytest.mark.parametrize("name", sorted(NETS))
def test_kernel_is_bitwise_the_module(name):
    torch.manual_seed(0)
    net = NETS[name]()
    f = _kernel(net)
    for _ in range(3):  # the cached scale is the module's
        x = torch.randn(N, 3)
        with torch.no_grad():
            want, got = net(x), f(x)
        assert len(want) == len(got) == 2
        for a, b in zip(want, got):
            assert torch.equal(a, b)


def _batches(policy_fn, kernels: bool, batches=3):
    env = _env(seed=4)
    torch.manual_seed(1)
    policy = policy_fn(env)
    collector = TensorRolloutCollector(env, policy, frames_per_batch=N * T, total_frames=N * T * batches,
                                       reset_at_each_iter=True)
    if not kernels:
        collector._plan.begin = lambda: None
    out = []
    for batch in collector:
        out.append(batch.clone())
        with torch.no_grad():  # the policy changes between batches: the kernels follow it
            for p in policy.parameters():
                p.add_(0.01)
    return out


@pytest.mark.parametrize("policy_fn", [make_mlp_policy, lambda env: _actor(NETS["relu_mlp"](), env)])
def test_rollout_with_kernels_is_bitwise_the_rollout_with_modules(policy_fn):
    for a, b in zip(_batches(policy_fn, True), _batches(policy_fn, False), strict=True):
        assert (a == b).all()


def test_hooks_and_global_hooks_are_honoured():
    env = _env()
    torch.manual_seed(0)
    policy = make_mlp_policy(env)
    collector = TensorRolloutCollector(env, policy, frames_per_batch=N * T, total_frames=-1)
    calls = []
    net = policy.module[0].module
    handle = net[0][0].register_forward_hook(lambda m, i, o: calls.append("local"))
    collector.rollout()
    assert calls == ["local"] * T
    handle.remove()
    calls.clear()
    handle = nn.modules.module.register_module_forward_hook(lambda m, i, o: calls.append("global"))
    try:
        collector.rollout()
    finally:
        handle.remove()
    assert len(calls) >= T
    calls.clear()
    collector.rollout()
    assert calls == []


def test_patched_forward_is_called():
    torch.manual_seed(0)
    net = NETS["make_mlp_policy"]()
    layer = net[0][0]
    layer.forward = lambda x: torch.zeros(x.shape[:-1] + (layer.out_features,))
    x = torch.randn(N, 3)
    with torch.no_grad():
        for a, b in zip(net(x), _kernel(net)(x)):
            assert torch.equal(a, b)
