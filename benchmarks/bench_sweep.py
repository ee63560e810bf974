"""Throughput of the local sweep backend in seed-iterations per second, and what it implies for
the full Table 4 / Figure 1 reproduction (5 configurations × 2 algorithms × 50 seeds).

Runs a fresh sweep at the paper's batch sizes (Table 3: N = 100 trajectories, T = 200 for
Pendulum and 500 for Mountain Car) but only ``--iterations`` iterations per run, with the
detector armed from iteration 0 (so its tests are included), on ``--workers`` processes.
Two rates are printed: the sweep's wall-clock rate (including spawning the workers, which
dominates short benchmark runs but not the paper's 300-500-iteration runs) and the steady rate,
``workers × Σ iterations / Σ run seconds`` from each run's own timer; the estimate of the full
reproduction uses the steady rate. The machine's load average is printed too: on a shared
machine both rates drop with it.

    python benchmarks/bench_sweep.py                 # ~2 minutes on 2 cores
    python benchmarks/bench_sweep.py --iterations 10 --seeds 1 --quick-too
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

from torchrl_nsd.experiments._executors import available_cores
from torchrl_nsd.experiments.sweep import PAPER_SCENARIOS, SweepSpec, run_sweep

FULL_SEEDS = 50


def measure(scenario: str, seeds: int, iterations: int, workers: int, quick: bool = False) -> tuple[float, float]:
    """(wall-clock, steady) seed-iterations per second of a fresh sweep of one scenario (both algorithms)."""
    overrides = dict(iterations=iterations, drift_onset=iterations // 2, activation=0)
    spec = SweepSpec(scenarios=[scenario], seeds=seeds, quick=quick, overrides=overrides)
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as d:
        start = time.perf_counter()
        out = run_sweep(spec, d, workers=workers, progress=False)
        wall = time.perf_counter() - start
    if out.errors:
        raise RuntimeError(f"{len(out.errors)} runs failed:\n" + next(iter(out.errors.values())))
    run_seconds = sum(r.seconds for r in out.results)
    return len(out.runs) * iterations / wall, max(1, min(workers, len(out.runs))) * len(out.runs) * iterations / run_seconds


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--iterations", type=int, default=30, help="iterations per run")
    p.add_argument("--seeds", type=int, default=2, help="seeds per algorithm (runs = 2 × seeds per env)")
    p.add_argument("--workers", type=int, default=available_cores())
    p.add_argument("--quick-too", action="store_true", help="also measure the quick-mode batch sizes")
    args = p.parse_args(argv)

    print(f"local backend, {args.workers} worker(s), {args.seeds} seed(s) × 2 algorithms, "
          f"{args.iterations} iterations per run; load average {os.getloadavg()[0]:.1f} on {available_cores()} cores")
    rates = {}
    for env, scenario in (("pendulum", "pendulum-e0.2-c20-i300"), ("mountain_car", "mountain_car-e0.09-c15-i100")):
        wall, rates[env] = measure(scenario, args.seeds, args.iterations, args.workers)
        s = PAPER_SCENARIOS[scenario]
        print(f"{env:>13} (paper N, T): {wall:7.2f} seed-iterations/s wall-clock, {rates[env]:7.2f} steady")
        if args.quick_too:
            wall, steady = measure(scenario, args.seeds, args.iterations, args.workers, quick=True)
            print(f"{env:>13} (quick N={s.quick['num_envs']}, T={s.quick['horizon']}): {wall:7.2f} wall-clock, "
                  f"{steady:7.2f} steady")

    total = 0.0
    for s in PAPER_SCENARIOS.values():
        seed_iterations = 2 * FULL_SEEDS * s.iterations
        total += seed_iterations / rates[s.env]
    print(f"\nfull reproduction (5 configurations × 2 algorithms × {FULL_SEEDS} seeds, "
          f"{sum(2 * FULL_SEEDS * s.iterations for s in PAPER_SCENARIOS.values())} seed-iterations): "
          f"estimated {total / 3600:.1f} h on {args.workers} worker(s) (target: 1 h on 2 cores)")


if __name__ == "__main__":
    main()
