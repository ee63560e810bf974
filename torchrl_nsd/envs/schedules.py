"""Drift schedules: maps from a clock value to the magnitude of a non-stationarity.

A schedule is a callable :class:`torch.nn.Module` ``t -> nu(t)``: ``t`` is a clock
value (a learning iteration, an env step or an episode index; a Python number or a
tensor of them) and the result is a floating tensor of the same shape. The paper's
perturbation (Section 6, Eq. 29) is :class:`ClampedRamp`; :class:`Step`,
:class:`Sinusoid`, :class:`RandomWalk` and :class:`Constant` cover the other usual
kinds of drift (abrupt faults, seasonality, ageing sensors). Schedules compose
with ``+`` into a :class:`SumSchedule`.

Parameters are registered buffers, so a schedule survives ``state_dict`` /
``load_state_dict``, ``.to()`` and checkpoints, and travels with the
:class:`~torchrl_nsd.envs.drift.DriftTransform` that owns it.
"""
from __future__ import annotations

import math
from numbers import Real

import torch
from torch import nn

from torchrl_nsd._validation import check_positive_int, check_positive_real, check_seed

__all__ = [
    "Schedule",
    "SumSchedule",
    "ClampedRamp",
    "Step",
    "Sinusoid",
    "RandomWalk",
    "Constant",
]


def _check_finite_real(name: str, value) -> float:
    """``value`` must be a finite real number of any sign."""
    if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(float(value)):
        raise ValueError(f"{name} must be a finite real number, got {value!r}")
    return float(value)


def _fmt(value: torch.Tensor) -> str:
    """Formats a 0-d buffer for ``__repr__`` (integers without a trailing ``.0``)."""
    v = value.item()
    if isinstance(v, float) and v.is_integer():
        return str(int(v))
    return f"{v:g}"


