"""Tests of the two-sample bootstrap test (Efron & Tibshirani, Algorithm 16.2; paper Eq. 10).

Oracles: the mouse data of Efron & Tibshirani (Table 2.1), scipy's Welch
statistic, an independent numpy implementation of Algorithm 16.2, and seeded Monte
Carlo estimates of the size under H0 (judged by their binomial standard error).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

import torchrl_nsd.detection.bootstrap as bootstrap_module
from torchrl_nsd.detection import BootstrapTestResult, bootstrap_mean_test, welch_statistic

TREATMENT = [94.0, 197, 16, 38, 99, 141, 23]
CONTROL = [52.0, 104, 146, 10, 51, 30, 40, 27, 46]


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def numpy_reference_pvalue(z, y, num_resamples, seed, alternative="two-sided"):
    """Algorithm 16.2 written literally in numpy (its own RNG): shift, resample, count."""
    z, y = np.asarray(z, float), np.asarray(y, float)

    def t(a, b):
        return (a.mean(-1) - b.mean(-1)) / np.sqrt(
            a.var(-1, ddof=1) / a.shape[-1] + b.var(-1, ddof=1) / b.shape[-1]
        )

    pooled = np.concatenate([z, y]).mean()
    z_tilde, y_tilde = z - z.mean() + pooled, y - y.mean() + pooled
    rng = np.random.default_rng(seed)
    t_star = t(
        z_tilde[rng.integers(0, z.size, (num_resamples, z.size))],
        y_tilde[rng.integers(0, y.size, (num_resamples, y.size))],
    )
    t_obs = t(z, y)
    if alternative == "greater":
        return float(np.mean(t_star >= t_obs))
    if alternative == "less":
        return float(np.mean(t_star <= t_obs))
    return float(np.mean(np.abs(t_star) >= abs(t_obs)))


def mc_tol(p: float, num_resamples: int, copies: int = 1, z: float = 4.0) -> float:
    """z standard errors of the difference of ``copies + 1`` independent MC p-values."""
    return z * math.sqrt(max(p * (1 - p), 1e-4) * (copies + 1) / num_resamples)


class TestWelchStatistic:
    @pytest.mark.parametrize(("n", "m", "seed"), [(2, 2, 0), (5, 9, 1), (40, 13, 2)])
    def test_matches_scipy(self, n, m, seed):
        rng = np.random.default_rng(seed)
        x, y = rng.normal(1, 2, n), rng.exponential(3, m)
        expected = stats.ttest_ind(x, y, equal_var=False).statistic
        assert float(welch_statistic(torch.tensor(x), torch.tensor(y))) == pytest.approx(expected, rel=1e-10)

    def test_batched_matches_rows(self):
        x, y = torch.randn(3, 4, 6, generator=gen(0)), torch.randn(3, 4, 8, generator=gen(1))
        batched = welch_statistic(x, y)
        assert batched.shape == (3, 4)
        for i in range(3):
            for j in range(4):
                assert float(batched[i, j]) == pytest.approx(float(welch_statistic(x[i, j], y[i, j])))

    @pytest.mark.parametrize(
        ("x", "y", "expected"),
        [([0.1] * 3, [0.1] * 7, 0.0), ([0.1] * 3, [0.3] * 7, -math.inf), ([2.0] * 4, [1.0] * 2, math.inf)],
    )
    def test_degenerate(self, x, y, expected):
        assert float(welch_statistic(torch.tensor(x), torch.tensor(y))) == expected


class TestMouseData:
    def test_statistic(self):
        res = bootstrap_mean_test(torch.tensor(TREATMENT), torch.tensor(CONTROL), num_resamples=10, generator=gen(0))
        assert float(res.statistic) == pytest.approx(1.0587, abs=1e-4)
        assert float(res.statistic) == pytest.approx(stats.ttest_ind(TREATMENT, CONTROL, equal_var=False).statistic)

    @pytest.mark.parametrize(("alternative", "expected"), [("greater", 0.1445), ("two-sided", 0.309), ("less", 0.8555)])
    def test_pvalues(self, alternative, expected):
        """Notes' values were themselves estimated with B = 200 000: allow both MC errors."""
        num = 200_000
        res = bootstrap_mean_test(
            torch.tensor(TREATMENT), torch.tensor(CONTROL), num_resamples=num, alternative=alternative, generator=gen(7)
        )
        assert abs(float(res.pvalue) - expected) < mc_tol(expected, num)
        assert res.reject is False and res.outcome == -1

    def test_against_numpy_reference(self):
        num = 100_000
        ours = bootstrap_mean_test(torch.tensor(TREATMENT), torch.tensor(CONTROL), num_resamples=num, generator=gen(3))
        ref = numpy_reference_pvalue(TREATMENT, CONTROL, num, seed=3)
        assert abs(float(ours.pvalue) - ref) < mc_tol(ref, num)


