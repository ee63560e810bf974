"""Tests of the windowed CUSUM and its run-length formulas (paper Eq. 25-27).

Oracles: a table of precomputed ARL0 values and delays (ARL0_TABLE), the
paper's matrix formula of Eq. 27 solved with numpy, and seeded Monte Carlo.
"""
from __future__ import annotations

import copy
import math
from fractions import Fraction

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_nsd.detection import WindowedCUSUM, arl0, expected_delay, threshold_for_arl0

# Notes, section 2: expected tests to a false alarm (alarm at m >= K).
ARL0_TABLE = {
    (1, 0.01): 100, (1, 0.05): 20, (1, 0.1): 10,
    (2, 0.01): 10_100, (2, 0.05): 420, (2, 0.1): 110,
    (3, 0.01): 1_000_200, (3, 0.05): 8_040, (3, 0.1): 1_020,
    (4, 0.01): 9.902e7, (4, 0.05): 152_840, (4, 0.1): 9_220,
    (5, 0.01): 9.803e9, (5, 0.05): 2.904e6, (5, 0.1): 83_030,
}  # fmt: skip


def paper_eq27(threshold: int, a: float) -> float:
    """u (I - P_a)^{-1} 1 with the (K+1)x(K+1) matrix of Eq. 27 (alarm row all zeros).

    Solved exactly in rational arithmetic (Gauss-Jordan on Fractions): a float solve
    loses ~1e-5 relative accuracy at K = 6, alpha = 0.01.
    """
    a = Fraction(str(a))
    size = threshold + 1
    p = [[Fraction(0)] * size for _ in range(size)]
    for state in range(threshold):
        p[state][max(state - 1, 0)] += 1 - a
        p[state][state + 1] = a
    # Augmented system [I - P | 1].
    rows = [[int(i == j) - p[i][j] for j in range(size)] + [Fraction(1)] for i in range(size)]
    for col in range(size):
        pivot = next(r for r in range(col, size) if rows[r][col] != 0)
        rows[col], rows[pivot] = rows[pivot], rows[col]
        rows[col] = [v / rows[col][col] for v in rows[col]]
        for r in range(size):
            if r != col and rows[r][col] != 0:
                rows[r] = [v - rows[r][col] * w for v, w in zip(rows[r], rows[col])]
    return float(rows[0][-1])  # u = [1, 0, ..., 0] picks the first component


def simulate_run_lengths(threshold: int, a: float, chains: int, seed: int) -> np.ndarray:
    """Independent vectorised simulator of the reflected walk: tests until m >= K from 0."""
    rng = np.random.default_rng(seed)
    m = np.zeros(chains, dtype=np.int64)
    steps = np.zeros(chains, dtype=np.int64)
    alive = np.ones(chains, dtype=bool)
    while alive.any():
        te = np.where(rng.random(alive.sum()) < a, 1, -1)
        m[alive] = np.maximum(0, m[alive] + te)
        steps[alive] += 1
        alive &= m < threshold
    return steps


