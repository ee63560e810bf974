"""Time one PG-NSD-RL training iteration through the TorchRL Trainer against a bare torch loop.

Paper setting (Table 3): Pendulum, N = 100 trajectories of H = 200 steps, 32-32 tanh policy,
G(PO)MDP + Adam, detector armed from iteration 0 (``activation=0``). In one process run,
interleaved over ``--rounds`` rounds, it times

* ``Trainer + Collector``: :func:`~torchrl_nsd.make_nsd_trainer` with torchrl's
  ``Collector`` (``fast_collector=False``);
* ``Trainer + TensorRolloutCollector``: the same trainer with the whole-horizon tensor
  rollout (``fast_collector=True``, the default);
* ``bare loop``: ``bare_gpomdp_iteration`` of ``benchmarks/bench_detection.py`` (batched
  rollout + G(PO)MDP backward + Adam step on plain tensors, no detection).

A trainer iteration is the time between two consecutive ``post_steps_log`` calls
(collection, detector, recorder, optimisation step, drift clock, logging). The detector
stores the batch in the first half of each window of 2k iterations and runs one test
(PDIS + bootstrap) in the second half, so both halves are reported, with their average
(the mean cost over a window of 2k). Also reported: collection alone (``rollout only``).
Medians; ratios are taken within this run. Usage::

    .venv/bin/python benchmarks/bench_training_iteration.py [--iterations 12] [--rounds 2] [--window 5]
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from bench_detection import N, T, bare_gpomdp_iteration  # noqa: E402  (benchmarks/ is on sys.path)

from torchrl_nsd import NSDConfig, make_nsd_trainer

torch.set_num_threads(1)  # after the import: bench_detection sets its own


class _Stamp:
    """Records ``perf_counter`` at the trainer's last stage of each iteration."""

    def __init__(self):
        self.times: list[float] = []

    def __call__(self, batch):
        self.times.append(time.perf_counter())

    def register(self, trainer, name="bench_stamp"):
        trainer.register_op("post_steps_log", self)


def trainer_iterations(fast: bool, iterations: int, window: int) -> dict[str, list[float]]:
    """Per-iteration seconds of a trainer run, split by the detector's role (store/test)."""
    stamp = _Stamp()
    cfg = NSDConfig(
        num_envs=N, horizon=T, iterations=iterations + 2, activation=0, window=window,
        progress_bar=False, fast_collector=fast,
    )
    trainer, hooks = make_nsd_trainer(cfg, hooks=[stamp])
    trainer.train()
    roles = [rec["role"] for rec in hooks["detector"].history]
    out: dict[str, list[float]] = {"store": [], "test": []}
    # the first iteration (warm-up, no start stamp) is dropped; iteration i lasts t_i - t_{i-1}
    for i in range(2, len(stamp.times)):
        out.setdefault(roles[i], []).append(stamp.times[i] - stamp.times[i - 1])
    return out


def rollout_only(fast: bool, reps: int) -> list[float]:
    """Seconds per batch of the trainer's collector alone."""
    trainer, _ = make_nsd_trainer(num_envs=N, horizon=T, iterations=reps + 1, progress_bar=False, fast_collector=fast)
    times, t0 = [], time.perf_counter()
    for _ in trainer.collector:
        t1 = time.perf_counter()
        times.append(t1 - t0)
        t0 = t1
    return times[1:]


def bare_iterations(reps: int) -> list[float]:
    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Linear(3, 32), torch.nn.Tanh(), torch.nn.Linear(32, 32), torch.nn.Tanh(), torch.nn.Linear(32, 1)
    )
    log_std = torch.zeros(1, requires_grad=True)
    opt = torch.optim.Adam(list(net.parameters()) + [log_std], lr=1e-3)
    bare_gpomdp_iteration(net, log_std, opt)  # warm-up
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        bare_gpomdp_iteration(net, log_std, opt)
        times.append(time.perf_counter() - t0)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--iterations", type=int, default=12, help="timed trainer iterations per path and round")
    parser.add_argument("--rounds", type=int, default=2, help="interleaved rounds (order alternates)")
    parser.add_argument("--window", type=int, default=5, help="detector window k (store k, then test k)")
    args = parser.parse_args()
    paths = {"collector": False, "fast": True}
    data: dict[str, list[float]] = {}
    for r in range(args.rounds):
        order = list(paths) if r % 2 == 0 else list(paths)[::-1]
        data.setdefault("bare", []).extend(bare_iterations(args.iterations))
        for name in order:
            for role, ts in trainer_iterations(paths[name], args.iterations, args.window).items():
                data.setdefault(f"{name}/{role}", []).extend(ts)
            data.setdefault(f"{name}/rollout", []).extend(rollout_only(paths[name], max(4, args.iterations // 2)))
    med = {k: statistics.median(v) for k, v in data.items() if v}
    for name in paths:
        med[f"{name}/window"] = (med[f"{name}/store"] + med[f"{name}/test"]) / 2
    labels = {"collector": "Trainer + Collector", "fast": "Trainer + TensorRolloutCollector"}
    print(f"Pendulum N={N} H={T}, detector k={args.window} armed at 0, torch threads=1, "
          f"{args.rounds} rounds x {args.iterations} iterations; medians in ms")
    print(f"  {'bare torch loop (rollout + G(PO)MDP backward + Adam)':58s} {med['bare'] * 1e3:8.1f}")
    for name, label in labels.items():
        for part in ("store", "test", "window", "rollout"):
            what = {"store": "storing iteration", "test": "testing iteration",
                    "window": "mean over a window of 2k", "rollout": "rollout only"}[part]
            ratio = med[f"{name}/{part}"] / med["bare"]
            print(f"  {label + ', ' + what:58s} {med[f'{name}/{part}'] * 1e3:8.1f}   {ratio:5.2f}x bare")
    print("ratios (trainer iteration / bare loop; target <= 2):")
    for part in ("store", "test", "window"):
        print(f"  {part:7s} fast {med[f'fast/{part}'] / med['bare']:5.2f}   collector "
              f"{med[f'collector/{part}'] / med['bare']:5.2f}   collector/fast "
              f"{med[f'collector/{part}'] / med[f'fast/{part}']:5.1f}")


if __name__ == "__main__":
    main()
