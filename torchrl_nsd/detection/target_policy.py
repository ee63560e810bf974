"""Per-state target policy π_μ minimising d2(π‖π1) + d2(π‖π2) (paper Sec. 4, Eq. 14-24).

The target policy used by NSD-RL to compare the returns of two iterations is chosen,
state by state, to minimise the sum of the exponentiated 2-Rényi divergences from the two
behaviour policies (Eq. 14). For Gibbs (categorical) policies the minimiser has a closed
form (Eq. 22-24). For diagonal Gaussian policies there is none: we minimise the convex
log-space objective ``F = log(d2(π‖π1) + d2(π‖π2))`` over ``(μ, v = σ²)`` inside the
domain of Eq. 15 with a damped Newton method, vectorised over all states.
"""
from __future__ import annotations

import torch

from torchrl_nsd._validation import (
    check_finite_tensor,
    check_positive_int,
    check_positive_real,
    check_positive_tensor,
)
from torchrl_nsd.detection.renyi import _as_tensor, _broadcast, _check_probs

__all__ = ["optimal_target_gaussian", "optimal_target_categorical"]

_ARMIJO_C1 = 1e-4
_FRACTION_TO_BOUNDARY = 0.99
_MAX_BACKTRACKS = 60


def _log_d2_terms(mu, v, m, q, c=None):
    """Per-dimension ℓ = log d2_j and its first/second derivatives in (μ_j, v_j).

    ℓ = log q - ½ log v - ½ log c + δ²/c with c = 2q - v, δ = μ - m (Sec. 4.1); ``c``
    may be passed when it is known more accurately than ``2q - v``.
    """
    if c is None:
        c = 2.0 * q - v
    delta = mu - m
    inv_c = 1.0 / c
    d_c = delta * inv_c
    ell = q.log() - 0.5 * v.log() - 0.5 * c.log() + delta * d_c
    g_mu = 2.0 * d_c
    g_v = -0.5 / v + 0.5 * inv_c + d_c.square()
    h_mm = 2.0 * inv_c
    h_mv = 2.0 * d_c * inv_c
    h_vv = 0.5 / v.square() + 0.5 * inv_c.square() + 2.0 * d_c.square() * inv_c
    return ell, g_mu, g_v, h_mm, h_mv, h_vv


def _objective(mu, v, m1, q1, m2, q2):
    """F = log(d2(π‖π1) + d2(π‖π2)) per state; d2 of a diagonal Gaussian is Π_j d2_j."""
    ell1 = (q1.log() - 0.5 * v.log() - 0.5 * (2.0 * q1 - v).log()
            + (mu - m1).square() / (2.0 * q1 - v)).sum(-1)
    ell2 = (q2.log() - 0.5 * v.log() - 0.5 * (2.0 * q2 - v).log()
            + (mu - m2).square() / (2.0 * q2 - v)).sum(-1)
    return torch.logaddexp(ell1, ell2)


