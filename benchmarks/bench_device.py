"""The seed engine on a torch device against the CPU, in one process: seconds per storing and
testing iteration, and whether the device's run is the CPU's up to roundings.

Pendulum at the paper's N = 100, T = 200, detector armed at 0 with window k = ``--window``.
Every random stream stays on the CPU (``SeedBatchedRunner(device=...)``), so both runs draw the
same numbers; their returns agree to float32 roundings for the first iterations and then part
(chaotic training, as across CPU kinds). Prints one line per (device, S), medians. With
``--reproduce``, also times the full Table 4 / Figure 1 reproduction on the device
(``torchrl-nsd reproduce --device DEVICE --workers 1 --seeds-per-task 50``) into ``--out``.
Without CUDA it measures the CPU only and says so. Usage::

    .venv/bin/python benchmarks/bench_device.py                       # cuda if available, S = 25 and 50
    .venv/bin/python benchmarks/bench_device.py --device cuda --sizes 50 --reproduce --out /tmp/repro-gpu
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

import torch

from torchrl_nsd import NSDConfig, SeedBatchedRunner


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def iterations(device: torch.device, size: int, window: int) -> tuple[dict[str, list[float]], list[float]]:
    """Per-iteration seconds by role, and seed 0's returns."""
    cfg = NSDConfig(iterations=2 * window + 2, activation=0, window=window, progress_bar=False)
    runner = SeedBatchedRunner(cfg, seeds=list(range(size)), device=device)
    runner.step()  # warm-up (kernels, caches)
    out: dict[str, list[float]] = {"store": [], "test": []}
    for _ in range(2 * window):
        _sync(device)
        start = time.perf_counter()
        runner.step()
        _sync(device)
        out.setdefault(runner.schedules[0].history[-1].role, []).append(time.perf_counter() - start)
    return out, runner.returns[0]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else None,
                   help="the device to compare with the CPU (default: cuda where available)")
    p.add_argument("--sizes", type=int, nargs="+", default=[25, 50], help="seeds per batch S")
    p.add_argument("--window", type=int, default=3, help="k: k storing then k testing iterations are timed")
    p.add_argument("--reproduce", action="store_true", help="also time the full reproduction on --device")
    p.add_argument("--out", default="runs/reproduce-device", help="--reproduce: output folder")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    devices = [torch.device("cpu")] + ([torch.device(args.device)] if args.device else [])
    if len(devices) == 1:
        print("no CUDA device here: the CPU only (pass --device to name another one)")
    print(f"Pendulum, N = 100, T = 200, 1 CPU thread, medians over k = {args.window} iterations per role")
    print(f"{'device':>8} {'S':>4} {'store s/it':>11} {'test s/it':>10} {'ms/seed-it store':>17} {'test':>7}  "
          f"returns of seed 0 vs the CPU")
    for size in args.sizes:
        cpu_returns = None
        for device in devices:
            res, returns = iterations(device, size, args.window)
            store, test = statistics.median(res["store"]), statistics.median(res["test"])
            if cpu_returns is None:
                cpu_returns, agree = returns, "-"
            else:
                first = next((i for i, (a, b) in enumerate(zip(cpu_returns, returns))
                              if abs(a - b) > 1e-3 * max(1.0, abs(a))), None)
                agree = "agree (rel. 1e-3) at every iteration" if first is None else f"agree until iteration {first}"
            print(f"{str(device):>8} {size:4d} {store:11.3f} {test:10.3f} {1e3 * store / size:17.2f} "
                  f"{1e3 * test / size:7.2f}  {agree}")
    if args.reproduce:
        if not args.device:
            sys.exit("--reproduce needs --device")
        cmd = [sys.executable, "-m", "torchrl_nsd.cli", "reproduce", "--device", args.device, "--workers", "1",
               "--seeds-per-task", "50", "--out", args.out, "--no-progress"]
        print("running:", " ".join(cmd))
        start = time.perf_counter()
        subprocess.run(cmd, check=True)
        print(f"full reproduction on {args.device}: {time.perf_counter() - start:.0f} s (timing.json in {args.out})")


if __name__ == "__main__":
    main()