class TestAgainstReference:
    @pytest.mark.parametrize("alternative", ["two-sided", "greater", "less"])
    @pytest.mark.parametrize("seed", [0, 1])
    def test_skewed_data(self, alternative, seed):
        """Lognormal vs normal (the skewed IS-weighted returns of NSD-RL)."""
        rng = np.random.default_rng(seed)
        z, y = rng.lognormal(0.0, 1.0, 25), rng.normal(1.9, 1.0, 15)
        num = 50_000
        ours = bootstrap_mean_test(torch.tensor(z), torch.tensor(y), num_resamples=num, alternative=alternative, generator=gen(seed))
        ref = numpy_reference_pvalue(z, y, num, seed=seed + 10, alternative=alternative)
        assert abs(float(ours.pvalue) - ref) < mc_tol(ref, num)


@pytest.mark.slow
class TestSizeUnderH0:
    @pytest.mark.parametrize("alternative", ["two-sided", "greater", "less"])
    def test_gaussian_unequal_variances(self, alternative):
        """2000 independent tests in one batched call; size within 4 binomial SE of alpha."""
        tests, n, m = 2000, 30, 20
        g = gen(11 + len(alternative))
        x = 1.0 + torch.randn(tests, n, generator=g, dtype=torch.float64)
        y = 1.0 + 3.0 * torch.randn(tests, m, generator=g, dtype=torch.float64)
        res = bootstrap_mean_test(x, y, num_resamples=500, alternative=alternative, generator=g)
        for level in (0.05, 0.2):
            size = float((res.pvalue <= level).double().mean())
            assert abs(size - level) < 4 * math.sqrt(level * (1 - level) / tests), (level, size)
        assert float(res.reject.double().mean()) == float((res.pvalue <= 0.05).double().mean())


class TestPower:
    def test_large_shift_rejects(self):
        g = gen(5)
        x, y = torch.randn(40, generator=g), torch.randn(50, generator=g) + 2.0
        res = bootstrap_mean_test(x, y, num_resamples=2000, generator=g)
        assert res.reject is True and res.outcome == 1 and float(res.pvalue) < 1e-3

    @pytest.mark.parametrize(("alternative", "rejects"), [("less", True), ("greater", False)])
    def test_one_sided_direction(self, alternative, rejects):
        g = gen(6)
        x, y = torch.randn(40, generator=g), torch.randn(50, generator=g) + 1.0
        assert bootstrap_mean_test(x, y, alternative=alternative, generator=g).reject is rejects

    def test_batched_mixture_keeps_order(self, monkeypatch):
        """Rows with a shift reject, H0 rows mostly do not; also with tiny internal chunks."""
        g = gen(8)
        shift = torch.tensor([0.0, 3.0] * 50, dtype=torch.float64)
        x = torch.randn(100, 20, generator=g, dtype=torch.float64) + shift[:, None]
        y = torch.randn(100, 25, generator=g, dtype=torch.float64)
        for chunk_elements in (bootstrap_module._MAX_CHUNK_ELEMENTS, 3 * 400 * 45):
            monkeypatch.setattr(bootstrap_module, "_MAX_CHUNK_ELEMENTS", chunk_elements)
            res = bootstrap_mean_test(x, y, num_resamples=400, generator=gen(9))
            assert bool(res.reject[1::2].all())
            assert float(res.reject[0::2].double().mean()) < 0.2
            assert torch.equal(res.statistic, welch_statistic(x, y))


class TestDegenerate:
    def test_equal_constants(self):
        res = bootstrap_mean_test(torch.full((5,), 0.1), torch.full((7,), 0.1), generator=gen(0))
        assert float(res.statistic) == 0.0 and float(res.pvalue) == 1.0 and res.reject is False

    @pytest.mark.parametrize("plus_one", [False, True])
    def test_different_constants(self, plus_one):
        res = bootstrap_mean_test(torch.full((5,), 0.1), torch.full((7,), 0.3), num_resamples=99, plus_one=plus_one)
        assert float(res.statistic) == -math.inf
        assert float(res.pvalue) == (0.01 if plus_one else 0.0)
        assert res.reject is True

    @pytest.mark.parametrize("alternative", ["two-sided", "greater", "less"])
    def test_nearly_constant_never_nan(self, alternative):
        x = torch.tensor([1.0, 1.0, 1.0, 1.0, 2.0])  # many resamples are constant
        y = torch.tensor([0.7, 0.7, 0.7])
        res = bootstrap_mean_test(x, y, num_resamples=5000, alternative=alternative, generator=gen(1))
        assert math.isfinite(float(res.statistic)) and 0.0 <= float(res.pvalue) <= 1.0

    def test_batched_mixture(self):
        x = torch.tensor([[1.0] * 4, [1.0] * 4, [0.0, 1.0, 2.0, 3.0]])
        y = torch.tensor([[1.0] * 3, [2.0] * 3, [5.0, 6.0, 7.0]])
        res = bootstrap_mean_test(x, y, num_resamples=500, generator=gen(2))
        assert res.statistic[0] == 0 and res.statistic[1] == -math.inf and torch.isfinite(res.statistic[2])
        assert res.pvalue[0] == 1 and res.pvalue[1] == 0 and not torch.isnan(res.pvalue).any()


