"""Sentinel episodes on ``pendulum-learning-fast``: size, power and what ε costs the learner.

Usage (see docs/benchmark/sentinel.md and docs/benchmark/sentinel_faults.md for the measured numbers):
    PYTHONPATH=. python docs/benchmark/sentinel.py [--seeds 0-23] [--sentinels 10]
    PYTHONPATH=. python docs/benchmark/sentinel.py --scenario pendulum-learning-gravity,pendulum-learning-actuator \
        --streaming --no-base

``--scenario`` names one scenario of the learning family or several (comma-separated; they must
share the run's config up to the change at i*, as ``pendulum-learning-fast``, ``-step``,
``-gravity`` and ``-actuator`` do); ``NAME@ONSET`` is the scenario with its step moved to ONSET
(e.g. ``pendulum-learning-gravity@105``). Every seed trains one trunk up to the earliest i*; there
each scenario's drift run and one no-drift control are forked from it (the same run bitwise up to
the fork, so every scenario is scored on the same batches before it and against the same
controls). With one
scenario the numbers are those of a drift run and its control forked at i*, as before.
``--betting`` adds ConformalChangeDetector's test (``benchmark.ConformalObserver``: two lanes of
``--sentinels`` envs of their own, frozen copies re-taken every 40 iterations, staggered by 20, a
guaranteed ARL0 of 2 arl0(K, α) = 16 080 iterations; the learner's envs are unchanged, so this costs
2 × 10 env episodes per seed and iteration more). ``--streaming`` adds Page–Hinkley and ADWIN on the learner's mean return (the benchmark's
StreamingObserver, calibrated by ``calibrate_streaming`` to the target ARL0 of 2 arl0(K, α)
iterations, as ``torchrl-nsd benchmark`` does); ``--no-base`` skips the regret baseline.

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
recorded tests with the library's WindowedCUSUM, as docs/benchmark/learning_fast.py does. Page–Hinkley
and ADWIN run with their calibrated parameters; their first alarm is their first detection.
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

from torchrl_nsd.detection import ADWINDetector, arl0, PageHinkleyDetector, WindowedCUSUM, bootstrap_mean_test
from torchrl_nsd.engines import SeedBatchedRunner
from torchrl_nsd.experiments.benchmark import (
    ConformalObserver, NoAdaptation, ReturnsTestObserver, SentinelObserver, StreamingObserver, benchmark_scenarios, calibrate_streaming,
)
from torchrl_nsd.experiments.benchmark.metrics import simulate_cusum_false_alarms
from torchrl_nsd.experiments.benchmark.observers import observer_schedules
from torchrl_nsd.experiments.benchmark.run import install_scenario_drift, scenario_env_observers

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


def streaming_observers(scenario):
    """Page–Hinkley and ADWIN on the learner's mean return, calibrated for the scenario's K and α."""
    cal = calibrate_streaming(scenario.threshold, scenario.alpha, K_WINDOW)
    return [StreamingObserver(cls, cal[name]["params"], name=name)
            for name, cls in (("page_hinkley", PageHinkleyDetector), ("adwin", ADWINDetector))]


def run_branches(scenarios, cfgs, seeds, onset, sentinels, streaming=(), betting=False):
    """One trunk per seed to i*, then each scenario's drift run and the no-drift control forked there.

    Returns ``{branch: {detector: schedules or returns}}`` with the branches ``"control"`` and the
    scenario names, and the control's learner returns. ``sentinels = 0``: the regret baseline (the
    learner alone, Adam at 0.005 whether armed or not): the control only.
    """
    first = cfgs[scenarios[0].name]
    named = {}
    if sentinels:
        named["plain"] = PlainTest()
        for refresh in ("arming", "window"):
            named[f"sentinel_{refresh[:3]}"] = SentinelObserver(num_sentinels=sentinels, refresh=refresh,
                                                                threshold=NEVER)
        named.update({o.name: o for o in streaming})
        if betting:  # two lanes of `sentinels` envs each, copies re-taken every 40 iterations, staggered by 20
            named["betting"] = ConformalObserver(2 * arl0(K_ALARM, first.alpha), num_sentinels=sentinels, lanes=2,
                                                 lifetime=4 * K_WINDOW)
        trunk = SeedBatchedRunner(first, seeds, observers=[NoAdaptation(), *named.values()])
    else:
        trunk = SeedBatchedRunner(dataclasses.replace(first, detector=False), seeds)
    advance(trunk, onset)
    branches = [("control", dataclasses.replace(trunk.cfg, drift=False), None)]
    if sentinels:
        branches += [(sc.name, cfgs[sc.name], sc) for sc in scenarios]
    out, control_returns = {}, None
    for branch, cfg, sc in branches:  # each a copy of the trunk at i*: the order changes nothing
        if not sentinels:
            cfg = dataclasses.replace(cfg, detector=False)
        run = trunk.fork(cfg, observers=([NoAdaptation()] if sentinels else []) + (
            scenario_env_observers(sc) if sc is not None else []))
        twins = copy.deepcopy(named)  # the detectors as they stood at i*, one copy for the branch
        run.observers += list(twins.values())
        if sc is not None:
            install_scenario_drift(run, sc)
        advance(run, cfg.iterations)
        dets = {"nsd_rl": run.schedules} if sentinels else {}
        for k, o in twins.items():
            dets[k] = o.schedules
            if k.startswith("sentinel"):
                dets["_" + k] = o.returns
        out[branch] = dets
        if branch == "control":
            control_returns = [list(r) for r in run.returns[: len(seeds)]]
        print(f"  branch {branch} done", flush=True)
        del run, twins
    return out, control_returns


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
    if len({tuple(p["scenarios"]) for p in parts}) != 1:
        raise ValueError(f"the files ran different scenarios: {[p['scenarios'] for p in parts]}")

    def pool(key):
        return {det: {b: sum((p[key][det][b] for p in parts), []) for b in parts[0][key][det]} for det in parts[0][key]}

    returns = {name: sum((p["returns"][name] for p in parts), []) for name in parts[0]["returns"]}
    sent_returns = {k: {i: torch.cat([p["sent_returns"][k][i] for p in parts]) for i in parts[0]["sent_returns"][k]}
                    for k in parts[0]["sent_returns"]}
    return pool("rows"), pool("stream"), returns, sent_returns, sum((p["seeds"] for p in parts), []), parts[0]["scenarios"]


def scenario_at(name, every):
    """``NAME`` or ``NAME@ONSET``: a benchmark scenario, its step moved to iteration ONSET."""
    base, _, at = name.partition("@")
    if base not in every:
        raise SystemExit(f"unknown scenario {base!r}; the learning family: "
                         f"{sorted(n for n in every if n.startswith('pendulum-learning'))}")
    sc = every[base]
    if not at:
        return sc
    if len(sc.terms) != 1 or sc.terms[0][0] != "step":
        raise SystemExit(f"{base}: only a single step can be moved, its drift is {sc.terms}")
    return sc.replaced(name=name, terms=((sc.terms[0][0], int(at), *sc.terms[0][2:]),), changes=(int(at),))


def first_alarms(rows, stream, key, branch, act):
    """Per seed, the first alarm of detector ``key`` in ``branch`` (None: none)."""
    if key in stream:
        return [d[0] if d else None for d in stream[key][branch]]
    return [first_alarm(r, act) for r in rows[key][branch]]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-23")
    ap.add_argument("--scenario", default="pendulum-learning-fast",
                    help="one or more (comma-separated) scenarios, NAME or NAME@ONSET (a step moved to ONSET)")
    ap.add_argument("--sentinels", type=int, default=10)
    ap.add_argument("--iterations", type=int, default=160)
    ap.add_argument("--streaming", action="store_true", help="Page–Hinkley and ADWIN on the learner's mean return")
    ap.add_argument("--betting", action="store_true", help="ConformalChangeDetector's test (betting) on two lanes "
                    "of --sentinels sentinel envs of its own (benchmark.ConformalObserver)")
    ap.add_argument("--no-base", action="store_true", help="skip the regret baseline (the learner alone)")
    ap.add_argument("--save", default=None, help="write the recorded tests and returns here (torch.save)")
    ap.add_argument("--load", default=None, help="report from --save files (comma-separated: their seeds pooled)")
    args = ap.parse_args()
    seeds = parse_seeds(args.seeds)
    torch.set_num_threads(1)
    logging.getLogger("torchrl_nsd").setLevel(logging.ERROR)
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    every = benchmark_scenarios()
    if args.load:
        rows, stream, returns, sent_returns, seeds, names = load(args.load.split(","))
    else:
        names = args.scenario.split(",")
    scenarios = [scenario_at(name, every) for name in names]
    cfgs = {sc.name: sc.nsd_config(iterations=args.iterations, threshold=NEVER) for sc in scenarios}
    base_cfg = cfgs[scenarios[0].name]
    onsets = {sc.name: sc.changes[0] for sc in scenarios}
    fork_at, act, n = min(onsets.values()), base_cfg.activation, base_cfg.num_envs
    if not args.load:
        sent_cfgs = {k: dataclasses.replace(c, num_envs=n - args.sentinels) for k, c in cfgs.items()}
        streaming = streaming_observers(scenarios[0]) if args.streaming else ()
        learners = [("sent", sent_cfgs, args.sentinels)] + ([] if args.no_base else [("base", cfgs, 0)])
        rows, stream, returns = {}, {}, {}  # (learner, det) -> {branch: per seed}
        for name, cf, ns in learners:
            dets, returns[name] = run_branches(scenarios, cf, seeds, fork_at, ns, streaming if ns else (),
                                               betting=args.betting and bool(ns))
            print(f"[{name}] done at {time.perf_counter() - t0:.0f} s", flush=True)
            if ns:
                sent_returns = {k: dets["control"]["_" + k] for k in ("sentinel_arm", "sentinel_win")}
            for branch, by_det in dets.items():
                for det, d in by_det.items():
                    if det.startswith("_"):
                        rows.setdefault((name, det[1:] + "_pool"), {})[branch] = pooled_rows(
                            d, len(seeds), act, args.iterations, base_cfg.alpha, base_cfg.num_resamples)
                    elif det in ("page_hinkley", "adwin", "betting"):
                        stream.setdefault((name, det), {})[branch] = [list(s.detections) for s in d[: len(seeds)]]
                    else:
                        rows.setdefault((name, det), {})[branch] = test_rows(d)
        if args.save:
            torch.save({"rows": rows, "stream": stream, "returns": returns, "sent_returns": sent_returns,
                        "seeds": seeds, "scenarios": names}, args.save)
    S = len(seeds)
    print(f"\nseeds {seeds[0]}..{seeds[-1]} ({S}), N = {n} (sent: {n - args.sentinels} learner + {args.sentinels} "
          f"sentinel envs each), T = {base_cfg.horizon}, k = {K_WINDOW}, B = {base_cfg.num_resamples}, "
          f"α = {base_cfg.alpha}, ī = {act}, {args.iterations} iterations; forked at {fork_at}: "
          + ", ".join(f"{sc.name} ({sc.description}, i* = {onsets[sc.name]})" for sc in scenarios))

    print("\nsize: tests with no change (the control runs: the trunk before the fork, no drift after it)")
    head = f"{'learner':7} {'detector':18} {'tests':>6} {'tested%':>8} {'reject%':>8} {'± SE':>6}  (α = 5 %)"
    print(head + "\n" + "-" * len(head))
    for (name, det), by in rows.items():
        h0 = [t for s in by["control"] for t in s]
        tested = [t for t in h0 if t[1]]
        p, se, _ = rate([t[2] for t in tested])
        print(f"{name:7} {det:18} {len(h0):6d} {100 * len(tested) / len(h0):8.1f} {100 * p:8.2f} {100 * se:6.2f}")

    keys = list(rows) + list(stream)
    tests_per_seed = sorted({t[0] for t in rows[("sent", "sentinel_arm")]["control"][0]})
    p_th, se_th = cusum_theory(tests_per_seed, act)
    for sc in scenarios:
        onset = onsets[sc.name]
        print(f"\n=== {sc.name}: {sc.description}, i* = {onset}")
        for what, lo, hi in (
            ("tests across the change (i* … i* + k − 1: D_i after i* against D_(i−k) before it)", onset, onset + K_WINDOW),
            ("tests after it (i* + k … i* + 2k − 1: D_i against D_(i−k), both after i*; a ramp's both in the ramp)",
             onset + K_WINDOW, onset + 2 * K_WINDOW),
        ):
            print(f"{what}, drift runs")
            for (name, det), by in rows.items():
                sel = [t for s in by[sc.name] for t in s if lo <= t[0] < hi]
                tested = [t for t in sel if t[1]]
                p, se, _ = rate([t[2] for t in tested])
                print(f"  {name:7} {det:18} tests {len(sel):4d}  tested {100 * len(tested) / max(1, len(sel)):5.1f} %  "
                      f"reject {100 * p:5.1f} % ± {100 * se:4.1f}")
        print(f"first alarm per seed, K = {K_ALARM} replayed for the tests, the calibrated detectors' own for "
              f"Page–Hinkley / ADWIN (None: no alarm); detected = first alarm in [i*, i* + {WITHIN}]; theory: "
              f"P(false alarm in a control run) = {100 * p_th:.2f} % ± {100 * se_th:.2f} (independent size-α tests "
              f"at the same {len(tests_per_seed)} test iterations)")
        head = (f"{'learner':7} {'detector':18} {'FA<i*':>6} {'detected':>8} {'± SE':>5} {'med delay':>9} "
                f"{'ctrl FA':>7}")
        print(head + "\n" + "-" * len(head))
        for key in keys:
            name, det = key
            fa_d = first_alarms(rows, stream, key, sc.name, act)
            fa_c = first_alarms(rows, stream, key, "control", act)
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
    for key in keys:
        fa_c = first_alarms(rows, stream, key, "control", act)
        print(f"  {key[0]:7} {key[1]:18} {1000 * sum(a is not None for a in fa_c) / (S * armed):6.2f}")

    if "base" in returns:
        print("\nwhat the sentinels cost the learner: its mean return per iteration (control runs: no drift)")
        for lo, hi in ((0, act), (act, fork_at), (fork_at, args.iterations), (0, args.iterations)):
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
        for lo, hi in ((act, fork_at), (fork_at, args.iterations)):
            its = [i for i in sorted(ret) if lo <= i < hi]
            print(f"  {k} episodes' own mean return, control, iterations {lo}-{hi - 1}: "
                  f"{float(torch.stack([ret[i] for i in its]).mean()):.1f}")
    print(f"\nwall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
