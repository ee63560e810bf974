"""The change detector's cost on tutorial 4's PPO loop: an A/B in one process (issue 18, item 7).

Tutorial 4's loop (``tutorials/04_ppo_with_nsd.py``; the learner is
:class:`~torchrl_nsd.experiments.ppo.PPOLearner` on :func:`~torchrl_nsd.experiments.ppo.gym_pendulum`,
the same objects the tutorial uses): collect ``N_ENVS x FRAMES`` steps of gymnasium ``Pendulum-v1``
envs with torchrl's ``Collector`` (no reset between batches: episodes span batches), then
``detector.step(batch)``, then PPO's epochs of minibatches, then ``drift.step_clock()``.

Two copies of that loop live in this process: **A** calls ``detector.step(batch)``, **B** does not;
otherwise they are built alike (same env layout, same seeds). They run interleaved, AB BA AB BA ...
(each arm first in half the pairs: in a first run with A always first, A − B exceeded the
detector's own time by ~5 % of the loop for three of four detectors), in blocks of one full
detector window (2k iterations; the detector is armed from iteration 0, so a block holds exactly
k storing and k testing iterations: the mean over a window is the cost of an armed detector, the
idle iterations before arming cost only the episode bookkeeping). Per block it records the wall
time (``time.perf_counter``) and the process CPU time (``time.process_time``: the ``SerialEnv``
steps its gymnasium envs in this process), and, inside A, the time of ``detector.step`` alone.
Reported, medians over blocks: the loop's time per iteration (B), A − B (paired blocks) and the
detector's own time, each as a fraction of B's loop time. One warm-up block of each is dropped.

Detectors (``--configs``):

* ``nsd_rl``: NSD-RL with the library's defaults (k = 10, K = 3, B = 1000, regime lr 1e-5), on the
  layout the previous tutorial used so that its tests have episodes to compare: each episode ends
  after 40 + Geometric(0.2) steps (:class:`RandomHorizon`), about 16 x 64 / 45 ≈ 23 expected complete
  episodes per batch once the resets have spread out;
* ``probe_gym50`` / ``probe_gym200``: ``test="sentinel"`` with a
  :class:`~torchrl_nsd.collectors.SentinelProbe` of m = 16 gymnasium ``Pendulum-v1`` envs (a second
  ``SerialEnv``), horizon 50 / 200, on the tutorial's fixed 200-step layout;
* ``probe_vec50`` / ``probe_vec200``: the same probe on :class:`~torchrl_nsd.envs.VectorPendulumEnv`
  (gymnasium's Pendulum-v1 dynamics and reward, 16 pendulums stepped as one tensor op);
* ``betting_vec50``: :class:`~torchrl_nsd.hooks.ConformalChangeDetector` on a
  ``SentinelProbe(VectorPendulumEnv(16), copies=2, horizon=50)``: two rollouts of 16 x 50 steps per
  iteration (the layout of ``docs/benchmark/ppo_probe.py --conformal 50``).

Usage (a busy machine: one torch thread, ``nice``)::

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/bench_detector_cost.py \
        [--configs nsd_rl probe_vec50 ...] [--pairs 4] [--window 10] [--out table.md]
"""
from __future__ import annotations

import argparse
import statistics
import time
import warnings

import gymnasium as gym
import torch
from torchrl.collectors import Collector
from torchrl.envs import Compose, GymWrapper, SerialEnv, StepCounter, TransformedEnv

from torchrl_nsd import ClampedRamp, ConformalChangeDetector, DriftTransform, NonStationarityDetector, VectorPendulumEnv
from torchrl_nsd.collectors import SentinelProbe
from torchrl_nsd.experiments.ppo import PPOLearner, gym_pendulum

torch.set_num_threads(1)

N_ENVS, FRAMES = 16, 64  # tutorial 4's full-mode batch: 64 steps of each of 16 envs (PPOLearner: 40 Adam steps)
CONFIGS = ("nsd_rl", "probe_gym50", "probe_gym200", "probe_vec50", "probe_vec200", "betting_vec50")


