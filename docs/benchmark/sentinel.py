"""Sentinel episodes on ``pendulum-learning-fast``: size, power and what ε costs the learner.

Usage (see docs/benchmark/sentinel.md for the measured numbers):
    PYTHONPATH=. python docs/benchmark/sentinel.py [--seeds 0-23] [--sentinels 10]

The scenario ``pendulum-learning-fast`` (Pendulum N = 100, T = 200, k = 10, B = 1000, α = 0.05, armed
at ī = 20, G(PO)MDP with Adam at 0.005 throughout, the paper's ramp e = 0.2, c = 20 on the observed
velocity from i* = 100), 160 iterations, adaptation arm ``none`` (an alarm changes nothing in
training). Two learners per seed, each with a no-drift control forked at i* (the same run bitwise
up to i*):

* ``sent``: the learner on N − n_s = 90 envs plus n_s = 10 sentinel envs (benchmark.SentinelObserver;
  the same env steps as a routed batch of 100 whose sentinel rows are masked out of the loss). The
  detectors on the same runs: NSD-RL (the runner's own schedules, on the learner's 90 rows), the
  plain returns test (same 90 rows) and two sentinel tests, each on its own 10 sentinel envs:
  ``sentinel_arm`` (the policy frozen at ī) and ``sentinel_win`` (frozen at the start of each 2k
  window); plus, offline on the recorded sentinel returns, each sentinel test *pooled* over the half
  windows (``*_pool``: at test iteration w+k+m, the sentinel episodes of w+k … w+k+m against those
  of w … w+m; tests of one window share episodes, so Eq. 27 does not hold for them).
* ``base``: the learner alone on N = 100 envs (Adam at 0.005, as armed in the scenario), the regret
  baseline, same seeds.

Every schedule runs with K = 10⁶ (no alarm, every window tested); the K = 3 alarms are replayed on the
recorded tests with the library's WindowedCUSUM, as docs/benchmark/learning_fast.py does.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import logging
import math
import random
import statistics
import time
import warnings

import torch

from torchrl_nsd.detection import WindowedCUSUM, bootstrap_mean_test
from torchrl_nsd.engines import SeedBatchedRunner
from torchrl_nsd.experiments.benchmark import NoAdaptation, ReturnsTestObserver, SentinelObserver, benchmark_scenarios
from torchrl_nsd.experiments.benchmark.metrics import simulate_cusum_false_alarms
from torchrl_nsd.experiments.benchmark.observers import observer_schedules

K_WINDOW, K_ALARM, NEVER, WITHIN = 10, 3, 10**6, 20


class PlainTest(ReturnsTestObserver):
    """The benchmark's plain returns test with K = NEVER."""

    def bind(self, runner) -> None:
        super().bind(runner)
        self.schedules = observer_schedules(runner, threshold=NEVER)


def parse_seeds(text):
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def advance(runner, until):
    while runner.iteration < until:
        runner.step()


def run_pair(cfg, seeds, onset, sentinels):
    """The drift run and its control (forked at i*); ``dets``: {detector: (drift, control) schedules}."""
    if not sentinels:  # the regret baseline: the learner alone (Adam at 0.005 whether armed or not)
        run = SeedBatchedRunner(dataclasses.replace(cfg, detector=False), seeds)
        advance(run, onset)
        ctrl = run.fork(dataclasses.replace(run.cfg, drift=False))
        advance(run, cfg.iterations)
        advance(ctrl, cfg.iterations)
        return run, ctrl, {}
    named = {"plain": PlainTest()}
    for refresh in ("arming", "window"):
        named[f"sentinel_{refresh[:3]}"] = SentinelObserver(num_sentinels=sentinels, refresh=refresh, threshold=NEVER)
    run = SeedBatchedRunner(cfg, seeds, observers=[NoAdaptation(), *named.values()])
    advance(run, onset)
    twins = {k: copy.deepcopy(o) for k, o in named.items()}
    ctrl = run.fork(dataclasses.replace(cfg, drift=False), observers=[NoAdaptation()])
    ctrl.observers += list(twins.values())
    advance(run, cfg.iterations)
    advance(ctrl, cfg.iterations)
    dets = {"nsd_rl": (run.schedules, ctrl.schedules)}
    for k in named:
        dets[k] = (named[k].schedules, twins[k].schedules)
        if k.startswith("sentinel"):
            dets[f"_{k}"] = (named[k].returns, twins[k].returns)
    return run, ctrl, dets


def test_rows(schedules):
    """Per seed, the test records: (iteration, tested, reject)."""
    out = []
    for s in schedules:
        out.append([(h.iteration, not h.degenerate and h.skipped is None, bool(h.reject))
                    for h in s.history if h.role == "test"])
    return out


