"""The paper's Section 6 experiments as a resumable multi-seed sweep (Table 4, Figure 1).

A :class:`SweepSpec` lists one :class:`~torchrl_nsd.NSDConfig` per
(configuration, algorithm, seed): the five drifts of Section 6 (four on Pendulum, one on
Mountain Car), each run by PG-NSD-RL (``detector=True``) and by the vanilla G(PO)MDP baseline
(``detector=False``), with the Table 3 hyper-parameters and K = 3, α = 0.05, k = 10.

:func:`run_sweep` executes the runs that are not finished yet, in parallel (one process per
core, or Ray tasks on a cluster), and writes each result atomically to
``<out>/runs/<config_hash>.json`` as soon as it finishes: re-running skips finished runs, an
interrupted sweep loses only the runs in flight, and changing any parameter changes the hash,
so stale results are never reused.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .._validation import check_choice, check_positive_int
from ..envs.tasks import TASKS
from ..engines.trainer import NSDConfig
from . import _executors
from .single_run import RunResult
from .scenarios import ALGORITHMS, PAPER_SCENARIOS, Scenario

__all__ = [
    "Scenario",
    "PAPER_SCENARIOS",
    "ALGORITHMS",
    "RESULT_FORMAT_VERSION",
    "SweepRun",
    "SweepSpec",
    "SweepOutcome",
    "ENGINES",
    "config_fingerprint",
    "config_hash",
    "execute_run",
    "execute_runs",
    "load_run",
    "run_sweep",
]

logger = logging.getLogger(__name__)

RESULT_FORMAT_VERSION = 1
GPOMDP_REVISION = 2
"""Bump when the meaning or layout of a stored result changes: every hash changes with it."""

ENGINES = ("batched", "trainer")
"""How runs execute, one of two engines. ``"batched"``, many seeds of one configuration as one batched program
(:class:`~torchrl_nsd.engines.seed_batched.SeedBatchedRunner`, the fast default), or
``"trainer"``, one TorchRL :class:`~torchrl.trainers.Trainer` per run
(:func:`~torchrl_nsd.make_nsd_trainer`). The two draw their random numbers differently
(the same distributions, not the same values), so the engine is part of a run's hash."""

# NSDConfig fields that do not change a run's numbers; every other field (including any
# field added to NSDConfig later) enters the hash.
NON_RESULT_FIELDS = frozenset({"progress_bar", "num_threads", "checkpoint_path", "checkpoint_every"})

# NSDConfig fields added after results were stored, left out of the fingerprint at their default
# (the runs stored before them had that value): the stored results keep their hash
OMITTED_AT_DEFAULT = {"reference": "previous", "reference_lag": 1}

