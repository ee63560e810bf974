"""Time the detection work of one paper-sized test against one bare torch G(PO)MDP iteration.

One test (what :func:`~torchrl_nsd.detection.change_test` does once both policies have been
evaluated on both batches): two batches of N = 100 trajectories × T = 200 steps, one action
dimension, B = 1000 resamples, and

* ``π_μ``: the Rényi-optimal target (Eq. 14) for all 2 × 20 000 states, one call per batch;
* ``PDIS ×2``: π_μ's log-probability of the actions and the per-decision IS estimates
  (Eq. 7) of both batches;
* ``bootstrap``: the two-sample bootstrap test (Eq. 10) on the two PDIS vectors;
* ``total``: the three in sequence (one full test).

The behaviour policies are close, as between iterations i and i − k of a slowly learning
policy: per state μ2 = μ1 + 0.05·N(0, 1) (in units of σ1 = 1) and σ2 = 1.02. The batches are
generated once, outside the timings. Reference: ``bare``, one iteration of a bare batched
torch G(PO)MDP loop on Pendulum (rollout, loss, backward, Adam step). Target (issue 2):
total under 20 % of the bare iteration.

All parts are timed in one process, with one thread, interleaved over the repetitions so
that every part sees the same machine load; medians of the wall clock (``perf_counter``)
and of the thread's CPU time (``thread_time``, less sensitive to other processes taking
the cores). Only the ratios within one run are meaningful. Usage::

    .venv/bin/python benchmarks/bench_detection.py [--reps 41]
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from torchrl_nsd.detection import bootstrap_mean_test, optimal_target_gaussian
from torchrl_nsd.detection.change_tests.nsd_rl import _target_log_prob  # what change_test uses
from torchrl_nsd.estimators import PerDecisionISEstimator

N, T, B = 100, 200, 1000
TARGET_RATIO = 0.20


def _pendulum_step(th, thdot, u):
    u = u.clamp(-2, 2)
    cost = (((th + torch.pi) % (2 * torch.pi)) - torch.pi) ** 2 + 0.1 * thdot**2 + 0.001 * u**2
    thdot = (thdot + (3 * 10.0 / 2 * torch.sin(th) + 3.0 * u) * 0.05).clamp(-8, 8)
    return th + thdot * 0.05, thdot, -cost


def bare_rollout(net, log_std):
    """The rollout half of :func:`bare_gpomdp_iteration`: ``[N, T]`` observations, actions, rewards."""
    th = torch.rand(N) * 2 * torch.pi - torch.pi
    thdot = torch.rand(N) * 2 - 1
    obs, acts, rews = [], [], []
    with torch.no_grad():
        for _ in range(T):
            o = torch.stack([th.cos(), th.sin(), thdot], -1)
            a = net(o) + log_std.exp() * torch.randn(N, 1)
            th, thdot, r = _pendulum_step(th, thdot, a.squeeze(-1))
            obs.append(o), acts.append(a), rews.append(r)
    return torch.stack(obs, 1), torch.stack(acts, 1), torch.stack(rews, 1)


def bare_update(net, log_std, opt, batch, gamma=0.99):
    """The optimisation half of :func:`bare_gpomdp_iteration`: G(PO)MDP loss, backward, Adam step."""
    obs, acts, rews = batch
    logp = torch.distributions.Normal(net(obs), log_std.exp()).log_prob(acts).sum(-1)
    x = rews * gamma ** torch.arange(T)
    x = x - x.mean(0)
    togo = x.flip(-1).cumsum(-1).flip(-1)
    loss = -(logp * togo).sum(-1).mean()
    opt.zero_grad()
    loss.backward()
    opt.step()


def bare_gpomdp_iteration(net, log_std, opt, gamma=0.99):
    """A bare batched torch rollout + G(PO)MDP loss + backward + Adam step (Pendulum)."""
    bare_update(net, log_std, opt, bare_rollout(net, log_std), gamma)


def make_bare_loop(seed: int = 0):
    """The policy net, log-std and optimiser of :func:`bare_gpomdp_iteration`."""
    torch.manual_seed(seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(3, 32), torch.nn.Tanh(), torch.nn.Linear(32, 32), torch.nn.Tanh(),
        torch.nn.Linear(32, 1),
    )
    log_std = torch.zeros(1, requires_grad=True)
    opt = torch.optim.Adam(list(net.parameters()) + [log_std], lr=1e-3)
    return net, log_std, opt


def policy_states(generator):
    """(loc1, scale1, loc2, scale2) of the two behaviour policies on N × T states."""
    loc1 = torch.randn(N, T, 1, generator=generator)
    loc2 = loc1 + 0.05 * torch.randn(N, T, 1, generator=generator)
    return loc1, torch.full_like(loc1, 1.0), loc2, torch.full_like(loc1, 1.02)


def make_batch(loc, scale, generator):
    """A [N, T] batch collected by N(loc, scale): actions, their log-probs, rewards, done."""
    action = loc + scale * torch.randn(loc.shape, generator=generator)
    lp = torch.distributions.Normal(loc, scale).log_prob(action).sum(-1)
    return TensorDict(
        {
            "action": action,
            "action_log_prob": lp,
            "next": {
                "reward": -torch.rand(N, T, 1, generator=generator),
                "done": torch.zeros(N, T, 1, dtype=torch.bool),
            },
        },
        [N, T],
    )


class DetectionTest:
    """The detection work of one test, split into its three parts."""

    def __init__(self, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        # batch D_i is collected by policy 1 (θ_i), D_{i-k} by policy 2 (θ_{i-k}); both
        # policies are evaluated on the states of both batches
        self.states = [policy_states(g), policy_states(g)]
        (loc1, scale1, _, _), (_, _, loc2, scale2) = self.states
        self.batches = [make_batch(loc1, scale1, g), make_batch(loc2, scale2, g)]
        self.estimator = PerDecisionISEstimator()
        self.generator = torch.Generator().manual_seed(seed)
        self.targets = self.pi_mu()
        self.estimates = self.pdis(self.targets)

    def pi_mu(self):
        return [optimal_target_gaussian(*s) for s in self.states]

    def pdis(self, targets):
        estimates = []
        for batch, (loc, scale) in zip(self.batches, targets):
            td = batch.copy()
            td["target_log_prob"] = _target_log_prob("gaussian", (loc, scale), td["action"])
            estimates.append(self.estimator(td)["pdis_return"])
        return estimates

    def bootstrap(self, estimates):
        return bootstrap_mean_test(*estimates, num_resamples=B, generator=self.generator)

    def total(self):
        return self.bootstrap(self.pdis(self.pi_mu()))


def interleaved_medians(cases: dict, reps: int) -> dict[str, tuple[float, float]]:
    """(wall, CPU) median seconds of each case, the cases taking turns in every repetition."""
    for fn in cases.values():  # warm-up
        fn()
    wall = {k: [] for k in cases}
    cpu = {k: [] for k in cases}
    for _ in range(reps):
        for k, fn in cases.items():
            w0, c0 = time.perf_counter(), time.thread_time()
            fn()
            cpu[k].append(time.thread_time() - c0)
            wall[k].append(time.perf_counter() - w0)
    return {k: (statistics.median(wall[k]), statistics.median(cpu[k])) for k in cases}


def main(reps: int = 41) -> dict[str, tuple[float, float]]:
    torch.set_num_threads(1)
    net, log_std, opt = make_bare_loop()
    test = DetectionTest()
    cases = {
        "bare": lambda: bare_gpomdp_iteration(net, log_std, opt),
        "pi_mu": test.pi_mu,
        "pdis": lambda: test.pdis(test.targets),
        "bootstrap": lambda: test.bootstrap(test.estimates),
        "total": test.total,
    }
    med = interleaved_medians(cases, reps)
    labels = {
        "bare": f"bare torch G(PO)MDP iteration (N={N}, T={T})",
        "pi_mu": f"π_μ for {2 * N * T} states (2 batches, Eq. 14)",
        "pdis": "target log-prob + PDIS ×2 (Eq. 7)",
        "bootstrap": f"bootstrap test (B={B}, Eq. 10)",
        "total": "one full detection test (total)",
    }
    print(f"medians of {reps} interleaved repetitions, 1 thread       wall ms    CPU ms")
    for k, label in labels.items():
        print(f"  {label:<52s} {med[k][0] * 1e3:8.2f}  {med[k][1] * 1e3:8.2f}")
    wall_ratio = med["total"][0] / med["bare"][0]
    cpu_ratio = med["total"][1] / med["bare"][1]
    print(f"ratio detection / training iteration: {wall_ratio:.3f} wall, {cpu_ratio:.3f} CPU "
          f"(target < {TARGET_RATIO:.2f})")
    return med


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--reps", type=int, default=41, help="interleaved repetitions")
    main(parser.parse_args().reps)
