"""Tests of the drift schedules (Section 6, Eq. 29) against hand-computed values."""
from __future__ import annotations

import io
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_nsd.envs import (
    ClampedRamp,
    Constant,
    RandomWalk,
    Schedule,
    Sinusoid,
    Step,
    SumSchedule,
)


def _roundtrip(module: torch.nn.Module, fresh: torch.nn.Module) -> torch.nn.Module:
    buffer = io.BytesIO()
    torch.save(module.state_dict(), buffer)
    buffer.seek(0)
    fresh.load_state_dict(torch.load(buffer))
    return fresh


class TestClampedRamp:
    # Eq. 29 with the paper's configurations, values written out by hand
    @pytest.mark.parametrize(
        "onset, slope, duration, t, expected",
        [
            (300, 0.2, 20, [0, 299, 300, 301, 310, 320, 321, 499], [0, 0, 0, 0.2, 2.0, 4.0, 4.0, 4.0]),
            (200, 0.2, 10, [199, 200, 205, 210, 211], [0, 0, 1.0, 2.0, 2.0]),
            (300, 0.15, 30, [300, 301, 330, 331], [0, 0.15, 4.5, 4.5]),
            (100, 0.09, 15, [99, 100, 101, 115, 116], [0, 0, 0.09, 1.35, 1.35]),
            (0, -1.0, 3, [0, 1, 2, 3, 4], [0, -1, -2, -3, -3]),
            (5, 2.0, 0, [4, 5, 6, 100], [0, 0, 0, 0]),
        ],
    )
    def test_values(self, onset, slope, duration, t, expected):
        nu = ClampedRamp(onset=onset, slope=slope, duration=duration)
        out = nu(torch.tensor(t))
        assert out.dtype == torch.get_default_dtype()
        torch.testing.assert_close(out, torch.tensor(expected, dtype=out.dtype))

    @pytest.mark.parametrize("t", [0, 7, 12, 40])
    def test_python_int_gives_scalar(self, t):
        out = ClampedRamp(onset=10, slope=0.5, duration=4)(t)
        assert out.shape == ()
        assert float(out) == pytest.approx(0.5 * min(max(t - 10, 0), 4))

    @given(
        onset=st.integers(0, 50),
        slope=st.floats(-5, 5, allow_nan=False),
        duration=st.integers(0, 50),
        t=st.integers(0, 200),
    )
    @settings(max_examples=60, deadline=None)
    def test_matches_eq29_cases(self, onset, slope, duration, t):
        # Eq. 29 literally: 0 before i*, e (i - i*) while i - i* <= c, e c afterwards
        if t < onset:
            expected = 0.0
        elif t - onset <= duration:
            expected = slope * (t - onset)
        else:
            expected = slope * duration
        out = ClampedRamp(onset, slope, duration)(t)
        assert float(out) == pytest.approx(expected, rel=1e-6, abs=1e-5)

    @pytest.mark.parametrize(
        "kwargs",
        [
            dict(onset=0, slope=1.0, duration=-1),
            dict(onset=-1, slope=1.0, duration=3),
            dict(onset=0, slope=float("nan"), duration=3),
            dict(onset=0, slope=1.0, duration=float("inf")),
            dict(onset=True, slope=1.0, duration=3),
            dict(onset=0, slope="fast", duration=3),
        ],
    )
    def test_rejects_bad_arguments(self, kwargs):
        with pytest.raises(ValueError):
            ClampedRamp(**kwargs)


class TestStep:
    @pytest.mark.parametrize("onset, magnitude", [(0, 1.0), (3, -2.5), (10, 0.0)])
    def test_values(self, onset, magnitude):
        t = torch.arange(15)
        expected = torch.where(t >= onset, magnitude, 0.0)
        torch.testing.assert_close(Step(onset, magnitude)(t), expected)

    @pytest.mark.parametrize("kwargs", [dict(onset=-2, magnitude=1.0), dict(onset=0, magnitude=math.inf)])
    def test_rejects_bad_arguments(self, kwargs):
        with pytest.raises(ValueError):
            Step(**kwargs)


class TestSinusoid:
    def test_quarter_period_values(self):
        nu = Sinusoid(amplitude=3.0, period=8, onset=2)
        out = nu(torch.tensor([0, 1, 2, 4, 6, 8, 10]))
        torch.testing.assert_close(out, torch.tensor([0.0, 0.0, 0.0, 3.0, 0.0, -3.0, 0.0]), atol=1e-6, rtol=0)

    @pytest.mark.parametrize("phase", [0.0, math.pi / 2, -1.0])
    def test_phase(self, phase):
        nu = Sinusoid(amplitude=1.5, period=5.0, phase=phase)
        t = torch.arange(12)
        expected = 1.5 * torch.sin(2 * math.pi * t.double() / 5.0 + phase)
        torch.testing.assert_close(nu(t), expected.float(), atol=1e-6, rtol=0)

    @pytest.mark.parametrize("kwargs", [dict(amplitude=1.0, period=0), dict(amplitude=1.0, period=-3), dict(amplitude=1.0, period=2, onset=-1)])
    def test_rejects_bad_arguments(self, kwargs):
        with pytest.raises(ValueError):
            Sinusoid(**kwargs)