def _normalise(value):
    """JSON-ready, with 20 and 20.0 (the same run) spelled the same way."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        return int(value)
    if isinstance(value, (int, float)):
        return value
    if isinstance(value, (list, tuple)):
        return [_normalise(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _normalise(v) for k, v in value.items()}
    raise ValueError(f"cannot fingerprint a configuration value of type {type(value).__name__}: {value!r}")


def config_fingerprint(cfg: NSDConfig, engine: str = "trainer") -> dict:
    """Every field of ``cfg`` that affects a run's results, plus the code and format versions
    and, for an engine other than ``"trainer"``, the engine (:data:`ENGINES`).
    """
    from .. import __version__

    check_choice("engine", engine, set(ENGINES))
    fields = {f.name: _normalise(getattr(cfg, f.name)) for f in dataclasses.fields(cfg) if f.name not in NON_RESULT_FIELDS
              and not (f.name in OMITTED_AT_DEFAULT and getattr(cfg, f.name) == OMITTED_AT_DEFAULT[f.name])}
    out = {"config": fields, "format_version": RESULT_FORMAT_VERSION, "torchrl_nsd": __version__}
    # entries added after the first stored results are omitted at their original value, so
    # that the results stored before them keep their hash
    if engine != "trainer":
        out["engine"] = engine
    revision = TASKS[cfg.env].revision
    if revision != 1:
        out["env_revision"] = revision
    if TASKS[cfg.env].terminates_early:
        # G(PO)MDP revision 2: a terminated trajectory is an absorbing state whose -b_t terms count
        # (objectives/gpomdp.py); results stored before it are not reused
        out["gpomdp_revision"] = GPOMDP_REVISION
    return out


def config_hash(cfg: NSDConfig, engine: str = "trainer") -> str:
    """A stable hash (20 hex digits of SHA-256) of :func:`config_fingerprint`; the run's file name.

    Examples:
        >>> a, b = NSDConfig(seed=0), NSDConfig(seed=1)
        >>> config_hash(a) == config_hash(NSDConfig(seed=0)), config_hash(a) == config_hash(b)
        (True, False)
        >>> config_hash(a) == config_hash(a, engine="batched")
        False
    """
    text = json.dumps(config_fingerprint(cfg, engine), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:20]


@dataclass
class SweepRun:
    """One run of a sweep: a configuration, an algorithm, a seed and the engine that runs it."""

    scenario: str
    algorithm: str
    seed: int
    config: NSDConfig
    engine: str = "trainer"

    @property
    def key(self) -> str:
        return config_hash(self.config, self.engine)


@dataclass
class SweepSpec:
    """The runs of the paper's Table 4 / Figure 1 reproduction.

    Args:
        scenarios: names in :data:`PAPER_SCENARIOS` (default: all five).
        seeds: a number of seeds (``0 .. n − 1``; paper: 50) or an explicit list.
        algorithms: names in :data:`ALGORITHMS` (default: PG-NSD-RL and the G(PO)MDP baseline).
        quick: the scaled-down mode of each :class:`Scenario` (fewer iterations, smaller batches).
        baseline_regime_lr: give the baseline NSD-RL's learning-rate schedule (1e-5 from the
            activation on); default: the baseline keeps Adam's 0.005 throughout.
        overrides: further :class:`NSDConfig` fields applied to every run (e.g.
            ``{"num_resamples": 200}``); applied last.
        engine: ``"batched"`` (default: the seeds of a configuration trained together, see
            :data:`ENGINES`) or ``"trainer"`` (one TorchRL Trainer per run).
        seeds_per_task: with the batched engine, seeds trained together by one worker: a
            task trains every configuration of a family on that many seeds, sharing their
            prefixes (:mod:`torchrl_nsd.engines.branching`); results are written when the task
            ends; a seed's numbers do not depend on it. Default 25: the reproduction's two
            families (per seed, Pendulum 44.5 M env steps after sharing, 80 M without; Mountain
            Car 27.5 M, 30 M without) in four tasks keep two workers busy.

    Examples:
        >>> spec = SweepSpec(scenarios=["pendulum-e0.2-c20-i300"], seeds=2, quick=True)
        >>> [(r.algorithm, r.seed, r.config.iterations, r.config.drift_onset) for r in spec.runs()]
        [('nsd_rl', 0, 120, 80), ('nsd_rl', 1, 120, 80), ('gpomdp', 0, 120, 80), ('gpomdp', 1, 120, 80)]
    """

    scenarios: Sequence[str] = tuple(PAPER_SCENARIOS)
    seeds: int | Sequence[int] = 50
    algorithms: Sequence[str] = tuple(ALGORITHMS)
    quick: bool = False
    baseline_regime_lr: bool = False
    overrides: dict = field(default_factory=dict)
    engine: str = "batched"
    seeds_per_task: int = 25

    def __post_init__(self):
        check_choice("engine", self.engine, set(ENGINES))
        check_positive_int("seeds_per_task", self.seeds_per_task)
        self.scenarios = tuple(self.scenarios)
        self.algorithms = tuple(self.algorithms)
        if not self.scenarios or not self.algorithms:
            raise ValueError("a sweep needs at least one scenario and one algorithm")
        for name in self.scenarios:
            check_choice("scenario", name, set(PAPER_SCENARIOS))
        for name in self.algorithms:
            check_choice("algorithm", name, set(ALGORITHMS))
        known = {f.name for f in dataclasses.fields(NSDConfig)}
        for key in self.overrides:
            check_choice("override", key, known - {"seed", "detector"})
        if isinstance(self.seeds, int):
            check_positive_int("seeds", self.seeds)
        else:
            self.seeds = [check_positive_int("seed", s, minimum=0) for s in self.seeds]
            if not self.seeds or len(set(self.seeds)) != len(self.seeds):
                raise ValueError("seeds must be a non-empty list without duplicates")

    def seed_list(self) -> list[int]:
        return list(range(self.seeds)) if isinstance(self.seeds, int) else list(self.seeds)

    def scenario_config(self, name: str, algorithm: str, seed: int) -> NSDConfig:
        """The :class:`NSDConfig` of one run."""
        s = PAPER_SCENARIOS[name]
        kw = dict(
            env=s.env, drift=True, drift_slope=s.drift_slope, drift_duration=s.drift_duration,
            drift_onset=s.drift_onset, iterations=s.iterations, activation=max(0, s.drift_onset - 50),
            window=10, alpha=0.05, threshold=3, seed=seed, detector=ALGORITHMS[algorithm],
            baseline_regime_lr=self.baseline_regime_lr, progress_bar=False, num_threads=1,
        )
        if self.quick:
            kw.update(s.quick)
        kw.update(self.overrides)
        return NSDConfig(**kw)

    def runs(self) -> list[SweepRun]:
        """Every run, ordered by scenario, then algorithm, then seed."""
        return [
            SweepRun(name, alg, seed, self.scenario_config(name, alg, seed), self.engine)
            for name in self.scenarios
            for alg in self.algorithms
            for seed in self.seed_list()
        ]


@dataclass
class SweepOutcome:
    """What :func:`run_sweep` did.

    Attributes:
        runs: the runs, in the order given.
        results: one :class:`RunResult` per run (``None`` where the run failed).
        executed: runs computed by this call.
        skipped: runs whose result file already existed.
        errors: run key → traceback of the runs that failed.
        seconds: wall-clock time of the call.
        run_dir: the folder of the per-run JSON files.
    """

    runs: list[SweepRun]
    results: list[RunResult | None]
    executed: int
    skipped: int
    errors: dict[str, str]
    seconds: float
    run_dir: Path


def execute_run(cfg: NSDConfig) -> dict:
    """Train one run in the current process (one torch thread) and return its result as a dict.

    The function every backend calls for the ``"trainer"`` engine: a local worker process, a
    Ray task, or the caller itself.
    """
    import torch

    from .single_run import run

    torch.set_num_threads(1)
    cfg = dataclasses.replace(cfg, progress_bar=False, num_threads=1)
    return asdict(run(cfg))


def execute_runs(task: tuple) -> list[dict]:
    """Run one task ``(engine, configs)`` or ``(engine, configs, device)`` in the current process;
    one result dict per config.

    ``"trainer"``: each config by :func:`execute_run` (on the CPU). ``"batched"``: configs that
    differ only in their seed, trained together by
    :class:`~torchrl_nsd.engines.seed_batched.SeedBatchedRunner` (one torch thread) on ``device``
    (default: the CPU).
    """
    engine, configs, device = (*task, None) if len(task) == 2 else task
    check_choice("engine", engine, set(ENGINES))
    if engine == "trainer":
        if device is not None and str(device) != "cpu":
            raise ValueError(f"the trainer engine runs on the CPU; device={device!r} needs engine='batched'")
        return [execute_run(cfg) for cfg in configs]
    import torch

    from ..engines.branching import run_branched

    torch.set_num_threads(1)
    # the distinct configurations and the seeds of each; those with the same seeds train as one
    # tree (engines.branching: every prefix they share trained once, bitwise the unshared runs)
    seeds_of: dict[str, list[int]] = {}
    config_of: dict[str, NSDConfig] = {}
    for c in configs:
        key = _seedless(c)
        seeds_of.setdefault(key, []).append(c.seed)
        config_of.setdefault(key, dataclasses.replace(c, progress_bar=False, num_threads=1))
    by_seeds: dict[tuple, list[str]] = {}
    for key, seeds in seeds_of.items():
        by_seeds.setdefault(tuple(seeds), []).append(key)
    out: dict[tuple[str, int], dict] = {}
    for seeds, keys in by_seeds.items():
        for key, results in zip(keys, run_branched([config_of[k] for k in keys], list(seeds), device=device)):
            out.update({(key, seed): asdict(r) for seed, r in zip(seeds, results)})
    return [out[(_seedless(c), c.seed)] for c in configs]


def _seedless(cfg: NSDConfig) -> str:
    fp = config_fingerprint(cfg)
    fp["config"].pop("seed")
    return json.dumps(fp, sort_keys=True)


def _family(cfg: NSDConfig) -> str:
    """What configurations that can share a training prefix have in common (see :func:`execute_runs`)."""
    from ..engines.seed_batched import FORK_DETECTION_FIELDS, FORK_DRIFT_FIELDS

    fp = config_fingerprint(cfg)
    for name in FORK_DRIFT_FIELDS | FORK_DETECTION_FIELDS | {"seed"}:
        fp["config"].pop(name, None)
    return json.dumps(fp, sort_keys=True)


def _tasks(runs: list[SweepRun], todo: list[int], seeds_per_task: int) -> list[list[int]]:
    """Indices of ``todo`` grouped into tasks: singletons (trainer), or, for the batched engine,
    every run of one family of configurations (:func:`_family`: they may share a training
    prefix) whose seed is in one group of ``seeds_per_task`` seeds."""
    groups: dict[tuple, list[int]] = {}
    for i in todo:
        run = runs[i]
        key = (i,) if run.engine == "trainer" else (run.engine, _family(run.config))
        groups.setdefault(key, []).append(i)
    tasks = []
    for group in groups.values():
        seeds = sorted({runs[i].seed for i in group})
        for s in range(0, len(seeds), seeds_per_task):
            chunk = set(seeds[s : s + seeds_per_task])
            tasks.append([i for i in group if runs[i].seed in chunk])

    def cost(task):  # env steps of the task (prefixes counted once per run): longest first keeps every worker busy
        return sum(runs[i].config.iterations * runs[i].config.horizon * runs[i].config.num_envs for i in task)

    return sorted(tasks, key=cost, reverse=True)


def _record(run: SweepRun, result: dict) -> dict:
    return {
        "key": run.key,
        "format_version": RESULT_FORMAT_VERSION,
        "scenario": run.scenario,
        "algorithm": run.algorithm,
        "seed": run.seed,
        "fingerprint": config_fingerprint(run.config),
        "result": result,
    }


def _write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file next to ``path``, flush it to disk, then rename it."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)  # atomic on POSIX and Windows: readers see the old file or the new one
    finally:
        if tmp.exists():
            tmp.unlink()


def load_run(path: str | Path, key: str | None = None) -> RunResult | None:
    """The :class:`RunResult` stored at ``path``; ``None`` if missing, unreadable or for another key."""
    path = Path(path)
    try:
        record = json.loads(path.read_text())
        if record.get("format_version") != RESULT_FORMAT_VERSION or (key is not None and record.get("key") != key):
            return None
        return RunResult(**record["result"])
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError) as err:
        logger.warning("ignoring unreadable result %s (%s); the run will be recomputed", path, err)
        return None


def run_sweep(
    runs: SweepSpec | Sequence[SweepRun],
    out_dir: str | Path,
    *,
    workers: int | None = None,
    backend: str = "local",
    address: str | None = None,
    progress: bool = True,
    ray_init_kwargs: dict | None = None,
    seeds_per_task: int | None = None,
    device: str | None = None,
) -> SweepOutcome:
    """Run every unfinished run of ``runs``; each result goes to ``<out_dir>/runs/<hash>.json``.

    Args:
        runs: a :class:`SweepSpec` or a list of :class:`SweepRun`.
        out_dir: output folder (created).
        workers: local worker processes (default: every available core; ``0``: run in this
            process, one after another). Ignored by the Ray backend.
        backend: ``"local"`` (a ``ProcessPoolExecutor`` with the ``spawn`` context) or ``"ray"``.
        address: Ray cluster address for ``ray.init(address=...)`` (``None``: an already
            initialised Ray, else a local Ray instance).
        progress: show a tqdm bar over runs.
        ray_init_kwargs: further arguments of ``ray.init`` (e.g. ``runtime_env``).
        seeds_per_task: seeds of one configuration trained together by the batched engine
            (default: the spec's, else 50).
        device: where the batched engine trains (e.g. ``"cuda"``; default: the CPU). A
            device changes a run's roundings, as another CPU kind does, not its distribution,
            so it is not part of a run's hash.

    Returns:
        A :class:`SweepOutcome`; failed runs are logged, listed in ``errors`` and not written.

    Examples:
        >>> import tempfile
        >>> spec = SweepSpec(scenarios=["pendulum-e0.2-c20-i300"], seeds=1, algorithms=["gpomdp"],
        ...                  overrides=dict(iterations=2, num_envs=4, horizon=5))
        >>> with tempfile.TemporaryDirectory() as d:
        ...     first = run_sweep(spec, d, workers=0, progress=False)
        ...     again = run_sweep(spec, d, workers=0, progress=False)
        >>> (first.executed, again.executed, again.skipped, len(again.results[0].returns))
        (1, 0, 1, 2)
    """
    start = time.perf_counter()
    check_choice("backend", backend, {"local", "ray"})
    run_list = runs.runs() if isinstance(runs, SweepSpec) else list(runs)
    keys = [r.key for r in run_list]
    if len(set(keys)) != len(keys):
        raise ValueError("the sweep lists the same configuration twice")
    run_dir = Path(out_dir) / "runs"
    run_dir.mkdir(parents=True, exist_ok=True)
    results: list[RunResult | None] = [load_run(run_dir / f"{k}.json", k) for k in keys]
    todo = [i for i, res in enumerate(results) if res is None]
    skipped = len(run_list) - len(todo)
    errors: dict[str, str] = {}
    if seeds_per_task is None:
        seeds_per_task = runs.seeds_per_task if isinstance(runs, SweepSpec) else 50
    check_positive_int("seeds_per_task", seeds_per_task)
    if device is not None:
        from .._validation import check_device

        device = str(check_device(device))  # refused here, not in a worker
        if device != "cpu" and any(run_list[i].engine != "batched" for i in todo):
            raise ValueError(f"device={device!r} needs the batched engine (the trainer engine runs on the CPU)")
    if todo:
        tasks = _tasks(run_list, todo, seeds_per_task)
        items = [(run_list[t[0]].engine, [run_list[i].config for i in t], device) for t in tasks]
        if backend == "ray":
            stream = _executors.ray_map(execute_runs, items, address=address, init_kwargs=ray_init_kwargs)
        else:
            stream = _executors.local_map(execute_runs, items, workers=workers)
        for j, task_results, error in _progress(stream, len(run_list), skipped, progress, [len(t) for t in tasks]):
            for pos, i in enumerate(tasks[j]):
                run = run_list[i]
                if error is not None:
                    errors[run.key] = error
                    logger.error("run %s (%s, %s, seed %d) failed:\n%s", run.key, run.scenario, run.algorithm, run.seed, error)
                    continue
                text = json.dumps(_record(run, task_results[pos]))
                _write_atomic(run_dir / f"{run.key}.json", text)
                results[i] = RunResult(**json.loads(text)["result"])  # as a resumed sweep reads it
    return SweepOutcome(
        runs=run_list, results=results, executed=len(todo) - len(errors), skipped=skipped, errors=errors,
        seconds=time.perf_counter() - start, run_dir=run_dir,
    )


def _progress(stream: Iterator, total: int, initial: int, enabled: bool, sizes: list[int]) -> Iterator:
    from tqdm.auto import tqdm

    with tqdm(total=total, initial=initial, unit="run", disable=not enabled, desc="sweep") as bar:
        for item in stream:
            bar.update(sizes[item[0]])
            yield item

