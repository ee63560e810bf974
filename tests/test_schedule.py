"""NSDSchedule: Algorithm 1's schedule (arming, windows, stored batches, CUSUM, alarm, re-arming)."""
from __future__ import annotations

import logging
from types import SimpleNamespace

import pytest

from torchrl_nsd.detection import MIN_EFFECTIVE_SAMPLE_SIZE, NSDSchedule, arl0


def _result(reject, ess=100.0):
    return SimpleNamespace(reject=reject, ess_new=ess, ess_old=ess, pvalue=0.01 if reject else 0.5)


def _drive(s, rejects, ess=100.0):
    """Run the schedule; ``rejects(i)`` is the outcome of the test at iteration i."""
    for _ in range(len(rejects)):
        rec = s.begin_iteration(0.0)
        res = None
        if rec.role == "store":
            s.store(rec.iteration)
        elif rec.role == "test":
            assert s.reference() == rec.iteration - s.window  # the payload stored at i - k
            res = _result(rejects[rec.iteration], ess)
        s.end_iteration(rec, res)
    return s


class TestSchedule:
    def test_roles_store_test_and_alarm(self):
        s = _drive(NSDSchedule(window=2, threshold=2, activation=3, rearm_after=5), [True] * 16)
        roles = [r.role for r in s.history]
        assert roles[:8] == ["idle"] * 3 + ["store", "store", "test", "test", "idle"]
        assert s.detections[0] == 6
        # re-armed 5 iterations after the alarm: store 11, 12, test 13 (alarm needs two rejections)
        assert roles[11:15] == ["store", "store", "test", "test"] and s.detections == [6, 14]

    def test_alarm_drops_every_stored_batch_and_calls_the_adaptation(self):
        calls = []
        s = NSDSchedule(window=3, threshold=1, activation=0, on_alarm=[calls.append], on_arm=[lambda i: calls.append(-i - 1)])
        _drive(s, [True] * 4)
        assert calls == [-1, 3] and s.num_stored == 0 and s.phase == "adapting"

    def test_degenerate_tests_do_not_enter_the_cusum(self, caplog):
        s = NSDSchedule(window=2, threshold=1, activation=0)
        with caplog.at_level(logging.WARNING):
            _drive(s, [True] * 8, ess=MIN_EFFECTIVE_SAMPLE_SIZE / 2)
        assert s.detections == [] and all(r.degenerate for r in s.history if r.role == "test")
        assert "degenerate" in caplog.text

    def test_skipped_tests_do_not_enter_the_cusum_and_no_mean_is_not_a_return(self):
        s = NSDSchedule(window=2, threshold=1, activation=0)
        for _ in range(4):
            rec = s.begin_iteration(None)
            if rec.role == "store":
                s.store(None)
            elif rec.role == "test":
                s.reference()
            s.end_iteration(rec, skipped="too few complete episodes" if rec.role == "test" else None)
        tests = [r for r in s.history if r.role == "test"]
        assert len(tests) == 2 and all(r.skipped and r.degenerate for r in tests)
        assert s.detections == [] and s.returns == [] and s.cusum.statistic == 0

    def test_misuse_raises(self):
        s = NSDSchedule(window=2, activation=1)
        rec = s.begin_iteration(0.0)
        with pytest.raises(RuntimeError, match="not a store"):
            s.store("x")
        s.end_iteration(rec)
        with pytest.raises(ValueError, match="finite"):
            s.begin_iteration(float("nan"))
        for _ in range(2):
            rec = s.begin_iteration(0.0)
            s.store("x")
            s.end_iteration(rec)
        rec = s.begin_iteration(0.0)
        with pytest.raises(ValueError, match="needs its change-test result"):
            s.end_iteration(rec)
        with pytest.raises(ValueError, match="either"):
            NSDSchedule(threshold=3, target_arl0=100)

    def test_auto_activation_waits_for_convergence(self):
        s = NSDSchedule(window=2, activation="auto", convergence_window=4, convergence_rtol=0.01)
        for r in [-500.0, -300.0, -200.0, -100.0, -100.0, -100.0, -100.0, -100.0]:
            rec = s.begin_iteration(r)
            if rec.role == "store":
                s.store(None)
            s.end_iteration(rec, _result(False) if rec.role == "test" else None)
        first_store = next(r.iteration for r in s.history if r.role == "store")
        assert first_store == 6  # the first iteration whose last 4 returns ([-100] * 4) have equal halves

    def test_state_dict_round_trip(self):
        a = _drive(NSDSchedule(window=2, threshold=3, activation=0), [True, False] * 5)
        b = NSDSchedule(window=2, threshold=3, activation=0)
        b.load_state_dict(a.state_dict())
        assert b.state_dict() == a.state_dict()

    @pytest.mark.slow
    def test_false_alarm_rate_matches_arl0(self):
        # H0: every test rejects with probability alpha; mean tests to a false alarm = arl0(K, alpha)
        import random

        K, alpha, rng = 2, 0.2, random.Random(0)
        counts = []
        for _ in range(400):
            s, tests = NSDSchedule(window=2, threshold=K, activation=0), 0
            while not s.detections:
                rec = s.begin_iteration(0.0)
                res = None
                if rec.role == "store":
                    s.store(None)
                elif rec.role == "test":
                    s.reference()
                    tests += 1
                    res = _result(rng.random() < alpha)
                s.end_iteration(rec, res)
            counts.append(tests)
        mean = sum(counts) / len(counts)
        # arl0 counts the tests before the alarm; the alarm's own test is the +1
        assert abs(mean - (arl0(K, alpha) + 1)) < 4 * (sum((c - mean) ** 2 for c in counts) / len(counts)) ** 0.5 / 20
