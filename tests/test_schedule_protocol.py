"""The schedule protocol: one state machine, one record, one checkpoint shape, one driver."""
from __future__ import annotations

import math
import pickle
from types import SimpleNamespace

import pytest

from torchrl_nsd.detection import (
    NSDSchedule,
    PageHinkleyDetector,
    ScheduleDriver,
    ScheduleRecord,
    SkippedTest,
    StreamingSchedule,
)


def _result(reject: bool):
    return SimpleNamespace(reject=reject, ess_new=50.0, ess_old=50.0, pvalue=0.01 if reject else 0.5)


def _manual(schedules, iterations, reject):
    """The two-phase loop written out by hand, schedule by schedule (the driver's oracle)."""
    refs = [[] for _ in schedules]
    for i in range(iterations):
        for j, s in enumerate(schedules):
            rec = s.begin_iteration(-100.0 - j)
            res = None
            if rec.role == "store":
                s.store((j, i))
            elif rec.role == "test":
                refs[j].append(s.reference())
                res = _result(reject(j, i))
            s.end_iteration(rec, res)
    return refs


class TestScheduleDriver:
    def test_matches_the_hand_written_loop(self):
        kw = dict(window=2, threshold=2, activation=1, rearm_after=3)
        reject = lambda j, i: (i + j) % 3 != 0  # noqa: E731
        by_hand = [NSDSchedule(**kw) for _ in range(3)]
        refs_by_hand = _manual(by_hand, 14, reject)
        driven = [NSDSchedule(**kw) for _ in range(3)]
        seen = [[] for _ in driven]
        calls = []

        def test(indices, references, records):
            calls.append(list(indices))
            for j, ref, rec in zip(indices, references, records):
                assert rec.role == "test" and rec.iteration == driven[j].iteration
                seen[j].append(ref)
            return [_result(reject(j, rec.iteration)) for j, rec in zip(indices, records)]

        for i in range(14):
            driver = ScheduleDriver(driven)
            driver.step([-100.0 - j for j in range(3)], payload=lambda j: (j, i), test=test)
        assert [s.history for s in driven] == [s.history for s in by_hand]
        assert seen == refs_by_hand and [s.detections for s in driven] == [s.detections for s in by_hand]
        assert calls[0] == [0, 1, 2]  # the testing schedules come in one call

    def test_none_entries_and_skips(self):
        scheds = [NSDSchedule(window=2, threshold=1, activation=0), None]
        driver = ScheduleDriver(scheds)
        out = []
        for _ in range(4):
            out.append(driver.step([-1.0, -1.0], payload=lambda j: "D",
                                   test=lambda idx, refs, recs: [SkippedTest("no episodes")]))
        assert all(o[1] is None for o in out)
        tests = [r for r in scheds[0].history if r.role == "test"]
        assert len(tests) == 2 and all(r.skipped == "no episodes" and r.degenerate and r.m == 0 for r in tests)
        assert scheds[0].detections == []  # K = 1: one counted rejection would have been an alarm

    def test_bad_use(self):
        driver = ScheduleDriver([NSDSchedule(window=2, activation=0)])
        with pytest.raises(ValueError, match="payload"):
            driver.step([-1.0])
        driver = ScheduleDriver([NSDSchedule(window=2, activation=0)])
        for _ in range(2):
            driver.step([-1.0], payload=lambda j: "D")
        with pytest.raises(ValueError, match="1 testing"):
            driver.step([-1.0], test=lambda idx, refs, recs: [])
        with pytest.raises(ValueError, match="Schedule"):
            ScheduleDriver(["nope"])


class TestOneRecordOneCheckpoint:
    def test_no_episode_is_nan_under_both_rules(self):
        nsd = NSDSchedule(window=2, activation=5)
        rec = nsd.end_iteration(nsd.begin_iteration(None))
        stream = StreamingSchedule(PageHinkleyDetector, scale=1.0)
        srec = stream.update(None, skipped="none")
        assert type(rec) is type(srec) is ScheduleRecord
        assert math.isnan(rec.mean_return) and math.isnan(srec.mean_return)
        assert srec.value is None and srec.role == "feed" and rec.role == "idle" and rec.m == 0 and srec.m is None

    def test_record_round_trip_and_nan_equality(self):
        rec = ScheduleRecord(iteration=3, role="test", mean_return=math.nan, pvalue=0.2, m=1)
        back = ScheduleRecord.from_dict(pickle.loads(pickle.dumps(rec.to_dict())))
        assert back == rec and back is not rec and back.mean_return is not rec.mean_return
        assert back != ScheduleRecord(iteration=3, role="test", mean_return=-1.0, pvalue=0.2, m=1)
        assert set(rec.to_dict()) == {"iteration", "role", "phase", "mean_return", "alarm", "m", "value", "half",
                                      "pvalue", "statistic", "reject", "ess", "estimate_new", "estimate_old",
                                      "degenerate", "skipped", "insufficient", "episodes", "episodes_old", "lr"}

    def test_same_checkpoint_shape(self):
        nsd, stream = NSDSchedule(window=2, activation=0), StreamingSchedule(PageHinkleyDetector, scale=1.0)
        nsd.end_iteration(nsd.begin_iteration(-1.0))
        stream.update(-1.0)
        a, b = nsd.state_dict(), stream.state_dict()
        assert set(a) == set(b) == {"iteration", "armed", "armed_once", "detections", "history", "returns", "rule"}
        assert a["history"][0].keys() == b["history"][0].keys()

    def test_first_iteration(self):
        s = NSDSchedule(window=2, activation=4, first_iteration=3)
        roles = [s.end_iteration(s.begin_iteration(-1.0)).role for _ in range(2)]
        assert s.history[0].iteration == 3 and roles == ["idle", "store"]