class RandomHorizon(gym.Wrapper):
    """Truncates each episode after ``min_steps + Geometric(p_end)`` steps (the previous tutorial's layout)."""

    def __init__(self, env, min_steps=40, p_end=0.2):
        super().__init__(env)
        self.min_steps, self.p_end = min_steps, p_end

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.t, self.horizon = 0, self.min_steps + int(self.np_random.geometric(self.p_end))
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        return obs, reward, terminated, truncated or self.t >= self.horizon, info


def _drift():
    # the tutorial's reward ramp, its onset far beyond the run: the cost of a stationary stretch
    return DriftTransform(ClampedRamp(onset=10**6, slope=-0.2, duration=20), in_keys=[("next", "reward")])


class Loop:
    """One copy of tutorial 4's loop on ``config``'s layout; ``detect=False``: the B arm (no detector)."""

    def __init__(self, config: str, window: int, seed: int = 0, detect: bool = True):
        torch.manual_seed(seed)
        self.drift = _drift()
        if config == "nsd_rl":
            env = TransformedEnv(SerialEnv(N_ENVS, lambda: GymWrapper(RandomHorizon(gym.make("Pendulum-v1")))),
                                 Compose(StepCounter(), self.drift))
        else:
            env = gym_pendulum(N_ENVS, self.drift)
        env.set_seed(seed)
        self.learner = PPOLearner(env)
        self.clocks = [self.drift]
        self.detector = None
        if detect and config == "nsd_rl":
            self.detector = NonStationarityDetector(self.learner.actor, optimizer=self.learner.optimizers,
                                                    window=window, activation=0, seed=seed)
        elif detect and config.startswith("betting_vec"):
            probe_drift = _drift()
            probe_env = TransformedEnv(VectorPendulumEnv(num_envs=16, max_steps=200, seed=seed + 1), probe_drift)
            self.clocks.append(probe_drift)
            probe = SentinelProbe(probe_env, self.learner.actor, horizon=int(config.removeprefix("betting_vec")),
                                  copies=2)
            self.detector = ConformalChangeDetector(self.learner.actor, probe, optimizer=self.learner.optimizers,
                                                    activation=0, seed=seed)
        elif detect:
            horizon = int(config.removeprefix("probe_gym").removeprefix("probe_vec"))
            probe_drift = _drift()
            if config.startswith("probe_gym"):
                probe_env = gym_pendulum(16, probe_drift)
                probe_env.set_seed(seed + 1)
            else:
                probe_env = TransformedEnv(VectorPendulumEnv(num_envs=16, max_steps=200, seed=seed + 1), probe_drift)
            self.clocks.append(probe_drift)
            probe = SentinelProbe(probe_env, self.learner.actor, horizon=horizon)
            self.detector = NonStationarityDetector(self.learner.actor, optimizer=self.learner.optimizers,
                                                    window=window, activation=0, seed=seed, probe=probe)
        self.collector = Collector(env, self.learner.actor, frames_per_batch=N_ENVS * FRAMES,
                                   total_frames=-1, auto_register_policy_transforms=False)
        self.batches = iter(self.collector)
        torch.set_num_threads(1)  # a SerialEnv's construction may hand threads back to torch

    def block(self, n: int) -> dict:
        """``n`` iterations: wall and CPU seconds, the detector's share, the roles it played."""
        det_wall = det_cpu = 0.0
        roles, tested = [], 0
        w0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n):
            batch = next(self.batches)
            if self.detector is not None:
                dw, dc = time.perf_counter(), time.process_time()
                self.detector.step(batch)
                det_wall += time.perf_counter() - dw
                det_cpu += time.process_time() - dc
                record = self.detector.history[-1]
                roles.append(record.role)
                # a test that ran (not skipped for too few episodes); the betting detector feeds every armed iteration
                tested += record.pvalue is not None or (record.role == "feed" and not record.skipped)
            self.learner.update(batch)
            for clock in self.clocks:
                clock.step_clock()
        return {"wall": time.perf_counter() - w0, "cpu": time.process_time() - c0,
                "det_wall": det_wall, "det_cpu": det_cpu, "roles": roles, "tested": tested}

    def close(self):
        self.collector.shutdown()
        torch.set_num_threads(1)