class Schedule(nn.Module):
    """Base class of drift schedules ``t -> nu(t)``.

    Subclasses implement :meth:`_value`, which receives the clock as a ``float64``
    tensor on the schedule's device. :meth:`forward` takes care of the conversion and
    returns a tensor of the default floating dtype with the shape of ``t``.

    Schedules add up: ``a + b`` is a :class:`SumSchedule`, and ``sum([a, b, c])``
    works too.

    Examples:
        >>> import torch
        >>> from torchrl_nsd.envs import ClampedRamp, Step
        >>> nu = ClampedRamp(onset=2, slope=0.5, duration=2) + Step(onset=5, magnitude=1.0)
        >>> nu(torch.arange(7))
        tensor([0.0000, 0.0000, 0.0000, 0.5000, 1.0000, 2.0000, 2.0000])
    """

    def _device(self) -> torch.device:
        for buffer in self.buffers():
            return buffer.device
        return torch.device("cpu")

    def forward(self, t) -> torch.Tensor:
        """Evaluates the schedule.

        Args:
            t: a clock value (``int`` or ``float``) or a tensor of them.

        Returns:
            ``nu(t)`` as a tensor of the default floating dtype with ``t``'s shape.
        """
        t = torch.as_tensor(t, device=self._device())
        if t.is_complex() or t.dtype == torch.bool:
            raise ValueError(f"the clock must be real numbers, got dtype {t.dtype}")
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise ValueError("the clock contains NaN or inf values")
        return self._value(t.to(torch.float64)).to(torch.get_default_dtype())

    def _value(self, t: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def __add__(self, other) -> SumSchedule:
        if not isinstance(other, Schedule):
            return NotImplemented
        return SumSchedule(self, other)

    def __radd__(self, other) -> Schedule:
        # lets the builtin ``sum`` (which starts from 0) combine schedules
        if isinstance(other, Real) and not isinstance(other, bool) and other == 0:
            return self
        return NotImplemented


class SumSchedule(Schedule):
    """Pointwise sum of schedules, ``nu(t) = sum_j nu_j(t)``.

    Nested sums are flattened, so ``(a + b) + c`` holds three terms.

    Args:
        *schedules: at least one :class:`Schedule`.

    Examples:
        >>> from torchrl_nsd.envs import Constant, Step, SumSchedule
        >>> nu = SumSchedule(Constant(1.0), Step(onset=3, magnitude=2.0))
        >>> nu(3)
        tensor(3.)
        >>> nu
        Constant(value=1) + Step(onset=3, magnitude=2)
    """

    def __init__(self, *schedules: Schedule):
        super().__init__()
        if not schedules:
            raise ValueError("SumSchedule needs at least one schedule")
        terms = []
        for j, schedule in enumerate(schedules):
            if not isinstance(schedule, Schedule):
                raise ValueError(
                    f"schedules[{j}] must be a Schedule, got {type(schedule).__name__}"
                )
            terms.extend(schedule.terms if isinstance(schedule, SumSchedule) else [schedule])
        self.terms = nn.ModuleList(terms)

    def _device(self) -> torch.device:
        return self.terms[0]._device()

    def _value(self, t: torch.Tensor) -> torch.Tensor:
        total = torch.zeros_like(t)
        for term in self.terms:
            total = total + term._value(t)
        return total

    def __repr__(self) -> str:
        return " + ".join(repr(term) for term in self.terms)


class ClampedRamp(Schedule):
    """The paper's additive clamped ramp ``nu`` (Section 6, Eq. 29).

    .. math::

        \\nu(t) = \\begin{cases} 0 & t < i^* \\\\ e\\,(t - i^*) & 0 \\le t - i^* \\le c \\\\
        e\\,c & t - i^* > c \\end{cases}

    with ``i* = onset``, ``e = slope`` (the speed of the anomaly) and ``c = duration``
    (the length of its transient). The paper uses ``(e, c) in {(0.2, 20), (0.2, 10),
    (0.15, 30)}`` with ``i* in {200, 300}`` on Pendulum and ``(0.09, 15)`` with
    ``i* = 100`` on Mountain Car.

    Args:
        onset: ``i*``, first clock value of the ramp (``>= 0``); ``nu(onset) = 0``.
        slope: ``e``, increase of ``nu`` per clock tick (any sign).
        duration: ``c``, number of ticks of the transient (``>= 0``); ``duration = 0``
            gives ``nu = 0`` everywhere.

    Examples:
        >>> from torchrl_nsd.envs import ClampedRamp
        >>> nu = ClampedRamp(onset=300, slope=0.2, duration=20)
        >>> nu(torch.tensor([0, 299, 300, 301, 320, 400]))
        tensor([0.0000, 0.0000, 0.0000, 0.2000, 4.0000, 4.0000])
    """

    def __init__(self, onset: float, slope: float, duration: float):
        super().__init__()
        onset = check_positive_real("onset", onset, allow_zero=True)
        slope = _check_finite_real("slope", slope)
        duration = check_positive_real("duration", duration, allow_zero=True)
        if not math.isfinite(slope * duration):
            raise ValueError(f"the plateau slope * duration must be finite, got {slope!r} * {duration!r}")
        self.register_buffer("onset", torch.tensor(onset, dtype=torch.float64))
        self.register_buffer("slope", torch.tensor(slope, dtype=torch.float64))
        self.register_buffer("duration", torch.tensor(duration, dtype=torch.float64))

    def _value(self, t: torch.Tensor) -> torch.Tensor:
        # Eq. 29: e * (i - i*) while 0 <= i - i* <= c, e * c afterwards, 0 before i*.
        elapsed = torch.minimum(torch.clamp(t - self.onset, min=0.0), self.duration)
        return self.slope * elapsed

    def extra_repr(self) -> str:
        return (
            f"onset={_fmt(self.onset)}, slope={_fmt(self.slope)}, "
            f"duration={_fmt(self.duration)}"
        )


class Step(Schedule):
    """Abrupt change: ``nu(t) = magnitude`` for ``t >= onset``, ``0`` before.

    Args:
        onset: first clock value with the change (``>= 0``).
        magnitude: size of the jump (any sign).

    Examples:
        >>> from torchrl_nsd.envs import Step
        >>> Step(onset=2, magnitude=-1.5)(torch.arange(4))
        tensor([ 0.0000,  0.0000, -1.5000, -1.5000])
    """

    def __init__(self, onset: float, magnitude: float):
        super().__init__()
        onset = check_positive_real("onset", onset, allow_zero=True)
        magnitude = _check_finite_real("magnitude", magnitude)
        self.register_buffer("onset", torch.tensor(onset, dtype=torch.float64))
        self.register_buffer("magnitude", torch.tensor(magnitude, dtype=torch.float64))

    def _value(self, t: torch.Tensor) -> torch.Tensor:
        return torch.where(t >= self.onset, self.magnitude, torch.zeros_like(t))

    def extra_repr(self) -> str:
        return f"onset={_fmt(self.onset)}, magnitude={_fmt(self.magnitude)}"


class Sinusoid(Schedule):
    """Periodic drift ``nu(t) = A sin(2 pi (t - onset) / period + phase)`` from ``onset`` on.

    ``nu(t) = 0`` for ``t < onset`` (with ``phase != 0`` the drift jumps at ``onset``).

    Args:
        amplitude: ``A`` (any sign).
        period: period in clock ticks (``> 0``).
        phase: phase in radians at ``t = onset``. Default: ``0.0``.
        onset: first clock value of the oscillation (``>= 0``). Default: ``0``.

    Examples:
        >>> from torchrl_nsd.envs import Sinusoid
        >>> Sinusoid(amplitude=2.0, period=4)(torch.arange(5)).round(decimals=4)
        tensor([ 0.,  2.,  0., -2., -0.])
    """

    def __init__(self, amplitude: float, period: float, phase: float = 0.0, onset: float = 0):
        super().__init__()
        amplitude = _check_finite_real("amplitude", amplitude)
        period = check_positive_real("period", period)
        phase = _check_finite_real("phase", phase)
        onset = check_positive_real("onset", onset, allow_zero=True)
        self.register_buffer("amplitude", torch.tensor(amplitude, dtype=torch.float64))
        self.register_buffer("period", torch.tensor(period, dtype=torch.float64))
        self.register_buffer("phase", torch.tensor(phase, dtype=torch.float64))
        self.register_buffer("onset", torch.tensor(onset, dtype=torch.float64))

    def _value(self, t: torch.Tensor) -> torch.Tensor:
        wave = self.amplitude * torch.sin(2 * math.pi * (t - self.onset) / self.period + self.phase)
        return torch.where(t >= self.onset, wave, torch.zeros_like(t))

    def extra_repr(self) -> str:
        return (
            f"amplitude={_fmt(self.amplitude)}, period={_fmt(self.period)}, "
            f"phase={_fmt(self.phase)}, onset={_fmt(self.onset)}"
        )


class RandomWalk(Schedule):
    """Seeded Gaussian random walk started at ``onset``.

    .. math::

        \\nu(t) = \\sigma \\sum_{k=1}^{\\lfloor t \\rfloor - t_0} \\xi_k, \\qquad
        \\xi_k \\overset{iid}{\\sim} \\mathcal{N}(0, 1),

    with ``sigma = scale`` and ``t0 = onset`` (``nu(t) = 0`` for ``t <= onset``).
    The increments ``xi`` are drawn from a :class:`torch.Generator` seeded with
    ``seed`` in fixed blocks of :attr:`block_size`, and their cumulative sums are
    cached lazily up to the largest clock requested so far: ``nu`` is a deterministic
    function of ``(seed, t)``, whatever the order of the calls. The cache is not part
    of the ``state_dict`` (it is rebuilt from ``seed``) and is dropped by
    ``load_state_dict``. Clocks beyond ``onset +`` :attr:`max_elapsed` (2**26 ticks, a
    512 MB cache) raise a :class:`ValueError`.

    Args:
        scale: ``sigma``, standard deviation of one increment (``>= 0``).
        seed: seed of the increments (integer ``>= 0``).
        onset: clock value where the walk starts (integer ``>= 0``). Default: ``0``.

    Examples:
        >>> from torchrl_nsd.envs import RandomWalk
        >>> nu = RandomWalk(scale=0.1, seed=0)
        >>> late_first = nu(torch.tensor([10, 3]))
        >>> bool((RandomWalk(scale=0.1, seed=0)(torch.tensor([3, 10])) == late_first.flip(0)).all())
        True
        >>> float(nu(0))
        0.0
    """

    block_size = 1024
    #: Largest elapsed clock ``t - onset`` supported (the cached path is 8 bytes per tick).
    max_elapsed = 2**26

    def __init__(self, scale: float, seed: int, onset: int = 0):
        super().__init__()
        scale = check_positive_real("scale", scale, allow_zero=True)
        seed = check_seed("seed", seed)
        onset = check_positive_int("onset", onset, minimum=0)
        if onset > 2**62:  # onset + the clock must fit in int64
            raise ValueError(f"onset must be at most 2**62, got {onset!r}")
        self.register_buffer("scale", torch.tensor(scale, dtype=torch.float64))
        self.register_buffer("seed", torch.tensor(seed, dtype=torch.int64))
        self.register_buffer("onset", torch.tensor(onset, dtype=torch.int64))
        # _path[k] = xi_1 + ... + xi_k (unit scale), k = 0 .. len - 1
        self.register_buffer("_path", torch.zeros(1, dtype=torch.float64), persistent=False)
        self._generator: torch.Generator | None = None
        self.register_load_state_dict_post_hook(RandomWalk._drop_cache)

    @staticmethod
    def _drop_cache(module: RandomWalk, incompatible_keys) -> None:
        module._path = torch.zeros(1, dtype=torch.float64, device=module._path.device)
        module._generator = None

    def _extend(self, length: int) -> None:
        """Grows the cached path to at least ``length`` entries, block by block."""
        if self._generator is None:
            self._generator = torch.Generator().manual_seed(int(self.seed))
            self._path = torch.zeros(1, dtype=torch.float64, device=self._path.device)
        blocks = []
        have = self._path.numel()
        while have < length:
            blocks.append(torch.randn(self.block_size, generator=self._generator, dtype=torch.float64))
            have += self.block_size
        if blocks:
            steps = torch.cat(blocks).to(self._path.device)
            tail = self._path[-1] + torch.cumsum(steps, 0)
            self._path = torch.cat([self._path, tail])

    def _value(self, t: torch.Tensor) -> torch.Tensor:
        elapsed = torch.clamp(torch.floor(t) - self.onset, min=0)
        if elapsed.numel() and float(elapsed.max()) > self.max_elapsed:
            raise ValueError(
                f"RandomWalk supports clocks up to onset + {self.max_elapsed}, got {float(t.max()):g}"
            )
        elapsed = elapsed.long()
        if elapsed.numel():
            self._extend(int(elapsed.max()) + 1)
        return self.scale * self._path[elapsed]

    def extra_repr(self) -> str:
        return f"scale={_fmt(self.scale)}, seed={int(self.seed)}, onset={int(self.onset)}"


class Constant(Schedule):
    """Time-invariant offset ``nu(t) = value`` (a bias present from the start).

    Args:
        value: the offset (any sign).

    Examples:
        >>> from torchrl_nsd.envs import Constant
        >>> Constant(0.5)(torch.zeros(2, 2))
        tensor([[0.5000, 0.5000],
                [0.5000, 0.5000]])
    """

    def __init__(self, value: float):
        super().__init__()
        value = _check_finite_real("value", value)
        self.register_buffer("value", torch.tensor(value, dtype=torch.float64))

    def _value(self, t: torch.Tensor) -> torch.Tensor:
        return self.value.expand_as(t).clone()

    def extra_repr(self) -> str:
        return f"value={_fmt(self.value)}"
