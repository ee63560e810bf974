"""Shared training prefixes: a family of configurations trained as one tree against one by one.

The reproduction's Pendulum family (NSD-RL and the G(PO)MDP baseline, ramps of the same onset)
shares long prefixes (``torchrl_nsd.engines.branching``). This times, in one process and one
torch thread, ``run_branched(configs, seeds)`` against ``SeedBatchedRunner(cfg, seeds).run()``
for each configuration, on a scaled copy of that family (the paper's N = 100, T = 200, shorter
runs), alternating the two, and prints the medians, their ratio, and the ratio of env steps the
tree saves (what the ratio should approach when the tree's bookkeeping is free).

    python benchmarks/bench_branching.py [--seeds 10] [--repeats 3] [--iterations 60]
"""
from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import torch

from torchrl_nsd import NSDConfig
from torchrl_nsd.engines import SeedBatchedRunner, branch_point, run_branched


def family(iterations: int) -> list[NSDConfig]:
    """NSD-RL and the baseline × ramps c = 20, c = 10 (e = 0.2) and e = 0.15, c = 30, onset at 3/5 of the run."""
    onset = 3 * iterations // 5
    base = NSDConfig(iterations=iterations, drift_onset=onset, activation=onset - iterations // 5, num_resamples=1000,
                     progress_bar=False, num_threads=1)
    ramps = [dict(), dict(drift_duration=10), dict(drift_slope=0.15, drift_duration=30)]
    return [dataclasses.replace(base, detector=d, **r) for r in ramps for d in (True, False)]


def env_steps_saved(configs: list[NSDConfig]) -> float:
    """Iterations one by one / iterations of the tree (every configuration has the same N, T)."""
    alone = sum(c.iterations for c in configs)
    # the tree trains each configuration's iterations after its latest branch point with the others once
    tree, done = 0, []
    for c in configs:
        tree += c.iterations - max([branch_point(c, d) for d in done], default=0)
        done.append(c)
    return alone / tree


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=60)
    args = parser.parse_args()
    torch.set_num_threads(1)
    configs, seeds = family(args.iterations), list(range(args.seeds))
    times = {"one by one": [], "tree": []}
    for _ in range(args.repeats):
        start = time.perf_counter()
        alone = [SeedBatchedRunner(c, seeds).run() for c in configs]
        times["one by one"].append(time.perf_counter() - start)
        start = time.perf_counter()
        tree = run_branched(configs, seeds)
        times["tree"].append(time.perf_counter() - start)
        assert [[r.returns for r in rs] for rs in tree] == [[r.returns for r in rs] for rs in alone]
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{len(configs)} configurations x {len(seeds)} seeds x {args.iterations} iterations, N = 100, T = 200")
    for k, v in med.items():
        print(f"  {k:>10}: {v:.1f} s (median of {args.repeats})")
    print(f"  speed-up: {med['one by one'] / med['tree']:.2f}x (env steps saved: {env_steps_saved(configs):.2f}x); "
          "results identical")


if __name__ == "__main__":
    main()