def _newton_direction(mu, v, m1, q1, m2, q2):
    """Objective, gradient and Newton direction of F at (μ, v), all states at once.

    ∇F = Σ_i w_i ∇L_i and ∇²F = Σ_i w_i H_i + w1 w2 (g1 - g2)(g1 - g2)ᵀ with softmax
    weights w of (L1, L2); the first term is block-diagonal (one 2x2 block per action
    dimension), the second has rank one and is handled by Sherman-Morrison.
    """
    l1, gm1, gv1, hmm1, hmv1, hvv1 = _log_d2_terms(mu, v, m1, q1)
    l2, gm2, gv2, hmm2, hmv2, hvv2 = _log_d2_terms(mu, v, m2, q2)
    big_l1, big_l2 = l1.sum(-1), l2.sum(-1)
    f = torch.logaddexp(big_l1, big_l2)
    w1 = torch.sigmoid(big_l1 - big_l2).unsqueeze(-1)
    w2 = torch.sigmoid(big_l2 - big_l1).unsqueeze(-1)
    g_mu = w1 * gm1 + w2 * gm2
    g_v = w1 * gv1 + w2 * gv2
    a = w1 * hmm1 + w2 * hmm2
    b = w1 * hmv1 + w2 * hmv2
    e = w1 * hvv1 + w2 * hvv2
    inv_det = 1.0 / (a * e - b.square())
    s = (w1 * w2).sqrt()
    u_mu = s * (gm1 - gm2)
    u_v = s * (gv1 - gv2)
    # A⁻¹(-g) and A⁻¹u block by block
    x_mu = (-e * g_mu + b * g_v) * inv_det
    x_v = (-a * g_v + b * g_mu) * inv_det
    y_mu = (e * u_mu - b * u_v) * inv_det
    y_v = (a * u_v - b * u_mu) * inv_det
    # Sherman-Morrison: (A + uuᵀ)⁻¹r = A⁻¹r - A⁻¹u (uᵀA⁻¹r) / (1 + uᵀA⁻¹u)
    u_x = (u_mu * x_mu + u_v * x_v).sum(-1, keepdim=True)
    u_y = (u_mu * y_mu + u_v * y_v).sum(-1, keepdim=True)
    coef = u_x / (1.0 + u_y)
    p_mu = x_mu - coef * y_mu
    p_v = x_v - coef * y_v
    slope = (g_mu * p_mu + g_v * p_v).sum(-1)  # gᵀp = -λ² (Newton decrement)
    return f, p_mu, p_v, slope


def _newton_step(mu, v, m1, q1, m2, q2, v_max, *, tol):
    """One damped Newton iteration for a batch of states.

    Returns ``(μ, v, continuing, stalled)``: ``stalled`` marks states whose line search
    found no decrease although their Newton decrement is still above ``tol``.
    """
    f, p_mu, p_v, slope = _newton_direction(mu, v, m1, q1, m2, q2)
    # fraction to boundary: keep 0 < v + α p_v < v_max in every dimension (Eq. 15)
    limit = torch.where(p_v < 0, v / (-p_v), (v_max - v) / p_v)
    limit = torch.where(p_v == 0, torch.full_like(limit, float("inf")), limit)
    alpha = (_FRACTION_TO_BOUNDARY * limit.amin(-1)).clamp(max=1.0)
    # states already within tol of the optimum take the (feasible) Newton step and stop:
    # their Armijo test would only compare float64 rounding errors
    small = -slope <= tol
    accepted = small.clone()
    # Armijo backtracking for the others; each round evaluates only the states still
    # searching
    searching = ~small
    for _ in range(_MAX_BACKTRACKS):
        idx = searching.nonzero().squeeze(-1)
        if idx.numel() == 0:
            break
        sel = [x.index_select(0, idx) for x in (mu, v, p_mu, p_v, m1, q1, m2, q2)]
        mu_s, v_s, pm_s, pv_s, m1_s, q1_s, m2_s, q2_s = sel
        a_s = alpha.index_select(0, idx)
        a = a_s.unsqueeze(-1)
        f_new = _objective(mu_s + a * pm_s, v_s + a * pv_s, m1_s, q1_s, m2_s, q2_s)
        ok = f_new <= f.index_select(0, idx) + _ARMIJO_C1 * a_s * slope.index_select(0, idx)
        accepted.index_copy_(0, idx, ok)
        searching.index_copy_(0, idx, ~ok)
        alpha.index_copy_(0, idx, torch.where(ok, a_s, 0.5 * a_s))
    step = accepted.unsqueeze(-1)
    a = alpha.unsqueeze(-1)
    mu = torch.where(step, mu + a * p_mu, mu)
    v = torch.where(step, v + a * p_v, v)
    return mu, v, accepted & ~small, ~accepted


