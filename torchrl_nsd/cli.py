"""Command line: ``torchrl-nsd detect`` (one drifting run) and ``torchrl-nsd tables`` (Tables 1–2)."""
from __future__ import annotations

import argparse
import sys

__all__ = ["main"]


def _bool(s: str) -> bool:
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean, got {s!r}")


def _add_detect(sub):
    p = sub.add_parser("detect", help="one PG-NSD-RL run on a drifting task (the README's demo)")
    p.add_argument("--env", choices=["pendulum", "mountain_car"], default="pendulum")
    p.add_argument("--iterations", type=int, default=160, help="learning iterations I (paper: 500)")
    p.add_argument("--onset", type=int, default=100, help="drift onset i* (paper: 300)")
    p.add_argument("--slope", type=float, default=0.2, help="drift speed e (paper: 0.2)")
    p.add_argument("--duration", type=float, default=20, help="transient duration c (paper: 20)")
    p.add_argument("--activation", type=int, default=None, help="iteration the detector is armed (default i* - 50)")
    p.add_argument("--drift", type=_bool, default=True, help="inject the drift (true/false)")
    p.add_argument("--detector", type=_bool, default=True, help="run NSD-RL (false: vanilla G(PO)MDP)")
    p.add_argument("--num-envs", type=int, default=100, help="trajectories per batch N")
    p.add_argument("--horizon", type=int, default=None, help="task horizon (default 200 / 500)")
    p.add_argument("--num-resamples", type=int, default=1000, help="bootstrap resamples B")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/detect", help="folder for log.csv, result.json, returns.png")
    p.add_argument("--no-progress", action="store_true")


def _add_tables(sub):
    p = sub.add_parser("tables", help="reproduce Tables 1 and 2 (Guess a Number)")
    p.add_argument("--repetitions", type=int, default=20, help="repetitions (each: --tests tests)")
    p.add_argument("--tests", type=int, default=100, help="tests per repetition")
    p.add_argument("--num-resamples", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)


def _detect(args) -> int:
    from .experiments.detection import run
    from .trainers.factory import TrainerConfig

    cfg = TrainerConfig(
        env=args.env, iterations=args.iterations, drift_onset=args.onset, drift_slope=args.slope,
        drift_duration=args.duration, activation=args.activation, drift=args.drift, detector=args.detector,
        num_envs=args.num_envs, horizon=args.horizon, num_resamples=args.num_resamples, seed=args.seed,
        progress_bar=not args.no_progress,
    )
    res = run(cfg, args.out)
    print(f"\n{cfg.env}: e={cfg.drift_slope}, c={cfg.drift_duration}, i*={cfg.drift_onset}, "
          f"detector armed at {cfg.activation}, {cfg.iterations} iterations, {res.seconds:.0f} s")
    if res.first_detection is None:
        print("no detection")
    else:
        print(f"first detection at iteration {res.first_detection}; all detections: {res.detections}")
    print(f"outcome: {res.outcome}" + (f", delay {res.delay} iterations" if res.delay is not None else ""))
    print(f"wrote {args.out}/log.csv, {args.out}/result.json, {args.out}/returns.png")
    return 0


def _tables(args) -> int:
    import torch

    from .experiments.guess_a_number import format_table1, format_table2, reproduce_table1, reproduce_table2

    kw = dict(num_repetitions=args.repetitions, num_tests=args.tests, num_resamples=args.num_resamples)
    g = torch.Generator().manual_seed(args.seed)
    print("Table 1 (π_{θ_{i-k}} = N(10, 13), π_{θ_i} = N(-1, 4); N(mean, std))\n")
    print(format_table1(reproduce_table1(generator=g, **kw)))
    print("\nTable 2 (π_{θ_i} = N(-1, 4), optimal π_μ)\n")
    print(format_table2(reproduce_table2(generator=g, **kw)))
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="torchrl-nsd", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_detect(sub)
    _add_tables(sub)
    args = parser.parse_args(argv)
    try:
        return {"detect": _detect, "tables": _tables}[args.command](args)
    except ValueError as err:
        parser.error(str(err))
    return 2


if __name__ == "__main__":
    sys.exit(main())