class TestReproducibility:
    def test_same_seed_same_result(self):
        x, y = torch.randn(4, 30, generator=gen(0)), torch.randn(4, 20, generator=gen(1))
        a = bootstrap_mean_test(x, y, generator=gen(42))
        b = bootstrap_mean_test(x, y, generator=gen(42))
        c = bootstrap_mean_test(x, y, generator=gen(43))
        assert torch.equal(a.pvalue, b.pvalue) and not torch.equal(a.pvalue, c.pvalue)

    def test_global_seed(self):
        x, y = torch.randn(30, generator=gen(0)), torch.randn(20, generator=gen(1))
        torch.manual_seed(3)
        a = bootstrap_mean_test(x, y)
        torch.manual_seed(3)
        assert torch.equal(a.pvalue, bootstrap_mean_test(x, y).pvalue)

    def test_batch_of_one_equals_unbatched(self):
        x, y = torch.randn(30, generator=gen(0)), torch.randn(20, generator=gen(1))
        a = bootstrap_mean_test(x, y, generator=gen(5))
        b = bootstrap_mean_test(x[None], y[None], generator=gen(5))
        assert b.pvalue.shape == (1,) and torch.equal(a.pvalue, b.pvalue[0])


class TestResult:
    def test_unbatched_types(self):
        res = bootstrap_mean_test([1.0, 2.0, 3.0], [1.5, 2.5], num_resamples=50, generator=gen(0))
        assert isinstance(res, BootstrapTestResult)
        assert type(res.reject) is bool and type(res.outcome) is int
        assert res.statistic.shape == () and res.pvalue.dtype == torch.float64
        with pytest.raises(dataclasses.FrozenInstanceError):
            res.reject = True

    def test_batched_types(self):
        x = torch.randn(2, 3, 10, generator=gen(0)) + torch.tensor([0.0, 0.0, 5.0])[:, None]
        res = bootstrap_mean_test(x, torch.randn(2, 3, 12, generator=gen(1)), num_resamples=200, generator=gen(2))
        assert res.statistic.shape == res.pvalue.shape == res.reject.shape == (2, 3)
        assert res.reject.dtype == torch.bool
        assert torch.equal(res.outcome, torch.where(res.reject, 1, -1))

    def test_plus_one_relation(self):
        x, y = torch.randn(5, 15, generator=gen(0)), torch.randn(5, 10, generator=gen(1))
        plain = bootstrap_mean_test(x, y, num_resamples=300, generator=gen(4))
        plus = bootstrap_mean_test(x, y, num_resamples=300, plus_one=True, generator=gen(4))
        assert torch.allclose(plus.pvalue * 301 - 1, plain.pvalue * 300)

    def test_reject_iff_pvalue_at_most_alpha(self):
        x, y = torch.randn(200, 10, generator=gen(0)), torch.randn(200, 10, generator=gen(1))
        res = bootstrap_mean_test(x, y, alpha=0.3, num_resamples=10, generator=gen(2))  # p on a 0.1 grid
        assert torch.equal(res.reject, res.pvalue <= 0.3) and bool((res.pvalue == 0.3).any())