class TestARL0:
    @pytest.mark.parametrize(("threshold", "alpha"), sorted(ARL0_TABLE))
    def test_notes_table(self, threshold, alpha):
        assert arl0(threshold, alpha) == pytest.approx(ARL0_TABLE[threshold, alpha], rel=1e-3)

    @pytest.mark.parametrize("threshold", [1, 2, 3, 4, 6])
    @pytest.mark.parametrize("alpha", [0.01, 0.05, 0.2, 0.5, 0.7])
    def test_paper_matrix_counts_alarm_step(self, threshold, alpha):
        oracle = paper_eq27(threshold, alpha)
        assert arl0(threshold, alpha, count_alarm_step=True) == pytest.approx(oracle, rel=1e-9)
        assert arl0(threshold, alpha) == pytest.approx(oracle - 1.0, rel=1e-9)

    def test_notes_paper_value_and_strict_inequality(self):
        assert arl0(3, 0.05, count_alarm_step=True) == pytest.approx(8041)
        # "m > K" of the pseudo-code behaves like threshold K + 1: 152 840 at K = 3.
        assert arl0(4, 0.05) == pytest.approx(152_840)

    def test_half_alpha_closed_form(self):
        # r = 1: T_j = 2 (j + 1), so E[N_K] = K (K + 1).
        assert [arl0(k, 0.5) for k in range(1, 6)] == pytest.approx([2, 6, 12, 20, 30])

    def test_overflow_gives_inf(self):
        assert arl0(2000, 0.001) == math.inf

    @settings(max_examples=25, deadline=None)
    @given(st.integers(1, 8), st.floats(0.005, 0.6), st.floats(0.001, 0.3))
    def test_monotone(self, threshold, alpha, bump):
        assert arl0(threshold + 1, alpha) > arl0(threshold, alpha)
        if alpha + bump < 1:
            assert arl0(threshold, alpha + bump) < arl0(threshold, alpha)

    @pytest.mark.parametrize(
        ("kwargs", "name"),
        [
            ({"threshold": 0, "alpha": 0.05}, "threshold"),
            ({"threshold": 1.5, "alpha": 0.05}, "threshold"),
            ({"threshold": True, "alpha": 0.05}, "threshold"),
            ({"threshold": 3, "alpha": 0.0}, "alpha"),
            ({"threshold": 3, "alpha": 1.0}, "alpha"),
            ({"threshold": 3, "alpha": float("nan")}, "alpha"),
            ({"threshold": 3, "alpha": 0.05, "count_alarm_step": 1}, "count_alarm_step"),
        ],
    )
    def test_bad_input(self, kwargs, name):
        with pytest.raises(ValueError, match=name):
            arl0(**kwargs)


class TestThresholdForARL0:
    @pytest.mark.parametrize(
        ("target", "alpha", "expected"),
        [
            (8000, 0.05, 3),
            (8040, 0.05, 3),
            (8041, 0.05, 4),
            (1, 0.05, 1),
            (20, 0.05, 1),
            (20.5, 0.05, 2),
            (1_000_000, 0.01, 3),
            (1e9, 0.01, 5),
            (1000, 0.1, 3),
            (12, 0.5, 3),
        ],
    )
    def test_values(self, target, alpha, expected):
        assert threshold_for_arl0(target, alpha) == expected

    def test_paper_convention(self):
        assert threshold_for_arl0(8041, 0.05, count_alarm_step=True) == 3
        assert threshold_for_arl0(8042, 0.05, count_alarm_step=True) == 4

    @settings(max_examples=25, deadline=None)
    @given(st.floats(1.0, 1e7), st.floats(0.01, 0.5))
    def test_smallest(self, target, alpha):  # alpha <= 0.5 keeps K (and the O(K) search) small
        k = threshold_for_arl0(target, alpha)
        assert arl0(k, alpha) >= target
        assert k == 1 or arl0(k - 1, alpha) < target

    @pytest.mark.parametrize(("target", "alpha"), [(0, 0.05), (-3, 0.05), (math.inf, 0.05), (10, 1.5)])
    def test_bad_input(self, target, alpha):
        with pytest.raises(ValueError, match="target|alpha"):
            threshold_for_arl0(target, alpha)


class TestExpectedDelay:
    @pytest.mark.parametrize(("power", "expected", "rel"), [(0.5, 12, 1e-12), (0.8, 4.45, 1e-3), (0.95, 3.27, 1e-3)])
    def test_notes_values(self, power, expected, rel):
        assert expected_delay(3, power) == pytest.approx(expected, rel=rel)

    @pytest.mark.parametrize("threshold", [1, 2, 3, 7])
    def test_power_one_is_threshold(self, threshold):
        assert expected_delay(threshold, 1.0) == threshold

    @pytest.mark.parametrize("threshold", [1, 3, 5])
    @pytest.mark.parametrize("power", [0.1, 0.3, 0.6, 0.9, 0.99])
    def test_matches_matrix_and_arl0(self, threshold, power):
        assert expected_delay(threshold, power) == pytest.approx(paper_eq27(threshold, power) - 1, rel=1e-9)
        assert expected_delay(threshold, power) == pytest.approx(arl0(threshold, power), rel=1e-12)
        assert expected_delay(threshold, power) >= threshold

    def test_power_zero_is_infinite(self):
        assert expected_delay(3, 0.0) == math.inf

    @pytest.mark.parametrize("power", [-0.1, 1.1, float("nan"), True, "0.5"])
    def test_bad_power(self, power):
        with pytest.raises(ValueError, match="power"):
            expected_delay(3, power)


