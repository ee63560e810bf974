"""Page–Hinkley and ADWIN baselines (torchrl_nsd/detection/streaming.py) against river itself."""
from __future__ import annotations

import math
import pickle
import sys

import pytest
import torch

drift = pytest.importorskip("river.drift")

from torchrl_nsd.detection.streaming import ADWINDetector, PageHinkleyDetector  # noqa: E402

PH_PARAMS = dict(threshold=15.0, delta=0.05, min_instances=20, alpha=1 - 1e-4)
ADWIN_PARAMS = dict(delta=0.01, max_buckets=5, min_window_length=5, grace_period=10)


def _stream(seed: int, segments=((0.0, 150), (3.0, 150), (-1.0, 150), (2.0, 150))) -> list[float]:
    """Piecewise-constant mean plus unit Gaussian noise, seeded."""
    g = torch.Generator().manual_seed(seed)
    return torch.cat([mean + torch.randn(n, generator=g, dtype=torch.float64) for mean, n in segments]).tolist()


def _oracle(river_detector, values) -> list[int]:
    """Positions where river's own object, fed directly, flags a drift."""
    alarms = []
    for i, v in enumerate(values):
        river_detector.update(v)
        if river_detector.drift_detected:
            alarms.append(i)
    return alarms


def _river_ph(mode="both"):
    return drift.PageHinkley(**PH_PARAMS, mode=mode)


def _river_adwin():
    return drift.ADWIN(**ADWIN_PARAMS, clock=1)


CASES = [
    (lambda: PageHinkleyDetector(**PH_PARAMS), _river_ph),
    (lambda: ADWINDetector(**ADWIN_PARAMS), _river_adwin),
]


@pytest.mark.parametrize("make, make_river", CASES, ids=["page-hinkley", "adwin"])
def test_alarms_match_river(make, make_river):
    det = make()
    for seed in (0, 1, 2):
        values = _stream(seed)
        expected = _oracle(make_river(), values)
        assert len(expected) >= 2  # several shifts, several alarms: the restart after an alarm is exercised
        assert det.update_many(values) == expected
        assert det.alarms == tuple(expected) and det.n_seen == len(values)
        det.reset()  # after a reset: the same alarms as a fresh river object
        assert det.n_seen == 0 and det.alarms == ()


@pytest.mark.parametrize("make, make_river", CASES, ids=["page-hinkley", "adwin"])
def test_reset_mid_stream_and_update_types(make, make_river):
    det = make()
    values = _stream(3)
    det.update_many(values[:200])
    det.reset()
    rest = values[200:]
    expected = _oracle(make_river(), rest)
    got = [i for i, v in enumerate(rest) if det.update(torch.tensor(v) if i % 2 else v)]
    assert got == expected and len(expected) >= 1


@pytest.mark.parametrize("make, make_river", CASES, ids=["page-hinkley", "adwin"])
def test_state_dict_round_trip(make, make_river):
    values = _stream(4)
    det = make()
    det.update_many(values[:250])
    state = pickle.loads(pickle.dumps(det.state_dict()))  # survives serialisation (torch.save pickles)
    restored = make()
    restored.load_state_dict(state)
    assert restored.n_seen == 250 and restored.alarms == det.alarms
    tail = values[250:]
    assert restored.update_many(tail) == det.update_many(tail)
    assert list(det.alarms) == _oracle(make_river(), values)
    with pytest.raises(ValueError, match="parameters"):
        other = type(det)(**{**det.params, det.sensitivity: det.params[det.sensitivity] / 2})
        other.load_state_dict(state)
    with pytest.raises(ValueError, match="state_dict is from"):
        (ADWINDetector() if isinstance(det, PageHinkleyDetector) else PageHinkleyDetector()).load_state_dict(state)


def test_page_hinkley_is_two_sided_by_default():
    drop = _stream(5, segments=((0.0, 200), (-3.0, 100)))
    assert PageHinkleyDetector(**PH_PARAMS).update_many(drop)  # a drop of the return is caught
    assert PageHinkleyDetector(**PH_PARAMS, mode="up").update_many(drop) == _oracle(_river_ph("up"), drop)
    assert PageHinkleyDetector(**PH_PARAMS).params["mode"] == "both"


@pytest.mark.parametrize(
    "make", [lambda: PageHinkleyDetector(40.0, delta=0.05), lambda: ADWINDetector(0.002)], ids=["page-hinkley", "adwin"]
)
@pytest.mark.parametrize("shift", [2.0, -2.0])
def test_mean_shift_detected(make, shift):
    delays = []
    for seed in range(20):
        values = _stream(seed, segments=((0.0, 200), (shift, 200)))
        det = make()
        pre = det.update_many(values[:200])
        post = [i for i, v in enumerate(values[200:]) if det.update(v)]
        assert not pre  # no false alarm before the change at these sensitivities
        assert post, f"shift {shift} missed (seed {seed})"
        delays.append(post[0] + 1)
    assert sum(delays) / len(delays) < 40, delays


