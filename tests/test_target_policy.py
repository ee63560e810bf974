"""Tests of the per-state target policy π_μ (paper Eq. 14-24, notes §4)."""
from __future__ import annotations

import math
import statistics
import time

import numpy as np
import pytest
import torch
from scipy import optimize

from torchrl_nsd.detection import (
    log_d2_categorical,
    log_d2_gaussian,
    optimal_target_categorical,
    optimal_target_gaussian,
)

D64 = torch.float64


def t64(x):
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def log_objective(loc, scale, loc1, scale1, loc2, scale2):
    """F = log(d2(π‖π1) + d2(π‖π2)) through the (quadrature-checked) divergence."""
    return torch.logaddexp(log_d2_gaussian(loc, scale, loc1, scale1),
                           log_d2_gaussian(loc, scale, loc2, scale2))


def np_log_objective(mu, v, m1, q1, m2, q2):
    """Independent numpy version of F in (μ, v); +inf outside the domain of Eq. 15."""
    c1, c2 = 2 * q1 - v, 2 * q2 - v
    if np.any(v <= 0) or np.any(c1 <= 0) or np.any(c2 <= 0):
        return np.inf
    l1 = np.sum(np.log(q1) - 0.5 * np.log(v) - 0.5 * np.log(c1) + (mu - m1) ** 2 / c1)
    l2 = np.sum(np.log(q2) - 0.5 * np.log(v) - 0.5 * np.log(c2) + (mu - m2) ** 2 / c2)
    return np.logaddexp(l1, l2)


def scipy_solve(m1, s1, m2, s2):
    """Bounded L-BFGS-B in rescaled variables (z = (μ - c)/σ_ref, w = v/σ_ref²), 3 starts."""
    q1, q2 = s1**2, s2**2
    ref = np.minimum(s1, s2)
    centre = (m1 / q1 + m2 / q2) / (1 / q1 + 1 / q2)
    d = len(m1)
    wmax = 2 * np.minimum(q1, q2) / ref**2

    def fun(x):
        return np_log_objective(centre + ref * x[:d], ref**2 * x[d:], m1, q1, m2, q2)

    best = None
    for frac in (0.1, 0.5, 0.9):
        x0 = np.concatenate([np.zeros(d), frac * wmax])
        bounds = [(None, None)] * d + [(1e-10 * w, w * (1 - 1e-10)) for w in wmax]
        res = optimize.minimize(fun, x0, method="L-BFGS-B", bounds=bounds,
                                options={"ftol": 1e-15, "gtol": 1e-11, "maxiter": 5000})
        if best is None or res.fun < best.fun:
            best = res
    return centre + ref * best.x[:d], ref * np.sqrt(best.x[d:]), best.fun


def random_states(n, d, seed, loc_sd=2.0, scale_range=(0.3, 3.0)):
    g = torch.Generator().manual_seed(seed)
    lo, hi = scale_range
    return (torch.randn(n, d, generator=g, dtype=D64) * loc_sd,
            lo + (hi - lo) * torch.rand(n, d, generator=g, dtype=D64),
            torch.randn(n, d, generator=g, dtype=D64) * loc_sd,
            lo + (hi - lo) * torch.rand(n, d, generator=g, dtype=D64))


