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

The benchmark's :class:`~torchrl_nsd.experiments.benchmark.StreamingObserver` drives one schedule
per seed, the trainer hook :class:`~torchrl_nsd.hooks.StreamingChangeDetector` one per run.

Examples:
    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> returns = torch.cat([torch.randn(40, generator=g), 6 + torch.randn(40, generator=g)]) - 100
    >>> s = StreamingSchedule(PageHinkleyDetector, {"threshold": 10.0, "min_instances": 5},
    ...                       activation=5, rearm_after=10)
    >>> records = [s.update(r, noise_scale=1.0) for r in returns.tolist()]
    >>> s.detections, records[0]["phase"], records[s.detections[0] + 1]["phase"]
    ([41], 'warmup', 'adapting')
    >>> s.scale, records[4]["value"], round(records[5]["value"], 3)
    (1.0, None, -99.308)
"""
from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

from .._validation import check_positive_int, check_positive_real
from .streaming import ADWINDetector, PageHinkleyDetector, StreamingDetector

__all__ = ["STREAMING_DETECTORS", "StreamingSchedule"]

logger = logging.getLogger(__name__)

_MIN_SCALE = 1e-12  # a measured noise scale of 0 (identical returns) is clamped to this


def _finite_or_none(name: str, value, *, minimum: float | None = None) -> float | None:
    if value is None:
        return None
    value = float(value)
    if not math.isfinite(value) or (minimum is not None and value < minimum):
        raise ValueError(f"{name} must be a finite number{'' if minimum is None else f' >= {minimum:g}'}, got {value!r}")
    return value


class StreamingSchedule:
    """Arming at ī, standardised feeding, alarm, adaptation trigger and re-arming of a streaming detector.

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
    ) -> None:
        if not (isinstance(detector, type) and issubclass(detector, StreamingDetector)):
            raise ValueError(
                f"detector must be a StreamingDetector subclass (PageHinkleyDetector, ADWINDetector), got {detector!r}"
            )
        try:  # validate the parameters now, and keep the wrapper's full set
            self.params = detector(**dict(params or {})).params
        except TypeError as err:
            raise ValueError(f"bad parameters for {detector.__name__}: {err}") from None
        if not isinstance(activation, int) or isinstance(activation, bool):
            raise ValueError(f"activation must be an integer >= 0 (a fixed iteration), got {activation!r}")
        for name, cbs in (("on_arm", on_arm), ("on_alarm", on_alarm)):
            if isinstance(cbs, str) or not all(callable(cb) for cb in cbs):
                raise ValueError(f"{name} must be a list of callables, got {cbs!r}")
        self.detector_cls = detector
        self.activation = check_positive_int("activation", activation, minimum=0)
        self.rearm_after = check_positive_int("rearm_after", rearm_after)
        self.scale = None if scale is None else check_positive_real("scale", scale)
        self.value_scale = check_positive_real("value_scale", value_scale)
        self.on_arm, self.on_alarm = list(on_arm), list(on_alarm)
        self.detector: StreamingDetector | None = None
        self.iteration = 0
        self.resume = self.activation  # next iteration at which a fresh detector is armed
        self.detections: list[int] = []
        self.history: list[dict] = []
        self.armed_once = False
        self._last_scale: float | None = None

    @classmethod
    def like(cls, detector: StreamingDetector, **kwargs: Any) -> StreamingSchedule:
        """A schedule building detectors of ``detector``'s class and parameters (``detector`` itself is not fed)."""
        if not isinstance(detector, StreamingDetector):
            raise ValueError(f"expected a StreamingDetector instance, got {detector!r}")
        return cls(type(detector), detector.params, **kwargs)

    @property
    def armed(self) -> bool:
        return self.detector is not None

    @property
    def phase(self) -> str:
        """``"warmup"`` (never armed), ``"armed"`` or ``"adapting"`` (silent after an alarm)."""
        return "armed" if self.armed else ("adapting" if self.armed_once else "warmup")

    def _arm(self, i: int) -> None:
        self.detector = self.detector_cls(**self.params)
        self.armed_once = True
        logger.info("%s armed at iteration %d", self.detector_cls.__name__, i)
        for cb in self.on_arm:
            cb(i)

    def update(self, mean_return: float | None, noise_scale: float | None = None, *, skipped: str | None = None) -> dict:
        """One iteration: arm if due, feed the standardised mean return, and on an alarm adapt.

        Args:
            mean_return: the batch's mean return; ``None`` when the batch has none (nothing is fed).
            noise_scale: the standard error of that mean (the spread of the per-episode returns
                over ``sqrt(n)``); only read to measure σ, when ``scale`` was not given.
            skipped: why there is no mean return (kept in the record).

        Returns:
            The iteration's record: ``iteration``, ``mean_return``, ``value`` (the value fed,
            or ``None``), ``alarm``, ``phase`` (after the iteration), and ``skipped`` if given.
        """
        mean_return = _finite_or_none("mean_return", mean_return)
        noise_scale = _finite_or_none("noise_scale", noise_scale, minimum=0.0)
        i = self.iteration
        arming = self.detector is None and i >= self.resume
        scale = self.scale
        if (arming or self.detector is not None) and mean_return is not None and scale is None:
            scale = self._last_scale if self._last_scale is not None else noise_scale
            if scale is None:
                raise ValueError(
                    f"iteration {i}: no noise scale to standardise the mean return with: pass scale= to "
                    "the schedule, or noise_scale= (the batch's standard error) to update"
                )
        if i < self.activation and noise_scale is not None:
            self._last_scale = noise_scale
        if arming:
            self._arm(i)
        value, alarm = None, False
        if self.detector is not None and mean_return is not None:
            self.scale = scale
            value = self.value_scale * mean_return / max(scale, _MIN_SCALE)
            alarm = self.detector.update(value)
        if alarm:
            self.detections.append(i)
            self.detector, self.resume = None, i + self.rearm_after
            logger.info("%s: change detected at iteration %d", self.detector_cls.__name__, i)
            for cb in self.on_alarm:
                cb(i)
        record = {"iteration": i, "mean_return": mean_return, "value": value, "alarm": alarm, "phase": self.phase}
        if skipped is not None:
            record["skipped"] = str(skipped)
        self.history.append(record)
        self.iteration += 1
        return record

    # -- checkpointing ---------------------------------------------------------------
    def state_dict(self) -> dict:
        """Plain state, the river detector's included (a pickle blob: load only trusted state dicts)."""
        return {
            "iteration": self.iteration,
            "resume": self.resume,
            "scale": self.scale,
            "last_scale": self._last_scale,
            "detector": None if self.detector is None else self.detector.state_dict(),
            "detections": list(self.detections),
            "history": [dict(r) for r in self.history],
            "armed_once": self.armed_once,
        }

    def load_state_dict(self, state_dict: dict) -> None:
        """Restore :meth:`state_dict` into a schedule built with the same detector class and parameters."""
        detector = None
        if state_dict["detector"] is not None:
            detector = self.detector_cls(**self.params)
            detector.load_state_dict(state_dict["detector"])
        self.detector = detector
        self.iteration = int(state_dict["iteration"])
        self.resume = int(state_dict["resume"])
        self.scale = None if state_dict["scale"] is None else float(state_dict["scale"])
        self._last_scale = None if state_dict["last_scale"] is None else float(state_dict["last_scale"])
        self.detections = [int(d) for d in state_dict["detections"]]
        self.history = [dict(r) for r in state_dict["history"]]
        self.armed_once = bool(state_dict["armed_once"])


STREAMING_DETECTORS: dict[str, type[StreamingDetector]] = {"page_hinkley": PageHinkleyDetector, "adwin": ADWINDetector}
"""The streaming detectors by name (``StreamingChangeDetector(detector="adwin")``)."""