def _validate(det, scale: float, num_streams: int, seed: int) -> tuple[float, float]:
    """Mean run length of ``det``'s configuration on fresh Gaussian streams, and its standard error."""
    lengths = []
    g = torch.Generator().manual_seed(seed)
    for _ in range(num_streams):
        det.reset()
        n = 0
        while True:
            values = (torch.randn(1000, generator=g, dtype=torch.float64) * scale).tolist()
            hit = det.update_many(values)
            if hit:
                lengths.append(n + hit[0] + 1)
                break
            n += len(values)
    t = torch.tensor(lengths, dtype=torch.float64)
    return float(t.mean()), float(t.std() / math.sqrt(len(t)))


@pytest.mark.parametrize(
    "cls, target, scale", [(PageHinkleyDetector, 200, 1.0), (ADWINDetector, 300, 10.0)], ids=["page-hinkley", "adwin"]
)
def test_calibration_reaches_target_arl0(cls, target, scale):
    res = cls.calibrate(target, noise_scale=scale, num_streams=200, seed=0)
    assert res.parameter == cls.sensitivity and res.detector.params[cls.sensitivity] == res.value
    assert res.arl0 >= target and res.arl0 < 1.1 * target  # the bisection lands on the target
    assert res.censored <= 2
    mean, se = _validate(res.detector, scale, num_streams=400, seed=12345)
    tol = 3.5 * math.hypot(se, res.arl0_stderr)
    assert abs(mean - target) < tol, (mean, se, res)


def test_calibration_on_reference_stream_and_scale():
    g = torch.Generator().manual_seed(7)
    reference = 5.0 + 2.0 * torch.randn(2000, generator=g, dtype=torch.float64)
    res = PageHinkleyDetector.calibrate(150, reference=reference, num_streams=100, delta=0.01)
    assert res.arl0 >= 150 and res.detector.params["delta"] == 0.01
    again = PageHinkleyDetector.calibrate(150, reference=reference.tolist(), num_streams=100, delta=0.01)
    assert again.value == res.value  # seeded: reproducible
    on_noise = PageHinkleyDetector.calibrate(150, noise_scale=2.0, num_streams=100, delta=0.01)
    assert 0.7 < res.value / on_noise.value < 1.4  # i.i.d. resampling of N(5, 2²) ≈ N(0, 2²) noise
    lower = PageHinkleyDetector.calibrate(50, noise_scale=2.0, num_streams=100, delta=0.01)
    assert lower.value < on_noise.value


def test_calibration_errors():
    with pytest.raises(ValueError, match="exactly one"):
        PageHinkleyDetector.calibrate(100)
    with pytest.raises(ValueError, match="exactly one"):
        PageHinkleyDetector.calibrate(100, noise_scale=1.0, reference=[1.0, 2.0])
    with pytest.raises(ValueError, match="calibrate chooses"):
        PageHinkleyDetector.calibrate(100, noise_scale=1.0, threshold=3.0)
    with pytest.raises(ValueError, match="target_arl0"):
        ADWINDetector.calibrate(-1, noise_scale=1.0)
    # ADWIN's range-based bound: unit noise cannot give a false alarm every 200 values
    with pytest.raises(ValueError, match="every delta"):
        ADWINDetector.calibrate(200, noise_scale=1.0, num_streams=20)
    # Page-Hinkley cannot alarm before min_instances values
    with pytest.raises(ValueError, match="every threshold"):
        PageHinkleyDetector.calibrate(20, noise_scale=1.0, num_streams=20, min_instances=30)


def test_invalid_values_and_parameters():
    det = PageHinkleyDetector()
    for bad in (float("nan"), float("inf"), True, "1.0", torch.ones(2)):
        with pytest.raises(ValueError):
            det.update(bad)
    assert det.n_seen == 0
    with pytest.raises(ValueError, match="mode"):
        PageHinkleyDetector(mode="sideways")
    with pytest.raises(ValueError, match="delta"):
        ADWINDetector(delta=1.0)
    with pytest.raises(ValueError, match="threshold"):
        PageHinkleyDetector(threshold=0.0)


def test_missing_river_message(monkeypatch):
    monkeypatch.setitem(sys.modules, "river", None)
    with pytest.raises(ImportError, match=r"pip install torchrl_nsd\[baselines\]"):
        PageHinkleyDetector()
