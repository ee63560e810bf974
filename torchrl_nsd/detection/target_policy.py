"""Per-state target policy π_μ minimising d2(π‖π1) + d2(π‖π2) (paper Sec. 4, Eq. 14-24).

The target policy used by NSD-RL to compare the returns of two iterations is chosen,
state by state, to minimise the sum of the exponentiated 2-Rényi divergences from the two
behaviour policies (Eq. 14). For Gibbs (categorical) policies the minimiser has a closed
form (Eq. 22-24). For diagonal Gaussian policies there is none: we minimise the convex
log-space objective ``F = log(d2(π‖π1) + d2(π‖π2))`` over ``(μ, v = σ²)`` inside the
domain of Eq. 15 with a damped Newton method, vectorised over all states.
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from torchrl_nsd._validation import (
    check_positive_int,
    check_positive_real,
)
from torchrl_nsd.detection.renyi import _broadcast, _check_gaussian_pair, _check_probs

__all__ = ["optimal_target_gaussian", "optimal_target_categorical"]

_ARMIJO_C1 = 1e-4
# default tolerances on λ² (see optimal_target_gaussian): the final Newton step from
# λ² <= tol leaves an error of ~tol/2 in σ units (nearby policies); ~6e-8 is float32's
# own rounding
_TOL_FLOAT64 = 1e-10
_TOL_LOW_PRECISION = 1e-7
# Newton steps from points whose squared decrement λ² is at most this are taken without
# the Armijo test: there the full step decreases F by ≈ λ²/2 (relative error O(λ)), and
# the test would only cost an evaluation of F
_ARMIJO_SKIP = 1e-6
_FRACTION_TO_BOUNDARY = 0.99
_MAX_BACKTRACKS = 60


def _log_d2_terms(mu, v, m, q, c=None):
    """Per-dimension ℓ = log d2_j and its first/second derivatives in (μ_j, v_j).

    ℓ = log q - ½ log v - ½ log c + δ²/c with c = 2q - v, δ = μ - m (Sec. 4.1); ``c``
    may be passed when it is known more accurately than ``2q - v``. (Used by the dual
    fallback; the Newton iterations use the fused :func:`_newton_direction`.)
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


class _Problem:
    """Per-state constants of F for a set of states.

    ``flat`` (one action dimension) stores every per-dimension tensor with shape ``[n]``
    instead of ``[n, 1]``: the sums over dimensions are then no-ops and the per-state
    weights need no broadcasting, which saves a large share of the elementwise work.
    """

    __slots__ = ("m1", "m2", "two_q1", "two_q2", "v_max", "log_q12", "flat")

    def __init__(self, m1, two_q1, m2, two_q2, v_max, log_q12, flat):
        self.m1, self.m2, self.two_q1, self.two_q2 = m1, m2, two_q1, two_q2
        self.v_max, self.log_q12, self.flat = v_max, log_q12, flat

    @classmethod
    def build(cls, m1, q1, m2, q2, flat):
        two_q1, two_q2 = 2.0 * q1, 2.0 * q2
        # v_max = 2 min(σ1², σ2²) (Eq. 15); v_max - v is exactly min(c1, c2)
        return cls(m1, two_q1, m2, two_q2, torch.minimum(two_q1, two_q2), (q1 / q2).log_(), flat)

    def select(self, idx):
        pick = [x.index_select(0, idx) for x in (self.m1, self.two_q1, self.m2, self.two_q2,
                                                  self.v_max, self.log_q12)]
        return _Problem(*pick, self.flat)

    def rowsum(self, x):
        return x if self.flat else x.sum(-1)

    def col(self, x):
        return x if self.flat else x.unsqueeze(-1)


