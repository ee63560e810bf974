"""Command line: ``torchrl-nsd detect`` (one drifting run), ``torchrl-nsd tables`` (Tables 1–2) and
``torchrl-nsd reproduce`` (Table 4 and Figure 1) and ``torchrl-nsd benchmark`` (change detectors compared)."""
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


# the detect command's flags are NSDConfig's fields (``--num-envs`` for ``num_envs``); these
# fields keep their older, shorter spellings as aliases, and these are not flags
_DETECT_ALIASES = {"drift_onset": ["--onset"], "drift_slope": ["--slope"], "drift_duration": ["--duration"]}
_DETECT_SKIP = {"progress_bar", "checkpoint_path", "checkpoint_every"}


def _field_help(cls) -> dict[str, str]:
    """The ``Attributes:`` entries of a dataclass's docstring, by field name."""
    import re

    out, name = {}, None
    for line in (cls.__doc__ or "").split("Attributes:", 1)[-1].splitlines():
        m = re.match(r"^ {8}(\w+): (.*)$", line)
        if m:
            name, out[m.group(1)] = m.group(1), m.group(2)
        elif name and line.startswith(" " * 12):
            out[name] += " " + line.strip()
        elif line.strip():
            name = None
    return out


def _activation(text: str):
    return text if text == "auto" else int(text)


def _add_config_flags(p, cls, *, aliases: dict, skip: set) -> None:
    """One flag per field of the dataclass ``cls`` (argparse from ``dataclasses.fields``); an
    unset flag keeps the field's default (the config's own, not a copy of it)."""
    import dataclasses
    import typing

    hints, helps = typing.get_type_hints(cls), _field_help(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        hint = hints[f.name]
        args = set(typing.get_args(hint)) - {type(None)}
        kw: dict = {"type": _bool if hint is bool else float if float in args or hint is float else int}
        if typing.get_origin(hint) is tuple:  # betas, hidden sizes
            kw = {"type": typing.get_args(hint)[0], "nargs": "+"}
        elif str in args and int in args:  # activation: an iteration or "auto"
            kw = {"type": _activation}
        elif hint is str:
            kw = {"type": str}
        if f.name == "env":
            from .envs.tasks import TASKS

            kw["choices"] = sorted(TASKS)
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        text = helps.get(f.name, "").replace("%", "%%")
        p.add_argument(f"--{f.name.replace('_', '-')}", *aliases.get(f.name, []), dest=f.name,
                       default=argparse.SUPPRESS, help=f"{text} (default: {default})", **kw)


def _add_detect(sub):
    from .engines.trainer import NSDConfig

    p = sub.add_parser("detect", help="one PG-NSD-RL run on a drifting task (the README's demo)")
    _add_config_flags(p, NSDConfig, aliases=_DETECT_ALIASES, skip=_DETECT_SKIP)
    p.add_argument("--out", default="runs/detect", help="folder for log.csv, result.json, returns.png")
    p.add_argument("--no-progress", action="store_true")


def _add_tables(sub):
    p = sub.add_parser("tables", help="reproduce Tables 1 and 2 (Guess a Number)")
    p.add_argument("--repetitions", type=int, default=20, help="repetitions (each: --tests tests)")
    p.add_argument("--tests", type=int, default=100, help="tests per repetition")
    p.add_argument("--num-resamples", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size-vs-n", action="store_true",
                   help="instead of the tables: the type I error of each Table 2 row against the batch size N")
    p.add_argument("--sizes", type=int, nargs="+", default=None, metavar="N",
                   help="--size-vs-n: batch sizes (default 10 30 100 300 1000 3000 10000)")
    p.add_argument("--size-tests", type=int, default=None,
                   help="--size-vs-n: tests per estimate (default 2000 up to N = 500, then 10^6 / N, at least 100)")
    p.add_argument("--out", default="docs/guess_a_number", help="--size-vs-n: folder for size_vs_n.{csv,md,png}")
    p.add_argument("--no-progress", action="store_true")


def _add_reproduce(sub):
    from .experiments.sweep import PAPER_SCENARIOS

    names = ", ".join(f"{s.panel}={s.name}" for s in PAPER_SCENARIOS.values())
    p = sub.add_parser("reproduce", help="reproduce Table 4 and Figure 1 (multi-seed, resumable)")
    p.add_argument("--quick", action="store_true", help="scaled-down configurations (minutes on 2 cores)")
    p.add_argument("--seeds", type=int, default=None, help="seeds per configuration and algorithm (default 50, quick 2)")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: all cores; 0: in-process)")
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.add_argument("--address", default=None, help="Ray cluster address (ray.init(address=...))")
    p.add_argument("--out", default=None, help="output folder (default runs/reproduce or runs/reproduce-quick)")
    p.add_argument("--configs", nargs="+", default=None, metavar="CONFIG",
                   help=f"configurations by panel letter or name (default all): {names}")
    p.add_argument("--baseline-regime-lr", action="store_true",
                   help="give the G(PO)MDP baseline NSD-RL's regime learning rate from the activation on")
    p.add_argument("--set", nargs="+", default=[], metavar="FIELD=VALUE", type=_override,
                   help="override NSDConfig fields of every run, e.g. --set num_resamples=200 horizon=100")
    p.add_argument("--engine", choices=["batched", "trainer"], default="batched",
                   help="batched: the seeds of a configuration trained together (fast, default); "
                        "trainer: one TorchRL Trainer per run")
    p.add_argument("--seeds-per-task", type=int, default=25,
                   help="batched engine: seeds trained together by one worker (default 25: each task trains "
                        "every configuration of a task family (Pendulum, Mountain Car) on 25 seeds, sharing "
                        "their common prefixes; four tasks at the paper's 50 seeds keep 2 workers balanced)")
    p.add_argument("--device", default=None,
                   help="batched engine: the torch device the seeds train on, e.g. cuda (default: the CPU); "
                        "the random streams stay on the CPU, so a seed draws the same numbers on every device. "
                        "On one GPU, use few workers (e.g. --workers 1 --seeds-per-task 50)")
    p.add_argument("--no-plots", action="store_true", help="skip Figure 1")
    p.add_argument("--no-progress", action="store_true")


