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
Medians; ratios are taken within this run, on the wall clock and, less sensitive to other
processes on a shared machine, on the thread's CPU time (``time.thread_time``; one torch thread).

Per stage (unless ``--no-stages``): a second, instrumented trainer run per path and round
splits each iteration into the collector's rollout, the detector hook (storing: episode
assembly, mean return, snapshot; testing: the change test, i.e. four policy evaluations on
``[N, T]`` states, π_μ, PDIS and the bootstrap), the optimisation stepper (G(PO)MDP loss,
backward, grad norm, Adam), the other hooks and the Trainer's own glue (the rest), next to the
bare loop's two halves (its rollout and its loss + backward + Adam, :func:`bare_split_iteration`).
The bare loop has no detection: a testing iteration's detector time is the floor that a
window of 2k adds over it (half of it per iteration on average). Usage::

    .venv/bin/python benchmarks/bench_training_iteration.py [--iterations 12] [--rounds 2] [--window 5] [--no-stages]
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from bench_detection import N, T, bare_gpomdp_iteration, bare_rollout, bare_update, make_bare_loop  # noqa: E402  (benchmarks/ is on sys.path)

from torchrl_nsd import NSDConfig, make_nsd_trainer

torch.set_num_threads(1)  # after the import: bench_detection sets its own


STAGES = ("rollout", "detector", "optim", "hooks", "glue")
STAGE_LABELS = {
    "rollout": "rollout (collector)",
    "detector": "detector hook (store / test)",
    "optim": "loss + backward + Adam (stepper)",
    "hooks": "other hooks (recorder, drift clock)",
    "glue": "Trainer glue (the rest)",
}


def _timed(acc: dict, key: str, fn):
    """``fn`` that adds its wall time to ``acc[key]``."""

    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[key] = acc.get(key, 0.0) + time.perf_counter() - start

    wrapper.__wrapped__ = fn
    return wrapper


class _Stamp:
    """Records ``perf_counter`` (and the stage times accumulated since) at the trainer's last stage."""

    def __init__(self, acc: dict):
        self.acc = acc
        self.times: list[float] = []
        self.cpu: list[float] = []  # the thread's CPU time (less sensitive to other processes)
        self.stages: list[dict] = []

    def __call__(self, batch):
        self.times.append(time.perf_counter())
        self.cpu.append(time.thread_time())
        self.stages.append(dict(self.acc))
        self.acc.clear()

    def register(self, trainer, name="bench_stamp"):
        trainer.register_op("post_steps_log", self)


def _instrument(trainer, hooks: dict, acc: dict) -> None:
    """Times the collector's batches, the stepper, the detector and the other hooks of ``trainer``."""
    collector = trainer.collector
    if hasattr(collector, "rollout"):  # TensorRolloutCollector: the whole batch is one call
        collector.rollout = _timed(acc, "rollout", collector.rollout)
    else:  # torchrl's Collector: its iterator yields one batch per next()
        iterator = collector.iterator

        def timed_iterator():
            it = iterator()
            while True:
                start = time.perf_counter()
                try:
                    batch = next(it)
                except StopIteration:
                    return
                acc["rollout"] = acc.get("rollout", 0.0) + time.perf_counter() - start
                yield batch

        collector.iterator = timed_iterator
    stepper = trainer.optimization_stepper
    stepper.step = _timed(acc, "optim", stepper.step)
    detector = hooks.get("detector")
    for attr in ("_pre_steps_log_ops", "_post_steps_ops", "_batch_process_ops", "_pre_optim_ops", "_post_optim_ops"):
        ops = getattr(trainer, attr)
        for i, (op, kwargs) in enumerate(ops):
            target = getattr(op, "__wrapped__", op)
            if isinstance(target, _Stamp):
                continue
            ops[i] = (_timed(acc, "detector" if target is detector else "hooks", op), kwargs)