class _LogD2Parts(NamedTuple):
    """The pieces of ``L_i = log d2(π‖π_i)`` at (μ, v) shared by F and its derivatives (Sec. 4.1).

    Per dimension ``ℓ_i = log q_i - ½ log(v c_i) + δ_i²/c_i`` with ``c_i = 2q_i - v`` and
    ``δ_i = μ - m_i``.
    """

    r: torch.Tensor  # L1 - L2 per state (sets the softmax weights; the log v terms cancel)
    c1: torch.Tensor  # c_i = 2 q_i - v, per dimension
    c2: torch.Tensor
    ic1: torch.Tensor  # 1 / c_i
    ic2: torch.Tensor
    dc1: torch.Tensor  # δ_i / c_i
    dc2: torch.Tensor
    e2: torch.Tensor  # δ_2² / c_2


class _Direction(NamedTuple):
    """The Newton direction of F at a point, for every state."""

    f: torch.Tensor | None  # F at the point (None: not computed)
    p_mu: torch.Tensor  # the direction p = -(∇²F)⁻¹ ∇F, μ and v parts
    p_v: torch.Tensor
    slope: torch.Tensor  # ∇Fᵀp = -λ², λ the Newton decrement
    room: torch.Tensor  # v_max - v: what is left below the bound of Eq. 15


class _NewtonSystem(NamedTuple):
    """``(A + ww u uᵀ) p = -g`` for every state: the Newton system of F (see :func:`_newton_step`).

    ``A`` is block-diagonal with one 2x2 block ``[[a, b], [b, e]]`` per action dimension.
    """

    ww: torch.Tensor  # w1 w2, per state
    g_mu: torch.Tensor  # ∇F, μ and v parts
    g_v: torch.Tensor
    a: torch.Tensor  # the 2x2 blocks of A
    b: torch.Tensor
    e: torch.Tensor
    u_mu: torch.Tensor  # u = g1 - g2 (the gradients of L1 and L2), μ and v parts
    u_v: torch.Tensor


def _log_d2_parts(mu, v, pb) -> _LogD2Parts:
    """The pieces of ``L_i`` at (μ, v) shared by F and its derivatives (:class:`_LogD2Parts`)."""
    c1 = pb.two_q1 - v
    c2 = pb.two_q2 - v
    ic1, ic2 = c1.reciprocal(), c2.reciprocal()
    d1 = mu - pb.m1
    d2 = mu - pb.m2
    dc1, dc2 = d1 * ic1, d2 * ic2
    e1, e2 = d1.mul_(dc1), d2.mul_(dc2)  # δ_i²/c_i (overwrites δ_i)
    # ℓ1 - ℓ2 = log(q1/q2) + δ1²/c1 - δ2²/c2 - ½ log(c1/c2)
    r = pb.rowsum(torch.add(pb.log_q12, e1).sub_(e2).sub_((c1 * ic2).log_(), alpha=0.5))
    return _LogD2Parts(r, c1, c2, ic1, ic2, dc1, dc2, e2)


def _weights(r):
    """Softmax weights ``(w1, w2) = (sigmoid(r), sigmoid(-r))`` of ``(L1, L2)``, r = L1 - L2."""
    return torch.sigmoid(r), torch.sigmoid(r.neg())


def _log_sum(r, w1, w2, v, c2, e2, pb):
    """``F = log(e^{L1} + e^{L2}) = L2 + max(r, 0) - log max(w1, w2)``, ``log max(w) ∈ [-log 2, 0]``."""
    log_q2 = (0.5 * pb.two_q2).log_()
    big2 = pb.rowsum(log_q2.add_(e2).sub_((v * c2).log_(), alpha=0.5))
    return big2.add_(r.clamp_min(0.0)).sub_(torch.maximum(w1, w2).log_())


def _objective(mu, v, pb):
    """F = log(d2(π‖π1) + d2(π‖π2)) per state; d2 of a diagonal Gaussian is Π_j d2_j."""
    parts = _log_d2_parts(mu, v, pb)
    return _log_sum(parts.r, *_weights(parts.r), v, parts.c2, parts.e2, pb)