def pooled_rows(returns, seeds_n, activation, last, alpha, resamples, seed=12345):
    """The sentinel test pooled over half windows, offline on the recorded sentinel returns."""
    g = [torch.Generator().manual_seed(seed + j) for j in range(seeds_n)]
    out = [[] for _ in range(seeds_n)]
    w = activation
    while w + 2 * K_WINDOW <= last:
        for m in range(K_WINDOW):
            new = torch.cat([returns[i] for i in range(w + K_WINDOW, w + K_WINDOW + m + 1)], -1)
            old = torch.cat([returns[i] for i in range(w, w + m + 1)], -1)
            res = bootstrap_mean_test(new, old, alpha=alpha, num_resamples=resamples, generator=g)
            for j in range(seeds_n):
                out[j].append((w + K_WINDOW + m, True, bool(res.reject[j])))
        w += 2 * K_WINDOW
    return out


def first_alarm(rows, activation):
    det = WindowedCUSUM(K_WINDOW, K_ALARM)
    det.activate(activation)
    for i, tested, reject in rows:
        if tested and det.update(i, reject):
            return i
    return None


def cusum_theory(test_iters, activation, alpha=0.05, reps=20000, seed=0):
    """P(an alarm) of the K = 3 windowed CUSUM fed independent size-α tests at ``test_iters``."""
    rng, hits = random.Random(seed), 0
    for _ in range(reps):
        det = WindowedCUSUM(K_WINDOW, K_ALARM)
        det.activate(activation)
        hits += any(det.update(i, rng.random() < alpha) for i in test_iters)
    p = hits / reps
    return p, math.sqrt(p * (1 - p) / reps)


def rate(flags):
    n = len(flags)
    p = sum(flags) / n if n else math.nan
    return p, (math.sqrt(p * (1 - p) / n) if n else math.nan), n


