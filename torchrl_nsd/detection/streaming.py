"""Baseline change detectors on a stream of per-iteration scalars: Page–Hinkley and ADWIN.

NSD-RL (Section 5) feeds the outcomes of a two-batch test to a windowed CUSUM. The
classic alternatives watch one number per iteration, typically the mean return of the
batch, with a generic streaming change detector. :class:`PageHinkleyDetector` and
:class:`ADWINDetector` wrap ``river.drift.PageHinkley`` and ``river.drift.ADWIN``
(`river <https://riverml.xyz>`_, not re-implemented here) behind one small interface,
:class:`StreamingDetector`:

* ``update(value) -> bool``: feed one value, True when it raises an alarm. After an
  alarm the river detector restarts from scratch at the next value (river's behaviour,
  and that of :class:`~torchrl_nsd.detection.WindowedCUSUM`, whose statistic restarts at 0);
* ``reset()``, ``n_seen``, ``alarms``, ``state_dict()`` / ``load_state_dict()``;
* ``calibrate(target_arl0, ...)`` / ``from_arl0(target_arl0, ...)``: choose the detector's
  sensitivity (Page–Hinkley ``threshold``, ADWIN ``delta``) so that its average run length
  on a stationary stream reaches ``target_arl0`` values, by seeded simulation.

The calibration is only as good as its noise model: it simulates i.i.d. Gaussian values of a
user-given scale, or i.i.d. resamples of a user-given stationary reference stream (e.g. the
mean returns of a run without drift); autocorrelated or drifting-while-learning streams have
a different false-alarm rate. Both detectors are shift-invariant, so only the spread matters.
The target is counted in values fed, i.e. iterations: NSD-RL's ARL0 (:func:`arl0`) counts
*tests*, and its windows test ``k`` of every ``2k`` iterations, so an ARL0 of ``A`` tests is
about ``2 A`` iterations.

river is an optional dependency: ``pip install torchrl_nsd[baselines]``.
"""
from __future__ import annotations

import math
import pickle
from dataclasses import dataclass
from numbers import Real
from typing import Any, ClassVar

import torch

from torchrl_nsd._validation import (
    check_choice,
    check_positive_int,
    check_positive_real,
    check_probability,
    check_seed,
)

__all__ = ["ADWINDetector", "CalibrationResult", "PageHinkleyDetector", "StreamingDetector"]

# Largest number of bracket expansions of :meth:`StreamingDetector.calibrate`.
_MAX_EXPANSIONS = 60


def _river_drift():
    """``river.drift``, imported on first use so that the core library does not need river."""
    try:
        from river import drift
    except ImportError as err:  # pragma: no cover - exercised only without river
        raise ImportError(
            "the streaming baseline detectors need river: pip install torchrl_nsd[baselines]"
        ) from err
    return drift


def _check_forgetting_factor(alpha) -> float:
    if isinstance(alpha, bool) or not isinstance(alpha, Real) or not 0.0 < float(alpha) <= 1.0:
        raise ValueError(f"alpha must be a number in (0, 1], got {alpha!r}")
    return float(alpha)


