"""Algorithm 1's schedule (PG-NSD-RL, lines 5–20) as one torch-only object.

:class:`NSDSchedule` decides, iteration by iteration, what NSD-RL does with the batch ``D_i``:
nothing (not armed), store ``(D_i, θ_i)`` (line 6), or test ``D_i`` against the stored
``D_{i−k}`` (lines 9–10) and feed the outcome to the :class:`~torchrl_nsd.detection.WindowedCUSUM`
(Eq. 25–26); on an alarm it records the detection, drops every stored batch and asks its
adaptation to act (line 18), and it re-arms after ``rearm_after`` iterations (line 17) or,
with ``activation="auto"``, once the mean return has converged again.

The arming state machine is :class:`~torchrl_nsd.detection.protocol.Schedule`'s (shared with
:class:`~torchrl_nsd.detection.StreamingSchedule`); :class:`WindowedCUSUMRule` is the decision
rule, and :class:`NSDSchedule` a schedule built with it.

It owns the stored payloads (whatever the engine passes to :meth:`store`: TensorDicts for the
TorchRL hook, per-seed tensors for the seed-batched engine), so no engine keeps a buffer of its
own. The change test itself is the engine's, called between :meth:`~torchrl_nsd.detection.protocol.Schedule.begin_iteration`
and :meth:`~torchrl_nsd.detection.protocol.Schedule.end_iteration` (the two-phase API of
:mod:`torchrl_nsd.detection.protocol`), or by a :class:`~torchrl_nsd.detection.ScheduleDriver`.

Examples:
    >>> from types import SimpleNamespace
    >>> s = NSDSchedule(window=2, threshold=2, activation=1)
    >>> roles = []
    >>> for i in range(8):
    ...     rec = s.begin_iteration(mean_return=-100.0)
    ...     roles.append(rec.role)
    ...     if rec.role == "store":
    ...         s.store(f"D_{i}")
    ...     result = SimpleNamespace(reject=True, ess_new=50.0, ess_old=50.0) if rec.role == "test" else None
    ...     if rec.role == "test":
    ...         assert s.reference() == f"D_{i - 2}"
    ...     rec = s.end_iteration(rec, result)
    >>> roles
    ['idle', 'store', 'store', 'test', 'test', 'idle', 'idle', 'idle']
    >>> s.detections, s.num_stored
    ([4], 0)

    The fixed-reference variant (``reference="fixed"``, ī = 2, lag 1): the batch of ī − 1 is the
    reference of every test until the alarm; the other store-half batches are not kept.

    >>> f = NSDSchedule(window=2, threshold=2, activation=2, reference="fixed")
    >>> roles = []
    >>> for i in range(8):
    ...     rec = f.begin_iteration(mean_return=-100.0)
    ...     roles.append(rec.role)
    ...     if rec.role == "store":
    ...         f.store(f"D_{i}")
    ...     if rec.role == "test":
    ...         assert f.reference() == "D_1"
    ...     rec = f.end_iteration(rec, SimpleNamespace(reject=True, ess_new=50.0, ess_old=50.0) if rec.role == "test" else None)
    >>> roles
    ['idle', 'store', 'idle', 'idle', 'test', 'test', 'idle', 'idle']
    >>> f.detections, f.num_stored
    ([5], 0)
"""
from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from .._validation import REFERENCES, check_positive_int, check_positive_real, check_reference
from .cusum import WindowedCUSUM, threshold_for_arl0
from .protocol import DecisionRule, Schedule, ScheduleRecord

__all__ = ["NSDSchedule", "MIN_EFFECTIVE_SAMPLE_SIZE", "REFERENCES", "WindowedCUSUMRule"]

logger = logging.getLogger(__name__)

MIN_EFFECTIVE_SAMPLE_SIZE = 2.0
"""A change test whose effective sample size is below this carries no information (see
:meth:`WindowedCUSUMRule.decide`)."""