def _dual_solve(m1, q1, m2, q2, *, max_iter):
    """Robust fallback: solve ``max_w min_x w L1 + (1-w) L2 + H(w)`` (= min_x F).

    ``log(e^a + e^b) = max_w w a + (1-w) b + H(w)`` with the binary entropy ``H`` makes
    min F a concave maximisation over the scalar ``s = logit w`` whose inner problem
    separates over the action dimensions: for fixed ``w`` the optimal μ_j is the
    ``w/c``-weighted mean and ``v_j`` solves a monotone 1-D equation. The outer
    optimality condition is ``L1 - L2 = s``, solved by safeguarded Newton in ``s``.
    """
    v_max = 2.0 * torch.minimum(q1, q2)
    off1, off2 = 2.0 * q1 - v_max, 2.0 * q2 - v_max  # c_i = off_i + (v_max - v), exactly
    delta2 = (m1 - m2).square()
    n = m1.shape[0]
    z = torch.zeros_like(m1)  # v = v_max sigmoid(z): geometric at both ends of Eq. 15
    s = torch.zeros(n, dtype=m1.dtype, device=m1.device)
    lo = torch.full_like(s, -float("inf"))
    hi = torch.full_like(s, float("inf"))
    active = torch.ones(n, dtype=torch.bool, device=m1.device)
    for _ in range(max_iter):
        w, w_c = torch.sigmoid(s).unsqueeze(-1), torch.sigmoid(-s).unsqueeze(-1)
        z = _dual_inner(z, w, w_c, v_max, off1, off2, delta2, max_iter=max_iter)
        v, r = v_max * torch.sigmoid(z), v_max * torch.sigmoid(-z)
        c1, c2 = off1 + r, off2 + r
        mu = m2 + (w * c2) / (w * c2 + w_c * c1) * (m1 - m2)
        l1, gm1, gv1, hmm1, hmv1, hvv1 = _log_d2_terms(mu, v, m1, q1, c1)
        l2, gm2, gv2, hmm2, hmv2, hvv2 = _log_d2_terms(mu, v, m2, q2, c2)
        psi = l1.sum(-1) - l2.sum(-1) - s  # decreasing in s; zero at the optimum
        # dψ/ds = -1 - w(1-w) Σ_j uᵀ H_j⁻¹ u, H_j = w H1_j + (1-w) H2_j, u = g1 - g2
        a, b, e = (w * x + w_c * y for x, y in ((hmm1, hmm2), (hmv1, hmv2), (hvv1, hvv2)))
        u_m, u_v = gm1 - gm2, gv1 - gv2
        quad = ((e * u_m.square() - 2.0 * b * u_m * u_v + a * u_v.square())
                / (a * e - b.square())).sum(-1)
        dpsi = -1.0 - (w * w_c).squeeze(-1) * quad
        lo = torch.where(psi > 0, s, lo)
        hi = torch.where(psi < 0, s, hi)
        step = (-psi / dpsi).clamp(-30.0, 30.0)
        s_new = s + step
        outside = (s_new < lo) | (s_new > hi) | ~s_new.isfinite()
        bracketed = lo.isfinite() & hi.isfinite()
        s_new = torch.where(outside & bracketed, 0.5 * (lo + hi), s_new)
        small = 1e-13 * (1.0 + s.abs())
        done = (psi == 0) | (step.abs() <= small) | (hi - lo <= small)
        s = torch.where(active, s_new, s)
        active &= ~done
        if not bool(active.any()):
            break
    return mu, v


def _dual_inner(z, w, w_c, v_max, off1, off2, delta2, *, max_iter):
    """Per dimension, minimise over v the weighted divergence with μ profiled out.

    With c_i = 2q_i - v and K = w(1-w)Δ², the reduced objective has derivative
    g'(v) = -1/(2v) + w/(2c1) + (1-w)/(2c2) + K/(w c2 + (1-w) c1)², increasing in v.
    Safeguarded Newton (bisection fallback) on g' = 0 in z, where v = v_max sigmoid(z).
    """
    k = w * w_c * delta2
    lo = torch.full_like(z, -690.0)
    hi = torch.full_like(z, 690.0)
    active = torch.ones_like(z, dtype=torch.bool)
    for _ in range(max_iter):
        sm = torch.sigmoid(-z)
        v, r = v_max * torch.sigmoid(z), v_max * sm
        c1, c2 = off1 + r, off2 + r
        cq = w * c2 + w_c * c1
        g1 = -0.5 / v + 0.5 * w / c1 + 0.5 * w_c / c2 + k / cq.square()
        # d g'/dz = g''(v) dv/dz with dv/dz = v sigmoid(-z); grouped to avoid overflow
        g2 = 0.5 * sm / v + v * (0.5 * w * (sm / c1) / c1 + 0.5 * w_c * (sm / c2) / c2
                                 + 2.0 * k * (sm / cq) / cq.square())
        lo = torch.where(g1 < 0, z, lo)
        hi = torch.where(g1 > 0, z, hi)
        step = -g1 / g2
        z_new = z + step
        outside = (z_new < lo) | (z_new > hi) | ~z_new.isfinite()
        z_new = torch.where(outside, 0.5 * (lo + hi), z_new)
        done = (g1 == 0) | (step.abs() <= 1e-13 * (1.0 + z.abs())) | (hi - lo <= 1e-13)
        z = torch.where(active, z_new, z)
        active &= ~done
        if not bool(active.any()):
            break
    return z


