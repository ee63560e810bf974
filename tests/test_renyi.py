"""Tests of the log exponentiated 2-Rényi divergences (notes §3)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import integrate, stats

from torchrl_nsd.detection import log_d2_categorical, log_d2_gaussian

T = torch.tensor


def _quad_d2(mu, s, mu_b, s_b):
    """∫ p²/q by numerical quadrature (1-D), around the integrand's mass."""
    p = stats.norm(mu, s)
    q = stats.norm(mu_b, s_b)
    # p²/q ∝ Gaussian with variance v c / ... centred near the tilted mean: integrate wide
    lo = min(mu, mu_b) - 20 * max(s, s_b)
    hi = max(mu, mu_b) + 20 * max(s, s_b)
    val, _ = integrate.quad(lambda x: np.exp(2 * p.logpdf(x) - q.logpdf(x)), lo, hi,
                            limit=500, points=[mu, mu_b], epsabs=0, epsrel=1e-11)
    return val


class TestLogD2GaussianOracle:
    @pytest.mark.parametrize(
        "loc, scale, loc_b, scale_b, expected",
        [(0.5, 1.0, 0.0, 1.0, 1.284025), (1.0, 0.8, -0.5, 1.2, 3.283839)],
    )
    def test_notes_values(self, loc, scale, loc_b, scale_b, expected):
        out = log_d2_gaussian(T([loc]), T([scale]), T([loc_b]), T([scale_b])).exp()
        assert float(out) == pytest.approx(expected, abs=2e-6)

    @pytest.mark.parametrize("seed", range(6))
    def test_matches_quadrature_1d(self, seed):
        rng = np.random.default_rng(seed)
        s_b = rng.uniform(0.3, 3.0)
        s = s_b * rng.uniform(0.2, 1.35)  # inside 2σ_b² > σ²
        mu, mu_b = rng.normal(0, 2, size=2)
        expected = _quad_d2(mu, s, mu_b, s_b)
        out = log_d2_gaussian(*(T([x], dtype=torch.float64) for x in (mu, s, mu_b, s_b))).exp()
        assert float(out) == pytest.approx(expected, rel=1e-8)

    def test_matches_2d_quadrature(self):
        mu, s = np.array([0.3, -1.0]), np.array([0.9, 1.4])
        mu_b, s_b = np.array([-0.2, 0.1]), np.array([1.1, 1.2])

        def log_pdf(x, m, sd):  # diagonal Gaussian density, written out
            z = (x - m) / sd
            return float(-0.5 * (z @ z) - np.log(sd).sum() - np.log(2 * np.pi))

        expected, _ = integrate.dblquad(
            lambda y, x: math.exp(2 * log_pdf(np.array([x, y]), mu, s)
                                  - log_pdf(np.array([x, y]), mu_b, s_b)),
            -12, 12, -14, 14, epsabs=1e-12, epsrel=1e-10,
        )
        out = log_d2_gaussian(T(mu), T(s), T(mu_b), T(s_b)).exp()
        assert float(out) == pytest.approx(expected, rel=1e-7)

    def test_monte_carlo_3d(self):
        # d2(P‖Q) = E_P[p/q]; with σ <= σ_b the estimator has finite variance
        rng = np.random.default_rng(7)
        mu, s = np.array([0.2, -0.4, 1.0]), np.array([0.8, 1.0, 0.5])
        mu_b, s_b = np.array([0.0, 0.0, 0.7]), np.array([1.0, 1.1, 0.6])
        x = rng.normal(mu, s, size=(400_000, 3))
        lr = (stats.norm(mu, s).logpdf(x) - stats.norm(mu_b, s_b).logpdf(x)).sum(-1)
        w = np.exp(lr)
        out = float(log_d2_gaussian(T(mu), T(s), T(mu_b), T(s_b)).exp())
        assert abs(w.mean() - out) < 5 * w.std() / math.sqrt(len(w))

    def test_product_over_dimensions(self):
        loc, scale = T([[0.3, -1.0, 2.0]]), T([[0.9, 1.4, 0.2]])
        loc_b, scale_b = T([[-0.2, 0.1, 2.1]]), T([[1.1, 1.2, 0.3]])
        joint = log_d2_gaussian(loc, scale, loc_b, scale_b)
        per_dim = sum(
            log_d2_gaussian(loc[..., j:j + 1], scale[..., j:j + 1], loc_b[..., j:j + 1],
                            scale_b[..., j:j + 1])
            for j in range(3)
        )
        torch.testing.assert_close(joint, per_dim)