class TestRandomWalk:
    @pytest.mark.parametrize("seed", [0, 7])
    def test_is_cumulative_sum_of_seeded_gaussians(self, seed):
        nu = RandomWalk(scale=0.5, seed=seed)
        xi = torch.randn(RandomWalk.block_size, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        expected = 0.5 * torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(xi, 0)])[:50]
        torch.testing.assert_close(nu(torch.arange(50)), expected.float())

    @pytest.mark.parametrize("order", [[3000, 5, 1500], [5, 1500, 3000], [1500, 3000, 5]])
    def test_order_of_calls_does_not_matter(self, order):
        reference = RandomWalk(scale=1.0, seed=3)(torch.tensor([5, 1500, 3000]))
        nu = RandomWalk(scale=1.0, seed=3)
        values = {t: float(nu(t)) for t in order}
        assert [values[5], values[1500], values[3000]] == reference.tolist()

    def test_onset_and_seeds(self):
        walk = RandomWalk(scale=1.0, seed=1)
        late = RandomWalk(scale=1.0, seed=1, onset=10)
        t = torch.arange(30)
        assert (late(t[:11]) == 0).all()
        torch.testing.assert_close(late(t[10:]), walk(t[:20]))
        assert not torch.equal(walk(t), RandomWalk(scale=1.0, seed=2)(t))

    def test_state_dict_roundtrip_rebuilds_cache(self):
        source = RandomWalk(scale=0.3, seed=11)
        target = RandomWalk(scale=1.0, seed=0)
        target(100)  # fill the cache with the wrong seed
        assert "_path" not in source.state_dict()
        _roundtrip(source, target)
        torch.testing.assert_close(target(torch.arange(100)), source(torch.arange(100)))

    @pytest.mark.parametrize("kwargs", [dict(scale=-1.0, seed=0), dict(scale=1.0, seed=-1), dict(scale=1.0, seed=0, onset=1.5)])
    def test_rejects_bad_arguments(self, kwargs):
        with pytest.raises(ValueError):
            RandomWalk(**kwargs)


class TestConstant:
    @pytest.mark.parametrize("value", [0.0, -0.7, 3.0])
    def test_values(self, value):
        torch.testing.assert_close(Constant(value)(torch.arange(4)), torch.full((4,), value))


class TestSumSchedule:
    def test_plus_operator_sums_pointwise(self):
        ramp, step = ClampedRamp(2, 1.0, 3), Step(4, 10.0)
        nu = ramp + step
        assert isinstance(nu, SumSchedule)
        t = torch.arange(8)
        torch.testing.assert_close(nu(t), ramp(t) + step(t))
        torch.testing.assert_close(nu(t), torch.tensor([0.0, 0, 0, 1, 12, 13, 13, 13]))

    def test_flattens_and_builtin_sum(self):
        terms = [Constant(1.0), Step(1, 1.0), ClampedRamp(0, 1.0, 2)]
        nested = (terms[0] + terms[1]) + terms[2]
        assert len(nested.terms) == 3
        assert len(sum(terms).terms) == 3
        torch.testing.assert_close(sum(terms)(torch.arange(4)), torch.tensor([1.0, 3, 4, 4]))

    def test_rejects_non_schedules(self):
        with pytest.raises(ValueError):
            SumSchedule(Constant(1.0), lambda t: t)
        with pytest.raises(ValueError):
            SumSchedule()
        with pytest.raises(TypeError):
            Constant(1.0) + 2.0


class TestScheduleModule:
    @pytest.mark.parametrize(
        "make",
        [
            lambda: ClampedRamp(3, 0.2, 20),
            lambda: Step(2, 1.0),
            lambda: Sinusoid(1.0, 6.0, phase=0.3, onset=1),
            lambda: RandomWalk(0.1, seed=5, onset=2),
            lambda: Constant(2.0),
            lambda: ClampedRamp(3, 0.2, 20) + Sinusoid(0.5, 4.0),
        ],
    )
    def test_state_dict_roundtrip_and_to(self, make):
        schedule = make()
        assert isinstance(schedule, Schedule)
        t = torch.arange(40)
        copy = _roundtrip(schedule, make())
        torch.testing.assert_close(copy(t), schedule(t))
        moved = make().to(torch.float32)  # a dtype cast of the buffers keeps the values
        torch.testing.assert_close(moved(t), schedule(t), atol=1e-5, rtol=1e-5)

    def test_load_state_dict_changes_parameters(self):
        target = ClampedRamp(0, 1.0, 1)
        _roundtrip(ClampedRamp(300, 0.2, 20), target)
        assert float(target(320)) == pytest.approx(4.0)

    @pytest.mark.parametrize(
        "schedule, text",
        [
            (ClampedRamp(300, 0.2, 20), "ClampedRamp(onset=300, slope=0.2, duration=20)"),
            (Step(5, -1.5), "Step(onset=5, magnitude=-1.5)"),
            (RandomWalk(0.1, seed=3), "RandomWalk(scale=0.1, seed=3, onset=0)"),
            (Constant(1.0) + Step(3, 2.0), "Constant(value=1) + Step(onset=3, magnitude=2)"),
        ],
    )
    def test_repr(self, schedule, text):
        assert repr(schedule) == text

    @pytest.mark.parametrize("shape", [(), (3,), (2, 4)])
    def test_output_shape_follows_clock(self, shape):
        t = torch.randint(0, 50, shape, generator=torch.Generator().manual_seed(0))
        for schedule in (ClampedRamp(3, 0.2, 20), RandomWalk(1.0, seed=0), Constant(1.0) + Step(1, 1.0)):
            assert schedule(t).shape == shape