def optimal_target_gaussian(
    loc1, scale1, loc2, scale2, *, max_iter: int = 50, tol: float = 1e-10
) -> tuple[torch.Tensor, torch.Tensor]:
    """Diagonal Gaussian π_μ = argmin d2(π‖π1) + d2(π‖π2), for every state (Eq. 14, 15).

    Minimises ``F = log(d2(π‖π1) + d2(π‖π2))``, jointly strictly convex in
    ``(μ, v = σ²)`` and infinite at the boundary ``v → 0`` or ``v → 2 min(σ1², σ2²)`` of
    Eq. 15, so the unique minimiser is interior. The action dimensions are coupled
    because ``d2 = Π_j d2_j``. Damped Newton: start at ``v0 = min σ_i²`` and the
    precision-weighted mean, fraction-to-boundary rule (0.99) and Armijo backtracking;
    all states advance in parallel and each stops once its squared Newton decrement
    ``λ² = -gᵀp`` is at most ``tol`` (after taking that last step). Realistic states
    converge in a handful of iterations. For very distant policies ``F`` is nearly
    ``max(L1, L2)`` and Newton on ``F`` crawls along a sharp curved valley; states that
    have not converged after ``max_iter`` iterations, or whose line search stalls, are
    solved instead through the equivalent one-dimensional dual problem (see
    ``_dual_solve``). Computation is in float64; the result carries no gradient.

    Args:
        loc1: means of behaviour policy 1, shape ``[..., d]``.
        scale1: standard deviations of policy 1 (> 0), broadcastable.
        loc2: means of behaviour policy 2, broadcastable.
        scale2: standard deviations of policy 2 (> 0), broadcastable.
        max_iter: maximum number of Newton iterations on ``F`` before the dual fallback.
        tol: stopping threshold on the squared Newton decrement.

    Returns:
        ``(loc, scale)`` of π_μ, both of the broadcast shape ``[..., d]`` and of the
        (promoted) input dtype.

    Raises:
        ValueError: on NaN/inf means, non-positive scales, shapes that do not broadcast
            or invalid ``max_iter``/``tol``.

    Examples:
        >>> import torch
        >>> loc, scale = optimal_target_gaussian(
        ...     torch.tensor([10.0]), torch.tensor([13.0]),
        ...     torch.tensor([-1.0]), torch.tensor([4.0]))
        >>> [round(float(loc), 4), round(float(scale), 4)]  # paper Table 1
        [-0.3487, 4.8461]
    """
    max_iter = check_positive_int("max_iter", max_iter)
    tol = check_positive_real("tol", tol)
    loc1 = check_finite_tensor("loc1", _as_tensor("loc1", loc1))
    scale1 = check_positive_tensor("scale1", _as_tensor("scale1", scale1))
    loc2 = check_finite_tensor("loc2", _as_tensor("loc2", loc2))
    scale2 = check_positive_tensor("scale2", _as_tensor("scale2", scale2))
    loc1, scale1, loc2, scale2 = _broadcast(
        ("loc1", "scale1", "loc2", "scale2"), (loc1, scale1, loc2, scale2)
    )
    out_dtype, shape = loc1.dtype, loc1.shape
    d = shape[-1]
    if loc1.numel() == 0:
        return loc1.detach().clone(), scale1.detach().clone()
    m1, m2 = (x.detach().to(torch.float64).reshape(-1, d) for x in (loc1, loc2))
    q1, q2 = (x.detach().to(torch.float64).reshape(-1, d).square() for x in (scale1, scale2))
    v_max = 2.0 * torch.minimum(q1, q2)  # Eq. 15: σ² < 2 min(σ1², σ2²)

    # start: v0 = min σ_i², μ0 = precision-weighted mean
    v = torch.minimum(q1, q2)
    mu = (m1 / q1 + m2 / q2) / (1.0 / q1 + 1.0 / q2)
    active = torch.ones(m1.shape[0], dtype=torch.bool, device=m1.device)
    failed = torch.zeros_like(active)
    for _ in range(max_iter):
        # work on the states that have not converged yet (per-state convergence masks)
        idx = active.nonzero().squeeze(-1)
        if idx.numel() == 0:
            break
        params = [x.index_select(0, idx) for x in (m1, q1, m2, q2, v_max)]
        mu_a, v_a, still, stalled = _newton_step(
            mu.index_select(0, idx), v.index_select(0, idx), *params, tol=tol
        )
        mu.index_copy_(0, idx, mu_a)
        v.index_copy_(0, idx, v_a)
        active.index_copy_(0, idx, still)
        failed.index_copy_(0, idx, stalled)
    # states where Newton on F did not converge (distant policies: F is then nearly
    # max(L1, L2) with a sharp curved valley) are solved through the dual problem
    idx = (active | failed).nonzero().squeeze(-1)
    if idx.numel() > 0:
        mu_a, v_a = _dual_solve(*(x.index_select(0, idx) for x in (m1, q1, m2, q2)),
                                max_iter=max(max_iter, 100))
        mu.index_copy_(0, idx, mu_a)
        v.index_copy_(0, idx, v_a)
    return mu.reshape(shape).to(out_dtype), v.sqrt().reshape(shape).to(out_dtype)


