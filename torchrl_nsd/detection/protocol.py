"""One schedule protocol: Algorithm 1's arming state machine with the decision rule as a strategy.

PG-NSD-RL (Algorithm 1 of the paper) and the streaming baselines share one life cycle: silent
until the activation iteration ī (``"warmup"``), then deciding at every iteration whether the
environment changed (``"armed"``); on an alarm the detection is recorded, the adaptation runs
(line 18) and the schedule stays silent ``rearm_after`` iterations (``"adapting"``, line 17) before
it arms again. Only the *decision* differs:

* :class:`~torchrl_nsd.detection.schedule.WindowedCUSUMRule` (:class:`~torchrl_nsd.detection.NSDSchedule`):
  store ``D_i`` in the first half of each 2k window, test it against ``D_{i−k}`` in the second
  half and feed the outcome to the windowed CUSUM (Eq. 25–26);
* :class:`~torchrl_nsd.detection.streaming_schedule.StreamingRule`
  (:class:`~torchrl_nsd.detection.StreamingSchedule`): feed the standardised mean return to a
  Page–Hinkley / ADWIN detector, a fresh one at each arming.

:class:`Schedule` is that state machine, written once; a :class:`DecisionRule` is the strategy.
Every iteration gives one :class:`ScheduleRecord` (the same fields whatever the rule) and
:meth:`Schedule.state_dict` has one shape. :class:`ScheduleDriver` steps a list of schedules (one
per run, per seed or per detector) over one iteration: begin → store / test → end.

The two-phase API of one schedule:

.. code-block:: python

    record = schedule.begin_iteration(mean_return)       # arms if due; record.role
    if record.role == "store":
        schedule.store(payload)
    elif record.role == "test":
        result = my_test(payload, schedule.reference())  # a ChangeTestResult
    record = schedule.end_iteration(record, result)      # decision, alarm, adaptation

Examples:
    A rule that raises an alarm whenever the mean return falls below a level, under the
    schedule's arming at ī = 2 and re-arming 3 iterations after an alarm:

    >>> class Below(DecisionRule):
    ...     name = "below"
    ...     def role(self, schedule, i):
    ...         return "feed" if schedule.armed else "idle"
    ...     def decide(self, schedule, record, result, skipped):
    ...         return record.role == "feed" and record.mean_return < -10
    >>> s = Schedule(Below(), activation=2, rearm_after=3)
    >>> records = [s.update(r) for r in [-1, -1, -1, -20, -20, -20, -1, -20]]
    >>> [r.role for r in records], s.detections
    (['idle', 'idle', 'feed', 'feed', 'idle', 'idle', 'feed', 'feed'], [3, 7])
    >>> records[3].phase, records[3].to_dict()["alarm"]
    ('adapting', True)
"""
from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from typing import Any

import torch

from .._validation import check_positive_int, check_positive_real
from .record import ScheduleRecord, SkippedTest

__all__ = ["DecisionRule", "Schedule", "ScheduleDriver", "ScheduleRecord", "SkippedTest"]

logger = logging.getLogger(__name__)


class DecisionRule:
    """The decision strategy of a :class:`Schedule` (what is done with each batch while armed).

    A rule overrides :meth:`role` and :meth:`decide`, and where it holds state
    :meth:`arm`, :meth:`disarm`, :meth:`state_dict` / :meth:`load_state_dict`.
    """

    name = "detector"

    def validate_activation(self, activation) -> None:
        """Refuse an activation rule the decision rule does not support (ValueError)."""

    def observe(self, schedule: Schedule, i: int, mean_return: float | None, noise_scale: float | None,
                arming: bool) -> None:
        """Before the (possible) arming at ``i``: see the batch's mean return and its standard error."""

    def arm(self, schedule: Schedule, i: int) -> None:
        """The schedule arms at ``i`` (before its ``on_arm`` callbacks)."""

    def disarm(self, schedule: Schedule, i: int) -> None:
        """An alarm at ``i`` (before the ``on_alarm`` callbacks)."""

    def role(self, schedule: Schedule, i: int) -> str:
        """What the engine does with batch ``i``."""
        raise NotImplementedError

    def record_fields(self, schedule: Schedule, i: int) -> dict:
        """Extra fields of the record at :meth:`Schedule.begin_iteration`."""
        return {}

    def decide(self, schedule: Schedule, record: ScheduleRecord, result, skipped: str | None) -> bool:
        """Fill ``record`` with the decision at its iteration; return whether it is an alarm."""
        raise NotImplementedError

    def statistic(self, schedule: Schedule) -> int | None:
        """The record's ``m`` after the decision (``None``: the rule has none)."""
        return None

    def store(self, schedule: Schedule, payload: Any) -> None:
        raise RuntimeError(f"the {self.name} rule stores no batch")

    def reference(self, schedule: Schedule) -> Any:
        raise RuntimeError(f"the {self.name} rule has no reference batch")

    def state_dict(self, store_fn: Callable[[Any], Any]) -> dict:
        return {}

    def load_state_dict(self, state_dict: dict, load_fn: Callable[[Any], Any]) -> None:
        pass


