"""Sentinel episodes in the seed-batched engine: a second small collector of the frozen policy.

The TorchRL path routes by env index (:class:`~torchrl_nsd.collectors.SentinelPolicy`). The seed
engine's rollout has no per-env policy, so here the sentinels are what the issue calls "a second
small collector": :class:`SentinelObserver` owns a :class:`~torchrl_nsd.engines.SeedBatchedRunner`
of ``num_sentinels`` envs per seed that never learns. At each arming of seed ``j``'s schedule
(``refresh="arming"``), or at the first store iteration of each of its 2k windows
(``refresh="window"``), it copies seed ``j``'s current parameters into it, and collects, at every
armed iteration and under the learner's drift (same schedule, same clock; a change of the dynamics
too: the parameter of each :class:`~torchrl_nsd.experiments.benchmark.observers.EnvParameterSchedule`
among the learner's observers is set on the sentinels' env to its value at the iteration),
``num_sentinels`` episodes of that frozen policy. The learner keeps
its own ``cfg.num_envs`` envs: run it with ``N − num_sentinels`` to spend the same env steps as a
routed batch of ``N`` whose sentinel rows are masked out of the loss (that is the cost of ε).

The decision is NSD-RL's schedule (:func:`~torchrl_nsd.experiments.benchmark.observers.observer_schedules`:
the run's k, K, ī, re-arming; windowed CUSUM, Eq. 25–26) over the two-sample bootstrap test of the
sentinel returns of ``D_i`` against those of ``D_{i−k}``
(:func:`~torchrl_nsd.detection.sentinel_change_test`, here on batches that hold only sentinel
rows, i.e. :func:`~torchrl_nsd.detection.returns_change_test`). Under H0 both samples are i.i.d.
episodes of one frozen policy in one environment, whatever the learner did in between: the
test's size is the bootstrap's, and the tests of a window use disjoint batches. With
``refresh="window"`` the frozen policy is chosen from the data before the window, so given it the
window's tests are again exact and independent, and the CUSUM's input stays i.i.d. Bernoulli(α)
(Eq. 27); the sentinels then lag the learner by at most 2k iterations instead of since ī.

Nothing of the learner's run changes: the observer draws only from its own runner's streams
(seeds ``s + SENTINEL_SEED_OFFSET``) and its own bootstrap generators.

Examples:
    >>> from torchrl_nsd import NSDConfig
    >>> from torchrl_nsd.engines import SeedBatchedRunner
    >>> from torchrl_nsd.experiments.benchmark import NoAdaptation
    >>> cfg = NSDConfig(iterations=6, num_envs=8, horizon=10, drift_onset=3, activation=1,
    ...                 window=2, threshold=1, num_resamples=50, progress_bar=False)
    >>> sentinel = SentinelObserver(num_sentinels=4)
    >>> runner = SeedBatchedRunner(cfg, seeds=[0, 1], observers=[NoAdaptation(), sentinel])
    >>> _ = runner.run()
    >>> [r.role for r in sentinel.schedules[0].history], sorted(sentinel.returns), sentinel.returns[5].shape
    (['idle', 'store', 'store', 'test', 'test', 'store'], [1, 2, 3, 4, 5], torch.Size([2, 4]))
"""
from __future__ import annotations

import dataclasses
import functools

import torch

from ..._trajectories import episode_returns
from ..._validation import check_choice
from ...detection.change_tests import returns_change_test
from ...detection.conformal import ConformalSchedule
from ...detection.schedule import NSDSchedule
from .observers import BOOTSTRAP_SEED_OFFSET, EnvParameterSchedule, batch_rows, observer_schedules

__all__ = ["SENTINEL_SEED_OFFSET", "ConformalObserver", "SentinelObserver"]

SENTINEL_SEED_OFFSET = 1 << 33
"""The sentinel runner of seed ``s`` is built with seed ``s + SENTINEL_SEED_OFFSET`` (its own
initial states and action noise; the learner's streams are untouched)."""


