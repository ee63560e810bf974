"""StreamingSchedule (detection/streaming_schedule.py): Page–Hinkley / ADWIN armed at ī, fed a
standardised mean-return stream, silent ``rearm_after`` iterations after an alarm; and the
benchmark's StreamingObserver, which drives one schedule per seed, against its former code."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch
from river.drift import ADWIN, PageHinkley

from torchrl_nsd.detection import ADWINDetector, PageHinkleyDetector, StreamingSchedule
from torchrl_nsd.engines import SeedBatchedRunner
from torchrl_nsd.experiments.benchmark import StreamingObserver
from torchrl_nsd.experiments.benchmark.observers import batch_noise_scale

sys.path.insert(0, str(Path(__file__).parent))
from test_benchmark import SEEDS, _cfg  # noqa: E402  (the benchmark's tiny configs)

PH = dict(threshold=2.0, delta=0.005, min_instances=3, alpha=1 - 1e-4, mode="both")
PH_SENSITIVE = dict(threshold=1.0, delta=0.005, min_instances=2)
ADWIN_SENSITIVE = dict(delta=0.99, grace_period=2, min_window_length=1)


class _OldStreamingObserver:
    """The StreamingObserver as it was before it drove a StreamingSchedule (the oracle)."""

    def __init__(self, detector_cls, params, *, name, value_scale=1.0):
        self.detector_cls, self.params, self.name, self.value_scale = detector_cls, dict(params), name, float(value_scale)

    def bind(self, runner):
        cfg, n = runner.cfg, runner.num_seeds
        self.activation, self.rearm_after = cfg.activation, cfg.rearm_after
        self.detectors = [None] * n
        self.resume = [self.activation] * n
        self.scale = None
        self._last_scale = None
        self.values = [[] for _ in range(n)]
        self._alarms = [[] for _ in range(n)]

    def on_iteration(self, runner, batch):
        i, n = runner.iteration, len(self.detectors)
        if i < self.activation:
            self._last_scale = batch_noise_scale(batch)[:n]
            return
        if self.scale is None:
            self.scale = self._last_scale if self._last_scale is not None else batch_noise_scale(batch)[:n]
        returns = [state.returns[-1] for state in runner.states]
        for j in range(n):
            if i < self.resume[j]:
                continue
            if self.detectors[j] is None:
                self.detectors[j] = self.detector_cls(**self.params)
            value = self.value_scale * returns[j] / max(float(self.scale[j]), 1e-12)
            self.values[j].append(value)
            if self.detectors[j].update(value):
                self._alarms[j].append(i)
                self.detectors[j], self.resume[j] = None, i + self.rearm_after

    def alarms(self):
        return [list(a) for a in self._alarms]


def _observers(cls):
    return [cls(PageHinkleyDetector, PH, name="ph"), cls(PageHinkleyDetector, PH_SENSITIVE, name="ph2", value_scale=2.0),
            cls(ADWINDetector, ADWIN_SENSITIVE, name="adwin")]


@pytest.mark.parametrize("activation", [6, 0])
def test_observer_alarms_identical_to_its_former_code(activation):
    # the oracle is the former code run on the same batches (no hard-coded alarm lists: the
    # batches themselves depend on the CPU's roundings, see tests/test_reproduction_bitwise.py)
    old, new = _observers(_OldStreamingObserver), _observers(StreamingObserver)
    SeedBatchedRunner(_cfg(activation=activation), SEEDS, observers=old + new).run()
    for o, n in zip(old, new):
        assert n.alarms() == o.alarms(), n.name
        assert n.values == o.values
        assert sum(len(a) for a in n.alarms()) >= 2  # re-arming is exercised
    assert all(len(a) >= 2 for a in new[1].alarms())


def _stream(seed=0, n=120, onset=40, shift=4.0, noise=3.0, offset=-50.0):
    """Mean returns with a step up at ``onset`` and back down at ``2 * onset``, and their standard errors."""
    g = torch.Generator().manual_seed(seed)
    means = offset + noise * torch.randn(n, generator=g, dtype=torch.float64)
    means[onset:2 * onset] += shift * noise
    sems = noise * (1 + 0.1 * torch.rand(n, generator=g, dtype=torch.float64))
    return means.tolist(), sems.tolist()


def _by_hand(river_cls, params, means, sems, *, activation, rearm_after, value_scale=1.0):
    """river's detector run by hand on the standardised stream, with the re-arming rule."""
    scale = sems[activation - 1] if activation > 0 else sems[0]
    det, alarms, resume = None, [], activation
    for i in range(activation, len(means)):
        if i < resume:
            continue
        det = det or river_cls(**params)
        det.update(value_scale * means[i] / scale)
        if det.drift_detected:
            alarms.append(i)
            det, resume = None, i + rearm_after
    return alarms


