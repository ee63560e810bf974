"""Page–Hinkley / ADWIN on the mean-return stream under NSD-RL's schedule, as one torch-only object.

:class:`StreamingSchedule` is the streaming counterpart of :class:`~torchrl_nsd.detection.NSDSchedule`:
it decides, iteration by iteration, whether a :class:`~torchrl_nsd.detection.StreamingDetector`
(Page–Hinkley or ADWIN) is fed the batch's mean return, and what happens on an alarm:

* before the activation iteration ī it only watches the noise (``"warmup"``);
* from ī on it feeds one *standardised* value per iteration, ``value_scale * R_i / σ`` (``"armed"``),
  where σ is the noise scale: given (``scale``), or measured as the standard error of the mean
  return of the last batch before ī (of ī's batch when ī = 0), i.e. the standard deviation of the
  stream on a stationary run, so that the values have the unit-Gaussian noise the detectors are
  calibrated on (:meth:`~torchrl_nsd.detection.StreamingDetector.calibrate` with ``noise_scale=1``);
* on an alarm at ``i`` it records the detection, runs ``on_alarm`` (the adaptation), drops the
  detector and stays silent until ``i + rearm_after`` (``"adapting"``), when it arms a fresh
  detector and runs ``on_arm``, as NSD-RL re-arms (Algorithm 1, line 17).

The arming state machine is :class:`~torchrl_nsd.detection.protocol.Schedule`'s (shared with
:class:`~torchrl_nsd.detection.NSDSchedule`); :class:`StreamingRule` is the decision rule. Its
records are :class:`~torchrl_nsd.detection.protocol.ScheduleRecord` (role ``"feed"`` while armed).

The benchmark's :class:`~torchrl_nsd.experiments.benchmark.StreamingObserver` drives one schedule
per seed, the trainer hook :class:`~torchrl_nsd.hooks.StreamingChangeDetector` one per run.

Examples:
    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> returns = torch.cat([torch.randn(40, generator=g), 6 + torch.randn(40, generator=g)]) - 100
    >>> s = StreamingSchedule(PageHinkleyDetector, {"threshold": 10.0, "min_instances": 5},
    ...                       activation=5, rearm_after=10)
    >>> records = [s.update(r, noise_scale=1.0) for r in returns.tolist()]
    >>> s.detections, records[0].phase, records[s.detections[0] + 1].phase
    ([41], 'warmup', 'adapting')
    >>> s.scale, records[4].value, round(records[5].value, 3)
    (1.0, None, -99.308)
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

from .._validation import check_positive_int, check_positive_real
from .protocol import DecisionRule, Schedule, ScheduleRecord
from .streaming import ADWINDetector, PageHinkleyDetector, StreamingDetector

__all__ = ["STREAMING_DETECTORS", "StreamingRule", "StreamingSchedule"]

_MIN_SCALE = 1e-12  # a measured noise scale of 0 (identical returns) is clamped to this


class StreamingRule(DecisionRule):
    """Feed ``value_scale * R_i / σ`` to a fresh streaming detector at each arming; its alarm is the decision.

    Args:
        detector: the :class:`~torchrl_nsd.detection.StreamingDetector` subclass.
        params: its parameters (validated here); default: its defaults.
        scale: the noise scale σ; ``None``: measured from the ``noise_scale`` of the batches
            (the last one given before ī, or the first one from ī on if none was).
        value_scale: the values fed are ``value_scale * mean_return / σ``.
    """

    def __init__(self, detector: type[StreamingDetector] = PageHinkleyDetector, params: dict[str, Any] | None = None,
                 *, scale: float | None = None, value_scale: float = 1.0) -> None:
        if not (isinstance(detector, type) and issubclass(detector, StreamingDetector)):
            raise ValueError(
                f"detector must be a StreamingDetector subclass (PageHinkleyDetector, ADWINDetector), got {detector!r}"
            )
        try:  # validate the parameters now, and keep the wrapper's full set
            self.params = detector(**dict(params or {})).params
        except TypeError as err:
            raise ValueError(f"bad parameters for {detector.__name__}: {err}") from None
        self.detector_cls = detector
        self.name = detector.__name__
        self.scale = None if scale is None else check_positive_real("scale", scale)
        self.value_scale = check_positive_real("value_scale", value_scale)
        self.detector: StreamingDetector | None = None
        self.last_scale: float | None = None  # the noise scale of the last batch before ī
        self._due_scale: float | None = None  # σ of this iteration's value

    def validate_activation(self, activation) -> None:
        if not isinstance(activation, int) or isinstance(activation, bool):
            raise ValueError(f"activation must be an integer >= 0 (a fixed iteration), got {activation!r}")

    def observe(self, schedule: Schedule, i: int, mean_return, noise_scale, arming: bool) -> None:
        scale = self.scale
        if (arming or schedule.armed) and mean_return is not None and scale is None:
            scale = self.last_scale if self.last_scale is not None else noise_scale
            if scale is None:
                raise ValueError(
                    f"iteration {i}: no noise scale to standardise the mean return with: pass scale= to "
                    "the schedule, or noise_scale= (the batch's standard error) to update"
                )
        if i < schedule.activation and noise_scale is not None:
            self.last_scale = noise_scale
        self._due_scale = scale

    def arm(self, schedule: Schedule, i: int) -> None:
        self.detector = self.detector_cls(**self.params)

    def disarm(self, schedule: Schedule, i: int) -> None:
        self.detector = None

    def role(self, schedule: Schedule, i: int) -> str:
        return "feed" if schedule.armed else "idle"

    def decide(self, schedule: Schedule, record: ScheduleRecord, result, skipped: str | None) -> bool:
        """Feed the standardised mean return (none without one); the detector's alarm."""
        if skipped is not None:
            record.skipped = str(skipped)
        if self.detector is None or record.mean_return != record.mean_return:  # nan: no mean return
            return False
        self.scale = self._due_scale
        record.value = self.value_scale * record.mean_return / max(self.scale, _MIN_SCALE)
        return self.detector.update(record.value)

    def state_dict(self, store_fn: Callable[[Any], Any]) -> dict:
        """The rule's state, the river detector's included (a pickle blob: load only trusted state dicts)."""
        return {
            "scale": self.scale,
            "last_scale": self.last_scale,
            "detector": None if self.detector is None else self.detector.state_dict(),
        }

    def load_state_dict(self, state_dict: dict, load_fn: Callable[[Any], Any]) -> None:
        detector = None
        if state_dict["detector"] is not None:
            detector = self.detector_cls(**self.params)
            detector.load_state_dict(state_dict["detector"])
        self.detector = detector
        self.scale = None if state_dict["scale"] is None else float(state_dict["scale"])
        self.last_scale = None if state_dict["last_scale"] is None else float(state_dict["last_scale"])