class WindowedCUSUMRule(DecisionRule):
    """NSD-RL's decision: store in the first half of each 2k window, test in the second, CUSUM.

    Args:
        window: k, the distance between compared iterations (windows are 2k long).
        threshold: CUSUM threshold K (alarm when m_i ≥ K, Eq. 26).
        reference: ``"previous"`` (``D_i`` against ``D_{i−k}``) or ``"fixed"`` (see
            :class:`NSDSchedule`).
        reference_lag: the first fixed reference is the batch of ī − ``reference_lag``.

    A test's result enters the CUSUM (Eq. 25–26) unless its effective sample size (of either
    batch) is below :data:`MIN_EFFECTIVE_SAMPLE_SIZE` (``degenerate``) or the engine skipped it.
    """

    name = "NSD-RL"

    def __init__(self, window: int, threshold: int, reference: str = "previous", reference_lag: int = 1) -> None:
        self.reference_mode, self.reference_lag = check_reference(reference, reference_lag)
        self.cusum = WindowedCUSUM(window, threshold)
        self.stored: dict[int, Any] = {}

    def arm(self, schedule: Schedule, i: int) -> None:
        self.cusum.activate(i)
        if self.reference_mode == "previous":  # a fixed reference may predate the arming
            self.stored.clear()

    def disarm(self, schedule: Schedule, i: int) -> None:
        self.stored.clear()  # the CUSUM deactivated itself on the alarm

    def role(self, schedule: Schedule, i: int) -> str:
        """What the engine does with batch ``i``: the CUSUM's half, or with ``"fixed"`` the rules of :class:`NSDSchedule`."""
        half = self.cusum.role(i)
        if self.reference_mode == "previous":
            return half
        if half == "idle":  # the pre-arming reference of ī − lag
            pre = (not schedule.armed_once and isinstance(schedule.activation, int) and self.reference_lag > 0
                   and i == schedule.activation - self.reference_lag and not self.stored)
            return "store" if pre else "idle"
        if half == "store":
            return "idle" if self.stored else "store"
        return "test" if self.stored else "idle"

    def record_fields(self, schedule: Schedule, i: int) -> dict:
        return {"half": self.cusum.role(i)} if self.reference_mode == "fixed" else {}

    def store(self, schedule: Schedule, payload: Any) -> None:
        i = schedule.iteration
        if (role := self.role(schedule, i)) != "store":
            raise RuntimeError(f"iteration {i} is not a store iteration (role {role!r})")
        self.stored[i] = payload

    def reference(self, schedule: Schedule) -> Any:
        i = schedule.iteration
        if self.reference_mode == "fixed":
            if self.role(schedule, i) != "test":
                raise RuntimeError(f"iteration {i} is not a test iteration with a reference")
            return next(iter(self.stored.values()))
        ref = self.cusum.reference_iteration(i)
        if ref not in self.stored:
            raise RuntimeError(f"no stored batch for iteration {ref}")
        return self.stored.pop(ref)

    def decide(self, schedule: Schedule, record: ScheduleRecord, result, skipped: str | None) -> bool:
        """The test's outcome into the record; ``Te`` into the CUSUM unless degenerate or skipped."""
        i = record.iteration
        if record.role != "test":
            return False
        if skipped is not None:
            record.degenerate, record.skipped = True, str(skipped)
            return False
        if result is None:
            raise ValueError(f"iteration {i} is a test iteration: end_iteration needs its change-test result")
        ess = min(float(result.ess_new), float(result.ess_old))
        record.reject, record.ess, record.degenerate = bool(result.reject), ess, not ess >= MIN_EFFECTIVE_SAMPLE_SIZE
        for key in ("pvalue", "statistic", "estimate_new", "estimate_old"):
            if hasattr(result, key):
                setattr(record, key, float(getattr(result, key)))
        if record.degenerate:
            logger.warning(
                "NSD-RL iteration %d: degenerate change test (effective sample size %.4g < %g): "
                "too few episodes, or policies too far apart for importance sampling; the test "
                "is left out of the CUSUM", i, ess, MIN_EFFECTIVE_SAMPLE_SIZE,
            )
            return False
        return self.cusum.update(i, result.reject)  # Eq. 25–26

    def statistic(self, schedule: Schedule) -> int:
        return self.cusum.statistic

    def state_dict(self, store_fn: Callable[[Any], Any]) -> dict:
        return {
            "cusum": self.cusum.state_dict(),
            "stored": {int(k): store_fn(v) for k, v in self.stored.items()},
            "reference": {"mode": self.reference_mode, "lag": self.reference_lag},
        }

    def load_state_dict(self, state_dict: dict, load_fn: Callable[[Any], Any]) -> None:
        saved = state_dict["reference"]
        if (saved["mode"], int(saved["lag"])) != (self.reference_mode, self.reference_lag):
            raise ValueError(
                f"the state dict is of reference={saved['mode']!r}, reference_lag={saved['lag']!r}; this schedule "
                f"has reference={self.reference_mode!r}, reference_lag={self.reference_lag!r}"
            )
        self.cusum.load_state_dict(state_dict["cusum"])
        self.stored = {int(k): load_fn(v) for k, v in state_dict["stored"].items()}


