"""Which share of a detector's test iterations actually test, per collector layout (issue layouts).

Usage (about a minute on one core):
    PYTHONPATH=. python docs/benchmark/short_horizon_layouts.py

A ``NonStationarityDetector`` (window k = 5, armed at 0, B = 200) is stepped over collector batches
of ``VectorPendulumEnv`` (200-step episodes, the policy frozen: this measures the layout only),
with its defaults (``test="nsd_rl"``, ``sample="episodes"``: whole episodes) and with
``test="short_horizon", sample="starts"`` (the episodes that start in the batch, cut or not).
``testing %`` is the share of the test iterations whose test ran (not skipped for too few
episodes, not degenerate); ``rows`` the median number of rows of the tested batches.

* (a) PPO's layout: 4 envs x 64 frames, episodes spanning batches, the envs in lockstep;
* (b) 64 envs x 24 frames, fixed horizons, in lockstep;
* (c) a single env, 256-frame batches;
* (d) ``reset_at_each_iter=True``, 16 envs x 100 frames: every row a fragment that the collector cuts.
"""
from __future__ import annotations

import logging
import statistics
import time
import warnings

import torch
from torchrl.collectors import Collector

from torchrl_nsd import NonStationarityDetector, VectorPendulumEnv, make_policy

LAYOUTS = {
    "a: 4 x 64, lockstep": dict(envs=4, frames=64, reset=False),
    "b: 64 x 24, lockstep": dict(envs=64, frames=24, reset=False),
    "c: 1 x 256": dict(envs=1, frames=256, reset=False),
    "d: 16 x 100, reset each batch": dict(envs=16, frames=100, reset=True),
}
ITERATIONS = 60


def run(spec, **detector_kwargs):
    torch.manual_seed(0)
    env = VectorPendulumEnv(num_envs=spec["envs"], max_steps=200, seed=0)
    policy = make_policy(env)
    det = NonStationarityDetector(policy, window=5, activation=0, num_resamples=200, regime_lr=None, **detector_kwargs)
    collector = Collector(env, policy, frames_per_batch=spec["envs"] * spec["frames"],
                          total_frames=spec["envs"] * spec["frames"] * ITERATIONS,
                          reset_at_each_iter=spec["reset"], auto_register_policy_transforms=False)
    for batch in collector:
        det.step(batch)
    collector.shutdown()
    tests = [r for r in det.history if r.role == "test"]
    ran = [r for r in tests if not r.degenerate and r.skipped is None]
    rows = [r.episodes for r in tests if r.episodes is not None]
    return len(tests), 100 * len(ran) / max(1, len(tests)), statistics.median(rows) if rows else 0


def main():
    torch.set_num_threads(1)
    logging.getLogger("torchrl_nsd").setLevel(logging.ERROR)
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    print(f"{'layout':32} {'detector':28} {'tests':>5} {'testing %':>9} {'rows':>5}")
    for name, spec in LAYOUTS.items():
        for label, kw in (("nsd_rl, episodes (defaults)", {}),
                          ("short_horizon, starts", dict(test="short_horizon", sample="starts"))):
            n, share, rows = run(spec, **kw)
            print(f"{name:32} {label:28} {n:5d} {share:9.1f} {rows:5.0f}", flush=True)
    print(f"\nwall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
