"""Detection while PPO learns, in PPO's usual layout: a sentinel probe beside NSD-RL and the plain tests.

Usage (see docs/benchmark/ppo_probe.md for the measured numbers):
    PYTHONPATH=. python docs/benchmark/ppo_probe.py --seeds 0-9 --save a.pt     # the runs (trunks 0, 1)
    PYTHONPATH=. python docs/benchmark/ppo_probe.py --seeds 10-19 --save b.pt   # (trunks 2, 3)
    PYTHONPATH=. python docs/benchmark/ppo_probe.py --load a.pt,b.pt           # the tables, from saved runs
    PYTHONPATH=. python docs/benchmark/ppo_probe.py --curve --seeds 0 --iterations 400   # the learner alone
    PYTHONPATH=. python docs/benchmark/ppo_probe.py --layouts                  # tested % per layout
    ... --epochs 2 --trunk-iterations 0                                        # the page's first design
    ... --horizons 50 --conformal 50,200 [--conformal-envs 16]  # betting detectors beside them (betting.md)

The learner (:class:`~torchrl_nsd.experiments.ppo.PPOLearner`): TorchRL ClipPPOLoss + GAE,
a TanhNormal actor and a value net, one Adam at 3e-4 throughout (no regime learning rate), ``--epochs``
(default 10, PPO's usual setting, Schulman et al. 2017, arXiv:1707.06347) x 4 minibatches per batch,
on ``VectorPendulumEnv(num_envs=4, max_steps=200)`` with a ``Collector`` of 256 frames per batch and
no ``reset_at_each_iter``: layout (a), 200-step episodes spanning 64-step batches in lockstep (4
episodes end in about one batch in three).

A competent trunk (``--trunk-iterations T0``, default 300): per trunk seed t, a learner trained alone
(no detector) for T0 iterations, kept in memory. Run seed s continues trunk s // 5 (seeds 0-19: trunks
0-3; the 5 runs of a trunk share its policy up to T0): a ``copy.deepcopy`` of the trunk's loop, torch
and the learner env's generator re-seeded with s, the detectors attached (their probes' envs seeded
from s), armed at ACT = T0 + 20. The run goes on to FORK = T0 + 100, where it is forked
(``copy.deepcopy`` of the whole loop, torch's RNG state restored for each branch) into four branches,
the control run to END = FORK + 40, each drift branch to its onset + WITHIN: ``control`` (no change),
``ramp`` (the paper's ramp e = 0.2, c = 20 on the observed velocity from FORK, the first iteration of
a 2k window, Eq. 28-29: a DriftTransform + ClampedRamp), ``gravity`` (g 10 -> 12.5 at FORK + 10, the
first iteration of a test half) and ``actuator`` (max_torque 2 -> 1 at FORK + 10), both through
EnvParameterDrift. Every change is applied to the probe's env too (its own transform and parameter
drift, set to the same iteration before each collection). ``--trunk-iterations 0``: no trunk, each
seed its own loop from iteration 0 (armed at 20, fork at 100).

The detectors, on the same runs, none adapting (``adaptation=NoAdaptation()``: an alarm changes
nothing), armed at ACT, k = 10, alpha = 0.05, B = 1000:

* ``probe_H50``: ``NonStationarityDetector(actor, probe=SentinelProbe(VectorPendulumEnv(16), actor,
  horizon=50))``, ``test="sentinel"``: m = 16 sentinel episodes of a copy of the actor frozen at each
  window's first store, rolled out by the detector at each store / test iteration (``--horizons``
  adds H = 200);
* ``nsd_rl``: NSD-RL with its defaults, on the learner's batches (whole completed episodes);
* ``plain``: the same schedule over the plain bootstrap test of the returns (``test="returns"``);
* ``page_hinkley``, ``adwin``: ``StreamingChangeDetector`` on the learner's mean return, calibrated
  (docs/benchmark/calibration.json, the benchmark's ``calibrate_streaming(3, 0.05, 10)``: a target
  ARL0 of 2 arl0(3, 0.05) = 16080 iterations of unit noise), re-armed 50 iterations after an alarm.

The windowed-CUSUM detectors run with K = 10**6 (every window tested, no alarm); their K = 3 alarms
are replayed on the recorded tests with the library's WindowedCUSUM, re-armed 50 iterations after
each alarm (as docs/benchmark/sentinel.py does, and as
``metrics.simulate_cusum_false_alarms`` models it).
"""
from __future__ import annotations

