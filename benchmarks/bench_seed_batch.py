"""Seconds per learning iteration of the batched seed engine for several batch sizes S, against
one TorchRL Trainer iteration (``make_nsd_trainer`` with ``TensorRolloutCollector``) and a bare
torch G(PO)MDP loop, in one run (the speed targets: a Trainer iteration over a 2k window <= 1.5x
the bare loop; a storing seed-iteration of the seed engine at S = 50 <= 0.25x).

Pendulum at the paper's N = 100, T = 200, detector armed at 0 with window k = ``--window``, one
torch thread. Storing iterations (rollout + G(PO)MDP step) and testing iterations (plus the
change tests: two policy evaluations on the other batch, π_μ, PDIS and one bootstrap per seed)
are reported separately, as medians, with the speed-up per seed-iteration over the Trainer
(measured in the same process, just before). Usage::

    .venv/bin/python benchmarks/bench_seed_batch.py                    # ~3 minutes
    .venv/bin/python benchmarks/bench_seed_batch.py --sizes 1 50 --window 3
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from bench_training_iteration import bare_iterations, trainer_iterations  # noqa: E402  (benchmarks/ is on sys.path)

from torchrl_nsd import SeedBatchedRunner, NSDConfig


def batched_iterations(size: int, window: int) -> dict[str, list[float]]:
    """Per-iteration seconds of ``SeedBatchedRunner`` on ``size`` seeds, split by role."""
    cfg = NSDConfig(iterations=2 * window + 2, activation=0, window=window, progress_bar=False)
    runner = SeedBatchedRunner(cfg, seeds=list(range(size)))
    runner.step()  # warm-up (an extra storing iteration, as the Trainer's dropped first one)
    out: dict[str, list[float]] = {"store": [], "test": []}
    for _ in range(2 * window):
        start = time.perf_counter()
        runner.step()
        role = runner.schedules[0].history[-1].role
        out.setdefault(role, []).append(time.perf_counter() - start)
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 10, 25, 50], help="seeds per batch S")
    p.add_argument("--window", type=int, default=5, help="k: k storing then k testing iterations are timed")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    bare_iterations(6)  # a fresh process's first iterations are slow (measured 80-110 ms against ~60 warm)
    bare = statistics.median(bare_iterations(max(6, 2 * args.window)))
    ref = trainer_iterations(True, 2 * args.window, args.window)
    t_store, t_test = statistics.median(ref["store"]), statistics.median(ref["test"])
    print(f"bare torch loop: {1e3 * bare:.1f} ms per iteration; Trainer over a 2k window: "
          f"{(t_store + t_test) / 2 / bare:.2f}x bare (target <= 1.5x)")
    print(f"Pendulum, N = 100, T = 200, 1 thread, medians over k = {args.window} iterations per role")
    print(f"{'engine':>18} {'store s/it':>11} {'test s/it':>10} {'ms/seed-it store':>17} {'test':>7} "
          f"{'speed-up store':>15} {'test':>6}")
    print(f"{'Trainer (1 seed)':>18} {t_store:11.3f} {t_test:10.3f} {1e3 * t_store:17.1f} {1e3 * t_test:7.1f}")
    for size in args.sizes:
        res = batched_iterations(size, args.window)
        store, test = statistics.median(res["store"]), statistics.median(res["test"])
        print(f"{'batched, S = ' + str(size):>18} {store:11.3f} {test:10.3f} {1e3 * store / size:17.1f} "
              f"{1e3 * test / size:7.1f} {t_store * size / store:14.1f}x {t_test * size / test:5.1f}x   "
              f"storing seed-iteration {store / size / bare:.2f}x bare (target at S = 50: <= 0.25x)")


if __name__ == "__main__":
    main()