class StreamingSchedule(Schedule):
    """Arming at ī, standardised feeding, alarm, adaptation trigger and re-arming of a streaming detector.

    A :class:`~torchrl_nsd.detection.protocol.Schedule` with the :class:`StreamingRule`.

    Args:
        detector: the :class:`~torchrl_nsd.detection.StreamingDetector` subclass
            (:class:`~torchrl_nsd.detection.PageHinkleyDetector`,
            :class:`~torchrl_nsd.detection.ADWINDetector`); a fresh one is built at each arming.
        params: its parameters (e.g. a calibrated ``threshold`` / ``delta``); default: its defaults.
        activation: iteration ī at which feeding starts (a fixed iteration).
        rearm_after: iterations of silence after an alarm before a fresh detector is armed.
        scale: the noise scale σ; ``None``: measured from the ``noise_scale`` passed to
            :meth:`update` (the last one given before ī, or the first one from ī on if none was).
        value_scale: the values fed are ``value_scale * mean_return / σ``.
        on_arm: callables ``f(iteration)`` run at each arming (at ī and at each re-arming).
        on_alarm: callables ``f(iteration)`` run after an alarm (the adaptation).
        first_iteration: the iteration of the first batch.
    """

    def __init__(
        self,
        detector: type[StreamingDetector] = PageHinkleyDetector,
        params: dict[str, Any] | None = None,
        *,
        activation: int = 0,
        rearm_after: int = 50,
        scale: float | None = None,
        value_scale: float = 1.0,
        on_arm: list[Callable[[int], Any]] | tuple = (),
        on_alarm: list[Callable[[int], Any]] | tuple = (),
        first_iteration: int = 0,
    ) -> None:
        super().__init__(StreamingRule(detector, params, scale=scale, value_scale=value_scale),
                         activation=activation, rearm_after=rearm_after, on_arm=on_arm, on_alarm=on_alarm,
                         first_iteration=first_iteration)

    @classmethod
    def like(cls, detector: StreamingDetector, **kwargs: Any) -> StreamingSchedule:
        """A schedule building detectors of ``detector``'s class and parameters (``detector`` itself is not fed)."""
        if not isinstance(detector, StreamingDetector):
            raise ValueError(f"expected a StreamingDetector instance, got {detector!r}")
        return cls(type(detector), detector.params, **kwargs)

    # the rule's state, read through the schedule
    detector = property(lambda self: self.rule.detector, doc="The detector being fed (``None`` while not armed).")
    detector_cls = property(lambda self: self.rule.detector_cls, doc="The detector class of each arming.")
    params = property(lambda self: self.rule.params, doc="The detector's parameters.")
    scale = property(lambda self: self.rule.scale, doc="The noise scale σ (given, or measured once armed).")
    value_scale = property(lambda self: self.rule.value_scale, doc="The values fed are ``value_scale * R_i / σ``.")


STREAMING_DETECTORS: dict[str, type[StreamingDetector]] = {"page_hinkley": PageHinkleyDetector, "adwin": ADWINDetector}
"""The streaming detectors by name (``StreamingChangeDetector(detector="adwin")``)."""