def load(paths):
    """The saved runs of ``paths`` (one run of the script each, disjoint seeds), pooled by seed."""
    parts = [torch.load(p, weights_only=False) for p in paths]
    rows = {key: tuple(sum((p["rows"][key][r] for p in parts), []) for r in (0, 1)) for key in parts[0]["rows"]}
    returns = {name: sum((p["returns"][name] for p in parts), []) for name in parts[0]["returns"]}
    sent_returns = {k: {i: torch.cat([p["sent_returns"][k][i] for p in parts]) for i in parts[0]["sent_returns"][k]}
                    for k in parts[0]["sent_returns"]}
    return rows, returns, sent_returns, sum((p["seeds"] for p in parts), [])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-23")
    ap.add_argument("--sentinels", type=int, default=10)
    ap.add_argument("--iterations", type=int, default=160)
    ap.add_argument("--save", default=None, help="write the recorded tests and returns here (torch.save)")
    ap.add_argument("--load", default=None, help="report from --save files (comma-separated: their seeds pooled)")
    args = ap.parse_args()
    seeds = parse_seeds(args.seeds)
    torch.set_num_threads(1)
    logging.getLogger("torchrl_nsd").setLevel(logging.ERROR)
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    sc = benchmark_scenarios()["pendulum-learning-fast"]
    base_cfg = sc.nsd_config(iterations=args.iterations, threshold=NEVER)
    onset, act, n = base_cfg.drift_onset, base_cfg.activation, base_cfg.num_envs
    sent_cfg = dataclasses.replace(base_cfg, num_envs=n - args.sentinels)
    if args.load:
        rows, returns, sent_returns, seeds = load(args.load.split(","))
    else:
        runs = {}
        for name, cfg, ns in (("sent", sent_cfg, args.sentinels), ("base", base_cfg, 0)):
            runs[name] = run_pair(cfg, seeds, onset, ns)
            print(f"[{name}] done at {time.perf_counter() - t0:.0f} s", flush=True)
        rows = {}  # (learner, det) -> (drift rows per seed, control rows per seed)
        for name, (run, ctrl, dets) in runs.items():
            for det, (d, c) in dets.items():
                if det.startswith("_"):
                    rows[(name, det[1:] + "_pool")] = tuple(
                        pooled_rows(r, len(seeds), act, args.iterations, base_cfg.alpha, base_cfg.num_resamples)
                        for r in (d, c))
                else:
                    rows[(name, det)] = (test_rows(d), test_rows(c))
        returns = {name: [list(r) for r in runs[name][1].returns[: len(seeds)]] for name in runs}
        sent_returns = {k: runs["sent"][2]["_" + k][1] for k in ("sentinel_arm", "sentinel_win")}
        if args.save:
            torch.save({"rows": rows, "returns": returns, "sent_returns": sent_returns, "seeds": seeds}, args.save)
    S = len(seeds)
    print(f"\nseeds {seeds[0]}..{seeds[-1]} ({S}), N = {n} (sent: {n - args.sentinels} learner + {args.sentinels} "
          f"sentinel envs each), T = {base_cfg.horizon}, k = {K_WINDOW}, B = {base_cfg.num_resamples}, "
          f"α = {base_cfg.alpha}, ī = {act}, i* = {onset}, {args.iterations} iterations")

    print("\nsize: tests with no change (drift runs before i*, control runs from i* on)")
    head = f"{'learner':7} {'detector':18} {'tests':>6} {'tested%':>8} {'reject%':>8} {'± SE':>6}  (α = 5 %)"
    print(head + "\n" + "-" * len(head))
    for (name, det), (d, c) in rows.items():
        h0 = [t for s in d for t in s if t[0] < onset] + [t for s in c for t in s if t[0] >= onset]
        tested = [t for t in h0 if t[1]]
        p, se, _ = rate([t[2] for t in tested])
        print(f"{name:7} {det:18} {len(h0):6d} {100 * len(tested) / len(h0):8.1f} {100 * p:8.2f} {100 * se:6.2f}")

    print(f"\nthe ramp's tests (i* + k … i* + 2k − 1: D_i against D_(i−k), both in the ramp), drift runs")
    for (name, det), (d, c) in rows.items():
        ramp = [t for s in d for t in s if onset + K_WINDOW <= t[0] < onset + 2 * K_WINDOW]
        tested = [t for t in ramp if t[1]]
        p, se, _ = rate([t[2] for t in tested])
        print(f"  {name:7} {det:18} tests {len(ramp):4d}  tested {100 * len(tested) / max(1, len(ramp)):5.1f} %  "
              f"reject {100 * p:5.1f} % ± {100 * se:4.1f}")

    tests_per_seed = sorted({t[0] for t in rows[("sent", "sentinel_arm")][1][0]})
    p_th, se_th = cusum_theory(tests_per_seed, act)
    print(f"\nfirst alarm per seed, K = {K_ALARM} replayed (None: no alarm); detected = first alarm in "
          f"[i*, i* + {WITHIN}]; theory: P(false alarm in a control run) = {100 * p_th:.2f} % ± {100 * se_th:.2f} "
          f"(independent size-α tests at the same {len(tests_per_seed)} test iterations)")
    head = (f"{'learner':7} {'detector':18} {'FA<i*':>6} {'detected':>8} {'± SE':>5} {'med delay':>9} "
            f"{'ctrl FA':>7}")
    print(head + "\n" + "-" * len(head))
    for (name, det), (d, c) in rows.items():
        fa_d = [first_alarm(s, act) for s in d]
        fa_c = [first_alarm(s, act) for s in c]
        early = sum(a is not None and a < onset for a in fa_d)
        hit = [a is not None and onset <= a <= onset + WITHIN for a in fa_d]
        p, se, _ = rate(hit)
        delays = [a - onset for a, h in zip(fa_d, hit) if h]
        print(f"{name:7} {det:18} {early:3d}/{S:<2d} {100 * p:7.1f}% {100 * se:5.1f} "
              f"{statistics.median(delays) if delays else math.nan:9.1f} "
              f"{sum(a is not None for a in fa_c):3d}/{S:<2d}")
        print(f"        drift {fa_d}\n        ctrl  {fa_c}")
    armed = args.iterations - act
    th, th_se = simulate_cusum_false_alarms(armed, window=K_WINDOW, threshold=K_ALARM, alpha=base_cfg.alpha,
                                            rearm_after=base_cfg.rearm_after, reps=4000)
    print(f"\nfalse alarms per 1000 armed iterations of the control runs (first alarms, {S} × {armed} iterations); "
          f"theory (independent size-α tests, re-armed after {base_cfg.rearm_after}): {th:.2f} ± {th_se:.2f}")
    for (name, det), (d, c) in rows.items():
        fa_c = [first_alarm(s, act) for s in c]
        print(f"  {name:7} {det:18} {1000 * sum(a is not None for a in fa_c) / (S * armed):6.2f}")

    print("\nwhat the sentinels cost the learner: its mean return per iteration (control runs: no drift)")
    for lo, hi in ((0, act), (act, onset), (onset, args.iterations), (0, args.iterations)):
        diffs = []
        for j in range(S):
            a = statistics.fmean(returns["sent"][j][lo:hi])
            b = statistics.fmean(returns["base"][j][lo:hi])
            diffs.append(b - a)
        ma = statistics.fmean(statistics.fmean(returns["sent"][j][lo:hi]) for j in range(S))
        mb = statistics.fmean(statistics.fmean(returns["base"][j][lo:hi]) for j in range(S))
        print(f"  iterations {lo:3d}-{hi - 1:3d}: with sentinels {ma:8.1f}, without {mb:8.1f}, regret "
              f"(without − with, paired by seed) {statistics.fmean(diffs):7.1f} ± {statistics.stdev(diffs) / math.sqrt(S):5.1f}")
    for k in ("sentinel_arm", "sentinel_win"):
        ret = sent_returns[k]
        for lo, hi in ((act, onset), (onset, args.iterations)):
            its = [i for i in sorted(ret) if lo <= i < hi]
            print(f"  {k} episodes' own mean return, control, iterations {lo}-{hi - 1}: "
                  f"{float(torch.stack([ret[i] for i in its]).mean()):.1f}")
    print(f"\nwall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