def optimal_target_categorical(probs1, probs2) -> torch.Tensor:
    """Categorical π_μ = argmin d2(π‖π1) + d2(π‖π2), closed form (Eq. 16-24).

    ``p_h = q1_h q2_h / ((q1_h + q2_h) C)`` with ``C = Σ_h q1_h q2_h / (q1_h + q2_h)``
    (Eq. 22, 24); actions with ``q1_h = 0`` or ``q2_h = 0`` get ``p_h = 0`` (``0/0 → 0``).
    The optimal objective is ``1 / C``. Computed in float64 as ``q1 · (q2 / (q1 + q2))``,
    which does not underflow beyond the inputs themselves.

    Args:
        probs1: probabilities of behaviour policy 1, shape ``[..., n]``.
        probs2: probabilities of behaviour policy 2, broadcastable.

    Returns:
        π_μ's probabilities, of the broadcast shape and the (promoted) input dtype.

    Raises:
        ValueError: on invalid probabilities, shapes that do not broadcast, or a state
            where the two supports are disjoint (every π has infinite divergence).

    Examples:
        >>> import torch
        >>> optimal_target_categorical(torch.tensor([0.5, 0.5]), torch.tensor([0.5, 0.5]))
        tensor([0.5000, 0.5000])
    """
    probs1 = _check_probs("probs1", probs1)
    probs2 = _check_probs("probs2", probs2)
    q1, q2 = _broadcast(("probs1", "probs2"), (probs1, probs2))
    out_dtype = q1.dtype
    q1, q2 = q1.to(torch.float64), q2.to(torch.float64)
    total = q1 + q2
    pos = total > 0
    ratio = torch.where(pos, q2 / torch.where(pos, total, torch.ones_like(total)), 0.0)
    h = q1 * ratio  # q1 q2 / (q1 + q2), Eq. 22
    c = h.sum(-1, keepdim=True)  # Eq. 24
    if not bool((c > 0).all()):
        raise ValueError(
            "probs1 and probs2 have disjoint supports in some state: no target policy has a "
            "finite divergence from both"
        )
    return (h / c).to(out_dtype)