def _newton_direction(mu, v, pb, *, with_f=True) -> _Direction:
    """Objective, Newton direction and slope of F at (μ, v), all states at once.

    ∇F = Σ_i w_i ∇L_i and ∇²F = Σ_i w_i H_i + w1 w2 (g1 - g2)(g1 - g2)ᵀ with softmax
    weights w of (L1, L2); the first term is block-diagonal (one 2x2 block per action
    dimension), the second has rank one (see :func:`_newton_step`). The room left below the
    bound of Eq. 15 is for the fraction-to-boundary rule; ``F`` is None unless ``with_f``.
    """
    r, c1, c2, ic1, ic2, dc1, dc2, e2 = _log_d2_parts(mu, v, pb)
    w1, w2 = _weights(r)
    f = _log_sum(r, w1, w2, v, c2, e2, pb) if with_f else None
    inv_v = v.reciprocal()
    w1c, w2c = pb.col(w1), pb.col(w2)
    p1, p2 = w1c * ic1, w2c * ic2  # w_i / c_i
    s1, s2 = w1c * dc1, w2c * dc2  # w_i δ_i / c_i
    # derivatives of w1 ℓ1 + w2 ℓ2 per dimension (w1 + w2 = 1), see _log_d2_terms
    pp = p1 + p2
    g_mu = (s1 + s2).mul_(2.0)
    g_v = torch.addcmul(torch.addcmul((pp - inv_v).mul_(0.5), s1, dc1), s2, dc2)
    a = pp.mul_(2.0)
    b = torch.addcmul(s1 * ic1, s2, ic2).mul_(2.0)
    e = torch.addcmul(p1.mul_(ic1), p2, ic2).add_(inv_v.square_()).mul_(0.5)
    e.addcmul_(s1.mul_(dc1), ic1, value=2.0).addcmul_(s2.mul_(dc2), ic2, value=2.0)
    # rank-one term: u = g1 - g2 per dimension
    u_mu = (dc1 - dc2).mul_(2.0)
    u_v = torch.addcmul(torch.addcmul((ic1 - ic2).mul_(0.5), dc1, dc1), dc2, dc2, value=-1.0)
    p_mu, p_v, slope = _newton_step(_NewtonSystem(w1.mul_(w2), g_mu, g_v, a, b, e, u_mu, u_v), pb)
    return _Direction(f, p_mu, p_v, slope, pb.v_max - v)