class TestMonteCarlo:
    @pytest.mark.parametrize(("threshold", "a", "chains"), [(3, 0.1, 4000), (3, 0.8, 20000), (2, 0.3, 20000)])
    def test_vectorised_chain(self, threshold, a, chains):
        steps = simulate_run_lengths(threshold, a, chains, seed=threshold * 100 + int(a * 10))
        se = steps.std(ddof=1) / math.sqrt(chains)
        assert abs(steps.mean() - arl0(threshold, a)) < 4 * se

    @pytest.mark.parametrize("window", [1, 3])
    def test_real_detector_arl0(self, window):
        """Drive WindowedCUSUM with Bernoulli(alpha) rejections; tests between alarms ~ arl0."""
        alpha, threshold, alarms_wanted = 0.2, 2, 1500
        rng = np.random.default_rng(window)
        det = WindowedCUSUM(window=window, threshold=threshold)
        det.activate(0)
        lengths, tests, iteration = [], 0, 0
        while len(lengths) < alarms_wanted:
            if det.role(iteration) == "test":
                tests += 1
                if det.update(iteration, bool(rng.random() < alpha)):
                    lengths.append(tests)
                    tests = 0
                    det.activate(iteration + 1)
            iteration += 1
        lengths = np.asarray(lengths)
        se = lengths.std(ddof=1) / math.sqrt(alarms_wanted)
        assert abs(lengths.mean() - arl0(threshold, alpha)) < 4 * se  # 30 tests
        assert det.num_alarms == alarms_wanted


