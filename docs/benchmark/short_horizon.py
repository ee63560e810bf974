"""The short-horizon test (``test="short_horizon"``) while the policy learns: size and power.

Usage (see docs/benchmark/short_horizon.md for the measured numbers and the wall time):
    PYTHONPATH=. python docs/benchmark/short_horizon.py [--seeds 0-23] [--iterations 140]

Setting: the benchmark scenario ``pendulum-learning-fast`` with its own NSDConfig (Pendulum,
N = 100, T = 200, G(PO)MDP with Adam at 0.005 throughout, no regime learning rate, k = 10, K = 3,
B = 1000, α = 0.05, armed at ī = 20, re-arming 50 iterations after an alarm; the paper's ramp
e = 0.2, c = 20 on the observed velocity from i* = 100), arm ``none`` (an alarm changes nothing
in training), cut at ``--iterations``.

One :class:`~torchrl_nsd.engines.SeedBatchedRunner` per seed set runs up to i*, then is forked
(``runner.fork``) into a drift run and a no-drift control (``drift=False``): the two are the same
run bitwise up to i*. Every detector sees the same batches:

* ``nsd_rl``: the runner's own schedules (NSD-RL's Te of Eq. 10, full horizon T = 200);
* ``returns``: the plain returns test (``ReturnsTestObserver``);
* ``sh_auto``: :class:`~torchrl_nsd.detection.ShortHorizonTest` with its defaults (H from
  (5, 10, 20, 50, 100, 200), the largest whose ESS stays ≥ 0.5 n on both batches);
* ``sh_f0.2``: the same with a lower ESS floor, 0.2 n (longer horizons);
* ``sh_H10`` / ``sh_H20`` / ``sh_H50``: the same test with H fixed (a one-point grid): what the
  choice of H on the same data does to the size.

Size: in the control runs (no change at all), the rejection rate of the tests that ran (not
degenerate: ESS ≥ 2, not skipped), with its binomial SE sqrt(p(1 − p)/n) and a seed-clustered SE
(the sd of the per-seed rates / sqrt(#seeds)); false alarms per 1000 armed iterations; runs with
a false alarm. Power: in the drift runs, the runs whose first alarm at or after i* comes within
20 iterations of it (i* ≤ alarm ≤ i* + 20), and the median delay of those; runs that had a false
alarm before i* are counted too (a re-arming pause can cover the ramp). ``testing %`` is the share
of the test iterations (role ``test``) whose test ran and was not degenerate.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import logging
import math
import statistics
import time
import warnings
from collections import Counter

import torch

from torchrl_nsd.detection import ShortHorizonTest
from torchrl_nsd.engines import SeedBatchedRunner
from torchrl_nsd.experiments.benchmark import benchmark_scenarios
from torchrl_nsd.experiments.benchmark.observers import NoAdaptation, ReturnsTestObserver, ShortHorizonObserver

FIXED = (10, 20, 50)
WITHIN = 20


def observers():
    out = {"returns": ReturnsTestObserver(), "sh_auto": ShortHorizonObserver(),
           "sh_f0.2": ShortHorizonObserver(ShortHorizonTest(min_ess_ratio=0.2), name="sh_f0.2")}
    for h in FIXED:
        out[f"sh_H{h}"] = ShortHorizonObserver(ShortHorizonTest(horizons=(h,)), name=f"sh_H{h}")
    return out


def records(schedules):
    """Per seed, the records of the test iterations."""
    return [[h for h in s.history if h.role == "test"] for s in schedules]


def summarise(name, ctrl_scheds, drift_scheds, onset, activation, iterations):
    ctrl, drift = records(ctrl_scheds), records(drift_scheds)
    ran = [[h for h in seed if not h.degenerate and h.skipped is None] for seed in ctrl]
    n_test = sum(len(s) for s in ctrl)
    n_ran = sum(len(s) for s in ran)
    rej = sum(bool(h.reject) for s in ran for h in s)
    p = rej / n_ran if n_ran else math.nan
    se = math.sqrt(p * (1 - p) / n_ran) if n_ran else math.nan
    rates = [sum(bool(h.reject) for h in s) / len(s) for s in ran if s]
    se_seed = statistics.stdev(rates) / math.sqrt(len(rates)) if len(rates) > 1 else math.nan
    armed = iterations - activation
    fa = [len(s.detections) for s in ctrl_scheds]
    det, delays, pre = 0, [], 0
    for s in drift_scheds:
        if any(a < onset for a in s.detections):
            pre += 1
        after = [a for a in s.detections if a >= onset]
        if after and after[0] <= onset + WITHIN:
            det += 1
            delays.append(after[0] - onset)
    # the drift runs' tests too (their pre-onset part is the control's): testing share over both
    all_tests = n_test + sum(len([h for h in s if h.iteration >= onset]) for s in drift)
    all_ran = n_ran + sum(len([h for h in s if h.iteration >= onset and not h.degenerate and h.skipped is None])
                          for s in drift)
    return dict(det=name, tests=n_test, ran=n_ran, rej=rej, p=p, se=se, se_seed=se_seed,
                fa_per_1000=1000 * sum(fa) / (armed * len(ctrl_scheds)), fa_runs=sum(x > 0 for x in fa),
                detected=det, runs=len(drift_scheds), delay=statistics.median(delays) if delays else math.nan,
                pre_fa=pre, testing=100 * all_ran / all_tests if all_tests else math.nan,
                med_ess=statistics.median([h.ess for s in ran for h in s]) if n_ran else math.nan)


def parse_seeds(text):
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-23")
    ap.add_argument("--iterations", type=int, default=140)
    ap.add_argument("--chunk", type=int, default=12, help="seeds per runner")
    args = ap.parse_args()
    seeds = parse_seeds(args.seeds)
    torch.set_num_threads(1)
    logging.getLogger("torchrl_nsd").setLevel(logging.ERROR)  # degenerate-test warnings: counted below
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    sc = benchmark_scenarios()["pendulum-learning-fast"]
    cfg = sc.nsd_config(iterations=args.iterations)
    onset = sc.changes[0]
    dets = ["nsd_rl", "returns", "sh_auto", "sh_f0.2", *[f"sh_H{h}" for h in FIXED]]
    ctrl_all = {d: [] for d in dets}
    drift_all = {d: [] for d in dets}
    horizons = {"ctrl": Counter(), "drift": Counter()}
    ctrl_h = []  # per control seed, {iteration: H} of sh_auto
    for start in range(0, len(seeds), args.chunk):
        chunk = seeds[start : start + args.chunk]
        obs = observers()
        run = SeedBatchedRunner(cfg, chunk, observers=[NoAdaptation(), *obs.values()])
        while run.iteration < onset:
            run.step()
        ctrl = run.fork(dataclasses.replace(cfg, drift=False), observers=[NoAdaptation()])
        twins = {k: copy.deepcopy(v) for k, v in obs.items()}  # the stored batches of the current window
        ctrl.observers += list(twins.values())
        for r in (run, ctrl):
            while r.iteration < cfg.iterations:
                r.step()
        for d in dets:
            drift_all[d] += run.schedules if d == "nsd_rl" else obs[d].schedules
            ctrl_all[d] += ctrl.schedules if d == "nsd_rl" else twins[d].schedules
        for tag, o in (("ctrl", twins["sh_auto"]), ("drift", obs["sh_auto"])):
            for per_seed in o.horizons:
                horizons[tag].update(h for i, h in per_seed.items() if tag == "ctrl" or i >= onset)
        ctrl_h += twins["sh_auto"].horizons
        print(f"[seeds {chunk[0]}..{chunk[-1]}] done at {time.perf_counter() - t0:.0f} s", flush=True)

    print(f"\nseeds {seeds[0]}..{seeds[-1]} ({len(seeds)}), pendulum-learning-fast: N = {cfg.num_envs}, "
          f"T = {cfg.horizon}, k = {cfg.window}, K = {cfg.threshold}, B = {cfg.num_resamples}, alpha = {cfg.alpha}, "
          f"armed at {cfg.activation}, Adam {cfg.lr} throughout, ramp from i* = {onset}, {cfg.iterations} iterations\n")
    head = (f"{'detector':9} {'tests':>5} {'ran':>5} {'testing%':>8} {'medESS':>7} {'rej':>4} {'size':>6} {'SE':>6} "
            f"{'SEseed':>6} {'FA/1000':>7} {'FAruns':>6} | {'detected<=20':>12} {'delay':>5} {'preFA':>5}")
    print(head)
    print("-" * len(head))
    for d in dets:
        r = summarise(d, ctrl_all[d], drift_all[d], onset, cfg.activation, cfg.iterations)
        print(f"{d:9} {r['tests']:5d} {r['ran']:5d} {r['testing']:8.1f} {r['med_ess']:7.1f} {r['rej']:4d} "
              f"{r['p']:6.3f} {r['se']:6.3f} {r['se_seed']:6.3f} {r['fa_per_1000']:7.2f} {r['fa_runs']:3d}/{len(ctrl_all[d]):<2d} | "
              f"{r['detected']:6d}/{r['runs']:<5d} {r['delay']:5.1f} {r['pre_fa']:5d}")
    print(f"\nsize = rejection rate of the control's tests that ran (no change); alpha + 2 SE is the bar")
    for tag in ("ctrl", "drift"):
        total = sum(horizons[tag].values())
        print(f"sh_auto chosen H ({'control, all tests' if tag == 'ctrl' else 'drift run, tests from i*'}): "
              + ", ".join(f"H={h}: {100 * c / total:.1f} %" for h, c in sorted(horizons[tag].items())))
    # the choice of H and the size: per chosen H, the control's sh_auto rejection rate, and the
    # rejection rate of each fixed-H test on the same (seed, iteration) split by whether sh_auto chose it
    chosen = {}
    for j, per_seed in enumerate(ctrl_h):
        chosen.update({(j, i): h for i, h in per_seed.items()})

    def ran_tests(d):
        return {(j, h.iteration): bool(h.reject) for j, seed in enumerate(records(ctrl_all[d])) for h in seed
                if not h.degenerate and h.skipped is None}

    auto = ran_tests("sh_auto")
    print("\ncontrol, sh_auto by chosen H: H, tests, rejection rate (SE)")
    for h in sorted({chosen[k] for k in auto if k in chosen}):
        sel = [v for k, v in auto.items() if chosen.get(k) == h]
        p = sum(sel) / len(sel)
        print(f"  H={h:3d}: {len(sel):5d} tests, {p:.3f} ({math.sqrt(p * (1 - p) / len(sel)):.3f})")
    print("control, fixed-H tests where sh_auto chose that H / chose another: tests, rejection rate")
    for h in FIXED:
        fixed = ran_tests(f"sh_H{h}")
        parts = []
        for label, sel in (("chosen", [v for k, v in fixed.items() if chosen.get(k) == h]),
                           ("other", [v for k, v in fixed.items() if k in chosen and chosen[k] != h])):
            parts.append(f"{label} {len(sel)} tests {sum(sel) / len(sel) if sel else math.nan:.3f}")
        print(f"  H={h:3d}: " + ", ".join(parts))
    # the ramp's signal: d = estimate_new − estimate_old of the tests of i* + k .. i* + 2k − 1 (D_i and
    # D_{i−k} both in the ramp, a drift difference of k·e = 2 rad/s), drift run against control
    lo, hi = onset + cfg.window, onset + 2 * cfg.window
    print(f"\nthe ramp's signal, tests {lo}..{hi - 1}: shift = mean d(drift) − mean d(control), "
          "sd = sd of d(control), n = tests that ran (drift/control)")
    for d in dets:
        def ds(scheds):
            return [h.estimate_new - h.estimate_old for seed in records(scheds) for h in seed
                    if lo <= h.iteration < hi and not h.degenerate and h.skipped is None]
        dr, ct = ds(drift_all[d]), ds(ctrl_all[d])
        if len(dr) > 1 and len(ct) > 1:
            shift, sd = statistics.fmean(dr) - statistics.fmean(ct), statistics.stdev(ct)
            print(f"  {d:9} n {len(dr):4d}/{len(ct):<4d} shift {shift:8.1f}  sd {sd:7.1f}  shift/sd {shift / sd:6.2f}")
    print(f"\nwall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
