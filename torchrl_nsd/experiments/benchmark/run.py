"""The benchmark as resumable tasks: one scenario × adaptation arm × group of seeds per result file.

A task trains its seeds with :class:`~torchrl_nsd.engines.SeedBatchedRunner` and four detectors
watching the same batches (:mod:`.observers`): NSD-RL (the runner's own schedules), the plain
returns test under the same schedule, Page–Hinkley and ADWIN. Tasks run on the sweep's executors
(:mod:`torchrl_nsd.experiments._executors`: spawned local processes, or in-process with
``workers=0``); each result is written atomically to ``<out>/runs/<hash>.json`` as its task ends,
and a re-run skips the tasks whose file exists (the hash covers the config, the drift, the arm,
the seeds and the calibration).

**Calibration of Page–Hinkley and ADWIN** (:func:`calibrate_streaming`): the windowed CUSUM tests
``k`` of every ``2k`` iterations, so its ARL0 of ``arl0(K, α)`` tests (Eq. 27) is about
``2 arl0(K, α)`` iterations; each streaming detector's sensitivity (PH ``threshold``, ADWIN
``delta``) is chosen by :meth:`~torchrl_nsd.detection.PageHinkleyDetector.calibrate` so that its
ARL0 on i.i.d. unit Gaussian noise is that many iterations, and it is fed each seed's mean return
divided by the seed's measured noise scale (:func:`.observers.batch_noise_scale` of the last batch
before ī: within-batch sd of the returns / √N), i.e. Gaussian noise of the measured scale. Both
detectors wait ``k`` values before their first alarm (PH ``min_instances``, ADWIN
``grace_period``), as NSD-RL's first test comes ``k`` iterations after ī.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ...detection.cusum import arl0
from ...envs.drift import DriftTransform
from ...envs.parameter_drift import EnvParameterDrift
from ...detection.streaming import ADWINDetector, PageHinkleyDetector
from .. import _executors
from ..sweep import _progress, _write_atomic, config_fingerprint
from .observers import (
    EnvParameterSchedule, NoAdaptation, OracleReset, ReturnsTestObserver, ShrinkPerturbArm, StreamingObserver,
)
from .reference import FixedReferenceObserver
from .scenarios import BenchmarkScenario, benchmark_scenarios

__all__ = ["BENCHMARK_FORMAT_VERSION", "DETECTORS", "BenchmarkSpec", "BenchmarkTask", "calibrate_streaming",
           "execute_task", "execute_trunk", "install_scenario_drift", "run_tasks", "scenario_env_observers"]

BENCHMARK_FORMAT_VERSION = 2  # 2: the fixed-reference detector, targets (reward, actuator), shrink_perturb
DETECTORS = ("nsd_rl", "returns_test", "page_hinkley", "adwin", "nsd_fixed_ref")
_STREAMING = {"page_hinkley": (PageHinkleyDetector, "min_instances"), "adwin": (ADWINDetector, "grace_period")}
_MOST_SENSITIVE = {"page_hinkley": 1e-3, "adwin": 0.999}  # when no value reaches a (short) target ARL0


@functools.lru_cache(maxsize=None)
def _calibrate_cached(threshold: int, alpha: float, window: int) -> str:
    return json.dumps(calibrate_streaming(threshold, alpha, window), default=str)


def calibrate_streaming(threshold: int, alpha: float, window: int = 10, *, num_streams: int = 32, seed: int = 0) -> dict:
    """Page–Hinkley's threshold and ADWIN's delta for the target ARL0 ``2 arl0(K, α)`` iterations.

    Returns ``{name: {"params": ..., "target_arl0": ..., "arl0": ..., "censored": ..., "note": ...}}``
    (module docstring: the noise model). Where no parameter reaches the target (ADWIN cannot
    alarm within ~60 values of unit noise), the most sensitive value is used and ``note`` says so.

    >>> cal = calibrate_streaming(2, 0.2, num_streams=8)
    >>> cal["page_hinkley"]["target_arl0"], sorted(cal["adwin"]["params"])
    (60.0, ['clock', 'delta', 'grace_period', 'max_buckets', 'min_window_length'])
    """
    target = 2.0 * arl0(threshold, alpha)
    out = {}
    for name, (cls, warmup) in _STREAMING.items():
        kw = {warmup: window}
        try:
            res = cls.calibrate(target, noise_scale=1.0, num_streams=num_streams, horizon=int(3 * target), seed=seed, **kw)
            det, arl, censored, note = res.detector, res.arl0, res.censored, ""
        except ValueError as err:
            if "at least" not in str(err):
                raise
            det = cls(**{cls.sensitivity: _MOST_SENSITIVE[name]}, **kw)
            arl, censored, note = float("nan"), None, f"target not reachable, most sensitive {cls.sensitivity} used"
        out[name] = {"params": det.params, "target_arl0": target, "arl0": arl, "censored": censored, "note": note}
    return out


@dataclass
class BenchmarkTask:
    """One result file: a scenario, an adaptation arm, seeds, and the streaming calibration."""

    scenario: BenchmarkScenario
    arm: str
    seeds: list[int]
    overrides: dict
    calibration: dict
    trunk: str | None = None
    """A file holding the runner trained to :attr:`fork_iteration` (:func:`execute_trunk`): the
    task forks it instead of training from iteration 0 (bitwise the same result)."""

    def config(self):
        return self.scenario.nsd_config(**self.overrides)

    @property
    def fork_iteration(self) -> int:
        """Where the task's training branches from every task of the same config and seeds.

        Before ī − 1 nothing of a scenario or arm has acted yet: no drift (every onset is at or
        after ī), no detector armed, no arm bound (the observers see ī − 1: the streaming
        detectors' noise scale and the fixed reference are taken from its batch). 0 when a
        change comes earlier.
        """
        cfg = self.config()
        if not isinstance(cfg.activation, int):
            return 0
        f = max(0, min([cfg.activation - 1, *self.scenario.changes]))
        past = torch.arange(f)
        return f if not bool(self.scenario.schedule()(past).any()) else 0

    def trunk_config(self):
        """The config the shared prefix trains under (no drift: zero before every onset anyway)."""
        return dataclasses.replace(self.config(), drift=False, iterations=self.fork_iteration,
                                   drift_onset=0, drift_slope=0.0, drift_duration=20)

    @property
    def trunk_key(self) -> str:
        fp = config_fingerprint(self.trunk_config(), "batched")
        fp["config"].pop("seed")
        fp.update(benchmark_trunk=BENCHMARK_FORMAT_VERSION, seeds=list(self.seeds))
        text = json.dumps(fp, sort_keys=True, separators=(",", ":"), default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:20]

    @property
    def key(self) -> str:
        fp = config_fingerprint(self.config(), "batched")
        fp["config"].pop("seed")
        fp.update(benchmark=BENCHMARK_FORMAT_VERSION, terms=self.scenario.terms, changes=self.scenario.changes,
                  arm=self.arm, seeds=list(self.seeds), calibration=self.calibration, target=self.scenario.target)
        text = json.dumps(fp, sort_keys=True, separators=(",", ":"), default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:20]


@dataclass
class BenchmarkSpec:
    """Which scenarios, seeds and sizes the benchmark runs.

    Args:
        scenarios: names in :func:`~.scenarios.benchmark_scenarios` (default: all).
        seeds: a number of seeds (``0 .. n − 1``) or a list.
        quick: the pipeline-check scale of the scenarios.
        overrides: :class:`~torchrl_nsd.NSDConfig` fields set in every run (e.g. ``num_envs``).
        horizon: H, iterations after a change within which an alarm counts as a detection.
        seeds_per_task: seeds trained together by one task.

    >>> spec = BenchmarkSpec(scenarios=["pendulum-paper"], seeds=3, quick=True)
    >>> [(t.scenario.name, t.arm, t.seeds) for t in spec.tasks(calibrations={})]
    [('pendulum-paper', 'none', [0, 1, 2]), ('pendulum-paper', 'adam_reset', [0, 1, 2]), ('pendulum-paper', 'oracle_reset', [0, 1, 2]), ('pendulum-paper', 'shrink_perturb', [0, 1, 2])]
    """

    scenarios: Sequence[str] | None = None
    seeds: int | Sequence[int] = 10
    quick: bool = False
    overrides: dict = field(default_factory=dict)
    horizon: int = 50
    seeds_per_task: int = 50

    def scenario_map(self) -> dict[str, BenchmarkScenario]:
        every = benchmark_scenarios(self.quick)
        names = list(every) if self.scenarios is None else list(self.scenarios)
        unknown = [n for n in names if n not in every]
        if unknown or not names:
            raise ValueError(f"unknown scenarios {unknown}; choose from {sorted(every)}")
        return {n: every[n] for n in names}

    def seed_list(self) -> list[int]:
        return list(range(self.seeds)) if isinstance(self.seeds, int) else [int(s) for s in self.seeds]

    def calibration_keys(self) -> set[tuple[int, float, int]]:
        return {(s.threshold, s.alpha, 10) for s in self.scenario_map().values()}

    def tasks(self, calibrations: dict) -> list[BenchmarkTask]:
        """Every task, by scenario, then arm, then seed group (``calibrations``: (K, α, k) → :func:`calibrate_streaming`)."""
        seeds, size = self.seed_list(), self.seeds_per_task
        return [
            BenchmarkTask(s, arm, seeds[g : g + size], dict(self.overrides), calibrations.get((s.threshold, s.alpha, 10), {}))
            for s in self.scenario_map().values()
            for arm in s.arms
            for g in range(0, len(seeds), size)
        ]


def scenario_env_observers(scenario: BenchmarkScenario) -> list:
    """The observers a scenario's change of the dynamics needs: ``[EnvParameterSchedule]`` for a
    parameter target (``g``, ``max_torque``, ...), ``[]`` for a drift of the observation or reward.

    Bound to a runner, the schedule sets the parameter for the runner's current iteration, so
    bind it (``SeedBatchedRunner(..., observers=...)`` or ``fork(observers=...)``) where the run
    starts or branches, before the change.
    """
    if scenario.target in ("observation", "reward"):
        return []
    return [EnvParameterSchedule(EnvParameterDrift(scenario.target, scenario.schedule()))]


def install_scenario_drift(runner, scenario: BenchmarkScenario) -> None:
    """Give ``runner`` the scenario's drift of the observation or reward where it is not the config's own.

    A reward drift replaces the runner's (zero) observation drift by a reward
    :class:`~torchrl_nsd.envs.DriftTransform`; an observation drift other than one ramp replaces
    the schedule of the runner's drift; the config's own ramp and dynamics targets
    (:func:`scenario_env_observers`) leave the runner as it is.
    """
    if scenario.target == "reward":  # the config's observation drift is zero: a reward drift instead
        runner.drift = [DriftTransform(scenario.schedule(), in_keys=["reward"])]
    elif scenario.target == "observation" and not scenario.config_ramp:
        (drift,) = runner.drift
        drift.schedule = scenario.schedule()


def _observers(task: BenchmarkTask) -> list:
    scenario = task.scenario
    arm = {"none": [NoAdaptation()], "oracle_reset": [OracleReset(scenario.changes)], "adam_reset": [],
           "shrink_perturb": [ShrinkPerturbArm()]}[task.arm]
    env = scenario_env_observers(scenario)
    streaming = [StreamingObserver(_STREAMING[name][0], cal["params"], name=name) for name, cal in task.calibration.items()]
    fixed = [FixedReferenceObserver()] if task.arm == "none" else []
    return env + arm + [ReturnsTestObserver()] + streaming + fixed


def _tests(history: list) -> list[list]:
    return [[r.iteration, bool(r.reject)] for r in history if r.role == "test" and not r.degenerate]


def execute_task(task: BenchmarkTask) -> dict:
    """Train one task in this process (one torch thread); per seed its returns and every detector's alarms."""
    from ...engines.seed_batched import SeedBatchedRunner

    torch.set_num_threads(1)
    start = time.perf_counter()
    observers = _observers(task)
    if task.trunk is None:
        runner = SeedBatchedRunner(task.config(), task.seeds, observers=observers)
    else:
        trunk = torch.load(task.trunk, weights_only=False)
        runner = trunk.fork(task.config(), observers=observers)
    install_scenario_drift(runner, task.scenario)
    results = runner.run()
    plain = next(o for o in observers if isinstance(o, ReturnsTestObserver))
    streams = {o.name: o.alarms() for o in observers if isinstance(o, StreamingObserver)}
    records = []
    for j, (seed, res) in enumerate(zip(task.seeds, results)):
        alarms = {"nsd_rl": list(res.detections), "returns_test": plain.alarms()[j]}
        alarms.update({name: a[j] for name, a in streams.items()})
        alarms.update({o.name: o.alarms()[j] for o in observers if isinstance(o, FixedReferenceObserver)})
        records.append({
            "seed": seed, "returns": res.returns, "alarms": alarms,
            "tests": {"nsd_rl": _tests(runner.schedules[j].history), "returns_test": _tests(plain.schedules[j].history)},
        })
    return {"records": records, "seconds": time.perf_counter() - start}


def execute_trunk(item: tuple) -> float:
    """Train a task's shared prefix (:meth:`BenchmarkTask.trunk_config`) and save the runner to ``path``."""
    from ...engines.seed_batched import SeedBatchedRunner

    task, path = item
    torch.set_num_threads(1)
    start = time.perf_counter()
    runner = SeedBatchedRunner(task.trunk_config(), task.seeds)
    for _ in range(task.fork_iteration):
        runner.step()
    tmp = Path(f"{path}.tmp")
    torch.save(runner, tmp)
    tmp.replace(path)
    return time.perf_counter() - start


def _train_trunks(tasks: list, todo: list[int], out: Path, workers, progress: bool) -> dict[str, str]:
    """Train once every prefix that two or more unfinished tasks share; ``{trunk_key: path}``."""
    groups: dict[str, list[int]] = {}
    for t in todo:
        if tasks[t].fork_iteration > 0:
            groups.setdefault(tasks[t].trunk_key, []).append(t)
    shared = {key: ts for key, ts in groups.items() if len(ts) > 1}
    if not shared:
        return {}
    trunk_dir = out / "trunks"
    trunk_dir.mkdir(parents=True, exist_ok=True)
    paths = {key: str(trunk_dir / f"{key}.pt") for key in shared}
    missing = [key for key in shared if not Path(paths[key]).exists()]
    items = [(tasks[shared[key][0]], paths[key]) for key in missing]
    stream = _executors.local_map(execute_trunk, items, workers=workers)
    if progress:
        from tqdm.auto import tqdm

        stream = tqdm(stream, total=len(items), desc="shared prefixes", unit="prefix")
    for j, _, error in stream:
        if error is not None:  # the tasks of that prefix train from iteration 0 instead
            paths.pop(missing[j])
    return paths


def run_tasks(spec: BenchmarkSpec, out_dir: str | Path, *, workers: int | None = None, progress: bool = True) -> tuple[list, list, dict, int]:
    """Calibrate, then run every unfinished task of ``spec``; ``(tasks, results, errors)``.

    ``results[t]`` is the stored dict of task ``t`` (``None`` where it failed; ``errors`` maps
    its key to the traceback); the last item counts the tasks computed by this call. Calibrations are written to ``<out>/calibration.json``.
    """
    out = Path(out_dir)
    run_dir = out / "runs"
    run_dir.mkdir(parents=True, exist_ok=True)
    # seeded, so the same in every call: computed once per process
    calibrations = {key: json.loads(_calibrate_cached(*key)) for key in sorted(spec.calibration_keys())}
    _write_atomic(out / "calibration.json", json.dumps(
        [{"threshold": k[0], "alpha": k[1], "window": k[2], "arl0_tests": arl0(k[0], k[1]), **v} for k, v in calibrations.items()],
        indent=1, default=str))
    tasks = spec.tasks(calibrations)
    results: list = [None] * len(tasks)
    for t, task in enumerate(tasks):
        path = run_dir / f"{task.key}.json"
        if path.exists():
            stored = json.loads(path.read_text())
            if stored.get("format_version") == BENCHMARK_FORMAT_VERSION:
                results[t] = stored
    todo = [t for t, r in enumerate(results) if r is None]
    errors: dict[str, str] = {}
    if todo:
        trunks = _train_trunks(tasks, todo, out, workers, progress)
        for t in todo:
            if tasks[t].fork_iteration > 0:
                tasks[t].trunk = trunks.get(tasks[t].trunk_key)
        stream = _executors.local_map(execute_task, [tasks[t] for t in todo], workers=workers)
        sizes = [len(tasks[t].seeds) for t in todo]
        skipped = sum(len(tasks[t].seeds) for t in range(len(tasks)) if results[t] is not None)
        for j, result, error in _progress(stream, sum(len(t.seeds) for t in tasks), skipped, progress, sizes):
            task = tasks[todo[j]]
            if error is not None:
                errors[task.key] = error
                continue
            stored = {"key": task.key, "format_version": BENCHMARK_FORMAT_VERSION, "scenario": task.scenario.name,
                      "arm": task.arm, "seeds": task.seeds, "config": dataclasses.asdict(task.config()), **result}
            _write_atomic(run_dir / f"{task.key}.json", json.dumps(stored))
            results[todo[j]] = stored
    if not errors:  # every branch of every prefix is done: the prefixes are not needed again
        for path in (out / "trunks").glob("*.pt") if (out / "trunks").exists() else ():
            path.unlink()
    return tasks, results, errors, len(todo) - len(errors)