class SentinelObserver:
    """Sentinel episodes of a policy frozen at each 2k window (or arming), tested under NSD-RL's schedule.

    Args:
        num_sentinels: sentinel episodes per seed and iteration (ε·N of a routed batch).
        refresh: ``"window"`` (default: the frozen copy is the policy at the start of each 2k
            window) or ``"arming"`` (the policy at each (re-)arming; measured powerless while the
            policy learns, ``docs/benchmark/sentinel.md``).
        name: the detector's name in the results.
        **schedule_overrides: passed to :func:`observer_schedules` (e.g. ``threshold=``).

    Attributes:
        schedules: one :class:`~torchrl_nsd.detection.NSDSchedule` per seed.
        returns: ``{iteration: [S, num_sentinels] float64}``, the sentinel returns of every
            iteration at which some seed was armed (for offline tests, e.g. pooled ones).
        sentinel: the sentinel runner (``None`` before :meth:`bind`).
    """

    def __init__(self, *, num_sentinels: int = 10, refresh: str = "window", name: str = "sentinel",
                 **schedule_overrides):
        if int(num_sentinels) < 2:
            raise ValueError(f"num_sentinels must be at least 2 (a two-sample test), got {num_sentinels!r}")
        self.refresh = check_choice("refresh", refresh, ("arming", "window"))
        self.num_sentinels, self.name, self.overrides = int(num_sentinels), name, schedule_overrides
        self.schedules: list[NSDSchedule] = []
        self.returns: dict[int, torch.Tensor] = {}
        self.sentinel = None
        self._runner = None

    def bind(self, runner) -> None:
        from ...engines import SeedBatchedRunner  # the engine is the observer's subject, built lazily

        cfg = runner.cfg
        self.alpha, self.num_resamples = cfg.alpha, cfg.num_resamples
        seeds = list(runner.seeds[: runner.num_seeds])
        self.sentinel = SeedBatchedRunner(
            dataclasses.replace(cfg, num_envs=self.num_sentinels), [s + SENTINEL_SEED_OFFSET for s in seeds],
            device=runner.device,
        )
        self.schedules = observer_schedules(runner, **self.overrides)
        if self.refresh == "arming":
            for j, sched in enumerate(self.schedules):
                sched.on_arm.append(functools.partial(self._refresh, j))
        self.generators = [torch.Generator().manual_seed(s + BOOTSTRAP_SEED_OFFSET) for s in seeds]

    def _refresh(self, j: int, iteration: int) -> None:
        """Seed ``j``'s sentinels act from now on with the learner's current parameters (θ_i, before its update)."""
        self.sentinel.policies[j].load_state_dict(self._runner.policies[j].state_dict())

    def on_iteration(self, runner, batch) -> None:
        self._runner = runner  # for _refresh, during this call only (a copy of the observer copies no runner)
        try:
            self._observe(runner, batch)
        finally:
            self._runner = None

    def _observe(self, runner, batch) -> None:
        learner = [float(episode_returns(batch_rows(batch, j)).mean()) for j in range(len(self.schedules))]
        starts = [not s.history or s.history[-1].role != "store" for s in self.schedules]
        records = [s.begin_iteration(r) for s, r in zip(self.schedules, learner)]  # arms (and refreshes) if due
        if self.refresh == "window":  # the first store iteration of a window: its sentinels start from θ_i
            for j, (rec, start) in enumerate(zip(records, starts)):
                if rec.role == "store" and start:
                    self._refresh(j, rec.iteration)
        if not any(s.armed for s in self.schedules):
            for s, rec in zip(self.schedules, records):
                s.end_iteration(rec)
            return
        self.sentinel.iteration = runner.iteration  # the same drift clock, and the learner's drift
        for mine, theirs in zip(self.sentinel.drift, runner.drift):  # (a control forked with drift=False: none)
            mine.schedule = theirs.schedule
        for obs in runner.observers:  # and the learner's dynamics: each parameter at this iteration's value
            if isinstance(obs, EnvParameterSchedule):
                obs.drift.set_clock(self.sentinel.base, runner.iteration)
        sb = self.sentinel.collect()
        rows = [batch_rows(sb, j) for j in range(len(self.schedules))]
        self.returns[runner.iteration] = torch.stack([episode_returns(r, dtype=torch.float64) for r in rows])
        testing = []
        for j, (sched, rec) in enumerate(zip(self.schedules, records)):
            if rec.role == "store":
                sched.store(rows[j].clone())
            elif rec.role == "test":
                testing.append(j)
        results = {}
        if testing:
            res = returns_change_test(
                torch.stack([rows[j] for j in testing]), torch.stack([self.schedules[j].reference() for j in testing]),
                alpha=self.alpha, num_resamples=self.num_resamples, generator=[self.generators[j] for j in testing],
            )
            results = {j: res[q] for q, j in enumerate(testing)}
        for j, (sched, rec) in enumerate(zip(self.schedules, records)):
            sched.end_iteration(rec, results.get(j))

    def alarms(self) -> list[list[int]]:
        """Per seed, the alarm iterations."""
        return [list(s.detections) for s in self.schedules]


