"""Why NSD-RL has no power on ``pendulum-learning-fast``: ESS, variance and signal of its tests.

Usage (a few minutes on one core; see docs/benchmark/learning_fast.md for the measured table):
    PYTHONPATH=. python docs/benchmark/learning_fast.py [--seeds 0,1,2,3,4,5]

Two regimes, each with the paper's ramp (e = 0.2, c = 20 on the observed velocity) and a no-drift
control forked from the same runner just before the ramp (bitwise the same run up to i*):

* ``fast``: the scenario ``pendulum-learning-fast``'s own NSDConfig (N = 100, T = 200, k = 10,
  K = 3, B = 1000, armed at ī = 20, Adam at 0.005 throughout, i* = 100), cut at 160 iterations;
* ``slow``: the same N, T, k, K, B and ramp, Adam at 0.005 up to ī = 100, then the paper's regime
  lr 1e-5, i* = 140, 180 iterations (a shorter stand-in for ``pendulum-paper``, ī = 250).

Both are forked from one runner at iteration 20 (the ``slow`` runner is the trunk, ``fast`` its
fork that arms there). Adaptation arm ``none`` (NoAdaptation: an alarm resets nothing), as in the
benchmark. Each run carries the plain returns test (ReturnsTestObserver) on the same batches.

Per regime, run (drift / control), phase and detector the table gives: tests (seed × test
iteration), degenerate % (ESS < 2: left out of the CUSUM), median ESS (and ESS/N), reject % of
the non-degenerate tests, mean and sd (plus a robust sd, 1.4826·MAD) of d = estimate_new −
estimate_old (NSD-RL: PDIS estimates of J(π_μ) on D_i and D_{i−k}; plain: the two mean returns),
and the median per-test standard error se = d / t (t: the test's Welch statistic). Phases by the
test iteration: ``pre`` (< i*), ``ramp`` (i* + k .. i* + 2k − 1: D_i against D_{i−k}, both in the
ramp, a drift difference of k·e = 2 rad/s), ``plateau`` (later: drift 4 on both batches).

Then the signal-to-noise ratio of the ramp: shift = mean d(drift, ramp) − mean d(control, ramp),
divided by the sd of d in the control's ramp tests and by the median se (≈ the mean Welch t the
shift alone would give); and the shift of each of the two estimates separately (do they move
together?), and the bias of the estimate_new against the new batch's mean return.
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

import torch

from torchrl_nsd.detection.cusum import WindowedCUSUM
from torchrl_nsd.engines import SeedBatchedRunner
from torchrl_nsd.experiments.benchmark import benchmark_scenarios
from torchrl_nsd.experiments.benchmark.observers import NoAdaptation, ReturnsTestObserver, observer_schedules

K_WINDOW = 10
K_ALARM = 3  # the scenario's CUSUM threshold, replayed on the recorded tests (first alarm per seed)
NEVER = 10**6  # the schedules' K while recording: no alarm, so every window is tested


class PlainTest(ReturnsTestObserver):
    """The benchmark's plain returns test with the runner's schedules but K = NEVER (never disarmed)."""

    def bind(self, runner) -> None:
        super().bind(runner)
        self.schedules = observer_schedules(runner, threshold=NEVER)


class PolicyScale:
    """Per iteration, each seed's mean policy standard deviation (read-only)."""

    def __init__(self):
        self.scale = {}

    def on_iteration(self, runner, batch) -> None:
        self.scale[runner.iteration] = batch["scale"][: runner.num_seeds].mean(dim=(1, 2, 3)).tolist()


def configs():
    sc = benchmark_scenarios()["pendulum-learning-fast"]
    # threshold NEVER: under arm "none" an alarm changes nothing in training (NoAdaptation), so
    # the runs are the scenario's; only the recorded tests go on after the first alarm
    fast = sc.nsd_config(iterations=160, threshold=NEVER)  # ī = 20, regime_lr = 0.005, i* = 100
    slow = sc.nsd_config(iterations=180, activation=100, regime_lr=1e-5, drift_onset=140, threshold=NEVER)
    return {"fast": (fast, 100), "slow": (slow, 140)}


def fork_with(runner, cfg, plain):
    """``runner`` forked under ``cfg`` (no detection change), carrying a copy of its plain-test observer."""
    child = runner.fork(cfg, observers=[NoAdaptation()])
    twin = copy.deepcopy(plain)  # its schedules hold the stored batches of the last store half
    scale = PolicyScale()
    child.observers += [twin, scale]
    return child, twin, scale


def advance(runner, until):
    while runner.iteration < until:
        runner.step()