import argparse
import copy
import json
import logging
import math
import statistics
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from torchrl.collectors import Collector
from torchrl.envs import RewardSum, TransformedEnv

from torchrl_nsd import (
    ClampedRamp, ConformalChangeDetector, DriftTransform, EnvParameterDrift, NonStationarityDetector, Step, StreamingChangeDetector,
    VectorPendulumEnv,
)
from torchrl_nsd.collectors import SentinelProbe
from torchrl_nsd.detection import WindowedCUSUM
from torchrl_nsd.experiments.benchmark import NoAdaptation
from torchrl_nsd.experiments.benchmark.metrics import simulate_cusum_false_alarms
from torchrl_nsd.experiments.ppo import PPOLearner

from sentinel import parse_seeds, rate  # docs/benchmark/sentinel.py, beside this script

K_WINDOW, K_ALARM, NEVER, WITHIN, ALPHA, B, REARM = 10, 3, 10**6, 20, 0.05, 1000, 50
N_ENVS, FRAMES, PROBE_ENVS = 4, 64, 16
BRANCHES = ("control", "ramp", "gravity", "actuator")
RUNS_PER_TRUNK = 5  # run seed s continues trunk seed s // RUNS_PER_TRUNK (with --trunk-iterations > 0)


@dataclass(frozen=True)
class Design:
    """The iterations of one design: a trunk of T0 iterations with no detector (T0 = 0: none), then
    the detectors armed at ACT = T0 + 20, the fork at FORK = T0 + 100, the ramp at FORK (the first
    iteration of a 2k window), the steps at FORK + 10 (the first of a test half), the control to
    FORK + 40 and each drift branch to its onset + WITHIN."""

    trunk: int = 300
    epochs: int = 10

    def __post_init__(self):
        if isinstance(self.trunk, bool) or not isinstance(self.trunk, int) or self.trunk < 0:
            raise ValueError(f"trunk iterations must be an int >= 0, got {self.trunk!r}")
        if isinstance(self.epochs, bool) or not isinstance(self.epochs, int) or self.epochs < 1:
            raise ValueError(f"epochs must be an int >= 1, got {self.epochs!r}")

    act = property(lambda self: self.trunk + 20)
    fork = property(lambda self: self.trunk + 100)
    ramp_onset = property(lambda self: self.fork)
    step_onset = property(lambda self: self.fork + K_WINDOW)
    end = property(lambda self: self.fork + 4 * K_WINDOW)

    @property
    def onsets(self):
        return {"ramp": self.ramp_onset, "gravity": self.step_onset, "actuator": self.step_onset}

    @property
    def branch_end(self):
        return {"control": self.end, **{b: onset + WITHIN + 1 for b, onset in self.onsets.items()}}

    def trunk_seed(self, seed):
        return seed // RUNS_PER_TRUNK if self.trunk else seed

    def as_dict(self):
        return {"trunk_iterations": self.trunk, "epochs": self.epochs}


# the saved runs of the first version of this page (no "design" entry): no trunk, 2 epochs
FIRST_DESIGN = Design(trunk=0, epochs=2)
PARAMETER_CHANGES = {"gravity": ("g", 2.5), "actuator": ("max_torque", -1.0)}
PROBE_SEED_OFFSET = 1 << 20
CALIBRATION = Path(__file__).with_name("calibration.json")
CALIBRATION_KEY = (K_ALARM, ALPHA, K_WINDOW)  # its entry: the benchmark's calibrate_streaming(3, 0.05, 10)