class NSDSchedule(Schedule):
    """Algorithm 1's schedule: a :class:`~torchrl_nsd.detection.protocol.Schedule` with the windowed-CUSUM rule.

    Args:
        window: k, the distance between compared iterations (windows are 2k long).
        threshold: CUSUM threshold K (alarm when m_i ≥ K, Eq. 26); default 3 (the paper's).
        target_arl0: instead of ``threshold``, the smallest K whose ARL0 (Eq. 27, in tests)
            reaches this at level ``alpha``.
        alpha: the level of each test (only used with ``target_arl0``).
        activation: iteration ī at which detection starts, or ``"auto"``: once the mean
            return has converged (``convergence_window``, ``convergence_rtol``).
        rearm_after: iterations of adaptation after an alarm before re-arming (line 17).
        convergence_window: iterations compared by the ``"auto"`` rule.
        convergence_rtol: the mean return of the last ``convergence_window / 2`` iterations
            must be within this relative distance of the previous half.
        on_arm: callables ``f(iteration)`` run when the schedule arms (e.g. set the regime
            learning rate).
        on_alarm: callables ``f(iteration)`` run after an alarm (the adaptation, line 18).
        reference: ``"previous"`` (default: NSD-RL, ``D_i`` against ``D_{i−k}``) or ``"fixed"``:
            every test-half batch against **one** reference batch per arming (below).
        reference_lag: with ``reference="fixed"``, the first reference is the batch of
            ī − ``reference_lag`` (default 1: the last batch before arming, so a change at ī + 0
            is seen; 0: the batch of ī). Only for ``"fixed"``.
        first_iteration: the iteration of the first batch.

    The fixed reference. NSD-RL's pairs ``(D_{i−k}, D_i)`` are both post-change when a step
    happens at ī + 0 (the first store iteration): it is never seen. With ``reference="fixed"``
    the windows, CUSUM, alarm and re-arming are the same, but the roles mean:

    * ``"store"`` only at the batches that become the reference: at the first arming, when
      ``activation`` is an int and ī − lag ≥ 0, iteration ī − lag — *before* arming, while the
      phase is still ``"warmup"`` (no ``on_arm`` has run yet); otherwise (``activation="auto"``,
      ī − lag < 0, and after every alarm) the first store-half iteration of the arming;
    * ``"idle"`` at the other store-half iterations (nothing to snapshot; the record says
      ``half="store"``), and at a test-half iteration with no reference held (the engine did not
      store it): nothing enters the CUSUM (``half="test"``);
    * ``"test"`` at every test-half iteration while a reference is held: :meth:`reference`
      returns it without removing it; an alarm drops it.

    Its tests share one reference batch, so they are not independent and Eq. 27's ARL0 does not
    hold for them; the reference must also stay comparable (π_μ's importance weights over
    θ_ref → θ_i, fine at the regime learning rate).

    Degenerate tests: a test whose effective sample size (of either batch) is below
    :data:`MIN_EFFECTIVE_SAMPLE_SIZE` cannot tell a change from noise (the importance
    weights sit on one trajectory). It is logged with a warning and does **not** enter the
    CUSUM (counting it as "no change" would pull m down); the record says ``degenerate=True``.
    """

    def __init__(
        self,
        *,
        window: int = 10,
        threshold: int | None = None,
        target_arl0: float | None = None,
        alpha: float = 0.05,
        activation: int | str = 0,
        rearm_after: int = 50,
        convergence_window: int = 20,
        convergence_rtol: float = 0.05,
        on_arm: list[Callable[[int], Any]] | tuple = (),
        on_alarm: list[Callable[[int], Any]] | tuple = (),
        reference: str = "previous",
        reference_lag: int = 1,
        first_iteration: int = 0,
    ) -> None:
        window = check_positive_int("window", window, minimum=2)
        check_reference(reference, reference_lag)
        if threshold is not None and target_arl0 is not None:
            raise ValueError("give either threshold or target_arl0, not both")
        if target_arl0 is not None:
            threshold = threshold_for_arl0(check_positive_real("target_arl0", target_arl0), alpha)
        threshold = check_positive_int("threshold", 3 if threshold is None else threshold)
        super().__init__(
            WindowedCUSUMRule(window, threshold, reference, reference_lag), activation=activation,
            rearm_after=rearm_after, convergence_window=convergence_window, convergence_rtol=convergence_rtol,
            on_arm=on_arm, on_alarm=on_alarm, first_iteration=first_iteration,
        )

    @property
    def cusum(self) -> WindowedCUSUM:
        return self.rule.cusum

    @property
    def window(self) -> int:
        return self.cusum.window

    @property
    def threshold(self) -> int:
        return self.cusum.threshold

    @property
    def reference_mode(self) -> str:
        return self.rule.reference_mode

    @property
    def reference_lag(self) -> int:
        return self.rule.reference_lag

    @property
    def num_stored(self) -> int:
        """How many batches the schedule holds (at most k, 1 with ``reference="fixed"``; 0 after an alarm)."""
        return len(self.rule.stored)

    @property
    def stored_iterations(self) -> list[int]:
        return sorted(self.rule.stored)
