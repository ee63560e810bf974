"""experiments/stats.py: Student-t quantiles and CDF, the incomplete beta, the confidence band."""
from __future__ import annotations

import numpy as np
import pytest

from torchrl_nsd.experiments.stats import (
    mean_confidence_band,
    regularized_incomplete_beta,
    student_t_cdf,
    student_t_ppf,
)


class TestStudentT:
    @pytest.mark.parametrize("df", [0.5, 1, 2, 3, 4.5, 9, 49, 200, 1e5])
    @pytest.mark.parametrize("p", [1e-9, 0.001, 0.05, 0.3, 0.5, 0.7, 0.9, 0.95, 0.975, 0.999, 1 - 1e-9])
    def test_quantile_and_cdf_match_scipy(self, df, p):
        stats = pytest.importorskip("scipy.stats")
        expected = stats.t.ppf(p, df)
        assert student_t_ppf(p, df) == pytest.approx(expected, rel=1e-10, abs=1e-12)
        assert student_t_cdf(expected, df) == pytest.approx(p, rel=1e-9)

    @pytest.mark.parametrize("p, df, textbook", [
        (0.95, 9, 1.833113), (0.975, 9, 2.262157), (0.975, 1, 12.706205), (0.995, 30, 2.749996),
        (0.9, 4, 1.533206),
    ])
    def test_textbook_quantiles(self, p, df, textbook):
        assert student_t_ppf(p, df) == pytest.approx(textbook, abs=5e-7)
        assert student_t_ppf(1 - p, df) == pytest.approx(-textbook, abs=5e-7)

    @pytest.mark.parametrize("a, b, x", [(2.0, 3.0, 0.4), (0.5, 0.5, 0.3), (300.0, 40.0, 0.9), (4.5, 0.5, 1.0)])
    def test_incomplete_beta_matches_scipy(self, a, b, x):
        special = pytest.importorskip("scipy.special")
        assert regularized_incomplete_beta(a, b, x) == pytest.approx(special.betainc(a, b, x), rel=1e-12)
        with pytest.raises(ValueError):
            regularized_incomplete_beta(a, b, 1.5)

    def test_band_matches_scipy_interval(self):
        stats = pytest.importorskip("scipy.stats")
        x = np.random.default_rng(0).normal(size=(7, 5))
        mean, lo, hi = mean_confidence_band(x, 0.9)
        ref_lo, ref_hi = stats.t.interval(0.9, 6, loc=x.mean(0), scale=stats.sem(x, axis=0))
        np.testing.assert_allclose(lo, ref_lo, rtol=1e-10)
        np.testing.assert_allclose(hi, ref_hi, rtol=1e-10)
        single = mean_confidence_band(x[:1])
        assert all(np.array_equal(v, x[0]) for v in single)

    @pytest.mark.parametrize("bad", [dict(p=0.0, df=3), dict(p=1.0, df=3), dict(p=0.5, df=0)])
    def test_bad_arguments(self, bad):
        with pytest.raises(ValueError):
            student_t_ppf(**bad)