def collect(runner, plain, name, onset):
    """One row per test: regime/run/detector/phase, ess, degenerate, reject, d, se, estimates."""
    rows = []
    for det, schedules in (("nsd_rl", runner.schedules), ("plain", plain.schedules)):
        for j, sched in enumerate(schedules):
            means = {h.iteration: h.mean_return for h in sched.history}
            for h in sched.history:
                if h.role != "test" or h.estimate_new is None:
                    continue
                i = h.iteration
                phase = "pre" if i < onset else ("ramp" if i < onset + 2 * K_WINDOW else "plateau")
                d = h.estimate_new - h.estimate_old
                t = math.nan if h.statistic is None else h.statistic
                rows.append(dict(
                    run=name, det=det, seed=j, i=i, phase=phase, ess=h.ess, degenerate=bool(h.degenerate),
                    reject=bool(h.reject), d=d, se=abs(d / t) if t and math.isfinite(t) else math.nan,
                    new=h.estimate_new, old=h.estimate_old,
                    bias_new=h.estimate_new - means[i], bias_old=h.estimate_old - means.get(i - K_WINDOW, math.nan),
                ))
    return rows


def first_alarms(rows, activation):
    """Per seed, the first alarm of a K_ALARM windowed CUSUM fed the recorded non-degenerate tests."""
    out = {}
    for seed in sorted({r["seed"] for r in rows}):
        det = WindowedCUSUM(K_WINDOW, K_ALARM)
        det.activate(activation)
        out[seed] = None
        for r in sorted((r for r in rows if r["seed"] == seed and not r["degenerate"]), key=lambda r: r["i"]):
            if det.update(r["i"], r["reject"]):
                out[seed] = r["i"]
                break
    return list(out.values())


def sd(x):
    return statistics.stdev(x) if len(x) > 1 else math.nan


def robust_sd(x):
    if not x:
        return math.nan
    m = statistics.median(x)
    return 1.4826 * statistics.median([abs(v - m) for v in x])


def med(x):
    x = [v for v in x if math.isfinite(v)]
    return statistics.median(x) if x else math.nan