def _add_benchmark(sub):
    p = sub.add_parser("benchmark", help="change-detection benchmark: NSD-RL vs a plain returns test, Page-Hinkley, ADWIN")
    p.add_argument("--quick", action="store_true", help="pipeline-check scale (minutes on 2 cores)")
    p.add_argument("--seeds", type=int, default=None, help="seeds per scenario and arm (default 10, quick 2)")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: all cores; 0: in-process)")
    p.add_argument("--out", default="docs/benchmark", help="output folder (results.csv, results.md, delay.png, runs/)")
    p.add_argument("--scenarios", nargs="+", default=None, metavar="NAME", help="scenario names (default all)")
    p.add_argument("--horizon", type=int, default=50, help="iterations after a change within which an alarm counts")
    p.add_argument("--set", nargs="+", default=[], metavar="FIELD=VALUE", type=_override,
                   help="override NSDConfig fields of every run, e.g. --set num_envs=20 horizon=50")
    p.add_argument("--no-plots", action="store_true", help="skip the delay figure")
    p.add_argument("--no-progress", action="store_true")


def _benchmark(args) -> int:
    import time

    from .experiments.benchmark import BenchmarkSpec, run_benchmark

    start = time.perf_counter()
    seeds = args.seeds if args.seeds is not None else (2 if args.quick else 10)
    spec = BenchmarkSpec(scenarios=args.scenarios, seeds=seeds, quick=args.quick, overrides=dict(args.set),
                         horizon=args.horizon, seeds_per_task=max(1, seeds))
    rep = run_benchmark(spec, args.out, workers=args.workers, progress=not args.no_progress, plots=not args.no_plots)
    print()
    print(rep.files["md"].read_text())
    print(f"{rep.executed} tasks computed, {rep.skipped} already done, {len(rep.errors)} failed")
    for name in ("csv", "md", "figure", "calibration"):
        if rep.files.get(name) is not None:
            print(f"{name}: {rep.files[name]}")
    print(f"elapsed: {time.perf_counter() - start:.1f} s")
    if rep.errors:
        for key, err in rep.errors.items():
            print(f"task {key} failed:\n{err}", file=sys.stderr)
        return 1
    return 0