@pytest.mark.parametrize("wrapper, river_cls, params", [
    (PageHinkleyDetector, PageHinkley, dict(threshold=8.0, delta=0.005, min_instances=5, alpha=1 - 1e-4, mode="both")),
    (ADWINDetector, ADWIN, dict(delta=0.05, clock=1, max_buckets=5, min_window_length=5, grace_period=10)),
])
@pytest.mark.parametrize("activation", [0, 7])
def test_schedule_equals_river_by_hand(wrapper, river_cls, params, activation):
    means, sems = _stream(seed=activation)
    on_arm, on_alarm = [], []
    sched = StreamingSchedule(wrapper, params, activation=activation, rearm_after=9, value_scale=1.5,
                              on_arm=[on_arm.append], on_alarm=[on_alarm.append])
    records = [sched.update(m, noise_scale=s) for m, s in zip(means, sems)]
    expected = _by_hand(river_cls, params, means, sems, activation=activation, rearm_after=9, value_scale=1.5)
    assert sched.detections == on_alarm == expected
    assert len(expected) >= 2 and any(i >= 40 for i in expected)
    assert on_arm == [activation] + [i + 9 for i in expected if i + 9 < len(means)]
    assert [r.iteration for r in records if r.alarm] == expected
    assert all(r.value is None for r in records[:activation])
    assert sched.scale == (sems[activation - 1] if activation else sems[0])
    assert records == sched.history


def test_given_scale_and_phases():
    means, _ = _stream(n=40, onset=20, shift=6.0)
    sched = StreamingSchedule(PageHinkleyDetector, PH, activation=3, rearm_after=5, scale=3.0)
    phases = [sched.update(m).phase for m in means]
    first = sched.detections[0]
    assert phases[:3] == ["warmup"] * 3 and phases[3:first] == ["armed"] * (first - 3)
    assert phases[first:first + 5] == ["adapting"] * 5 and phases[first + 5] == "armed"
    assert sched.history[4].value == pytest.approx(means[4] / 3.0)


def test_skipped_iterations_feed_nothing_and_the_scale_is_the_last_one_given():
    sched = StreamingSchedule(PageHinkleyDetector, PH, activation=3)
    sched.update(1.0, noise_scale=2.0)
    sched.update(None, skipped="too few complete episodes")
    rec = sched.update(None)
    assert rec.value is None and sched.history[1].skipped == "too few complete episodes"
    rec = sched.update(10.0, noise_scale=7.0)  # the last scale before ī = 3 was iteration 0's
    assert sched.scale == 2.0 and rec.value == 5.0 and sched.detector.n_seen == 1


def test_state_dict_round_trip_continues_identically():
    means, sems = _stream(seed=3)
    a = StreamingSchedule(PageHinkleyDetector, PH, activation=4, rearm_after=6)
    for m, s in zip(means[:50], sems[:50]):
        a.update(m, noise_scale=s)
    b = StreamingSchedule(PageHinkleyDetector, PH, activation=4, rearm_after=6)
    b.load_state_dict(a.state_dict())
    for m, s in zip(means[50:], sems[50:]):
        assert a.update(m, noise_scale=s) == b.update(m, noise_scale=s)
    assert a.history == b.history and a.detections == b.detections and a.detections


@pytest.mark.parametrize("kw, match", [
    (dict(detector=int), "StreamingDetector"),
    (dict(activation=-1), "activation"),
    (dict(activation="auto"), "activation"),
    (dict(rearm_after=0), "rearm_after"),
    (dict(scale=0.0), "scale"),
    (dict(value_scale=math.inf), "value_scale"),
    (dict(on_alarm=[3]), "on_alarm"),
    (dict(params={"nope": 1}), "nope"),
])
def test_bad_arguments(kw, match):
    kw = {"detector": PageHinkleyDetector, **kw}
    with pytest.raises((ValueError, TypeError), match=match):
        StreamingSchedule(kw.pop("detector"), kw.pop("params", None), **kw)


def test_bad_updates():
    sched = StreamingSchedule(PageHinkleyDetector, activation=0)
    with pytest.raises(ValueError, match="noise scale"):
        sched.update(1.0)  # no scale given, none measured
    with pytest.raises(ValueError, match="mean_return"):
        sched.update(math.nan, noise_scale=1.0)
    with pytest.raises(ValueError, match="noise_scale"):
        sched.update(1.0, noise_scale=-1.0)