def mean(x):
    return statistics.fmean(x) if x else math.nan


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2,3,4,5,6,7,8,9")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    torch.set_num_threads(1)
    logging.getLogger("torchrl_nsd").setLevel(logging.ERROR)  # the degenerate-test warnings: counted below
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    cfg = configs()
    (fast, fast_onset), (slow, slow_onset) = cfg["fast"], cfg["slow"]
    n = fast.num_envs

    plain_slow, scale_slow = PlainTest(), PolicyScale()
    slow_run = SeedBatchedRunner(slow, seeds, observers=[NoAdaptation(), plain_slow, scale_slow])
    advance(slow_run, fast.activation)  # iteration 20: neither has armed, the fork may change ī and the regime lr
    plain_fast, scale_fast = PlainTest(), PolicyScale()
    fast_run = slow_run.fork(fast, observers=[NoAdaptation(), plain_fast, scale_fast])
    runs, scales = [], {}
    for run, plain, sc_obs, (c, onset), name in ((fast_run, plain_fast, scale_fast, cfg["fast"], "fast"),
                                                 (slow_run, plain_slow, scale_slow, cfg["slow"], "slow")):
        advance(run, onset)
        ctrl, plain_ctrl, sc_ctrl = fork_with(run, dataclasses.replace(c, drift=False), plain)
        advance(run, c.iterations)
        advance(ctrl, c.iterations)
        runs.append((name, onset, (run, plain), (ctrl, plain_ctrl)))
        scales[name] = ({**scale_slow.scale, **sc_obs.scale} if name == "fast" else sc_obs.scale, sc_ctrl.scale)
        print(f"[{name}] done at {time.perf_counter() - t0:.0f} s", flush=True)

    rows = []
    for name, onset, (run, plain), (ctrl, plain_ctrl) in runs:
        for r in collect(run, plain, "drift", onset) + collect(ctrl, plain_ctrl, "control", onset):
            r["regime"] = name
            rows.append(r)

    print(f"\nseeds {seeds}, N = {n}, T = {fast.horizon}, k = {K_WINDOW}, B = {fast.num_resamples}")
    print("fast: Adam 0.005 throughout, armed at 20, i* = 100; slow: Adam 0.005 to 100, then regime lr 1e-5, i* = 140\n")
    head = (f"{'regime':6} {'run':8} {'phase':8} {'det':7} {'tests':>5} {'degen%':>6} {'medESS':>7} {'ESS/N':>6} "
            f"{'rej%':>5} {'mean d':>8} {'sd d':>8} {'rsd d':>8} {'med se':>8}")
    print(head)
    print("-" * len(head))
    for regime in ("fast", "slow"):
        for run in ("drift", "control"):
            for phase in ("pre", "ramp", "plateau"):
                for det in ("nsd_rl", "plain"):
                    sel = [r for r in rows if (r["regime"], r["run"], r["phase"], r["det"]) == (regime, run, phase, det)]
                    if not sel:
                        continue
                    ok = [r for r in sel if not r["degenerate"]]
                    ds = [r["d"] for r in ok]
                    ess = med([r["ess"] for r in sel]) if det == "nsd_rl" else float(n)
                    print(f"{regime:6} {run:8} {phase:8} {det:7} {len(sel):5d} "
                          f"{100 * (len(sel) - len(ok)) / len(sel):6.1f} {ess:7.2f} {ess / n:6.3f} "
                          f"{100 * mean([float(r['reject']) for r in ok]):5.1f} {mean(ds):8.1f} {sd(ds):8.1f} "
                          f"{robust_sd(ds):8.1f} {med([r['se'] for r in ok]):8.1f}")
    print("\nthe ramp's signal (non-degenerate tests of the ramp phase; shift = drift − control)")
    head2 = (f"{'regime':6} {'det':7} {'n':>7} {'shift d':>8} {'sd ctrl':>8} {'SNR sd':>7} {'rSNR':>6} {'med se':>7} "
             f"{'shift/se':>8} {'shift new':>9} {'shift old':>9} {'bias new':>9} {'bias old':>9} {'rSNR all':>8}")
    print(head2)
    print("-" * len(head2))
    for regime in ("fast", "slow"):
        for det in ("nsd_rl", "plain"):
            def pick(run, phase="ramp", every=False):
                return [r for r in rows if (r["regime"], r["run"], r["phase"], r["det"]) == (regime, run, phase, det)
                        and (every or not r["degenerate"])]
            dr, ct = pick("drift"), pick("control")
            shift = mean([r["d"] for r in dr]) - mean([r["d"] for r in ct])
            s_ct = sd([r["d"] for r in ct])
            rs_ct = robust_sd([r["d"] for r in ct])
            se = med([r["se"] for r in dr + ct])
            sn = mean([r["new"] for r in dr]) - mean([r["new"] for r in ct])
            so = mean([r["old"] for r in dr]) - mean([r["old"] for r in ct])
            allr = [r for r in rows if r["regime"] == regime and r["det"] == det and not r["degenerate"]]
            dr_all, ct_all = pick("drift", every=True), pick("control", every=True)
            rshift_all = med([r["d"] for r in dr_all]) - med([r["d"] for r in ct_all])
            print(f"{regime:6} {det:7} {len(dr):3d}/{len(ct):<3d} {shift:8.1f} {s_ct:8.1f} {shift / s_ct:7.2f} "
                  f"{shift / rs_ct:6.2f} {se:7.1f} {shift / se:8.2f} {sn:9.1f} {so:9.1f} "
                  f"{med([r['bias_new'] for r in allr]):9.1f} {med([r['bias_old'] for r in allr]):9.1f} "
                  f"{rshift_all / robust_sd([r['d'] for r in ct_all]):8.2f}")
    print("\nper test window (control runs, no drift): median ESS of NSD-RL's tests, % degenerate, mean policy std")
    for regime in ("fast", "slow"):
        for w0 in sorted({r["i"] // (2 * K_WINDOW) for r in rows if r["regime"] == regime}):
            sel = [r for r in rows if r["regime"] == regime and r["run"] == "control" and r["det"] == "nsd_rl"
                   and r["i"] // (2 * K_WINDOW) == w0]
            if not sel:
                continue
            its = sorted({r["i"] for r in sel})
            sc_tab = scales[regime][1] if its[0] in scales[regime][1] else scales[regime][0]
            std = mean([mean(sc_tab[i]) for i in its if i in sc_tab])
            print(f"  {regime:5} tests {its[0]:3d}-{its[-1]:3d}: median ESS {med([r['ess'] for r in sel]):6.2f}  "
                  f"degenerate {100 * mean([float(r['degenerate']) for r in sel]):5.1f} %  policy std {std:.3f}")
    print(f"\nfirst alarm per seed, K = {K_ALARM} replayed on the recorded tests (None: no alarm)")
    for regime, (c, onset) in cfg.items():
        for run in ("drift", "control"):
            for det in ("nsd_rl", "plain"):
                sel = [r for r in rows if (r["regime"], r["run"], r["det"]) == (regime, run, det)]
                print(f"  {regime:5} {run:8} {det:7} {first_alarms(sel, c.activation)}")
    print(f"\nwall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