def _check_callbacks(name: str, cbs) -> list:
    if isinstance(cbs, str) or not all(callable(cb) for cb in cbs):
        raise ValueError(f"{name} must be a list of callables, got {cbs!r}")
    return list(cbs)


def _finite_or_none(name: str, value, i: int, *, minimum: float | None = None) -> float | None:
    if value is None:
        return None
    value = float(value)
    if not math.isfinite(value) or (minimum is not None and value < minimum):
        bound = "" if minimum is None else f" >= {minimum:g}"
        raise ValueError(f"iteration {i}: {name} must be a finite number{bound}, got {value!r} "
                         "(NaN or inf rewards in valid steps?)")
    return value


class Schedule:
    """Arming at ī (or ``"auto"``), alarms, adaptation trigger and re-arming around a decision rule.

    Args:
        rule: the :class:`DecisionRule` (windowed CUSUM over change tests, streaming detector).
        activation: iteration ī at which the schedule first arms, or ``"auto"``: once the mean
            return has converged (``convergence_window``, ``convergence_rtol``), and again at
            least ``rearm_after // 2`` iterations after each alarm.
        rearm_after: iterations after an alarm before re-arming (Algorithm 1, line 17).
        convergence_window: iterations compared by the ``"auto"`` rule.
        convergence_rtol: the mean return of the last ``convergence_window / 2`` iterations
            must be within this relative distance of the previous half.
        on_arm: callables ``f(iteration)`` run at each arming (e.g. the regime learning rate).
        on_alarm: callables ``f(iteration)`` run after each alarm (the adaptation, line 18).
        first_iteration: the iteration of the first batch (a schedule bound to a run already
            under way, e.g. a forked one).

    Attributes:
        iteration: the iteration of the next batch.
        detections: the alarm iterations.
        history: one :class:`ScheduleRecord` per iteration.
        returns: the finite mean returns seen (the ``"auto"`` rule's input).
    """

    def __init__(
        self,
        rule: DecisionRule,
        *,
        activation: int | str = 0,
        rearm_after: int = 50,
        convergence_window: int = 20,
        convergence_rtol: float = 0.05,
        on_arm: Sequence[Callable[[int], Any]] = (),
        on_alarm: Sequence[Callable[[int], Any]] = (),
        first_iteration: int = 0,
    ) -> None:
        if not isinstance(rule, DecisionRule):
            raise ValueError(f"rule must be a DecisionRule, got {rule!r}")
        rule.validate_activation(activation)
        if activation != "auto":
            activation = check_positive_int("activation", activation, minimum=0)
        self.rule = rule
        self.activation = activation
        self.rearm_after = check_positive_int("rearm_after", rearm_after)
        self.convergence_window = check_positive_int("convergence_window", convergence_window, minimum=2)
        self.convergence_rtol = check_positive_real("convergence_rtol", convergence_rtol)
        self.on_arm, self.on_alarm = _check_callbacks("on_arm", on_arm), _check_callbacks("on_alarm", on_alarm)
        self.iteration = check_positive_int("first_iteration", first_iteration, minimum=0)
        self.armed = False
        self.armed_once = False
        self.detections: list[int] = []
        self.history: list[ScheduleRecord] = []
        self.returns: list[float] = []

    @property
    def phase(self) -> str:
        """``"warmup"`` (never armed), ``"armed"`` or ``"adapting"`` (after an alarm)."""
        return "armed" if self.armed else ("adapting" if self.armed_once else "warmup")

    # -- arming ----------------------------------------------------------------------
    def _converged(self) -> bool:
        w = self.convergence_window
        if len(self.returns) < w:
            return False
        recent = torch.tensor(self.returns[-w:], dtype=torch.float64, device="cpu")
        first, second = recent[: w // 2].mean(), recent[w // 2 :].mean()
        return bool((second - first).abs() <= self.convergence_rtol * first.abs().clamp_min(1e-12))

    def _due(self, i: int) -> bool:
        """Whether the schedule arms at ``i`` (it is not armed)."""
        last = self.detections[-1] if self.detections else None
        if self.activation == "auto":
            return (last is None or i - last >= self.rearm_after // 2) and self._converged()
        if last is None:
            return i >= self.activation and not self.armed_once
        return i - last >= self.rearm_after

    def _arm(self, i: int) -> None:
        self.rule.arm(self, i)
        self.armed = self.armed_once = True
        logger.info("%s armed at iteration %d", self.rule.name, i)
        for cb in self.on_arm:
            cb(i)

    # -- the two phases --------------------------------------------------------------
    def begin_iteration(self, mean_return: float | None, *, noise_scale: float | None = None,
                        episodes: int | None = None) -> ScheduleRecord:
        """Record the batch's mean return, arm if due, and say what to do with the batch.

        Args:
            mean_return: the batch's mean return; ``None`` when it has no complete episode (the
                record says ``nan``; the ``"auto"`` activation rule only sees real means).
            noise_scale: the standard error of that mean (a streaming rule measures its noise
                scale with it).
            episodes: the number of complete episodes of the batch (kept in the record).

        Returns:
            The iteration's :class:`ScheduleRecord` so far (``iteration``, ``role``, ``mean_return``).
        """
        i = self.iteration
        mean_return = _finite_or_none("mean_return", mean_return, i)
        noise_scale = _finite_or_none("noise_scale", noise_scale, i, minimum=0.0)
        if mean_return is not None:
            self.returns.append(mean_return)
        arming = not self.armed and self._due(i)
        self.rule.observe(self, i, mean_return, noise_scale, arming)
        if arming:
            self._arm(i)
        return ScheduleRecord(
            iteration=i, role=self.rule.role(self, i), mean_return=math.nan if mean_return is None else mean_return,
            episodes=episodes, **self.rule.record_fields(self, i),
        )

    def store(self, payload: Any) -> None:
        """Line 6: keep ``payload`` (the batch and parameters of this iteration) for its test."""
        self.rule.store(self, payload)

    def reference(self) -> Any:
        """Lines 9–10: the payload the test at this iteration compares against."""
        return self.rule.reference(self)

    def end_iteration(self, record: ScheduleRecord, result=None, *, skipped: str | None = None) -> ScheduleRecord:
        """Decide (the rule), and on an alarm record it, disarm and run ``on_alarm``.

        Args:
            record: the record :meth:`begin_iteration` returned.
            result: the change test's outcome at a test iteration (see the rule).
            skipped: why the engine could not test (or feed) at this iteration: kept in the
                record, left out of the decision.

        Returns:
            The completed record (``alarm``, ``m`` or ``value``, ``phase``, the test's outcome).
        """
        i = record.iteration
        if i != self.iteration:
            raise RuntimeError(f"end_iteration for iteration {i}, but the schedule is at {self.iteration}")
        alarm = bool(self.rule.decide(self, record, result, skipped))
        if alarm:  # lines 16–18
            self.detections.append(i)
            self.armed = False
            self.rule.disarm(self, i)
            logger.info("%s: change detected at iteration %d", self.rule.name, i)
            for cb in self.on_alarm:
                cb(i)
        record.alarm, record.m, record.phase = alarm, self.rule.statistic(self), self.phase
        self.history.append(record)
        self.iteration += 1
        return record

    def update(self, mean_return: float | None, noise_scale: float | None = None, *,
               skipped: str | None = None) -> ScheduleRecord:
        """:meth:`begin_iteration` and :meth:`end_iteration` in one call (a rule that tests nothing)."""
        record = self.begin_iteration(mean_return, noise_scale=noise_scale)
        if record.role in ("store", "test"):
            raise RuntimeError(f"iteration {record.iteration} is a {record.role} iteration: use begin_iteration, "
                               "store/reference and end_iteration (or a ScheduleDriver)")
        return self.end_iteration(record, skipped=skipped)

    def coverage(self) -> dict:
        """How many test iterations actually tested: skipping is not testing.

        Returns ``{"test_iterations", "tested", "skipped", "degenerate", "share"}``: the iterations
        whose role was ``"test"``, those whose test entered the decision, those the engine could not
        test (too few episodes, ...), those tested but left out (ESS < 2), and tested / test
        iterations (``nan`` before the first).

        >>> from types import SimpleNamespace
        >>> from torchrl_nsd.detection import NSDSchedule
        >>> ok, few = (SimpleNamespace(reject=False, ess_new=e, ess_old=9.0) for e in (9.0, 1.2))
        >>> s = NSDSchedule(window=2, threshold=5, activation=0)
        >>> for i, res in enumerate([None, None, ok, few, None, None, "skip"]):
        ...     rec = s.begin_iteration(-1.0)
        ...     if rec.role == "store":
        ...         s.store(i)
        ...     _ = s.end_iteration(rec, None if res == "skip" else res, skipped="no episode" if res == "skip" else None)
        >>> [r.role for r in s.history], s.coverage()
        (['store', 'store', 'test', 'test', 'store', 'store', 'test'], {'test_iterations': 3, 'tested': 1, 'skipped': 1, 'degenerate': 1, 'share': 0.3333333333333333})
        """
        history = self.history
        cache = self.__dict__.get("_coverage_cache")  # (history list, records counted, tests, skipped, degenerate)
        if cache is None or cache[0] is not history or cache[1] > len(history):
            cache = (history, 0, 0, 0, 0)
        _, seen, tests, skipped, degenerate = cache
        for r in history[seen:]:  # only the records since the last call: a long run's logs stay cheap
            if r.role == "test":
                tests += 1
                skipped += r.skipped is not None
                degenerate += r.skipped is None and bool(r.degenerate)
        self._coverage_cache = (history, len(history), tests, skipped, degenerate)
        tested = tests - skipped - degenerate
        return {"test_iterations": tests, "tested": tested, "skipped": skipped, "degenerate": degenerate,
                "share": tested / tests if tests else math.nan}

    # -- checkpointing ---------------------------------------------------------------
    def state_dict(self, store_fn: Callable[[Any], Any] = lambda p: p) -> dict:
        """Plain state: the schedule's, and the rule's under ``"rule"``.

        ``store_fn`` turns each stored payload into something checkpointable.
        """
        return {
            "iteration": self.iteration,
            "armed": self.armed,
            "armed_once": self.armed_once,
            "detections": list(self.detections),
            "history": [r.to_dict() for r in self.history],
            "returns": list(self.returns),
            "rule": self.rule.state_dict(store_fn),
        }

    def load_state_dict(self, state_dict: dict, load_fn: Callable[[Any], Any] = lambda p: p) -> None:
        """Restore :meth:`state_dict` into a schedule built with the same arguments."""
        self.rule.load_state_dict(state_dict["rule"], load_fn)
        self.iteration = int(state_dict["iteration"])
        self.armed = bool(state_dict["armed"])
        self.armed_once = bool(state_dict["armed_once"])
        self.detections = [int(d) for d in state_dict["detections"]]
        self.history = [ScheduleRecord.from_dict(dict(r)) for r in state_dict["history"]]
        self.returns = [float(r) for r in state_dict["returns"]]


class ScheduleDriver:
    """Steps a list of schedules over one iteration: begin → store / test → end.

    One driver serves every engine: the trainer hooks (one schedule), the seed-batched engine
    (one per seed, ``None`` for a seed that runs no detection) and the benchmark's detectors.
    The engine supplies the batch's data through three arguments of :meth:`step`:

    * ``mean_returns[j]`` (and optionally ``noise_scales[j]``, ``episodes[j]``): schedule ``j``'s
      input to :meth:`Schedule.begin_iteration`;
    * ``payload(j)``: what schedule ``j`` stores at a ``"store"`` iteration (called only then);
    * ``test(indices, references, records)``: the change tests of every schedule at a
      ``"test"`` iteration in one call (the engine may batch or chunk them): ``indices`` are the
      testing schedules' positions, ``references[q]`` the payload ``schedules[indices[q]]``
      compares against (:meth:`Schedule.reference`), ``records[q]`` its record (which the test
      may annotate). It returns one result per index (anything with ``reject``, ``ess_new``,
      ``ess_old``), or a :class:`SkippedTest` for a schedule it could not test.

    Examples:
        >>> from types import SimpleNamespace
        >>> from torchrl_nsd.detection import NSDSchedule
        >>> scheds = [NSDSchedule(window=2, threshold=2, activation=1), None]
        >>> driver = ScheduleDriver(scheds)
        >>> reject = SimpleNamespace(reject=True, ess_new=50.0, ess_old=50.0)
        >>> for i in range(6):
        ...     records = driver.step([-100.0, -100.0], payload=lambda j: f"D_{i}",
        ...                           test=lambda idx, refs, recs: [reject for _ in idx])
        >>> [r.role for r in scheds[0].history], scheds[0].detections, records[1]
        (['idle', 'store', 'store', 'test', 'test', 'idle'], [4], None)
    """

    def __init__(self, schedules: Sequence[Schedule | None]) -> None:
        self.schedules = list(schedules)
        for s in self.schedules:
            if s is not None and not isinstance(s, Schedule):
                raise ValueError(f"schedules must be Schedule objects (or None), got {s!r}")

    def begin(self, mean_returns: Sequence[float | None], *, noise_scales: Sequence[float | None] | None = None,
              episodes: Sequence[int | None] | None = None,
              payload: Callable[[int], Any] | None = None) -> list[ScheduleRecord | None]:
        """Every schedule's :meth:`Schedule.begin_iteration`, and :meth:`Schedule.store` of ``payload(j)``."""
        records: list[ScheduleRecord | None] = []
        for j, sched in enumerate(self.schedules):
            if sched is None:
                records.append(None)
                continue
            rec = sched.begin_iteration(
                mean_returns[j], noise_scale=None if noise_scales is None else noise_scales[j],
                episodes=None if episodes is None else episodes[j],
            )
            if rec.role == "store":  # line 6
                if payload is None:
                    raise ValueError(f"schedule {j} stores its batch at iteration {rec.iteration}: pass payload=")
                sched.store(payload(j))
            records.append(rec)
        return records

    def end(self, records: Sequence[ScheduleRecord | None], results: dict | None = None) -> list[ScheduleRecord | None]:
        """Every schedule's :meth:`Schedule.end_iteration` with ``results[j]`` (a result or :class:`SkippedTest`)."""
        results = results or {}
        out = []
        for j, (sched, rec) in enumerate(zip(self.schedules, records, strict=True)):
            if sched is None:
                out.append(None)
                continue
            res = results.get(j)
            if isinstance(res, SkippedTest):
                out.append(sched.end_iteration(rec, skipped=res.reason))
            else:
                out.append(sched.end_iteration(rec, res))
        return out

    def step(self, mean_returns: Sequence[float | None], *, payload: Callable[[int], Any] | None = None,
             test: Callable[[list, list, list], Sequence] | None = None,
             noise_scales: Sequence[float | None] | None = None,
             episodes: Sequence[int | None] | None = None) -> list[ScheduleRecord | None]:
        """One iteration of every schedule (see the class docstring); the completed records."""
        records = self.begin(mean_returns, noise_scales=noise_scales, episodes=episodes, payload=payload)
        testing = [j for j, rec in enumerate(records) if rec is not None and rec.role == "test"]
        results = {}
        if testing:  # lines 9–10
            if test is None:
                raise ValueError(f"schedules {testing} test at iteration {records[testing[0]].iteration}: pass test=")
            refs = [self.schedules[j].reference() for j in testing]
            outcome = list(test(testing, refs, [records[j] for j in testing]))
            if len(outcome) != len(testing):
                raise ValueError(f"test returned {len(outcome)} results for {len(testing)} testing schedules")
            results = dict(zip(testing, outcome))
        return self.end(records, results)