class TestLogD2GaussianProperties:
    @pytest.mark.parametrize("shape", [(3,), (4, 2), (2, 3, 5)])
    def test_output_shape_drops_last_dim(self, shape):
        g = torch.Generator().manual_seed(0)
        loc = torch.randn(shape, generator=g)
        out = log_d2_gaussian(loc, torch.ones(shape), torch.zeros(shape), torch.ones(shape))
        assert out.shape == shape[:-1]

    def test_broadcasting(self):
        loc = torch.zeros(5, 3)
        out = log_d2_gaussian(loc, T([1.0]), T([0.0, 1.0, 2.0]), T(1.5))
        assert out.shape == (5,)
        full = log_d2_gaussian(loc, torch.ones(5, 3), T([0.0, 1.0, 2.0]).expand(5, 3),
                               torch.full((5, 3), 1.5))
        torch.testing.assert_close(out, full)

    def test_self_divergence_is_zero(self):
        loc, scale = T([[0.3, -2.0]]), T([[0.5, 3.0]])
        torch.testing.assert_close(log_d2_gaussian(loc, scale, loc, scale), T([0.0]))

    @pytest.mark.parametrize("scale", [2.0, math.sqrt(2.0) * 1.000001, 10.0])
    def test_infinite_outside_domain(self, scale):
        # 2σ_b² - σ² <= 0 in one dimension makes the whole divergence infinite
        out = log_d2_gaussian(T([[0.0, 0.0]]), T([[1.0, scale]]), T([[0.0, 5.0]]), T([[1.0, 1.0]]))
        assert torch.isinf(out).all() and (out > 0).all()

    def test_autograd_no_nan(self):
        loc = T([[0.1], [0.2], [0.3]], dtype=torch.float64).requires_grad_()
        scale = T([[1.0], [3.0], [1.0]], dtype=torch.float64).requires_grad_()
        out = log_d2_gaussian(loc, scale, torch.zeros(3, 1, dtype=torch.float64),
                              torch.ones(3, 1, dtype=torch.float64))
        assert not out.isnan().any()
        assert torch.isinf(out[1]) and out[[0, 2]].isfinite().all()
        out[[0, 2]].sum().backward()
        assert loc.grad.isfinite().all() and scale.grad.isfinite().all()
        # analytic: ∂/∂μ = 2δ/c with c = 2 - 1 = 1; row 1 gets no gradient
        torch.testing.assert_close(loc.grad.squeeze(-1), T([0.2, 0.0, 0.6], dtype=torch.float64))

    def test_gradcheck(self):
        g = torch.Generator().manual_seed(3)
        args = [torch.randn(4, 2, generator=g, dtype=torch.float64),
                torch.rand(4, 2, generator=g, dtype=torch.float64) + 0.5,
                torch.randn(4, 2, generator=g, dtype=torch.float64),
                torch.rand(4, 2, generator=g, dtype=torch.float64) + 1.0]
        args = [a.requires_grad_() for a in args]
        assert torch.autograd.gradcheck(log_d2_gaussian, args)

    def test_far_apart_is_finite_in_log_space(self):
        out = log_d2_gaussian(T([1e3], dtype=torch.float64), T([1.0], dtype=torch.float64),
                              T([0.0], dtype=torch.float64), T([1.0], dtype=torch.float64))
        assert float(out) == pytest.approx(1e6)  # δ²/c with c = 1; exp() would overflow

    def test_dtype_preserved(self):
        out = log_d2_gaussian(torch.zeros(2, dtype=torch.float32), torch.ones(2),
                              torch.ones(2), torch.ones(2))
        assert out.dtype == torch.float32
        assert float(out) == pytest.approx(2.0)


