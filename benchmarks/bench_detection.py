"""Time the detection work of one paper-sized test against one bare torch G(PO)MDP iteration.

One test: two batches of 100 trajectories × 200 steps, one action dimension, B = 1000:
π_μ for all 40 000 states (Eq. 14), both PDIS estimates (Eq. 7) and the bootstrap test (Eq. 10).
Target (issue 2): under 20 % of one training iteration of a bare torch G(PO)MDP loop.

    python benchmarks/bench_detection.py
"""
from __future__ import annotations

import statistics
import time

import torch
from tensordict import TensorDict

from torchrl_nsd.detection import bootstrap_mean_test, optimal_target_gaussian
from torchrl_nsd.estimators import PerDecisionISEstimator

N, T, B = 100, 200, 1000
torch.set_num_threads(max(1, torch.get_num_threads()))


def _pendulum_step(th, thdot, u):
    u = u.clamp(-2, 2)
    cost = (((th + torch.pi) % (2 * torch.pi)) - torch.pi) ** 2 + 0.1 * thdot**2 + 0.001 * u**2
    thdot = (thdot + (3 * 10.0 / 2 * torch.sin(th) + 3.0 * u) * 0.05).clamp(-8, 8)
    return th + thdot * 0.05, thdot, -cost


def bare_gpomdp_iteration(net, log_std, opt, gamma=0.99):
    """A bare batched torch rollout + G(PO)MDP loss + backward + Adam step (Pendulum)."""
    th = torch.rand(N) * 2 * torch.pi - torch.pi
    thdot = torch.rand(N) * 2 - 1
    obs, acts, rews = [], [], []
    with torch.no_grad():
        for _ in range(T):
            o = torch.stack([th.cos(), th.sin(), thdot], -1)
            a = net(o) + log_std.exp() * torch.randn(N, 1)
            th, thdot, r = _pendulum_step(th, thdot, a.squeeze(-1))
            obs.append(o), acts.append(a), rews.append(r)
    obs, acts, rews = torch.stack(obs, 1), torch.stack(acts, 1), torch.stack(rews, 1)
    logp = torch.distributions.Normal(net(obs), log_std.exp()).log_prob(acts).sum(-1)
    x = rews * gamma ** torch.arange(T)
    x = x - x.mean(0)
    togo = x.flip(-1).cumsum(-1).flip(-1)
    loss = -(logp * togo).sum(-1).mean()
    opt.zero_grad()
    loss.backward()
    opt.step()


def make_batch(loc, scale):
    action = loc + scale * torch.randn_like(loc)
    lp = torch.distributions.Normal(loc, scale).log_prob(action).sum(-1)
    return TensorDict(
        {
            "action": action,
            "action_log_prob": lp,
            "next": {"reward": -torch.rand(N, T, 1), "done": torch.zeros(N, T, 1, dtype=torch.bool)},
        },
        [N, T],
    )


def detection_test(est, states, gen):
    loc1, sc1, loc2, sc2 = states
    estimates = []
    for loc, sc in ((loc1, sc1), (loc2, sc2)):
        batch = make_batch(loc, sc)
        mu, s = optimal_target_gaussian(loc1, sc1, loc2, sc2)
        batch["target_log_prob"] = torch.distributions.Normal(mu, s).log_prob(batch["action"]).sum(-1)
        estimates.append(est(batch)["pdis_return"])
    return bootstrap_mean_test(estimates[0], estimates[1], num_resamples=B, generator=gen)


def median_time(fn, reps):
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(reps: int = 15):
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 32), torch.nn.Tanh(), torch.nn.Linear(32, 32), torch.nn.Tanh(), torch.nn.Linear(32, 1))
    log_std = torch.zeros(1, requires_grad=True)
    opt = torch.optim.Adam(list(net.parameters()) + [log_std], lr=1e-3)
    loc1 = torch.randn(N, T, 1)
    states = (loc1, torch.full_like(loc1, 1.0), loc1 + 0.05 * torch.randn_like(loc1), torch.full_like(loc1, 1.02))
    est = PerDecisionISEstimator()
    gen = torch.Generator().manual_seed(0)
    bare_gpomdp_iteration(net, log_std, opt)
    detection_test(est, states, gen)
    t_bare = median_time(lambda: bare_gpomdp_iteration(net, log_std, opt), reps)
    t_pimu = median_time(lambda: optimal_target_gaussian(*states), reps)
    t_det = median_time(lambda: detection_test(est, states, gen), reps)
    print(f"bare torch G(PO)MDP iteration (N={N}, T={T}):   {t_bare * 1e3:8.2f} ms (median of {reps})")
    print(f"π_μ for {N * T} states (one batch, Eq. 14):       {t_pimu * 1e3:8.2f} ms")
    print(f"one full detection test (2× π_μ, 2× PDIS, bootstrap B={B}): {t_det * 1e3:8.2f} ms")
    print(f"ratio detection / training iteration: {t_det / t_bare:.3f}  (target < 0.20)")


if __name__ == "__main__":
    main()