class ConformalObserver:
    """Betting on sentinel episodes in the seed engine: a :class:`~torchrl_nsd.detection.ConformalSchedule` per seed.

    The seed-engine counterpart of :class:`~torchrl_nsd.hooks.ConformalChangeDetector` with a
    ``SentinelProbe(copies=lanes)``: ``lanes`` sentinel runners of ``num_sentinels`` envs per seed
    (lane ``l`` built with seeds ``s + SENTINEL_SEED_OFFSET + (l + 1) · 2³⁰``), lane ``l`` of seed
    ``j`` acting with seed ``j``'s parameters copied at the lane's restarts (every ``lifetime``
    iterations, staggered: :meth:`~torchrl_nsd.detection.ConformalRule.restarting`). At every
    armed iteration each lane collects under the learner's drift and dynamics (as
    :class:`SentinelObserver` does) and its returns are fed to the seed's schedule.

    Args:
        target_arl0: the guaranteed ARL0 in iterations (e.g. ``2 · arl0(K, α)``, the windowed
            CUSUM's).
        num_sentinels: episodes per lane, seed and iteration.
        lanes, lifetime: the rule's.
        name: the detector's name in the results.

    Attributes:
        schedules: one :class:`~torchrl_nsd.detection.ConformalSchedule` per seed (its
            ``detections`` are the alarms).
    """

    def __init__(self, target_arl0: float, *, num_sentinels: int = 10, lanes: int = 2, lifetime: int = 40,
                 name: str = "betting") -> None:
        if int(num_sentinels) < 1:
            raise ValueError(f"num_sentinels must be at least 1, got {num_sentinels!r}")
        self.target_arl0, self.num_sentinels, self.lanes, self.lifetime = target_arl0, int(num_sentinels), lanes, lifetime
        self.name = name
        self.schedules: list[ConformalSchedule] = []
        self.runners = []
        self._runner = None

    def bind(self, runner) -> None:
        from ...engines import SeedBatchedRunner

        cfg = runner.cfg
        seeds = list(runner.seeds[: runner.num_seeds])
        self.runners = [SeedBatchedRunner(dataclasses.replace(cfg, num_envs=self.num_sentinels),
                                          [s + SENTINEL_SEED_OFFSET + (lane + 1) * (1 << 30) for s in seeds],
                                          device=runner.device) for lane in range(self.lanes)]
        self.schedules = [ConformalSchedule(self.target_arl0, lanes=self.lanes, lifetime=self.lifetime, seed=s,
                                            activation=cfg.activation, rearm_after=cfg.rearm_after,
                                            first_iteration=runner.iteration) for s in seeds]

    def on_iteration(self, runner, batch) -> None:
        learner = [float(episode_returns(batch_rows(batch, j)).mean()) for j in range(len(self.schedules))]
        records = [s.begin_iteration(r) for s, r in zip(self.schedules, learner)]
        feeding = [rec.role == "feed" for rec in records]
        if not any(feeding):
            for s, rec in zip(self.schedules, records):
                s.end_iteration(rec)
            return
        for j, (sched, rec) in enumerate(zip(self.schedules, records)):
            for lane in sched.rule.restarting(rec.iteration) if feeding[j] else ():
                self.runners[lane].policies[j].load_state_dict(runner.policies[j].state_dict())
        lane_returns = []
        for sentinel in self.runners:
            sentinel.iteration = runner.iteration  # the learner's drift clock and drift, its dynamics
            for mine, theirs in zip(sentinel.drift, runner.drift):
                mine.schedule = theirs.schedule
            for obs in runner.observers:
                if isinstance(obs, EnvParameterSchedule):
                    obs.drift.set_clock(sentinel.base, runner.iteration)
            sb = sentinel.collect()
            lane_returns.append([episode_returns(batch_rows(sb, j), dtype=torch.float64)
                                 for j in range(len(self.schedules))])
        for j, (sched, rec) in enumerate(zip(self.schedules, records)):
            sched.end_iteration(rec, [lane_returns[lane][j] for lane in range(self.lanes)] if feeding[j] else None)

    def alarms(self) -> list[list[int]]:
        """Per seed, the alarm iterations."""
        return [list(s.detections) for s in self.schedules]