def _newton_step(system: _NewtonSystem, pb) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``p = -(A + ww u uᵀ)⁻¹ g`` and the slope ``gᵀp = -λ²`` of the Newton system (its tensors
    are left as they are).

    One action dimension: one 2x2 system per state, solved exactly; otherwise
    Sherman-Morrison over the block-diagonal ``A``, O(d).
    """
    ww, g_mu, g_v, a, b, e, u_mu, u_v = system
    if pb.flat:
        # A + ww u uᵀ is one 2x2 matrix per state: Cramer's rule
        wu_mu, wu_v = ww * u_mu, ww * u_v
        a = torch.addcmul(a, wu_mu, u_mu)
        b = torch.addcmul(b, wu_mu, u_v)
        e = torch.addcmul(e, wu_v, u_v)
        # the results go into this function's buffers whose values are not needed any more:
        # a new buffer of a large batch can cost more (page faults) than the arithmetic
        inv_det = torch.mul(a, e, out=wu_v).addcmul_(b, b, value=-1.0).reciprocal_()
        p_mu = torch.mul(b, g_v, out=wu_mu).addcmul_(e, g_mu, value=-1.0).mul_(inv_det)
        p_v = b.mul_(g_mu).addcmul_(a, g_v, value=-1.0).mul_(inv_det)
        slope = torch.mul(g_mu, p_mu, out=a).addcmul_(g_v, p_v)
        return p_mu, p_v, slope
    s = pb.col(ww.sqrt())
    u_mu = u_mu * s
    u_v = u_v * s
    inv_det = torch.addcmul(a * e, b, b, value=-1.0).reciprocal_()
    # A⁻¹(-g) and A⁻¹u block by block
    x_mu = torch.addcmul(b * g_v, e, g_mu, value=-1.0).mul_(inv_det)
    x_v = torch.addcmul(b * g_mu, a, g_v, value=-1.0).mul_(inv_det)
    y_mu = torch.addcmul(e * u_mu, b, u_v, value=-1.0).mul_(inv_det)
    y_v = torch.addcmul(a * u_v, b, u_mu, value=-1.0).mul_(inv_det)
    # Sherman-Morrison: (A + uuᵀ)⁻¹r = A⁻¹r - A⁻¹u (uᵀA⁻¹r) / (1 + uᵀA⁻¹u)
    u_x = torch.addcmul(u_mu * x_mu, u_v, x_v).sum(-1, keepdim=True)
    u_y = torch.addcmul(u_mu * y_mu, u_v, y_v).sum(-1, keepdim=True).add_(1.0)
    coef = u_x.div_(u_y)
    p_mu = x_mu.sub_(coef * y_mu)
    p_v = x_v.sub_(coef * y_v)
    slope = torch.mul(g_mu, p_mu, out=y_mu).addcmul_(g_v, p_v).sum(-1)
    return p_mu, p_v, slope


def _max_step(v, p_v, room, pb):
    """Fraction-to-boundary step length: keep 0 < v + α p_v < v_max (Eq. 15).

    ``room = v_max - v``. The largest feasible α is ``1 / max_j rate_j`` with
    ``rate = max(-p_v / v, p_v / room)`` (one of the two is >= 0); returns
    ``min(1, 0.99 / rate)`` per state.
    """
    rate = torch.div(p_v, v.neg())
    rate = torch.maximum(rate, torch.div(p_v, room), out=rate)
    if not pb.flat:
        rate = rate.amax(-1)
    return rate.clamp_(min=_FRACTION_TO_BOUNDARY).reciprocal_().mul_(_FRACTION_TO_BOUNDARY)


def _start_and_direction(m1, q1, m2, q2, pb):
    """Starting point near the optimum for close policies, and the Newton direction there.

    F = log 2 + (L1 + L2)/2 + O((L1 - L2)²), so for nearby policies (the common case:
    consecutive iterates of a slowly learning policy) the optimum is close to the
    minimiser of L1 + L2 (weights w = ½ in ``_dual_solve``), which separates over the
    dimensions. With μ profiled out (the 1/c-weighted mean) its v solves
    ``-1/v + ½(1/c1 + 1/c2) + 2Δ²/(c1 + c2)² = 0``; for Δ = m1 - m2 = 0 this is the
    smaller root ``v_a = 8 q1 q2 / (3s + sqrt(9s² - 32 q1 q2))``, s = q1 + q2, of a
    quadratic (``9s² - 32 q1 q2 = 9(q1 - q2)² + 4 q1 q2``), and the Δ² term is taken into
    account to first order, ``v0 = v_a / (1 + Δ²/(4 v_a))`` (which also stays inside the
    domain for distant policies); ``μ0 = m2 + Δ c2 / (c1 + c2)``. The error is O(ε³) for
    policies at distance ε, against O(ε) for the plain ``v = min σ_i²`` and
    precision-weighted mean: for the typical change between two iterations the first
    Newton step already reaches the tolerance.

    At this point ``δ_i / c_i = ∓Δ / (c1 + c2) = ∓k`` exactly, which simplifies the
    derivatives of :func:`_newton_direction` (same formulas with ``δ1/c1 = -k``,
    ``δ2/c2 = k`` and ``w1 + w2 = 1``) and spares the cancellation in ``μ0 - m_i``.
    Returns ``(μ0, v0, direction)`` (F not computed).

    Temporaries are updated in place where the value they hold is not needed any more (the
    same operations: a new buffer of a large batch costs page faults).
    """
    p4 = (4.0 * q1).mul_(q2)
    dq = q1 - q2
    den = torch.addcmul(p4, dq, dq, value=9.0).sqrt_().add_(q1 + q2, alpha=3.0)
    v_a = p4.mul_(2.0).div_(den)
    delta = m1 - m2
    t = 4.0 * v_a
    v = v_a.mul_(t).div_(t.addcmul_(delta, delta))  # v_a / (1 + Δ²/(4 v_a))
    c1, c2 = pb.two_q1 - v, pb.two_q2 - v
    k = delta.div_(torch.add(c1, c2, out=t))  # Δ / (c1 + c2)
    mu = torch.addcmul(m2, k, c2)  # (m1 c2 + m2 c1) / (c1 + c2)
    ic1, ic2 = c1.reciprocal(), c2.reciprocal_()
    k2 = k * k
    # r = L1 - L2 = log(q1/q2) + δ1²/c1 - δ2²/c2 - ½ log(c1/c2), δ1²/c1 - δ2²/c2 = 2k²(q1 - q2)
    r = torch.addcmul(pb.log_q12, k2, dq, value=2.0, out=den if pb.flat else None)
    r = pb.rowsum(r.sub_(c1.mul_(ic2).log_(), alpha=0.5))
    w1, w2 = torch.sigmoid(r), r.neg_().sigmoid_()  # _weights(r), r overwritten
    inv_v = v.reciprocal()
    w1c, w2c = pb.col(w1), pb.col(w2)
    p1, p2 = w1c * ic1, w2c * ic2  # w_i / c_i
    pp = p1 + p2
    # 2 (w1 δ1/c1 + w2 δ2/c2)
    g_mu = (w2c - w1c).mul_(k).mul_(2.0) if pb.flat else k.mul(w2c - w1c).mul_(2.0)
    g_v = (pp - inv_v).mul_(0.5).add_(k2)
    b = (p2 - p1).mul_(k).mul_(2.0)
    e = p1.mul_(ic1).addcmul_(p2, ic2).add_(inv_v.square_()).mul_(0.5)
    a = pp.mul_(2.0)
    e.addcmul_(k2, a)  # + 2k² (w1/c1 + w2/c2)
    u_mu = k.mul_(-4.0)
    u_v = ic1.sub_(ic2).mul_(0.5)
    p_mu, p_v, slope = _newton_step(_NewtonSystem(w1.mul_(w2), g_mu, g_v, a, b, e, u_mu, u_v), pb)
    return mu, v, _Direction(None, p_mu, p_v, slope, pb.v_max - v)


def _backtrack(mu0, v0, p_mu, p_v, f0, slope, alpha, pb):
    """Armijo backtracking (α halved) from (μ0, v0) for states whose first trial failed.

    Returns ``(μ, v, accepted)``; states never accepted stay at (μ0, v0).
    """
    accepted = torch.zeros_like(f0, dtype=torch.bool)
    searching = torch.ones_like(accepted)
    for _ in range(_MAX_BACKTRACKS - 1):
        idx = searching.nonzero().squeeze(-1)
        if idx.numel() == 0:
            break
        alpha.index_copy_(0, idx, 0.5 * alpha.index_select(0, idx))
        sub = pb.select(idx)
        a_s = alpha.index_select(0, idx)
        a = sub.col(a_s)
        f_new = _objective(torch.addcmul(mu0.index_select(0, idx), a, p_mu.index_select(0, idx)),
                           torch.addcmul(v0.index_select(0, idx), a, p_v.index_select(0, idx)), sub)
        ok = f_new <= f0.index_select(0, idx) + _ARMIJO_C1 * a_s * slope.index_select(0, idx)
        accepted.index_copy_(0, idx, ok)
        searching.index_copy_(0, idx, ~ok)
    a = pb.col(torch.where(accepted, alpha, torch.zeros_like(alpha)))
    return torch.addcmul(mu0, a, p_mu), torch.addcmul(v0, a, p_v), accepted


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
    loc1, scale1, loc2, scale2, *, max_iter: int = 50, tol: float | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Diagonal Gaussian π_μ = argmin d2(π‖π1) + d2(π‖π2), for every state (Eq. 14, 15).

    Minimises ``F = log(d2(π‖π1) + d2(π‖π2))``, jointly strictly convex in
    ``(μ, v = σ²)`` and infinite at the boundary ``v → 0`` or ``v → 2 min(σ1², σ2²)`` of
    Eq. 15, so the unique minimiser is interior. The action dimensions are coupled
    because ``d2 = Π_j d2_j``. Damped Newton (see ``_newton_solve``): start at the
    minimiser of ``L1 + L2`` (``_start_and_direction``, exact for identical policies and
    O(ε³) off for policies at distance ε), fraction-to-boundary rule (0.99) and Armijo
    backtracking; all states advance in parallel and each stops once its squared Newton
    decrement ``λ² = -gᵀp`` is at most ``tol`` (after taking that last step). For nearby
    policies (consecutive iterates of a slowly learning policy) one Newton step is
    usually enough; realistic states converge in a handful of iterations. For very
    distant policies ``F`` is nearly ``max(L1, L2)`` and Newton on ``F`` crawls along a
    sharp curved valley; states that have not converged after ``max_iter`` iterations,
    or whose line search stalls, are solved instead through the equivalent
    one-dimensional dual problem (see ``_dual_solve``). Computation is in float64; the
    result carries no gradient.

    Any π_μ gives a valid test (optimality only lowers the variance of the IS
    estimates), so the default ``tol`` follows the precision of the result: the last
    Newton step from ``λ² <= tol`` leaves an error of about ``tol / 2`` in σ units for
    nearby policies (quadratic convergence), so ``1e-10`` for float64 results and
    ``1e-7`` for float32 (or lower precision) results, whose own rounding (~6e-8) is of
    the same size: measured within ~3 float32 ulps of the exact optimum (1 with 1e-10),
    F within 2e-13 relative of its minimum, from close to very distant policies.

    Args:
        loc1: means of behaviour policy 1, shape ``[..., d]``.
        scale1: standard deviations of policy 1 (> 0), broadcastable.
        loc2: means of behaviour policy 2, broadcastable.
        scale2: standard deviations of policy 2 (> 0), broadcastable.
        max_iter: maximum number of Newton iterations on ``F`` before the dual fallback.
        tol: stopping threshold on the squared Newton decrement; None (default): 1e-10
            for float64 results, 1e-7 otherwise.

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
    if tol is not None:
        tol = check_positive_real("tol", tol)
    loc1, scale1, loc2, scale2 = _check_gaussian_pair(
        ("loc1", "scale1", "loc2", "scale2"), (loc1, scale1, loc2, scale2)
    )
    out_dtype, shape = loc1.dtype, loc1.shape
    if tol is None:
        tol = _TOL_FLOAT64 if out_dtype == torch.float64 else _TOL_LOW_PRECISION
    d = shape[-1]
    if loc1.numel() == 0:
        return loc1.detach().clone(), scale1.detach().clone()
    m1, m2 = (x.detach().to(torch.float64).reshape(-1, d) for x in (loc1, loc2))
    q1, q2 = (_squared_float64(x, d) for x in (scale1, scale2))
    flat = d == 1
    if flat:  # one action dimension: work on [n] tensors (see _Problem)
        m1, q1, m2, q2 = (x.view(-1) for x in (m1, q1, m2, q2))
    mu, v = _newton_solve(m1, q1, m2, q2, flat, max_iter=max_iter, tol=tol)
    if flat:
        m1, q1, m2, q2, mu, v = (x.view(-1, 1) for x in (m1, q1, m2, q2, mu, v))
    return mu.reshape(shape).to(out_dtype), v.sqrt_().reshape(shape).to(out_dtype)  # v is ours


def _squared_float64(x, d):
    """``x²`` in float64, shape ``[-1, d]``: squared in place when the conversion copied ``x``
    (a new buffer of a large batch is not free)."""
    y = x.detach().to(torch.float64).reshape(-1, d)
    return y.square_() if x.dtype != torch.float64 else y.square()


class _TentativeStep(NamedTuple):
    """A Newton step taken without its Armijo test, which the next iteration checks."""

    mu: torch.Tensor  # the point it was taken from
    v: torch.Tensor
    p_mu: torch.Tensor  # its direction
    p_v: torch.Tensor
    f: torch.Tensor | None  # F at the point (None: not computed yet)
    slope: torch.Tensor  # ∇Fᵀp = -λ² at the point
    alpha: torch.Tensor  # the step length taken
    lam2: torch.Tensor  # λ² at the point

    def select(self, idx) -> _TentativeStep:
        return _TentativeStep(*(None if x is None else x.index_select(0, idx) for x in self))


def _armijo_repair(step: _TentativeStep, mu, v, direction: _Direction, pb):
    """Check the Armijo condition of the tentative ``step`` that led to (μ, v); backtrack the failures.

    ``direction`` (computed at (μ, v), with F) gives F there. The rare states whose step fails
    the test are moved back and backtracked (:func:`_backtrack`), and ``mu``, ``v`` and
    ``direction`` are updated in place for them. Steps from points with ``λ² <= _ARMIJO_SKIP``
    are not checked. Returns None when every step passes, else the indices of the states whose
    line search stalled (no decrease although λ² > tol; their slope is set to 0 so that they
    stop here, for the dual fallback).
    """
    f0 = _objective(step.mu, step.v, pb) if step.f is None else step.f
    bound = torch.addcmul(f0, step.alpha, step.slope, value=_ARMIJO_C1)
    bound.masked_fill_(step.lam2 <= _ARMIJO_SKIP, float("inf"))  # unchecked steps
    excess = direction.f - bound
    if float(excess.amax()) <= 0.0:  # (False with a NaN: then look at every state)
        return None
    bad = (~(excess <= 0.0)).nonzero().squeeze(-1)
    sub = pb.select(bad)
    mu_b, v_b, ok = _backtrack(
        *(x.index_select(0, bad) for x in (step.mu, step.v, step.p_mu, step.p_v, f0, step.slope, step.alpha)), sub
    )
    mu.index_copy_(0, bad, mu_b)
    v.index_copy_(0, bad, v_b)
    for full, part in zip(direction, _newton_direction(mu_b, v_b, sub)):
        full.index_copy_(0, bad, part)
    stalled = bad[~ok]
    direction.slope.index_fill_(0, stalled, 0.0)
    return stalled


def _store(mu, v, idx, mu_a, v_a):
    """The results ``(mu, v)`` with the active states' ``(mu_a, v_a)`` written at ``idx`` (None: all)."""
    if idx is None:
        return mu_a, v_a
    mu.index_copy_(0, idx, mu_a)
    v.index_copy_(0, idx, v_a)
    return mu, v


