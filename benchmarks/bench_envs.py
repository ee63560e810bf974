"""Rollout speed: the batched TorchRL envs (``env.rollout``) vs. a bare torch loop.

For Pendulum and Mountain Car with ``N`` trajectories of ``T`` steps (no grad), times

* ``actor``: ``env.rollout(T, actor, break_when_any_done=False)`` with a 32-32 tanh MLP
  wrapped as a ``ProbabilisticActor`` (``Normal`` by default, ``--dist tanh`` for
  ``TanhNormal``, ``return_log_prob=True``) vs. the same MLP, a Gaussian sample and
  its log-prob and the same dynamics written as plain tensors in a Python loop;
* ``fixed``: the same with a constant action (a plain callable policy) vs. the bare
  dynamics alone, i.e. the env's own per-step overhead.

Prints the medians, their ratio and the per-step overhead. Usage::

    .venv/bin/python benchmarks/bench_envs.py [--num-envs 100] [--horizon 200] \\
        [--repeats 15] [--dist normal|tanh] [--threads 1]
"""
from __future__ import annotations

import argparse
import math
import statistics
import time

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor, TanhNormal

from torchrl_nsd.envs.mountain_car import VectorMountainCarEnv
from torchrl_nsd.envs.pendulum import VectorPendulumEnv

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def make_actor(env, dist: str = "normal") -> ProbabilisticActor:
    """32-32 tanh MLP -> (loc, scale) -> ``Normal`` or ``TanhNormal`` actor for ``env``."""
    obs_dim = env.observation_spec["observation"].shape[-1]
    net = nn.Sequential(
        nn.Linear(obs_dim, 32), nn.Tanh(), nn.Linear(32, 32), nn.Tanh(), nn.Linear(32, 2),
        NormalParamExtractor(),
    )
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    spec = env.action_spec
    if dist == "tanh":
        cls, kwargs = TanhNormal, {"low": spec.space.low[0], "high": spec.space.high[0]}
    else:
        cls, kwargs = torch.distributions.Normal, {}
    return ProbabilisticActor(
        module, in_keys=["loc", "scale"], distribution_class=cls, distribution_kwargs=kwargs,
        return_log_prob=True, spec=spec,
    )


def gaussian_action(net, obs: torch.Tensor):
    loc, scale = net(obs)
    noise = torch.randn_like(loc)
    log_prob = -0.5 * noise**2 - scale.log() - _LOG_SQRT_2PI
    return loc + scale * noise, log_prob


def bare_pendulum(net, n: int, horizon: int) -> torch.Tensor:
    th = torch.rand(n) * 2 * math.pi - math.pi
    thdot = torch.rand(n) * 2 - 1
    total = torch.zeros(n)
    for _ in range(horizon):
        if net is None:
            u = torch.zeros(n)
        else:
            a, _ = gaussian_action(net, torch.stack((th.cos(), th.sin(), thdot), -1))
            u = a.clamp(-2, 2).squeeze(-1)
        total -= ((th + math.pi) % (2 * math.pi) - math.pi) ** 2 + 0.1 * thdot**2 + 0.001 * u**2
        thdot = (thdot + (15.0 * th.sin() + 3.0 * u) * 0.05).clamp(-8, 8)
        th = th + thdot * 0.05
    return total


def bare_mountain_car(net, n: int, horizon: int) -> torch.Tensor:
    x = torch.rand(n) * 0.2 - 0.6
    v = torch.zeros(n)
    total = torch.zeros(n)
    for _ in range(horizon):
        if net is None:
            f = torch.zeros(n)
        else:
            a, _ = gaussian_action(net, torch.stack((x, v), -1))
            f = a.clamp(-1, 1).squeeze(-1)
        v = (v + f * 0.0015 - 0.0025 * torch.cos(3 * x)).clamp(-0.07, 0.07)
        x = (x + v).clamp(-1.2, 0.6)
        v = torch.where((x <= -1.2) & (v < 0), torch.zeros_like(v), v)
        total += torch.sin(3 * x) * 0.45 - 0.45
    return total


def median_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=100)
    parser.add_argument("--horizon", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--dist", choices=("normal", "tanh"), default="normal")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    n, horizon = args.num_envs, args.horizon
    print(f"N={n} T={horizon} repeats={args.repeats} dist={args.dist} threads={torch.get_num_threads()}")
    print(f"{'env':<14}{'policy':<8}{'torchrl [s]':>12}{'bare [s]':>10}{'ratio':>7}{'+ms/step':>10}")
    for name, env_cls, bare in (
        ("pendulum", VectorPendulumEnv, bare_pendulum),
        ("mountain_car", VectorMountainCarEnv, bare_mountain_car),
    ):
        env = env_cls(num_envs=n, max_steps=horizon, seed=0)
        actor = make_actor(env, args.dist)
        net = actor.module[0].module  # the same weights in the bare loop
        zero = torch.zeros(env.action_spec.shape, dtype=env.action_spec.dtype)

        def fixed(td):  # one parameter: rollout calls it on the tensordict
            return td.set("action", zero)

        with torch.no_grad():
            for label, policy, bare_net in (("actor", actor, net), ("fixed", fixed, None)):
                t_env = median_time(
                    lambda: env.rollout(horizon, policy, break_when_any_done=False), args.repeats
                )
                t_bare = median_time(lambda: bare(bare_net, n, horizon), args.repeats)
                print(
                    f"{name:<14}{label:<8}{t_env:>12.4f}{t_bare:>10.4f}{t_env / t_bare:>7.1f}"
                    f"{1e3 * (t_env - t_bare) / horizon:>10.3f}"
                )
    print("+ms/step: TorchRL time over the bare loop, per step (medians of wall-clock time)")


if __name__ == "__main__":
    main()