def _as_value(value) -> float:
    """``value`` (a real number or a one-element tensor) as a finite float."""
    if isinstance(value, torch.Tensor):
        if value.numel() != 1 or value.is_complex():
            raise ValueError(f"value must be a real scalar, got a tensor of shape {tuple(value.shape)}")
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(float(value)):
        raise ValueError(f"value must be a finite real number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class CalibrationResult:
    """Outcome of :meth:`StreamingDetector.calibrate`.

    Attributes:
        detector: a fresh detector built with the calibrated parameter.
        parameter: name of the calibrated parameter (``"threshold"`` or ``"delta"``).
        value: its calibrated value: the least sensitive end of the final bisection bracket,
            whose estimated ARL0 is at least the target.
        arl0: estimated average run length (values fed until an alarm) at ``value``.
        arl0_stderr: its standard error, ``arl0 / sqrt(alarms)`` (exponential run lengths).
        target: the requested ARL0.
        num_streams: number of simulated stationary streams.
        horizon: length of each stream; runs without an alarm are censored there.
        censored: number of streams without an alarm at ``value``.
        evaluations: number of parameter values simulated.
    """

    detector: StreamingDetector
    parameter: str
    value: float
    arl0: float
    arl0_stderr: float
    target: float
    num_streams: int
    horizon: int
    censored: int
    evaluations: int


class _Streams:
    """Seeded stationary streams, generated chunk by chunk and identically on every pass."""

    def __init__(self, num_streams: int, horizon: int, chunk: int, seed: int, scale, reference):
        base = torch.Generator().manual_seed(seed)
        self.seeds = torch.randint(2**62, (num_streams,), generator=base, device=base.device).tolist()
        self.horizon, self.chunk, self.scale, self.reference = horizon, chunk, scale, reference

    def __iter__(self):
        for seed in self.seeds:
            yield self._stream(seed)

    def _stream(self, seed: int):
        gen = torch.Generator().manual_seed(seed)
        for start in range(0, self.horizon, self.chunk):
            size = min(self.chunk, self.horizon - start)
            if self.reference is None:
                values = torch.randn(size, generator=gen, dtype=torch.float64, device=gen.device) * self.scale
            else:
                idx = torch.randint(self.reference.numel(), (size,), generator=gen, device=gen.device)
                values = self.reference[idx]
            yield from values.tolist()


class StreamingDetector:
    """Common interface of the river-backed change detectors on a scalar stream.

    Subclasses set :attr:`river_name` (the class in ``river.drift``), :attr:`sensitivity`
    (the parameter :meth:`calibrate` tunes, searched in a log scale) and its starting value.
    """

    river_name: ClassVar[str]
    sensitivity: ClassVar[str]
    #: bounds of the search variable ``u`` (the parameter stays finite and valid inside)
    _search_range: ClassVar[tuple[float, float]] = (-700.0, 700.0)

    def __init__(self, **params: Any) -> None:
        self._params = dict(params)
        self._detector = self._build(self._params)
        self._n_seen = 0
        self._alarms: list[int] = []

    @classmethod
    def _build(cls, params: dict[str, Any]):
        return getattr(_river_drift(), cls.river_name)(**params)

    # calibration search variable u: parameter = exp(_direction * u), and the ARL0 grows with u
    _direction: ClassVar[float] = 1.0

    @classmethod
    def _to_param(cls, u: float) -> float:
        return math.exp(cls._direction * u)

    @classmethod
    def _initial_value(cls, scale: float) -> float:  # starting point of the bracket search
        raise NotImplementedError

    # -- streaming interface ---------------------------------------------------------------
    @property
    def params(self) -> dict[str, Any]:
        """The parameters of the wrapped river detector (a copy)."""
        return dict(self._params)

    @property
    def detector(self):
        """The wrapped river detector (read it; feed values through :meth:`update`)."""
        return self._detector

    @property
    def n_seen(self) -> int:
        """Number of values fed since construction or the last :meth:`reset`."""
        return self._n_seen

    @property
    def alarms(self) -> tuple[int, ...]:
        """0-based positions (since the last :meth:`reset`) of the values that raised an alarm."""
        return tuple(self._alarms)

    def update(self, value) -> bool:
        """Feed one value (e.g. the mean return of an iteration); True if it raises an alarm."""
        self._detector.update(_as_value(value))
        self._n_seen += 1
        alarm = bool(self._detector.drift_detected)
        if alarm:
            self._alarms.append(self._n_seen - 1)
        return alarm

    def update_many(self, values) -> list[int]:
        """Feed a sequence of values in order; return the positions (in ``values``) of the alarms."""
        return [i for i, value in enumerate(values) if self.update(value)]

    def reset(self) -> None:
        """Forget every value seen: a fresh river detector with the same parameters."""
        self._detector = self._build(self._params)
        self._n_seen = 0
        self._alarms = []

    def state_dict(self) -> dict[str, Any]:
        """A snapshot of the detector: parameters, counters and the pickled river object.

        The ``"detector"`` entry is a ``pickle`` blob: load only state dicts you trust.
        """
        return {
            "class": type(self).__name__,
            "params": dict(self._params),
            "detector": pickle.dumps(self._detector),
            "n_seen": self._n_seen,
            "alarms": list(self._alarms),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore a snapshot of :meth:`state_dict` taken from a detector of the same class and parameters."""
        if state_dict.get("class") != type(self).__name__:
            raise ValueError(f"state_dict is from a {state_dict.get('class')!r}, not a {type(self).__name__}")
        if state_dict.get("params") != self._params:
            raise ValueError(
                f"state_dict parameters {state_dict.get('params')!r} differ from this detector's {self._params!r}"
            )
        detector = pickle.loads(state_dict["detector"])
        if type(detector).__name__ != self.river_name:
            raise ValueError(f"state_dict holds a {type(detector).__name__}, not a river {self.river_name}")
        self._detector = detector
        self._n_seen = int(state_dict["n_seen"])
        self._alarms = [int(i) for i in state_dict["alarms"]]

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self._params.items())
        return f"{type(self).__name__}({params})"

    # -- calibration -----------------------------------------------------------------------
    @classmethod
    def calibrate(
        cls,
        target_arl0: float,
        *,
        noise_scale: float | None = None,
        reference=None,
        num_streams: int = 64,
        horizon: int | None = None,
        max_iter: int = 30,
        rtol: float = 1e-3,
        seed: int = 0,
        **params: Any,
    ) -> CalibrationResult:
        """Tune :attr:`sensitivity` so the average run length on a stationary stream reaches ``target_arl0``.

        Simulates ``num_streams`` seeded stationary streams (the same ones for every candidate
        value, so the estimated ARL0 is monotone in the parameter), brackets the target by
        doubling steps in a log scale of the parameter, then bisects. The ARL0 of a candidate
        is the censored-exponential estimate ``sum(min(RL, horizon)) / alarms`` (the sample
        mean of the run lengths when every stream alarms). Runtime is bounded by about
        ``(expansions + max_iter) * num_streams * horizon`` river updates (~1 µs each).

        Args:
            target_arl0: desired expected number of values (iterations) until a false alarm.
            noise_scale: standard deviation of the i.i.d. Gaussian noise model.
            reference: alternatively, a 1-D stationary reference stream (>= 2 values), resampled
                i.i.d. with replacement. Give exactly one of ``noise_scale`` and ``reference``.
            num_streams: simulated streams per candidate value.
            horizon: length of each stream (default ``ceil(5 * target_arl0)``).
            max_iter: bisection steps at most.
            rtol: stop when the bracket's relative width in the parameter is below this.
            seed: seed of the simulated streams.
            **params: the other parameters of the detector, held fixed.

        Returns:
            A :class:`CalibrationResult` whose ``detector`` is ready to use.
        """
        target = check_positive_real("target_arl0", target_arl0)
        num_streams = check_positive_int("num_streams", num_streams)
        horizon = math.ceil(5 * target) if horizon is None else check_positive_int("horizon", horizon)
        max_iter = check_positive_int("max_iter", max_iter)
        rtol = check_probability("rtol", rtol)
        seed = check_seed("seed", seed)
        if cls.sensitivity in params:
            raise ValueError(f"{cls.sensitivity} is what calibrate chooses: do not pass it")
        if (noise_scale is None) == (reference is None):
            raise ValueError("give exactly one of noise_scale and reference")
        if reference is not None:
            # the simulation runs on CPU, with CPU generators
            reference = torch.as_tensor(reference, dtype=torch.float64, device="cpu").flatten()
            if reference.numel() < 2 or not bool(reference.isfinite().all()):
                raise ValueError("reference must hold at least 2 finite values")
            scale = float(reference.std())
        else:
            scale = check_positive_real("noise_scale", noise_scale)
        streams = _Streams(num_streams, horizon, min(horizon, max(256, math.ceil(target))),
                           seed, scale, reference)
        evaluations = 0

        def estimate(u: float) -> tuple[float, int]:
            nonlocal evaluations
            evaluations += 1
            # every parameter of the wrapper (its defaults may differ from river's)
            full = cls(**params, **{cls.sensitivity: cls._to_param(u)}).params
            total, alarms = 0, 0
            for stream in streams:
                det = cls._build(full)
                length = horizon
                for i, value in enumerate(stream):
                    det.update(value)
                    if det.drift_detected:
                        length, alarms = i + 1, alarms + 1
                        break
                total += length
            return (total / alarms if alarms else math.inf), alarms

        lo, hi = cls._search_range
        lo_est = hi_est = None
        u, step = cls._direction * math.log(cls._initial_value(scale)), math.log(2.0)
        for _ in range(_MAX_EXPANSIONS):  # bracket: ARL0(lo) < target <= ARL0(hi)
            u = min(max(u, lo), hi)
            est = estimate(u)
            at_bound = u in (lo, hi)
            if est[0] >= target:
                hi, hi_est, u = u, est, u - step
            else:
                lo, lo_est, u = u, est, u + step
            step *= 2
            if (hi_est is not None and lo_est is not None) or at_bound:
                break
        if hi_est is None:
            raise ValueError(f"calibrate: no {cls.sensitivity} reaches an ARL0 of {target:g} within the horizon")
        if lo_est is None:
            raise ValueError(
                f"calibrate: every {cls.sensitivity} gives an ARL0 of at least {target:g} on this noise "
                "model: the detector cannot alarm that early (its warm-up, min_instances or "
                "grace_period, is too long, or, for ADWIN, the noise is small against its "
                "range-based bound)"
            )
        for _ in range(max_iter):
            a, b = cls._to_param(lo), cls._to_param(hi)
            if abs(a - b) <= rtol * max(abs(a), abs(b)):
                break
            mid = 0.5 * (lo + hi)
            mid_est = estimate(mid)
            if mid_est[0] >= target:
                hi, hi_est = mid, mid_est
            else:
                lo = mid
        value = cls._to_param(hi)
        arl, alarms = hi_est
        return CalibrationResult(
            detector=cls(**params, **{cls.sensitivity: value}),
            parameter=cls.sensitivity,
            value=value,
            arl0=arl,
            arl0_stderr=arl / math.sqrt(alarms) if alarms else math.inf,
            target=target,
            num_streams=num_streams,
            horizon=horizon,
            censored=num_streams - alarms,
            evaluations=evaluations,
        )

    @classmethod
    def from_arl0(cls, target_arl0: float, **kwargs: Any) -> StreamingDetector:
        """The detector of :meth:`calibrate` (same arguments), without the diagnostics."""
        return cls.calibrate(target_arl0, **kwargs).detector


class PageHinkleyDetector(StreamingDetector):
    """Page–Hinkley test on a scalar stream (``river.drift.PageHinkley``), two-sided by default.

    The cumulative deviation of each value from the running mean, minus (plus) the tolerance
    ``delta``, is compared with its running minimum (maximum); an alarm is raised when the gap
    exceeds ``threshold`` (Page, 1954). Both ``threshold`` and ``delta`` are in the units of
    the values (returns): calibrate ``threshold`` with :meth:`calibrate` for the noise level.

    Args:
        threshold: alarm threshold λ (river's default 50).
        delta: magnitude of changes tolerated (river's default 0.005).
        min_instances: values seen before any alarm (river's default 30).
        alpha: forgetting factor of the cumulative sums (river's default ``1 - 1e-4``).
        mode: ``"both"`` (default: a drop or a rise of the return), ``"up"`` or ``"down"``.

    >>> det = PageHinkleyDetector(threshold=20.0, delta=0.5, min_instances=10)
    >>> g = torch.Generator().manual_seed(0)
    >>> stream = torch.cat([torch.randn(100, generator=g), 5 + torch.randn(100, generator=g)])
    >>> det.update_many(stream)
    [104]
    >>> det.n_seen, det.alarms
    (200, (104,))
    """

    river_name = "PageHinkley"
    sensitivity = "threshold"

    def __init__(
        self,
        threshold: float = 50.0,
        *,
        delta: float = 0.005,
        min_instances: int = 30,
        alpha: float = 1 - 0.0001,
        mode: str = "both",
    ) -> None:
        super().__init__(
            threshold=check_positive_real("threshold", threshold),
            delta=check_positive_real("delta", delta, allow_zero=True),
            min_instances=check_positive_int("min_instances", min_instances),
            alpha=_check_forgetting_factor(alpha),
            mode=check_choice("mode", mode, ("both", "up", "down")),
        )

    @classmethod
    def _initial_value(cls, scale: float) -> float:
        return 10.0 * scale


class ADWINDetector(StreamingDetector):
    """ADWIN adaptive windowing (``river.drift.ADWIN``, Bifet & Gavaldà 2007) on a scalar stream.

    Keeps a variable-length window of recent values and raises an alarm when two sub-windows
    have significantly different means at confidence ``delta``; detects a drop or a rise.

    Args:
        delta: significance value in (0, 1); smaller means fewer false alarms (river's default 0.002).
        clock: check for a change every ``clock`` values. Default 1, not river's 32 (meant for
            fast streams): one value per RL iteration is a short stream, and 32 would add up
            to 31 iterations of delay.
        max_buckets: buckets of each size kept before merging (river's default 5).
        min_window_length: smallest sub-window compared (river's default 5).
        grace_period: values seen before any alarm (river's default 10).

    >>> det = ADWINDetector(delta=0.002)
    >>> g = torch.Generator().manual_seed(0)
    >>> stream = torch.cat([torch.randn(100, generator=g), 3 + torch.randn(100, generator=g)])
    >>> det.update_many(stream)
    [110]
    """

    river_name = "ADWIN"
    sensitivity = "delta"
    _search_range = (1e-9, 700.0)  # of u = -log(delta): the ARL0 grows with u
    _direction = -1.0

    def __init__(
        self,
        delta: float = 0.002,
        *,
        clock: int = 1,
        max_buckets: int = 5,
        min_window_length: int = 5,
        grace_period: int = 10,
    ) -> None:
        super().__init__(
            delta=check_probability("delta", delta),
            clock=check_positive_int("clock", clock),
            max_buckets=check_positive_int("max_buckets", max_buckets),
            min_window_length=check_positive_int("min_window_length", min_window_length),
            grace_period=check_positive_int("grace_period", grace_period),
        )

    @classmethod
    def _initial_value(cls, scale: float) -> float:
        return 0.002