class TestGaussianPaperOracle:
    def test_table1(self):
        args = (t64([10.0]), t64([13.0]), t64([-1.0]), t64([4.0]))
        loc, scale = optimal_target_gaussian(*args)
        assert float(loc) == pytest.approx(-0.3487, abs=5e-5)
        assert float(scale) == pytest.approx(4.8461, abs=5e-5)
        assert float(log_objective(loc, scale, *args).exp()) == pytest.approx(3.9533, abs=5e-5)

    def test_symmetric_in_the_two_policies(self):
        a = optimal_target_gaussian(t64([10.0]), t64([13.0]), t64([-1.0]), t64([4.0]))
        b = optimal_target_gaussian(t64([-1.0]), t64([4.0]), t64([10.0]), t64([13.0]))
        torch.testing.assert_close(a, b)

    @pytest.mark.parametrize("mean1, objective", [(1.0, 3.12), (35.0, 47.23), (50.0, 586.86)])
    def test_table2(self, mean1, objective):
        args = (t64([mean1]), t64([13.0]), t64([-1.0]), t64([4.0]))
        loc, scale = optimal_target_gaussian(*args)
        assert float(log_objective(loc, scale, *args).exp()) == pytest.approx(objective, abs=5e-3)

    def test_table2_last_row_beats_the_paper(self):
        # the paper reports 7.93e12 for N(100, 13): its optimiser stopped early; a grid
        # search confirms a much lower optimum
        args = (t64([100.0]), t64([13.0]), t64([-1.0]), t64([4.0]))
        loc, scale = optimal_target_gaussian(*args)
        ours = float(log_objective(loc, scale, *args))
        mu = np.linspace(-1.0, 100.0, 1501)[:, None]
        v = np.linspace(1e-4, 32.0 - 1e-4, 1501)[None, :]
        c1, c2 = 2 * 169.0 - v, 2 * 16.0 - v
        grid = np.logaddexp(
            np.log(169.0) - 0.5 * np.log(v * c1) + (mu - 100.0) ** 2 / c1,
            np.log(16.0) - 0.5 * np.log(v * c2) + (mu + 1.0) ** 2 / c2,
        )
        assert ours <= grid.min() + 1e-12
        assert ours > grid.min() - 1e-2  # the grid is fine enough to be close
        assert math.exp(ours) < 7.93e12 / 1e3


class TestGaussianAgainstScipy:
    @pytest.mark.parametrize("d", [1, 2, 3])
    @pytest.mark.parametrize("seed", [0, 1])
    def test_matches_bounded_minimize(self, d, seed):
        m1, s1, m2, s2 = random_states(3, d, seed)
        loc, scale = optimal_target_gaussian(m1, s1, m2, s2)
        for i in range(3):
            ref = torch.minimum(s1[i], s2[i]).numpy()
            sp_loc, sp_scale, sp_f = scipy_solve(m1[i].numpy(), s1[i].numpy(),
                                                 m2[i].numpy(), s2[i].numpy())
            ours = np_log_objective(loc[i].numpy(), scale[i].numpy() ** 2, m1[i].numpy(),
                                    s1[i].numpy() ** 2, m2[i].numpy(), s2[i].numpy() ** 2)
            assert ours <= sp_f + 1e-10 * max(1.0, abs(sp_f))
            np.testing.assert_allclose(loc[i].numpy() / ref, sp_loc / ref, atol=1e-4)
            np.testing.assert_allclose(scale[i].numpy() / ref, sp_scale / ref, atol=1e-4)


class TestGaussianOptimality:
    @pytest.mark.parametrize("d", [1, 2, 3])
    def test_gradient_vanishes(self, d):
        m1, s1, m2, s2 = random_states(2000, d, seed=10 + d)
        loc, scale = optimal_target_gaussian(m1, s1, m2, s2)
        mu = loc.clone().requires_grad_()
        v = scale.square().clone().requires_grad_()
        f = log_objective(mu, v.sqrt(), m1, s1, m2, s2)
        g_mu, g_v = torch.autograd.grad(f.sum(), (mu, v))
        # dimensionless gradients: ∂F/∂μ·σ and ∂F/∂v·v
        assert (g_mu * scale).abs().max() < 1e-6
        assert (g_v * v).abs().max() < 1e-6

    @pytest.mark.parametrize("d", [1, 3])
    def test_interior_and_lower_than_perturbations(self, d):
        m1, s1, m2, s2 = random_states(500, d, seed=20 + d)
        loc, scale = optimal_target_gaussian(m1, s1, m2, s2)
        v_max = 2 * torch.minimum(s1, s2).square()
        assert (scale.square() < v_max).all() and (scale > 0).all()
        f0 = log_objective(loc, scale, m1, s1, m2, s2)
        g = torch.Generator().manual_seed(5)
        for _ in range(20):
            dmu = 1e-3 * scale * torch.randn(loc.shape, generator=g, dtype=D64)
            dv = torch.exp(1e-3 * torch.randn(loc.shape, generator=g, dtype=D64))
            f = log_objective(loc + dmu, scale * dv, m1, s1, m2, s2)
            assert (f >= f0 - 1e-12).all()

    def test_mean_between_behaviour_means_1d(self):
        m1, s1, m2, s2 = random_states(1000, 1, seed=3)
        loc, _ = optimal_target_gaussian(m1, s1, m2, s2)
        lo, hi = torch.minimum(m1, m2), torch.maximum(m1, m2)
        assert ((loc >= lo - 1e-12) & (loc <= hi + 1e-12)).all()