def trainer_iterations(
    fast: bool, iterations: int, window: int, stages: dict | None = None, cpu: dict | None = None
) -> dict[str, list[float]]:
    """Per-iteration seconds of a trainer run, split by the detector's role (store/test).

    With ``cpu`` (a dict), also fills ``cpu[role]`` with the thread CPU seconds per iteration.

    With ``stages`` (a dict), also fills ``stages[role][stage]`` with the seconds of each
    stage of :data:`STAGES` per iteration (``glue``: the iteration less the timed stages).
    """
    acc: dict[str, float] = {}
    stamp = _Stamp(acc)
    cfg = NSDConfig(
        num_envs=N, horizon=T, iterations=iterations + 2, activation=0, window=window,
        progress_bar=False, fast_collector=fast,
    )
    trainer, hooks = make_nsd_trainer(cfg, hooks=[stamp])
    if stages is not None:
        _instrument(trainer, hooks, acc)
    trainer.train()
    roles = [rec.role for rec in hooks["detector"].history]
    out: dict[str, list[float]] = {"store": [], "test": []}
    # the first iteration (warm-up, no start stamp) is dropped; iteration i lasts t_i - t_{i-1}
    for i in range(2, len(stamp.times)):
        total = stamp.times[i] - stamp.times[i - 1]
        out.setdefault(roles[i], []).append(total)
        if cpu is not None:
            cpu.setdefault(roles[i], []).append(stamp.cpu[i] - stamp.cpu[i - 1])
        if stages is not None:
            parts = {k: stamp.stages[i].get(k, 0.0) for k in STAGES if k != "glue"}
            parts["glue"] = total - sum(parts.values())
            for k, v in parts.items():
                stages.setdefault(roles[i], {}).setdefault(k, []).append(v)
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


def bare_iterations(reps: int, parts: dict | None = None, cpu: list | None = None) -> list[float]:
    """Seconds per ``bare_gpomdp_iteration``; with ``parts``, also the rollout and the
    optimisation of :func:`bare_split_iteration` (the same code in two halves), interleaved;
    with ``cpu``, appends the thread CPU seconds of each iteration."""
    net, log_std, opt = make_bare_loop()
    bare_gpomdp_iteration(net, log_std, opt)  # warm-up
    times = []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.thread_time()
        bare_gpomdp_iteration(net, log_std, opt)
        times.append(time.perf_counter() - t0)
        if cpu is not None:
            cpu.append(time.thread_time() - c0)
        if parts is not None:
            for k, v in bare_split_iteration(net, log_std, opt).items():
                parts.setdefault(k, []).append(v)
    return times