class RecordingProbe(SentinelProbe):
    """A SentinelProbe that keeps the mean return of each rollout (per iteration), to report J_H."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.means: list[float] = []

    def rollout(self):
        td = super().rollout()
        self.means.append(float(td["next", "reward"].sum((-2, -1)).mean()))
        return td


def pendulum(num_envs, seed, *, ramp_onset, episode_reward=False):
    """A VectorPendulumEnv with the ramp's DriftTransform on the observed velocity, off (scale 0);
    ``episode_reward``: a RewardSum too (the learner's return, read where episodes end)."""
    base = VectorPendulumEnv(num_envs=num_envs, max_steps=200, seed=seed)
    ramp = DriftTransform(ClampedRamp(onset=ramp_onset, slope=0.2, duration=20), in_keys="observation", index=2,
                          scale=0.0)
    env = TransformedEnv(base, ramp)
    if episode_reward:
        env.append_transform(RewardSum())
    return env, base, ramp


def streaming_params():
    cal = json.loads(CALIBRATION.read_text())
    entry = next(c for c in cal if (c["threshold"], c["alpha"], c["window"]) == CALIBRATION_KEY)
    return {name: entry[name]["params"] for name in ("page_hinkley", "adwin")}


class Loop:
    """One seed's PPO loop: envs, learner, collector, detectors, and what they recorded.

    ``detectors=False`` builds the learner alone (a trunk); :meth:`attach` adds the detectors later.
    A detector counts its own iterations from its first ``step``: ``offset`` is the loop's iteration
    at that step, added to every iteration the detector records."""

    def __init__(self, seed, horizons, design, *, detectors=True, envs=N_ENVS, frames=FRAMES, conformal=(),
                 conformal_envs=PROBE_ENVS):
        torch.manual_seed(seed)
        self.design = design
        self.env, base, ramp = pendulum(envs, seed, ramp_onset=design.ramp_onset, episode_reward=True)
        self.bases, self.ramps, self.changes = [base], [ramp], []
        self.ppo = PPOLearner(self.env, epochs=design.epochs, minibatch=-(-envs * frames // 4))  # 4 minibatches
        self.detectors = {}
        self.offset = 0
        self.collector = Collector(self.env, self.ppo.actor, frames_per_batch=envs * frames, total_frames=-1,
                                   auto_register_policy_transforms=False)
        self.iteration = 0
        self.returns: list[float] = []  # the learner's mean return of the episodes completed per iteration
        self.times: list[dict] = []  # per iteration: the loop's own time and each detector's
        if detectors:
            self.attach(seed, horizons, conformal, conformal_envs)

    def attach(self, seed, horizons, conformal=(), conformal_envs=PROBE_ENVS):
        """The detectors, armed at the design's ACT (in the loop's iterations), probes seeded from ``seed``."""
        if self.detectors:
            raise RuntimeError("the detectors are already attached")
        self.offset = self.iteration
        actor = self.ppo.actor
        act = self.design.act - self.offset
        if act < 0:
            raise ValueError(f"attached at iteration {self.offset}, after the activation {self.design.act}")
        kw = dict(window=K_WINDOW, activation=act, threshold=NEVER, alpha=ALPHA, num_resamples=B, seed=seed,
                  adaptation=NoAdaptation())
        for h in horizons:
            penv, pbase, pramp = pendulum(PROBE_ENVS, seed + PROBE_SEED_OFFSET * (1 + h),
                                          ramp_onset=self.design.ramp_onset)
            self.bases.append(pbase)
            self.ramps.append(pramp)
            probe = RecordingProbe(penv, actor, horizon=h)
            self.detectors[f"probe_H{h}"] = NonStationarityDetector(actor, probe=probe, **kw)
        for h in conformal:  # betting: two staggered frozen copies re-taken every 40 iterations, m envs each
            penv, pbase, pramp = pendulum(conformal_envs, seed + PROBE_SEED_OFFSET * (1 + h) + 7,
                                          ramp_onset=self.design.ramp_onset)
            self.bases.append(pbase)
            self.ramps.append(pramp)
            probe = RecordingProbe(penv, actor, horizon=h, copies=2)
            self.detectors[f"betting_H{h}"] = ConformalChangeDetector(
                actor, probe, activation=act, rearm_after=REARM, adaptation=NoAdaptation(), seed=seed)
        self.detectors["nsd_rl"] = NonStationarityDetector(actor, **kw)
        self.detectors["plain"] = NonStationarityDetector(actor, test="returns", **kw)
        for name, params in streaming_params().items():
            self.detectors[name] = StreamingChangeDetector(name, params=params, activation=act, rearm_after=REARM,
                                                           adaptation=NoAdaptation())

    def set_clocks(self):
        for tr in self.ramps:
            tr.set_clock(self.iteration)
        for change in self.changes:
            for base in self.bases:
                change.set_clock(base, self.iteration)

    def step(self):
        self.set_clocks()
        t0 = time.perf_counter()
        batch = self.collector.next()
        t1 = time.perf_counter()
        took = {}
        for name, det in self.detectors.items():
            a = time.perf_counter()
            det.step(batch)
            took[name] = time.perf_counter() - a
        t2 = time.perf_counter()
        self.ppo.update(batch)
        t3 = time.perf_counter()
        took["loop"] = (t1 - t0) + (t3 - t2)  # collection and update: the loop without any detector
        self.times.append(took)
        done = batch["next", "done"].squeeze(-1)  # where the 200-step episodes end
        self.returns.append(float(batch["next", "episode_reward"].squeeze(-1)[done].mean()) if bool(done.any())
                            else math.nan)
        self.iteration += 1

    def fork(self):
        self.collector._iterator = None  # the collector's generator cannot be copied; next() makes a new one
        return copy.deepcopy(self)

    def apply(self, branch):
        if branch == "ramp":
            for tr in self.ramps:
                tr.scale.fill_(1.0)
        elif branch in PARAMETER_CHANGES:
            name, offset = PARAMETER_CHANGES[branch]
            self.changes.append(EnvParameterDrift(name, Step(onset=self.design.step_onset, magnitude=offset)))

    def record(self):
        out = {"returns": list(self.returns), "times": self.times, "rows": {}, "alarms": {}, "fed": {}, "probe": {}}
        o, act = self.offset, self.design.act
        out["statistic"] = {}
        for name, det in self.detectors.items():
            if isinstance(det, ConformalChangeDetector):
                out["alarms"][name] = [a + o for a in det.detections]
                out["fed"][name] = sum(r.role == "feed" and not r.skipped for r in det.schedule.history
                                       if r.iteration + o >= act)
                out["statistic"][name] = [(r.iteration + o, r.value) for r in det.schedule.history]
                out["probe"][name] = list(det.probe.means)
            elif isinstance(det, StreamingChangeDetector):
                out["alarms"][name] = [a + o for a in det.detections]
                out["fed"][name] = sum(r.value is not None for r in det.schedule.history if r.iteration + o >= act)
            else:
                out["rows"][name] = [(h.iteration + o, not h.degenerate and h.skipped is None, bool(h.reject))
                                     for h in det.schedule.history if h.role == "test"]
                if det.probe is not None:
                    out["probe"][name] = list(det.probe.means)
        return out


class Trunks:
    """The learners trained alone for the design's T0 iterations, one per trunk seed, kept in memory.

    Not on disk: the loop (envs mid-episode, collector, learner) does not pickle (a weakref in it), so
    a process that runs seeds owns whole trunk groups (seeds 0-9: trunks 0 and 1)."""

    def __init__(self, design):
        self.design, self.loops = design, {}

    def get(self, trunk_seed):
        if trunk_seed not in self.loops:
            loop = Loop(trunk_seed, (), self.design, detectors=False)
            t0 = time.perf_counter()
            while loop.iteration < self.design.trunk:
                loop.step()
            print(f"trunk {trunk_seed}: {self.design.trunk} iterations in {time.perf_counter() - t0:.0f} s", flush=True)
            self.loops[trunk_seed] = loop
        return self.loops[trunk_seed]


def run_seed(seed, horizons, design, trunks=None, conformal=(), conformal_envs=PROBE_ENVS):
    """One run seed: its trunk continued (or, with T0 = 0, a fresh loop), the detectors attached, to
    the fork, then the four branches."""
    if design.trunk:
        loop = (trunks or Trunks(design)).get(design.trunk_seed(seed)).fork()
        torch.manual_seed(seed)
        loop.bases[0].set_seed(seed)  # the learner env's generator: this run's own
        loop.attach(seed, horizons, conformal, conformal_envs)
    else:
        loop = Loop(seed, horizons, design, conformal=conformal, conformal_envs=conformal_envs)
    while loop.iteration < design.fork:
        loop.step()
    trunk_rng = torch.get_rng_state()
    out = {}
    for branch in BRANCHES:
        torch.set_rng_state(trunk_rng)
        b = loop.fork()
        b.apply(branch)
        while b.iteration < design.branch_end[branch]:
            b.step()
        out[branch] = b.record()
    return out


# -- the report ------------------------------------------------------------------------------------
def replay_alarms(rows, activation):
    """The K = 3 windowed CUSUM over recorded tests, armed at ``activation``, re-armed REARM iterations
    after each alarm."""
    det, alarms, resume = WindowedCUSUM(K_WINDOW, K_ALARM), [], None
    det.activate(activation)
    for i, tested, reject in rows:
        if resume is not None:
            if i < resume:
                continue
            det.activate(resume)
            resume = None
        if tested and det.update(i, reject):
            alarms.append(i)
            resume = i + REARM
    return alarms


def pct(p):
    return f"{100 * p:5.1f}" if p == p else "  nan"


def _mean(xs):
    xs = [x for x in xs if x == x]
    return statistics.fmean(xs) if xs else math.nan


def _sd(xs):
    xs = [x for x in xs if x == x]
    return statistics.stdev(xs) if len(xs) > 1 else 0.0


def report(runs, seeds, design):
    S = len(seeds)
    ACT, FORK, END, T0 = design.act, design.fork, design.end, design.trunk
    ONSETS = design.onsets
    ctrl = [runs[s]["control"] for s in seeds]
    dets = list(ctrl[0]["rows"]) + list(ctrl[0]["alarms"])
    trunk_seeds = sorted({design.trunk_seed(s) for s in seeds})
    print(f"seeds {seeds[0]}..{seeds[-1]} ({S}); PPO (Adam 3e-4, {design.epochs} epochs x 4 minibatches) on {N_ENVS} x "
          f"{FRAMES} frames, 200-step lockstep episodes; k = {K_WINDOW}, alpha = {ALPHA}, B = {B}, armed at {ACT}; "
          f"fork at {FORK}; ramp at {design.ramp_onset}, gravity / actuator steps at {design.step_onset}; "
          f"{END} iterations")
    if T0:
        print(f"trunk: {T0} iterations of the learner alone per trunk seed; run seed s continues trunk s // "
              f"{RUNS_PER_TRUNK}: trunks {trunk_seeds}")

    print("\nthe learner's mean return (episodes completed in the block's iterations), control runs, mean over seeds")
    step = 50 if T0 >= 100 else 20
    blocks = [(lo, lo + step) for lo in range(0, T0, step)] + [(lo, lo + 20) for lo in range(T0, END, 20)]
    for lo, hi in blocks:
        vals = [_mean(c["returns"][lo:hi]) for c in ctrl]
        print(f"  iterations {lo:3d}-{hi - 1:3d}: {_mean(vals):8.1f}  (sd over seeds {_sd(vals):.1f})")
    if T0:
        print(f"the trunks' return at T0 = {T0} (mean of iterations {T0 - 25}-{T0 - 1}) and each branch's return "
              f"in the {WITHIN} iterations before and from its onset (mean over its runs)")
        for t in trunk_seeds:
            mine = [s for s in seeds if design.trunk_seed(s) == t]
            line = f"  trunk {t}: {_mean(runs[mine[0]]['control']['returns'][T0 - 25:T0]):8.1f};"
            for branch in BRANCHES:
                onset = ONSETS.get(branch, design.step_onset)
                before = _mean([_mean(runs[s][branch]["returns"][onset - WITHIN:onset]) for s in mine])
                after = _mean([_mean(runs[s][branch]["returns"][onset:onset + WITHIN]) for s in mine])
                line += f"  {branch} {before:7.1f} -> {after:7.1f}"
            print(line + f"  (runs {mine})")
    for name in ctrl[0]["probe"]:
        h = [c["probe"][name] for c in ctrl]
        m = [statistics.fmean(x[j] for x in h) for j in range(END - ACT)]
        print(f"  {name}: mean sentinel return J_H of the frozen copy, iterations {ACT}-{FORK - 1}: "
              f"{statistics.fmean(m[:FORK - ACT]):.1f}; {FORK}-{END - 1}: {statistics.fmean(m[FORK - ACT:]):.1f}")
        for branch, onset in ONSETS.items():
            hb = [runs[s][branch]["probe"][name] for s in seeds]
            if min(map(len, hb)) < onset - ACT + WITHIN:  # the betting detector rolls out only while armed
                hb = [x for x in hb if len(x) >= onset - ACT + WITHIN]
                if not hb:
                    continue
            mb = [statistics.fmean(x[j] for x in hb) for j in range(onset - ACT, onset - ACT + WITHIN)]
            print(f"    {branch}: J_H in iterations {onset}-{onset + WITHIN - 1}: {statistics.fmean(mb):.1f}")

    print("\nsize: tests with no change (the trunk before the fork, the control branch after it)")
    head = f"{'detector':14} {'H0 tests':>8} {'tested%':>8} {'reject%':>8} {'± SE':>6}   (alpha = 5 %)"
    print(head + "\n" + "-" * len(head))
    for det in ctrl[0]["rows"]:
        h0 = [t for c in ctrl for t in c["rows"][det]]
        tested = [t for t in h0 if t[1]]
        p, se, _ = rate([t[2] for t in tested])
        print(f"{det:14} {len(h0):8d} {100 * len(tested) / len(h0):8.1f} {pct(p):>8} {100 * se:6.2f}")
    for det in ctrl[0]["alarms"]:
        fed = [c["fed"][det] for c in ctrl]
        what = ("the probe's returns, every armed iteration" if det in ctrl[0].get("statistic", {})
                else "iterations that complete >= 2 episodes")
        print(f"{det:14} values fed on {100 * sum(fed) / (S * (END - ACT)):.1f} % of the armed iterations ({what})")
    for det in ctrl[0].get("statistic", {}):
        logs = [v for c in ctrl for i, v in c["statistic"][det] if v is not None and i >= ACT]
        print(f"{det:14} log10 of the lanes' statistic on the control runs: median {statistics.median(logs):.2f}, "
              f"max {max(logs):.2f} (alarm at log10(2 x 16080) = {math.log10(2 * 16080):.2f})")

    print(f"\nthe changes' tests, drift branches: tests from the onset to onset + {2 * K_WINDOW - 1}, reject % of the tested")
    for branch, onset in ONSETS.items():
        for det in ctrl[0]["rows"]:
            rows = [t for s in seeds for t in runs[s][branch]["rows"][det] if onset <= t[0] < onset + 2 * K_WINDOW]
            tested = [t for t in rows if t[1]]
            p, se, _ = rate([t[2] for t in tested])
            print(f"  {branch:9} {det:14} tests {len(rows):4d}  tested {100 * len(tested) / max(1, len(rows)):5.1f} %  "
                  f"reject {pct(p)} % ± {100 * se:4.1f}")

    armed = END - ACT
    th, th_se = simulate_cusum_false_alarms(armed, window=K_WINDOW, threshold=K_ALARM, alpha=ALPHA, rearm_after=REARM,
                                            reps=4000)
    print(f"\nalarms, K = {K_ALARM} (replayed for the CUSUM detectors; the streaming detectors' own): false alarms per "
          f"1000 armed iterations of the control runs ({S} x {armed}; theory for independent size-alpha tests "
          f"{th:.2f} ± {th_se:.2f}); per drift branch: runs whose first alarm is before the onset, runs detected within "
          f"{WITHIN} iterations (first alarm in [i*, i* + {WITHIN}]), median delay")

    def alarms_of(rec, det):
        return replay_alarms(rec["rows"][det], ACT) if det in rec["rows"] else rec["alarms"][det]

    head = f"{'detector':14} {'FA/1000':>7} " + " ".join(f"{b + ' FA<i* / det / delay':>30}" for b in ONSETS)
    print(head + "\n" + "-" * len(head))
    for det in dets:
        fa = sum(len(alarms_of(c, det)) for c in ctrl)
        cells = []
        for branch, onset in ONSETS.items():
            first = [(alarms_of(runs[s][branch], det) or [None])[0] for s in seeds]
            early = sum(a is not None and a < onset for a in first)
            hit = [a is not None and onset <= a <= onset + WITHIN for a in first]
            delays = [a - onset for a, h in zip(first, hit) if h]
            cells.append(f"{early:3d}/{S:<3d} {sum(hit):3d}/{S:<3d} ({100 * sum(hit) / S:5.1f} %) "
                         f"{statistics.median(delays) if delays else math.nan:5.1f}")
        print(f"{det:14} {1000 * fa / (S * armed):7.2f} " + " ".join(f"{c:>30}" for c in cells))
    for det in dets:
        print(f"  {det} first alarms: " + "; ".join(
            f"{b} {[(alarms_of(runs[s][b], det) or [None])[0] for s in seeds]}" for b in BRANCHES))

    if T0:
        trunk_loop = [t["loop"] for c in ctrl for t in c["times"][:T0]]
        print(f"\nthe trunks' loop (collection + update, no detector): median "
              f"{1000 * statistics.median(trunk_loop):.1f} ms per iteration")
    print("\ncost: median over armed iterations of detector.step's time / (collection + PPO update + detector.step); "
          "control runs")
    for det in dets:
        ratios = [t[det] / (t["loop"] + t[det]) for c in ctrl for t in c["times"][ACT:]]
        secs = [t[det] for c in ctrl for t in c["times"][ACT:]]
        loop = [t["loop"] for c in ctrl for t in c["times"][ACT:]]
        print(f"  {det:14} {100 * statistics.median(ratios):5.1f} %  (median {1000 * statistics.median(secs):6.1f} ms "
              f"against {1000 * statistics.median(loop):6.1f} ms for collection + update)")


# -- the learning curve and the layouts ------------------------------------------------------------
def curve(seeds, iterations, design):
    for seed in seeds:
        loop = Loop(seed, (), design, detectors=False)
        while loop.iteration < iterations:
            loop.step()
        blocks = [statistics.fmean([r for r in loop.returns[lo:lo + 25] if r == r]) for lo in range(0, iterations, 25)]
        print(f"seed {seed}: mean return per 25 iterations: " + " ".join(f"{b:.0f}" for b in blocks), flush=True)


def layout_runs(iterations=40, design=FIRST_DESIGN):
    """Tested % of the probe detector (and NSD-RL's defaults) per collector layout, PPO learning, one run each
    (measured at the first design's 2 epochs, armed at 20)."""
    from torchrl.envs import GymEnv, SerialEnv, StepCounter

    def cartpole(n, seed):
        env = TransformedEnv(SerialEnv(n, lambda: GymEnv("CartPole-v1")), StepCounter())
        env.set_seed(seed)
        return env

    specs = {
        "a: 4 x 64, lockstep": dict(make=lambda n, s: pendulum(n, s, ramp_onset=design.ramp_onset)[0], envs=4, frames=64, reset=False),
        "b: 64 x 24, lockstep": dict(make=lambda n, s: pendulum(n, s, ramp_onset=design.ramp_onset)[0], envs=64, frames=24, reset=False),
        "c: 1 x 256": dict(make=lambda n, s: pendulum(n, s, ramp_onset=design.ramp_onset)[0], envs=1, frames=256, reset=False),
        "d: CartPole 16 x 100, reset each batch": dict(make=cartpole, envs=16, frames=100, reset=True),
    }
    print(f"{'layout':40} {'detector':14} {'tests':>5} {'tested %':>8} {'episodes per test':>18} {'s/iter':>7}")
    for name, spec in specs.items():
        torch.manual_seed(0)
        env = spec["make"](spec["envs"], 0)
        ppo = PPOLearner(env, epochs=design.epochs, minibatch=-(-spec["envs"] * spec["frames"] // 4))  # 4 minibatches
        probe = SentinelProbe(spec["make"](PROBE_ENVS, PROBE_SEED_OFFSET), ppo.actor, horizon=50)
        kw = dict(window=K_WINDOW, activation=design.act, threshold=NEVER, alpha=ALPHA, num_resamples=B,
                  adaptation=NoAdaptation())
        dets = {"probe_H50": NonStationarityDetector(ppo.actor, probe=probe, **kw),
                "nsd_rl": NonStationarityDetector(ppo.actor, **kw)}
        collector = Collector(env, ppo.actor, frames_per_batch=spec["envs"] * spec["frames"],
                              total_frames=spec["envs"] * spec["frames"] * iterations, reset_at_each_iter=spec["reset"],
                              auto_register_policy_transforms=False)
        t0 = time.perf_counter()
        for batch in collector:
            for det in dets.values():
                det.step(batch)
            ppo.update(batch)
        collector.shutdown()
        per_iter = (time.perf_counter() - t0) / iterations
        for label, det in dets.items():
            tests = [r for r in det.schedule.history if r.role == "test"]
            ran = [r for r in tests if not r.degenerate and r.skipped is None]
            eps = [r.episodes for r in tests if r.episodes is not None]
            print(f"{name:40} {label:14} {len(tests):5d} {100 * len(ran) / max(1, len(tests)):8.1f} "
                  f"{statistics.median(eps) if eps else 0:18.0f} {per_iter:7.2f}", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-19")
    ap.add_argument("--horizons", default="50", help="the probes' H, comma-separated (one probe detector each)")
    ap.add_argument("--conformal", default="", help="betting detectors' probe H, comma-separated "
                    "(ConformalChangeDetector, SentinelProbe(16 envs, copies=2)); default none")
    ap.add_argument("--conformal-envs", type=int, default=PROBE_ENVS, help="envs per copy of the betting probes")
    ap.add_argument("--save", default=None, help="write the recorded runs here (torch.save), after each seed")
    ap.add_argument("--load", default=None, help="report from --save files (comma-separated; their seeds pooled)")
    ap.add_argument("--curve", action="store_true", help="train the learner alone and print its learning curve")
    ap.add_argument("--iterations", type=int, default=400, help="with --curve")
    ap.add_argument("--layouts", action="store_true", help="tested % of the probe detector per collector layout")
    ap.add_argument("--epochs", type=int, default=10, help="PPO epochs per batch (4 minibatches each)")
    ap.add_argument("--trunk-iterations", type=int, default=300,
                    help="T0: iterations of the learner alone per trunk seed (run seed s continues trunk s // "
                         f"{RUNS_PER_TRUNK}); 0: no trunk, each seed its own loop from iteration 0")
    args = ap.parse_args()
    torch.set_num_threads(1)
    logging.getLogger("torchrl_nsd").setLevel(logging.ERROR)
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    design = Design(trunk=args.trunk_iterations, epochs=args.epochs)
    if args.curve:
        curve(parse_seeds(args.seeds), args.iterations, design)
    elif args.layouts:
        layout_runs()
    else:
        if args.load:
            runs, designs = {}, set()
            for p in args.load.split(","):
                saved = torch.load(p, weights_only=False)
                designs.add(tuple(sorted(saved.get("design", FIRST_DESIGN.as_dict()).items())))
                runs.update(saved["runs"])
            if len(designs) != 1:
                raise ValueError(f"the files {args.load} hold runs of different designs: {sorted(designs)}")
            d = dict(designs.pop())
            design = Design(trunk=d["trunk_iterations"], epochs=d["epochs"])
        else:
            horizons = [int(h) for h in args.horizons.split(",") if h]
            conformal = [int(h) for h in args.conformal.split(",") if h]
            runs, trunks = {}, Trunks(design)
            for seed in parse_seeds(args.seeds):
                runs[seed] = run_seed(seed, horizons, design, trunks, conformal, args.conformal_envs)
                print(f"seed {seed} done at {time.perf_counter() - t0:.0f} s", flush=True)
                if args.save:
                    torch.save({"design": design.as_dict(), "runs": runs}, args.save)
        report(runs, sorted(runs), design)
    print(f"\nwall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