class TestGaussianEdgeCases:
    @pytest.mark.parametrize("d", [1, 3])
    def test_identical_policies(self, d):
        m1, s1, _, _ = random_states(50, d, seed=1)
        loc, scale = optimal_target_gaussian(m1, s1, m1, s1)
        torch.testing.assert_close(loc, m1, rtol=0, atol=1e-12)
        torch.testing.assert_close(scale, s1, rtol=0, atol=1e-12)

    @pytest.mark.parametrize("eps", [1e-4, 1e4])
    def test_scale_invariance_tiny_and_huge_scales(self, eps):
        # d2 is invariant under a common affine map of the action, so π_μ transforms along
        m1, s1, m2, s2 = random_states(200, 2, seed=4)
        loc, scale = optimal_target_gaussian(m1, s1, m2, s2)
        loc_e, scale_e = optimal_target_gaussian(eps * m1 + 7.0, eps * s1, eps * m2 + 7.0, eps * s2)
        torch.testing.assert_close((loc_e - 7.0) / eps, loc, rtol=0, atol=1e-6 + 1e-9 / eps)
        torch.testing.assert_close(scale_e / eps, scale, rtol=1e-8, atol=0)

    def test_nearly_deterministic(self):
        args = (t64([[0.0]]), t64([[1e-4]]), t64([[1e-4]]), t64([[2e-4]]))
        loc, scale = optimal_target_gaussian(*args)
        sp_loc, sp_scale, _ = scipy_solve(*(a[0].numpy() for a in args))
        np.testing.assert_allclose(loc[0].numpy(), sp_loc, atol=1e-9)
        np.testing.assert_allclose(scale[0].numpy(), sp_scale, rtol=1e-4)

    def test_very_distant_symmetric(self):
        # symmetric case: μ* is the midpoint and ∂F/∂v = 0 reduces to one equation in v
        d_half, q = 500.0, 1.0
        loc, scale = optimal_target_gaussian(t64([0.0]), t64([1.0]), t64([1e3]), t64([1.0]))
        v_star = optimize.brentq(
            lambda v: -0.5 / v + 0.5 / (2 * q - v) + d_half**2 / (2 * q - v) ** 2,
            1e-14, 2 * q - 1e-14, xtol=1e-300, rtol=1e-14,
        )
        assert float(loc) == pytest.approx(500.0, rel=1e-12)
        assert float(scale) ** 2 == pytest.approx(v_star, rel=1e-9)

    def test_very_distant_asymmetric_finite(self):
        args = (t64([[0.0, 1.0]]), t64([[1.0, 0.5]]), t64([[1e3, -1e3]]), t64([[3.0, 2.0]]))
        loc, scale = optimal_target_gaussian(*args)
        assert loc.isfinite().all() and scale.isfinite().all() and (scale > 0).all()
        f = log_objective(loc, scale, *args)
        assert f.isfinite().all() and float(f) > 1e5  # raw d2 would overflow float64
        mu = loc.clone().requires_grad_()
        v = scale.square().clone().requires_grad_()
        g_mu, g_v = torch.autograd.grad(log_objective(mu, v.sqrt(), *args).sum(), (mu, v))
        assert not (g_mu.isnan().any() or g_v.isnan().any())
        # relative to the size of F, the gradient is at float64 noise level
        assert (g_mu * scale).abs().max() < 1e-9 * float(f)
        assert (g_v * v).abs().max() < 1e-9 * float(f)

    def test_float32_and_batch_shape(self):
        m1, s1, m2, s2 = random_states(24, 2, seed=8)
        shaped = [x.reshape(2, 3, 4, 2) for x in (m1, s1, m2, s2)]
        loc64, scale64 = optimal_target_gaussian(*shaped)
        loc32, scale32 = optimal_target_gaussian(*(x.float() for x in shaped))
        assert loc32.dtype == torch.float32 and loc32.shape == (2, 3, 4, 2)
        torch.testing.assert_close(loc32, loc64.float(), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(scale32, scale64.float(), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(loc64.reshape(24, 2), optimal_target_gaussian(m1, s1, m2, s2)[0])

    def test_broadcasting_shared_policy(self):
        loc, scale = optimal_target_gaussian(torch.zeros(5, 1), torch.ones(1), torch.ones(5, 1),
                                             torch.full((5, 1), 2.0))
        assert loc.shape == (5, 1) and torch.allclose(loc, loc[0])

    @pytest.mark.parametrize(
        "kwargs, name",
        [({"max_iter": 0}, "max_iter"), ({"tol": -1.0}, "tol"), ({"tol": float("nan")}, "tol")],
    )
    def test_bad_options(self, kwargs, name):
        with pytest.raises(ValueError, match=name):
            optimal_target_gaussian(t64([0.0]), t64([1.0]), t64([1.0]), t64([1.0]), **kwargs)

    @pytest.mark.parametrize("position, bad, name",
                             [(1, 0.0, "scale1"), (3, -2.0, "scale2"), (0, float("nan"), "loc1")])
    def test_bad_inputs(self, position, bad, name):
        args = [t64([0.0]), t64([1.0]), t64([1.0]), t64([1.0])]
        args[position] = t64([bad])
        with pytest.raises(ValueError, match=name):
            optimal_target_gaussian(*args)

    def test_not_broadcastable(self):
        with pytest.raises(ValueError, match="broadcastable"):
            optimal_target_gaussian(torch.zeros(3), torch.ones(2), torch.zeros(3), torch.ones(3))


class TestGaussianDistantPolicies:
    """Far-apart policies: F ≈ max(L1, L2) and the dual fallback takes over."""

    @pytest.mark.parametrize("d", [1, 2, 3])
    def test_gradient_vanishes_relative_to_objective(self, d):
        m1, s1, m2, s2 = random_states(300, d, seed=30 + d, loc_sd=50.0)
        loc, scale = optimal_target_gaussian(m1, s1, m2, s2)
        mu = loc.clone().requires_grad_()
        v = scale.square().clone().requires_grad_()
        f = log_objective(mu, v.sqrt(), m1, s1, m2, s2)
        assert f.isfinite().all() and f.median() > 50
        g_mu, g_v = torch.autograd.grad(f.sum(), (mu, v))
        size = f.detach().abs().clamp(min=1.0).unsqueeze(-1)
        assert ((g_mu * scale).abs() / size).max() < 1e-8
        assert ((g_v * v).abs() / size).max() < 1e-8

    @pytest.mark.parametrize("seed", [0, 1])
    def test_matches_scipy(self, seed):
        m1, s1, m2, s2 = random_states(2, 2, seed=40 + seed, loc_sd=20.0)
        loc, scale = optimal_target_gaussian(m1, s1, m2, s2)
        for i in range(2):
            _, _, sp_f = scipy_solve(m1[i].numpy(), s1[i].numpy(), m2[i].numpy(), s2[i].numpy())
            ours = np_log_objective(loc[i].numpy(), scale[i].numpy() ** 2, m1[i].numpy(),
                                    s1[i].numpy() ** 2, m2[i].numpy(), s2[i].numpy() ** 2)
            assert ours <= sp_f + 1e-10 * abs(sp_f)

    @pytest.mark.parametrize("d", [1, 3])
    def test_fallback_agrees_with_newton(self, d):
        # max_iter=1 sends almost every state through the dual solver
        m1, s1, m2, s2 = random_states(400, d, seed=50 + d)
        loc, scale = optimal_target_gaussian(m1, s1, m2, s2)
        loc_f, scale_f = optimal_target_gaussian(m1, s1, m2, s2, max_iter=1)
        ref = torch.minimum(s1, s2)
        torch.testing.assert_close(loc_f / ref, loc / ref, rtol=0, atol=1e-8)
        torch.testing.assert_close(scale_f / ref, scale / ref, rtol=0, atol=1e-8)


class TestGaussianSpeed:
    def test_40k_one_dim_states(self, record_property):
        m1, s1, m2, s2 = random_states(40_000, 1, seed=0, loc_sd=1.0, scale_range=(0.2, 1.2))
        # one thread: OpenMP threads slow down badly when another process holds a core
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            optimal_target_gaussian(m1, s1, m2, s2)  # warm-up
            times = []
            for _ in range(5):
                start = time.perf_counter()
                loc, scale = optimal_target_gaussian(m1, s1, m2, s2)
                times.append(time.perf_counter() - start)
        finally:
            torch.set_num_threads(threads)
        median = statistics.median(times)
        record_property("median_seconds_40k_states", median)
        assert loc.isfinite().all() and scale.isfinite().all()
        assert median < 5.0  # loose: the machine may be shared; typically ~0.1 s


class TestCategorical:
    @staticmethod
    def _scipy(q1, q2):
        support = (q1 > 0) & (q2 > 0)
        n = len(q1)

        def fun(p):
            return np.sum(np.where(support, p**2 / np.where(support, q1, 1), 0.0)
                          + np.where(support, p**2 / np.where(support, q2, 1), 0.0))

        bounds = [(0.0, 1.0) if s else (0.0, 0.0) for s in support]
        res = optimize.minimize(fun, np.where(support, 1.0, 0.0) / support.sum(), method="SLSQP",
                                bounds=bounds, constraints=[{"type": "eq", "fun": lambda p: p.sum() - 1}],
                                options={"ftol": 1e-14, "maxiter": 1000})
        assert res.success and n == len(res.x)
        return res.x, res.fun

    @pytest.mark.parametrize("n", [2, 3, 6])
    @pytest.mark.parametrize("seed", [0, 1])
    def test_matches_constrained_minimize(self, n, seed):
        rng = np.random.default_rng(seed)
        q1, q2 = rng.dirichlet(np.ones(n)), rng.dirichlet(np.ones(n))
        p = optimal_target_categorical(t64(q1), t64(q2))
        sp_p, sp_f = self._scipy(q1, q2)
        np.testing.assert_allclose(p.numpy(), sp_p, atol=1e-6)
        ours = float(torch.logaddexp(log_d2_categorical(p, t64(q1)), log_d2_categorical(p, t64(q2))).exp())
        assert ours == pytest.approx(sp_f, rel=1e-8)
        # optimal value 1 / C, Eq. 24
        assert ours == pytest.approx(1.0 / np.sum(q1 * q2 / (q1 + q2)), rel=1e-12)

    def test_zero_probabilities(self):
        q1 = t64([0.0, 0.0, 0.5, 0.5])
        q2 = t64([0.0, 0.4, 0.3, 0.3])
        p = optimal_target_categorical(q1, q2)
        assert not p.isnan().any()
        assert float(p[0]) == 0.0 and float(p[1]) == 0.0
        sp_p, _ = self._scipy(q1.numpy(), q2.numpy())
        np.testing.assert_allclose(p.numpy(), sp_p, atol=1e-6)
        assert torch.isfinite(log_d2_categorical(p, q1)) and torch.isfinite(log_d2_categorical(p, q2))

    def test_identical_and_batched(self):
        probs = torch.softmax(torch.randn(4, 3, 5, generator=torch.Generator().manual_seed(2)), -1)
        p = optimal_target_categorical(probs, probs)
        assert p.dtype == torch.float32 and p.shape == (4, 3, 5)
        torch.testing.assert_close(p, probs)
        torch.testing.assert_close(p.sum(-1), torch.ones(4, 3))

    def test_tiny_probabilities_do_not_underflow(self):
        q1 = t64([1.0 - 2e-300, 1e-300, 1e-300])
        q2 = t64([1.0 - 2e-200, 1e-200, 1e-200])
        p = optimal_target_categorical(q1, q2)
        assert float(p[1]) > 0 and float(p[1]) == pytest.approx(1e-300, rel=1e-9)

    def test_disjoint_supports(self):
        with pytest.raises(ValueError, match="disjoint"):
            optimal_target_categorical(t64([[0.5, 0.5], [1.0, 0.0]]), t64([[0.5, 0.5], [0.0, 1.0]]))

    @pytest.mark.parametrize("name", ["probs1", "probs2"])
    def test_validation(self, name):
        good, bad = t64([0.5, 0.5]), t64([0.7, 0.7])
        args = (bad, good) if name == "probs1" else (good, bad)
        with pytest.raises(ValueError, match=name):
            optimal_target_categorical(*args)
