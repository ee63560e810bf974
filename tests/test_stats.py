"""experiments/stats.py: the Student-t confidence band of Figure 1, against scipy's interval."""
from __future__ import annotations

import numpy as np
import pytest

from torchrl_nsd.experiments.stats import mean_confidence_band

stats = pytest.importorskip("scipy.stats")


class TestConfidenceBand:
    @pytest.mark.parametrize("level", [0.5, 0.9, 0.99])
    def test_band_matches_scipy_interval(self, level):
        x = np.random.default_rng(0).normal(size=(7, 5))
        mean, lo, hi = mean_confidence_band(x, level)
        ref_lo, ref_hi = stats.t.interval(level, 6, loc=x.mean(0), scale=stats.sem(x, axis=0))
        np.testing.assert_allclose(mean, x.mean(0), rtol=1e-12)
        np.testing.assert_allclose(lo, ref_lo, rtol=1e-10)
        np.testing.assert_allclose(hi, ref_hi, rtol=1e-10)

    def test_textbook_quantile(self):
        # two runs, 90 %: half-width t_{0.95, 1} · s / √2 with s = √2 and the textbook t_{0.95, 1} = 6.313752
        mean, lo, hi = mean_confidence_band([[0.0], [2.0]], 0.9)
        assert hi[0] - mean[0] == pytest.approx(6.313752, abs=1e-6)

    def test_one_run_collapses_onto_the_mean(self):
        x = np.random.default_rng(1).normal(size=(1, 4))
        assert all(np.array_equal(v, x[0]) for v in mean_confidence_band(x))

    @pytest.mark.parametrize("bad", [dict(level=0.0), dict(level=1.5), dict(curves=np.zeros(3))])
    def test_bad_arguments(self, bad):
        kwargs = {"curves": np.zeros((2, 3)), **bad}
        with pytest.raises(ValueError):
            mean_confidence_band(**kwargs)