def _override(text: str) -> tuple[str, object]:
    """``FIELD=VALUE`` with VALUE parsed as JSON when it is (numbers, true/false, lists), else a string."""
    import json

    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected FIELD=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _reproduce(args) -> int:
    import time

    from .experiments.reproduce import reproduce
    from .experiments.sweep import PAPER_SCENARIOS, SweepSpec

    start = time.perf_counter()
    by_panel = {s.panel: s.name for s in PAPER_SCENARIOS.values()}
    configs = [by_panel.get(c, c) for c in (args.configs or list(PAPER_SCENARIOS))]
    seeds = args.seeds if args.seeds is not None else (2 if args.quick else 50)
    spec = SweepSpec(scenarios=configs, seeds=seeds, quick=args.quick, baseline_regime_lr=args.baseline_regime_lr,
                     overrides=dict(args.set), engine=args.engine, seeds_per_task=args.seeds_per_task)
    out = args.out or ("runs/reproduce-quick" if args.quick else "runs/reproduce")
    rep = reproduce(spec, out, workers=args.workers, backend=args.backend, address=args.address,
                    progress=not args.no_progress, plots=not args.no_plots, device=args.device)
    o = rep.outcome
    print()
    print(rep.table4_markdown)
    print(f"{len(o.runs)} runs: {o.executed} computed, {o.skipped} already done, {len(o.errors)} failed")
    print(f"per-run results: {rep.files['runs']}/<config hash>.json")
    print(f"summary: {rep.files['summary']}")
    print(f"Table 4: {rep.files['table4']}")
    for path in rep.files["figure1"]:
        print(f"Figure 1: {path}")
    print(f"elapsed: {time.perf_counter() - start:.1f} s")
    if o.errors:
        print(f"failed runs (see the log above): {', '.join(o.errors)}", file=sys.stderr)
        return 1
    return 0


def _detect(args) -> int:
    from .experiments.single_run import run
    from .engines.trainer import NSDConfig

    given = {k: v for k, v in vars(args).items() if k not in ("command", "out", "no_progress")}
    cfg = NSDConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in given.items()},
                    progress_bar=not args.no_progress)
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


def _size_vs_n(args) -> int:
    import shlex
    import time

    from .experiments import guess_a_number as gn

    start = time.perf_counter()
    points = gn.size_versus_n(
        args.sizes or gn.SIZE_VS_N_SAMPLES, num_tests=args.size_tests or gn.default_num_tests,
        num_resamples=args.num_resamples, seed=args.seed, progress=not args.no_progress,
    )
    seconds = time.perf_counter() - start
    command = f"torchrl-nsd tables --size-vs-n --out {shlex.quote(args.out)}"
    command += f" --sizes {' '.join(map(str, args.sizes))}" if args.sizes else ""
    command += f" --size-tests {args.size_tests}" if args.size_tests else ""
    command += f" --num-resamples {args.num_resamples}" if args.num_resamples != 1000 else ""
    command += f" --seed {args.seed}" if args.seed else ""
    note = f"`{command}`: B = {args.num_resamples}, seed {args.seed}, {seconds:.0f} s wall time."
    files = gn.write_size_versus_n(points, args.out, note=note)
    print(gn.format_size_versus_n(points))
    print(f"\n{note}")
    for path in files.values():
        print(f"wrote {path}")
    return 0


def _tables(args) -> int:
    import torch

    if args.size_vs_n:
        return _size_vs_n(args)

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
    _add_reproduce(sub)
    _add_benchmark(sub)
    args = parser.parse_args(argv)
    try:
        return {"detect": _detect, "tables": _tables, "reproduce": _reproduce, "benchmark": _benchmark}[args.command](args)
    except ValueError as err:
        parser.error(str(err))
    return 2


if __name__ == "__main__":
    sys.exit(main())