def _newton_solve(m1, q1, m2, q2, flat, *, max_iter, tol):
    """Damped Newton on F for all states, then the dual fallback where it fails.

    Every iteration computes the Newton direction and the squared decrement λ² at the
    current point of the states still active (at the starting point, together with it:
    :func:`_start_and_direction`), and takes the fraction-to-boundary step.
    States with ``λ² <= tol`` stop after that step. For the others the step is
    tentative: its Armijo condition is checked at the next iteration, whose F at the
    new point comes with the direction (:func:`_armijo_repair`): the accepted iterates are
    those of a classical Armijo line search that tries the full step first, at one
    evaluation per iteration instead of two in the common case. Steps from points with
    ``λ² <= _ARMIJO_SKIP`` are not checked at all (deep in the region of quadratic
    convergence, where the full step decreases F by about λ²/2): then F itself is never
    computed. Convergence is still decided by the decrement at the final point only. While
    every state is active no indexing is done at all; once some have converged, the others
    are compacted.
    """
    pb = _Problem.build(m1, q1, m2, q2, flat)
    mu_a, v_a, direction = _start_and_direction(m1, q1, m2, q2, pb)
    n = mu_a.shape[0]
    device = mu_a.device
    failed = None  # states handed to the dual fallback (bool mask once there are some)
    mu = v = None  # results, allocated when the first states stop
    idx = None  # global indices of the active states; None: all of them
    pending = None  # the tentative step of the last iteration, while some are to be checked
    for it in range(max_iter):
        if it:  # the direction at the starting point comes with it
            direction = _newton_direction(mu_a, v_a, pb, with_f=pending is not None)
        if pending is not None:
            stalled = _armijo_repair(pending, mu_a, v_a, direction, pb)
            if stalled is not None:
                if failed is None:
                    failed = torch.zeros(n, dtype=torch.bool, device=device)
                failed.index_fill_(0, stalled if idx is None else idx.index_select(0, stalled), True)
        _, p_mu, p_v, slope, room = direction
        alpha = _max_step(v_a, p_v, room, pb)
        lam2_max = -float(slope.amin())  # max λ²; NaN if any λ² is NaN
        lam2 = None if lam2_max <= min(tol, _ARMIJO_SKIP) else slope.neg()
        pending = None if lam2_max <= _ARMIJO_SKIP else _TentativeStep(
            mu_a, v_a, p_mu, p_v, direction.f, slope, alpha, lam2)
        a = pb.col(alpha)
        if pending is None:  # nothing refers to the current point: step in place
            mu_a.addcmul_(a, p_mu)
            v_a.addcmul_(a, p_v)
        else:
            mu_a = torch.addcmul(mu_a, a, p_mu)
            v_a = torch.addcmul(v_a, a, p_v)
        # states within tol of the optimum take this (feasible) Newton step and stop
        keep = None if lam2_max <= tol else (~(lam2 <= tol)).nonzero().squeeze(-1)
        if keep is not None and keep.numel() == mu_a.shape[0]:
            continue  # every state goes on: no indexing at all
        # some (or all) states stop: store the active states, keep those going on
        mu, v = _store(mu, v, idx, mu_a, v_a)
        if keep is None:
            idx = None
            break
        idx = keep if idx is None else idx.index_select(0, keep)
        pb = pb.select(keep)
        mu_a, v_a = mu_a.index_select(0, keep), v_a.index_select(0, keep)
        if pending is not None:
            pending = pending.select(keep)
    else:  # max_iter reached: the states still active go to the dual fallback
        mu, v = _store(mu, v, idx, mu_a, v_a)
        if idx is None:
            idx = torch.arange(n, device=device)
        if failed is None:
            failed = torch.zeros(n, dtype=torch.bool, device=device)
        failed.index_fill_(0, idx, True)
    if failed is not None:
        _dual_fallback(failed, m1, q1, m2, q2, flat, mu, v, max_iter=max_iter)
    return mu, v


def _dual_fallback(failed, m1, q1, m2, q2, flat, mu, v, *, max_iter) -> None:
    """Solve the ``failed`` states through the dual problem (:func:`_dual_solve`), into ``mu``, ``v``.

    Newton on F does not converge for distant policies: F is then nearly max(L1, L2), with a
    sharp curved valley.
    """
    idx = failed.nonzero().squeeze(-1)
    sel = [x.index_select(0, idx) for x in (m1, q1, m2, q2)]
    if flat:
        sel = [x.unsqueeze(-1) for x in sel]
    mu_d, v_d = _dual_solve(*sel, max_iter=max(max_iter, 100))
    if flat:
        mu_d, v_d = mu_d.squeeze(-1), v_d.squeeze(-1)
    mu.index_copy_(0, idx, mu_d)
    v.index_copy_(0, idx, v_d)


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