class TestWindowedCUSUM:
    @pytest.mark.parametrize(
        ("window", "start", "expected"),
        [
            (2, 5, ["idle"] * 5 + ["store", "store", "test", "test"] * 3),
            (1, 0, ["store", "test"] * 6),
            (3, 2, ["idle"] * 2 + ["store"] * 3 + ["test"] * 3 + ["store"] * 3 + ["test"]),
        ],
    )
    def test_roles(self, window, start, expected):
        det = WindowedCUSUM(window, threshold=5)
        assert det.role(start) == "idle"  # not armed yet
        det.activate(start)
        assert [det.role(i) for i in range(len(expected))] == expected

    def test_reference_iterations_never_reused(self):
        det = WindowedCUSUM(window=3, threshold=100)
        det.activate(4)
        used, tested = [], []
        for i in range(4, 4 + 6 * 5):
            if det.role(i) == "test":
                used.append(det.reference_iteration(i))
                tested.append(i)
                det.update(i, reject=False)
        assert used == [4, 5, 6, 10, 11, 12, 16, 17, 18, 22, 23, 24, 28, 29, 30]
        assert [t - r for t, r in zip(tested, used)] == [3] * 15
        assert len(set(used) | set(tested)) == 2 * len(used)  # every batch used once
        assert det.window_start == 34

    def test_reference_iteration_outside_test_raises(self):
        det = WindowedCUSUM(window=2, threshold=3)
        det.activate(0)
        with pytest.raises(ValueError, match="not a test iteration"):
            det.reference_iteration(1)

    def test_statistic_carried_across_windows(self):
        det = WindowedCUSUM(window=2, threshold=3)
        det.activate(0)
        assert det.update(2, True) is False and det.statistic == 1
        assert det.update(3, True) is False and det.statistic == 2
        assert det.window_start == 4  # next window, m kept
        assert det.role(4) == "store" and det.role(5) == "store"
        assert det.update(6, True) is True  # m = 3 >= K: Eq. 26
        assert det.last_alarm == 6

    def test_reflected_at_zero(self):
        det = WindowedCUSUM(window=1, threshold=2)
        det.activate(0)
        for i, reject, m in [(1, False, 0), (3, False, 0), (5, True, 1), (7, False, 0), (9, True, 1)]:
            assert det.update(i, reject) is False
            assert det.statistic == m  # Eq. 25: m = max(0, m + Te)

    def test_alarm_at_threshold_not_above(self):
        det = WindowedCUSUM(window=1, threshold=2)
        det.activate(0)
        assert det.update(1, True) is False
        assert det.update(3, torch.tensor(True)) is True  # m = 2 = K alarms

    def test_restart_after_alarm(self):
        det = WindowedCUSUM(window=1, threshold=1)
        det.activate(0)
        assert det.update(1, True) is True
        assert (det.statistic, det.active, det.num_alarms, det.last_alarm) == (0, False, 1, 1)
        assert det.role(2) == "idle" and det.role(3) == "idle"
        with pytest.raises(ValueError, match="role 'idle'"):
            det.update(3, True)
        det.activate(10)
        assert det.window_start == 10 and det.role(11) == "test"
        assert det.update(11, True) is True
        assert (det.num_alarms, det.last_alarm) == (2, 11)

    def test_skipped_iterations_jump_windows(self):
        det = WindowedCUSUM(window=2, threshold=5)
        det.activate(0)
        assert det.role(13) == "store" and det.role(14) == "test"
        assert det.window_start == 0  # role() is a pure query
        assert det.reference_iteration(14) == 12
        det.update(14, True)
        assert det.window_start == 12
        assert det.role(13) == "store"
        det.update(15, True)  # last test of the window [12, 15]
        assert det.window_start == 16 and det.statistic == 2

    def test_update_rules(self):
        det = WindowedCUSUM(window=2, threshold=5)
        with pytest.raises(ValueError, match="role 'idle'"):
            det.update(2, True)  # inactive
        det.activate(0)
        with pytest.raises(ValueError, match="role 'store'"):
            det.update(1, True)
        det.update(2, True)
        with pytest.raises(ValueError, match="later than"):
            det.update(2, True)
        assert det.statistic == 1

    def test_reset(self):
        det = WindowedCUSUM(window=1, threshold=1)
        det.activate(3)
        det.update(4, True)
        det.reset()
        assert det.state_dict() == WindowedCUSUM(window=1, threshold=1).state_dict()

    @pytest.mark.parametrize("split", [0, 7, 20])
    def test_state_dict_round_trip(self, split):
        rng = np.random.default_rng(split)
        rejects = rng.random(60) < 0.5
        a, b = WindowedCUSUM(window=2, threshold=2), WindowedCUSUM(window=2, threshold=2)

        def step(det, i):
            if det.role(i) == "idle" and not det.active:
                det.activate(i)
            return det.update(i, bool(rejects[i])) if det.role(i) == "test" else None

        for i in range(split):
            step(a, i)
        sd = copy.deepcopy(a.state_dict())
        assert all(v is None or type(v) in (int, bool) for v in sd.values())
        b.load_state_dict(sd)
        assert b.state_dict() == sd
        outs_a = [step(a, i) for i in range(split, 60)]
        outs_b = [step(b, i) for i in range(split, 60)]
        assert outs_a == outs_b and a.state_dict() == b.state_dict()
        assert a.num_alarms > 0

    def test_load_state_dict_mismatch(self):
        sd = WindowedCUSUM(window=2, threshold=3).state_dict()
        with pytest.raises(ValueError, match="window"):
            WindowedCUSUM(window=3, threshold=3).load_state_dict(sd)
        with pytest.raises(ValueError, match="missing"):
            WindowedCUSUM(window=2, threshold=3).load_state_dict({"window": 2})
        with pytest.raises(ValueError, match="statistic"):
            WindowedCUSUM(window=2, threshold=3).load_state_dict({**sd, "statistic": -1})

    @pytest.mark.parametrize(
        ("window", "threshold", "name"),
        [(0, 3, "window"), (-1, 3, "window"), (1.5, 3, "window"), ("2", 3, "window"), (True, 3, "window"),
         (2, 0, "threshold"), (2, 2.0, "threshold"), (2, None, "threshold")],
    )
    def test_bad_constructor(self, window, threshold, name):
        with pytest.raises(ValueError, match=name):
            WindowedCUSUM(window, threshold)

    @pytest.mark.parametrize("iteration", [-1, 1.5, None, "3"])
    def test_bad_iteration(self, iteration):
        det = WindowedCUSUM(window=2, threshold=3)
        with pytest.raises(ValueError, match="iteration"):
            det.activate(iteration)
        det.activate(0)
        with pytest.raises(ValueError, match="iteration"):
            det.role(iteration)