class TestLogD2GaussianValidation:
    @pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
    @pytest.mark.parametrize("position, name", [(1, "scale"), (3, "scale_b")])
    def test_bad_scale(self, bad, position, name):
        args = [T([0.0]), T([1.0]), T([0.0]), T([1.0])]
        args[position] = T([bad])
        with pytest.raises(ValueError, match=name):
            log_d2_gaussian(*args)

    @pytest.mark.parametrize("position, name", [(0, "loc"), (2, "loc_b")])
    def test_nan_loc(self, position, name):
        args = [T([0.0]), T([1.0]), T([0.0]), T([1.0])]
        args[position] = T([float("nan")])
        with pytest.raises(ValueError, match=name):
            log_d2_gaussian(*args)

    def test_not_broadcastable(self):
        with pytest.raises(ValueError, match="broadcastable"):
            log_d2_gaussian(torch.zeros(3), torch.ones(2), torch.zeros(3), torch.ones(3))

    def test_scalars_rejected(self):
        with pytest.raises(ValueError, match="last"):
            log_d2_gaussian(T(0.0), T(1.0), T(0.0), T(1.0))


class TestLogD2Categorical:
    def test_hand_computed(self):
        out = log_d2_categorical(T([0.5, 0.5]), T([0.25, 0.75]))
        assert float(out.exp()) == pytest.approx(0.25 / 0.25 + 0.25 / 0.75)

    @pytest.mark.parametrize("n", [2, 5, 20])
    def test_matches_direct_sum(self, n):
        rng = np.random.default_rng(n)
        p, q = rng.dirichlet(np.ones(n), size=(8,)), rng.dirichlet(np.ones(n), size=(8,))
        expected = np.log((p**2 / q).sum(-1))
        torch.testing.assert_close(log_d2_categorical(T(p), T(q)), T(expected))

    def test_zero_probabilities(self):
        p = T([[0.0, 0.5, 0.5], [0.5, 0.5, 0.0], [0.5, 0.0, 0.5]])
        q = T([[0.0, 0.5, 0.5], [0.5, 0.0, 0.5], [0.2, 0.3, 0.5]])
        out = log_d2_categorical(p, q)
        assert float(out[0]) == pytest.approx(0.0)  # 0/0 contributes nothing
        assert torch.isinf(out[1]) and out[1] > 0  # q = 0 < p
        assert float(out[2].exp()) == pytest.approx(0.25 / 0.2 + 0.25 / 0.5)
        assert not out.isnan().any()

    def test_log_space_beyond_float64_range(self):
        q = T([1.0, 5e-324], dtype=torch.float64)  # subnormal: 0.25 / q overflows
        out = log_d2_categorical(T([0.5, 0.5], dtype=torch.float64), q)
        expected = 2 * math.log(0.5) - math.log(5e-324)
        assert float(out) == pytest.approx(expected, rel=1e-6) and math.isfinite(float(out))

    def test_self_divergence_and_shape(self):
        p = torch.softmax(torch.randn(3, 4, 6, generator=torch.Generator().manual_seed(0)), -1)
        out = log_d2_categorical(p, p)
        assert out.shape == (3, 4)
        torch.testing.assert_close(out, torch.zeros(3, 4), atol=1e-6, rtol=0)

    @pytest.mark.parametrize(
        "p, q, name",
        [([0.5, 0.6], [0.5, 0.5], "probs"), ([-0.1, 1.1], [0.5, 0.5], "probs"),
         ([0.5, 0.5], [float("nan"), 0.5], "probs_b"), ([0.5, 0.5], [0.9, 0.3], "probs_b")],
    )
    def test_validation(self, p, q, name):
        with pytest.raises(ValueError, match=name):
            log_d2_categorical(T(p), T(q))

    def test_not_broadcastable(self):
        with pytest.raises(ValueError, match="broadcastable"):
            log_d2_categorical(torch.full((3,), 1 / 3), torch.full((2,), 0.5))