def measure(config: str, window: int, pairs: int) -> dict:
    a, b = Loop(config, window), Loop(config, window, detect=False)  # the same env layout, with and without
    n = 2 * window
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # e.g. the NSD-RL warm-up's few episodes
        a.block(n), b.block(n)  # warm-up
        blocks = []
        for j in range(pairs):  # ABBA ABBA ...: each arm first in half the pairs (no order bias)
            if j % 2:
                y = b.block(n)
                blocks.append((a.block(n), y))
            else:
                blocks.append((a.block(n), b.block(n)))
    alarms = list(a.detector.detections)
    a.close(), b.close()
    full = [(x, y) for x, y in blocks if x["roles"] == ["store"] * window + ["test"] * window]
    med = statistics.median
    out = {"config": config, "blocks": len(blocks), "full_windows": len(full), "alarms": alarms,
           "tests_run": sum(x["tested"] for x, _ in blocks), "tests_due": window * len(blocks)}
    out["pairs_cpu_s"] = [(round(x["cpu"], 2), round(y["cpu"], 2), round(x["det_cpu"], 2)) for x, y in blocks]
    for clock in ("wall", "cpu"):
        loop = med(y[clock] for _, y in blocks)
        out[f"loop_{clock}"] = loop / n  # seconds per iteration, B
        out[f"a_{clock}"] = med(x[clock] for x, _ in blocks) / n
        out[f"ab_{clock}"] = med(x[clock] - y[clock] for x, y in blocks) / loop
        out[f"det_{clock}"] = med(x[f"det_{clock}"] / y[clock] for x, y in blocks)
        out[f"det_{clock}_s"] = med(x[f"det_{clock}"] for x, _ in blocks) / n
    return out


def table(rows: list[dict], window: int, pairs: int) -> str:
    lines = [
        f"{pairs} interleaved pairs (AB BA ...) of blocks of one 2k = {2 * window}-iteration window each (one warm-up pair dropped); "
        f"{N_ENVS} envs x {FRAMES} steps per batch; medians over blocks.",
        "",
        "| detector | loop s/iter (B), wall / CPU | detector s/iter, wall / CPU | detector / loop, wall / CPU "
        "| (A − B) / B, wall / CPU | full windows | tests run | alarms |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        lines.append(
            f"| `{r['config']}` | {r['loop_wall']:.3f} / {r['loop_cpu']:.3f} | {r['det_wall_s']:.3f} / "
            f"{r['det_cpu_s']:.3f} | {100 * r['det_wall']:.1f} % / {100 * r['det_cpu']:.1f} % | "
            f"{100 * r['ab_wall']:.1f} % / {100 * r['ab_cpu']:.1f} % | {r['full_windows']} of {r['blocks']} | "
            f"{r['tests_run']} of {r['tests_due']} | {r['alarms'] or 'none'} |")
    return "\n".join(lines)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--configs", nargs="+", choices=CONFIGS, default=list(CONFIGS))
    parser.add_argument("--pairs", type=int, default=4)
    parser.add_argument("--window", type=int, default=10)
    parser.add_argument("--out", default=None, help="also write the table to this Markdown file")
    args = parser.parse_args()
    start = time.perf_counter()
    rows = []
    for config in args.configs:
        rows.append(measure(config, args.window, args.pairs))
        print(rows[-1], flush=True)
    text = table(rows, args.window, args.pairs)
    print(text)
    print(f"total {time.perf_counter() - start:.0f} s")
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