def bare_split_iteration(net, log_std, opt, gamma=0.99) -> dict[str, float]:
    """``bare_gpomdp_iteration`` (benchmarks/bench_detection.py), timed in its two halves."""
    t0 = time.perf_counter()
    batch = bare_rollout(net, log_std)
    t1 = time.perf_counter()
    bare_update(net, log_std, opt, batch, gamma)
    return {"rollout": t1 - t0, "optim": time.perf_counter() - t1}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--iterations", type=int, default=12, help="timed trainer iterations per path and round")
    parser.add_argument("--rounds", type=int, default=2, help="interleaved rounds (order alternates)")
    parser.add_argument("--window", type=int, default=5, help="detector window k (store k, then test k)")
    parser.add_argument("--no-stages", action="store_true", help="skip the per-stage breakdown")
    args = parser.parse_args()
    paths = {"collector": False, "fast": True}
    data: dict[str, list[float]] = {}
    stages: dict[str, dict] = {name: {} for name in paths}
    bare_parts: dict[str, list[float]] = {}
    cpu: dict[str, list[float]] = {"bare": []}
    for r in range(args.rounds):
        order = list(paths) if r % 2 == 0 else list(paths)[::-1]
        data.setdefault("bare", []).extend(
            bare_iterations(args.iterations, None if args.no_stages else bare_parts, cpu=cpu["bare"])
        )
        for name in order:
            roles_cpu: dict[str, list[float]] = {}
            for role, ts in trainer_iterations(paths[name], args.iterations, args.window, cpu=roles_cpu).items():
                data.setdefault(f"{name}/{role}", []).extend(ts)
            for role, ts in roles_cpu.items():
                cpu.setdefault(f"{name}/{role}", []).extend(ts)
            data.setdefault(f"{name}/rollout", []).extend(rollout_only(paths[name], max(4, args.iterations // 2)))
            if not args.no_stages:  # a separate, instrumented run (its wrappers stay out of the timings above)
                trainer_iterations(paths[name], args.iterations, args.window, stages=stages[name])
    med = {k: statistics.median(v) for k, v in data.items() if v}
    bare = med["bare"]
    for name in paths:
        med[f"{name}/window"] = (med[f"{name}/store"] + med[f"{name}/test"]) / 2
    labels = {"collector": "Trainer + Collector", "fast": "Trainer + TensorRolloutCollector"}
    print(f"Pendulum N={N} H={T}, detector k={args.window} armed at 0, torch threads=1, "
          f"{args.rounds} rounds x {args.iterations} iterations; medians in ms")
    print(f"  {'bare torch loop (rollout + G(PO)MDP backward + Adam)':58s} {bare * 1e3:8.1f}")
    for name, label in labels.items():
        for part in ("store", "test", "window", "rollout"):
            what = {"store": "storing iteration", "test": "testing iteration",
                    "window": "mean over a window of 2k", "rollout": "rollout only"}[part]
            ratio = med[f"{name}/{part}"] / bare
            print(f"  {label + ', ' + what:58s} {med[f'{name}/{part}'] * 1e3:8.1f}   {ratio:5.2f}x bare")
    print("ratios (trainer iteration / bare loop; target <= 1.5 over the window):")
    for part in ("store", "test", "window"):
        print(f"  {part:7s} fast {med[f'fast/{part}'] / bare:5.2f}   collector "
              f"{med[f'collector/{part}'] / bare:5.2f}   collector/fast "
              f"{med[f'collector/{part}'] / med[f'fast/{part}']:5.1f}")
    cmed = {k: statistics.median(v) for k, v in cpu.items() if v}
    for name in paths:
        cmed[f"{name}/window"] = (cmed[f"{name}/store"] + cmed[f"{name}/test"]) / 2
    print(f"the same ratios on the thread's CPU time (bare {cmed['bare'] * 1e3:.1f} ms; less sensitive to other processes):")
    for part in ("store", "test", "window"):
        print(f"  {part:7s} fast {cmed[f'fast/{part}'] / cmed['bare']:5.2f}   collector "
              f"{cmed[f'collector/{part}'] / cmed['bare']:5.2f}")
    if args.no_stages:
        return
    # per stage: medians of each stage (their sum need not be the iteration's median), as a
    # fraction of the bare iteration; the bare loop's own halves for comparison
    bp = {k: statistics.median(v) for k, v in bare_parts.items()}
    print("per stage (instrumented runs; medians in ms, and x bare iteration):")
    print(f"  {'':38s} {'bare loop':>15s} {'storing':>15s} {'testing':>15s} {'window of 2k':>15s}")
    for name, label in labels.items():
        print(f"  {label}")
        st = stages[name]
        for k in (*STAGES, "total"):
            vals = {}
            for role in ("store", "test"):
                if k == "total":
                    series = [sum(x) for x in zip(*(st[role][s] for s in STAGES))]
                else:
                    series = st[role][k]
                vals[role] = statistics.median(series)
            vals["window"] = (vals["store"] + vals["test"]) / 2
            b = bp.get(k) if k in ("rollout", "optim") else (bp["rollout"] + bp["optim"] if k == "total" else 0.0)
            cells = [f"{b * 1e3:7.1f} {b / bare:5.2f}x"] + [
                f"{vals[role] * 1e3:7.1f} {vals[role] / bare:5.2f}x" for role in ("store", "test", "window")
            ]
            lab = "iteration (sum)" if k == "total" else STAGE_LABELS[k]
            print(f"    {lab:36s} " + " ".join(f"{c:>15s}" for c in cells))


if __name__ == "__main__":
    main()
