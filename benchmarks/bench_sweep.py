"""Throughput of the local sweep backend in seed-iterations per second, for both engines in the
same run, and what it implies for the full Table 4 / Figure 1 reproduction (5 configurations ×
2 algorithms × 50 seeds).

Engines (``torchrl_nsd.experiments.sweep.ENGINES``): ``trainer``, one TorchRL Trainer per run
(``--seeds`` seeds per algorithm), and ``batched``, the seeds of a configuration trained
together (``--batch-seeds`` seeds per algorithm, ``--seeds-per-task`` per worker task).

Runs a fresh sweep at the paper's batch sizes (Table 3: N = 100 trajectories, T = 200 for
Pendulum and 500 for Mountain Car) but only ``--iterations`` iterations per run, with the
detector armed from iteration 0 (so its tests are included), on ``--workers`` processes.
Two rates are printed: the sweep's wall-clock rate (including spawning the workers, which
dominates short benchmark runs but not the paper's 300-500-iteration runs) and the steady rate,
``workers × Σ iterations / Σ run seconds`` from each run's own timer; the estimate of the full
reproduction uses the steady rate. The machine's load average is printed too: on a shared
machine both rates drop with it.

    python benchmarks/bench_sweep.py                 # ~4 minutes on 2 cores
    python benchmarks/bench_sweep.py --iterations 10 --seeds 1 --batch-seeds 10 --quick-too
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

from torchrl_nsd.experiments._executors import available_cores
from torchrl_nsd.experiments.sweep import PAPER_SCENARIOS, SweepSpec, run_sweep

FULL_SEEDS = 50


def measure(scenario: str, seeds: int, iterations: int, workers: int, quick: bool = False,
            engine: str = "trainer", seeds_per_task: int = 25) -> tuple[float, float]:
    """(wall-clock, steady) seed-iterations per second of a fresh sweep of one scenario (both algorithms)."""
    overrides = dict(iterations=iterations, drift_onset=iterations // 2, activation=0)
    spec = SweepSpec(scenarios=[scenario], seeds=seeds, quick=quick, overrides=overrides, engine=engine,
                     seeds_per_task=seeds_per_task)
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as d:
        start = time.perf_counter()
        out = run_sweep(spec, d, workers=workers, progress=False)
        wall = time.perf_counter() - start
    if out.errors:
        raise RuntimeError(f"{len(out.errors)} runs failed:\n" + next(iter(out.errors.values())))
    run_seconds = sum(r.seconds for r in out.results)  # batched engine: each seed's share of its task
    tasks = len(out.runs) if engine == "trainer" else -(-len(out.runs) // seeds_per_task)
    return len(out.runs) * iterations / wall, max(1, min(workers, tasks)) * len(out.runs) * iterations / run_seconds


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--iterations", type=int, default=30, help="iterations per run")
    p.add_argument("--seeds", type=int, default=2, help="trainer engine: seeds per algorithm")
    p.add_argument("--batch-seeds", type=int, default=25, help="batched engine: seeds per algorithm")
    p.add_argument("--seeds-per-task", type=int, default=25, help="batched engine: seeds per worker task")
    p.add_argument("--workers", type=int, default=available_cores())
    p.add_argument("--quick-too", action="store_true", help="also measure the quick-mode batch sizes")
    args = p.parse_args(argv)

    print(f"local backend, {args.workers} worker(s), {args.iterations} iterations per run, detector armed "
          f"at 0 (half the iterations test); load average {os.getloadavg()[0]:.1f} on {available_cores()} cores")
    rates = {}
    for engine, seeds in (("trainer", args.seeds), ("batched", args.batch_seeds)):
        print(f"engine {engine!r}: {seeds} seed(s) × 2 algorithms")
        for env, scenario in (("pendulum", "pendulum-e0.2-c20-i300"), ("mountain_car", "mountain_car-e0.09-c15-i100")):
            wall, rates[engine, env] = measure(scenario, seeds, args.iterations, args.workers, engine=engine,
                                               seeds_per_task=args.seeds_per_task)
            s = PAPER_SCENARIOS[scenario]
            print(f"{env:>13} (paper N, T): {wall:7.2f} seed-iterations/s wall-clock, {rates[engine, env]:7.2f} steady")
            if args.quick_too:
                wall, steady = measure(scenario, seeds, args.iterations, args.workers, quick=True, engine=engine,
                                       seeds_per_task=args.seeds_per_task)
                print(f"{env:>13} (quick N={s.quick['num_envs']}, T={s.quick['horizon']}): {wall:7.2f} wall-clock, "
                      f"{steady:7.2f} steady")
    for env in ("pendulum", "mountain_car"):
        print(f"batched / trainer steady rate, {env}: {rates['batched', env] / rates['trainer', env]:.1f}x")

    n_seed_iterations = sum(2 * FULL_SEEDS * s.iterations for s in PAPER_SCENARIOS.values())
    for engine in ("trainer", "batched"):
        total = sum(2 * FULL_SEEDS * s.iterations / rates[engine, s.env] for s in PAPER_SCENARIOS.values())
        print(f"full reproduction (5 configurations × 2 algorithms × {FULL_SEEDS} seeds, {n_seed_iterations} "
              f"seed-iterations), engine {engine!r}: estimated {total / 3600:.2f} h on {args.workers} worker(s) "
              f"(target: 1 h on 2 cores)")


if __name__ == "__main__":
    main()