class TestValidation:
    @pytest.mark.parametrize(
        ("kwargs", "name"),
        [
            ({"alpha": 0.0}, "alpha"), ({"alpha": 1.0}, "alpha"), ({"alpha": float("nan")}, "alpha"),
            ({"num_resamples": 0}, "num_resamples"), ({"num_resamples": 10.0}, "num_resamples"),
            ({"alternative": "two_sided"}, "alternative"), ({"plus_one": 1}, "plus_one"),
            ({"generator": 3}, "generator"),
        ],
    )  # fmt: skip
    def test_bad_options(self, kwargs, name):
        with pytest.raises(ValueError, match=name):
            bootstrap_mean_test(torch.randn(5), torch.randn(5), **kwargs)

    @pytest.mark.parametrize(
        ("x", "y", "match"),
        [
            (torch.randn(1), torch.randn(5), "x must have at least 2"),
            (torch.randn(5), torch.randn(3, 1), "y must have at least 2"),
            (torch.tensor(1.0), torch.randn(5), "x must have at least 2"),
            (torch.tensor([1.0, float("nan")]), torch.randn(5), "x contains NaN"),
            (torch.randn(5), torch.tensor([1.0, float("inf")]), "y contains NaN or inf"),
            (torch.randn(2, 5), torch.randn(3, 5), "batch shape"),
            ("abc", torch.randn(5), "x must be a tensor"),
        ],
    )
    def test_bad_samples(self, x, y, match):
        with pytest.raises(ValueError, match=match):
            bootstrap_mean_test(x, y)

    def test_integer_input_accepted(self):
        res = bootstrap_mean_test(torch.tensor([1, 2, 3, 4]), torch.tensor([10, 11, 12]), generator=gen(0))
        assert res.reject is True


samples = st.lists(st.integers(-50, 50), min_size=2, max_size=15)


class TestProperties:
    @settings(max_examples=25, deadline=None)
    @given(samples, samples, st.sampled_from(["two-sided", "greater", "less"]), st.booleans())
    def test_pvalue_in_unit_interval(self, x, y, alternative, plus_one):
        res = bootstrap_mean_test(
            torch.tensor(x, dtype=torch.float64), torch.tensor(y, dtype=torch.float64),
            num_resamples=200, alternative=alternative, plus_one=plus_one, generator=gen(0),
        )  # fmt: skip
        assert 0.0 <= float(res.pvalue) <= 1.0 and not math.isnan(float(res.statistic))
        assert (not plus_one) or float(res.pvalue) >= 1 / 201

    @settings(max_examples=25, deadline=None)
    @given(samples, samples, st.sampled_from([0.5, 2.0, 3.7, -1.5]), st.integers(-1000, 1000))
    def test_statistic_affine_invariance(self, x, y, scale, shift):
        x, y = torch.tensor(x, dtype=torch.float64), torch.tensor(y, dtype=torch.float64)
        base = welch_statistic(x, y)
        moved = welch_statistic(scale * x + shift, scale * y + shift)
        expected = base if scale > 0 else -base
        assert torch.isclose(moved, expected, rtol=1e-7, atol=1e-7) or (moved.abs() < 1e-7 and base.abs() < 1e-7)

    @settings(max_examples=25, deadline=None)
    @given(samples, samples)
    def test_swap_flips_statistic(self, x, y):
        x, y = torch.tensor(x, dtype=torch.float64), torch.tensor(y, dtype=torch.float64)
        assert float(welch_statistic(y, x)) == -float(welch_statistic(x, y))

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_swap_keeps_two_sided_pvalue_distribution(self, seed):
        rng = np.random.default_rng(seed)
        x, y = torch.tensor(rng.normal(0.0, 1.0, 12)), torch.tensor(rng.normal(0.5, 2.0, 17))
        num = 20_000
        a = float(bootstrap_mean_test(x, y, num_resamples=num, generator=gen(seed)).pvalue)
        b = float(bootstrap_mean_test(y, x, num_resamples=num, generator=gen(seed + 100)).pvalue)
        assert abs(a - b) < mc_tol(a, num)
        # One-sided p-values exchange roles: greater(x, y) ~ less(y, x).
        g = float(bootstrap_mean_test(x, y, num_resamples=num, alternative="greater", generator=gen(1)).pvalue)
        s = float(bootstrap_mean_test(y, x, num_resamples=num, alternative="less", generator=gen(2)).pvalue)
        assert abs(g - s) < mc_tol(g, num)


def test_one_generator_per_test_draws_what_each_test_alone_draws():
    x, y = torch.randn(3, 4, 20), torch.randn(3, 4, 15) + 0.3
    gens = [torch.Generator().manual_seed(s) for s in range(12)]
    batched = bootstrap_mean_test(x, y, num_resamples=300, generator=gens)
    for r in range(12):
        alone = bootstrap_mean_test(x.reshape(12, 20)[r], y.reshape(12, 15)[r], num_resamples=300,
                                    generator=torch.Generator().manual_seed(r))
        assert float(batched.pvalue.reshape(-1)[r]) == float(alone.pvalue)
    with pytest.raises(ValueError, match="one per test"):
        bootstrap_mean_test(x, y, generator=gens[:3])
    with pytest.raises(ValueError):
        bootstrap_mean_test(x, y, generator=[0] * 12)
