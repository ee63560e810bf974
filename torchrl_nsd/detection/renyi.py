"""Exponentiated 2-Rényi divergence between per-state policies, in log space.

The exponentiated 2-Rényi divergence of a target distribution ``P`` from a behaviour
distribution ``Q`` is ``d2(P || Q) = ∫ p² / q = E_Q[(p/q)²]`` (paper Sec. 3, Eq. 8 and
the per-state terms of Eq. 14). It bounds the variance of the importance-sampling
estimators of Eq. 5-7. Raw ``d2`` overflows float64 for moderately separated policies,
so both functions return ``log d2``.
"""
from __future__ import annotations

import torch

from torchrl_nsd._validation import check_finite_tensor, check_positive_tensor

__all__ = ["log_d2_gaussian", "log_d2_categorical"]


def _as_tensor(name: str, value) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        try:
            value = torch.as_tensor(value, dtype=torch.get_default_dtype(), device="cpu")  # data from nothing: CPU
        except (TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"{name} must be a tensor or convertible to one") from err
    if not torch.is_floating_point(value):
        value = value.to(torch.get_default_dtype())
    return value


def _broadcast(names: tuple[str, ...], tensors: tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
    """Broadcast ``tensors`` together, raising ValueError naming them when impossible."""
    shape = tensors[0].shape
    if any(t.shape != shape for t in tensors[1:]):  # torch.broadcast_shapes is slow-ish
        try:
            shape = torch.broadcast_shapes(*(t.shape for t in tensors))
        except RuntimeError as err:
            shapes = ", ".join(f"{n}={tuple(t.shape)}" for n, t in zip(names, tensors))
            raise ValueError(f"{', '.join(names)} must be broadcastable, got {shapes}") from err
    if len(shape) == 0:
        raise ValueError(
            f"{', '.join(names)} must have a last (event) dimension [..., d], got scalars"
        )
    dtype = tensors[0].dtype
    for t in tensors[1:]:
        dtype = torch.promote_types(dtype, t.dtype)
    return [t if t.dtype == dtype and t.shape == shape else t.to(dtype).expand(shape)
            for t in tensors]


def _check_gaussian_pair(names, values):
    """Validate ``(loc, scale, loc', scale')`` (finite means, positive scales) and broadcast them."""
    checked = tuple(
        (check_positive_tensor if j % 2 else check_finite_tensor)(n, _as_tensor(n, v))
        for j, (n, v) in enumerate(zip(names, values))
    )
    return _broadcast(names, checked)


def log_d2_gaussian(loc, scale, loc_b, scale_b) -> torch.Tensor:
    """Log of ``d2(N(loc, diag(scale²)) || N(loc_b, diag(scale_b²)))``.

    Per dimension, with ``v = scale²``, ``q = scale_b²``, ``c = 2q - v`` and
    ``δ = loc - loc_b``, ``log d2 = log q - ½ log v - ½ log c + δ²/c`` (Sec. 4.1; no ½ in
    the exponent). The diagonal divergence is the product over dimensions, so the log
    is summed over the last dimension. Where ``c <= 0`` in any dimension the divergence
    is infinite and ``+inf`` is returned; the forward pass never produces NaN, also
    under autograd (gradients there are zero).

    Args:
        loc: target means, shape ``[..., d]``.
        scale: target standard deviations (> 0), broadcastable with ``loc``.
        loc_b: behaviour means, broadcastable.
        scale_b: behaviour standard deviations (> 0), broadcastable.

    Returns:
        ``log d2`` with the broadcast shape minus its last dimension, ``[...]``.

    Raises:
        ValueError: on NaN/inf locations, non-positive scales or shapes that do not
            broadcast.

    Examples:
        >>> import torch
        >>> out = log_d2_gaussian(torch.tensor([0.5]), torch.tensor([1.0]),
        ...                       torch.tensor([0.0]), torch.tensor([1.0]))
        >>> round(float(out.exp()), 6)
        1.284025
    """
    loc, scale, loc_b, scale_b = _check_gaussian_pair(
        ("loc", "scale", "loc_b", "scale_b"), (loc, scale, loc_b, scale_b)
    )
    v = scale.square()
    q = scale_b.square()
    c = 2.0 * q - v  # Σ* = 2Σ_b - Σ must be positive definite (Eq. 15)
    finite = c > 0
    # evaluate the formula on a safe value where c <= 0 so that neither the forward
    # nor the backward pass sees log(<=0) or a division by zero
    c_safe = torch.where(finite, c, torch.ones_like(c))
    delta = loc - loc_b
    # log of |Σ_b| / sqrt(|Σ| |Σ*|) · exp(δᵀ Σ*⁻¹ δ), per dimension (Sec. 4.1)
    per_dim = q.log() - 0.5 * v.log() - 0.5 * c_safe.log() + delta.square() / c_safe
    per_dim = torch.where(finite, per_dim, torch.full_like(per_dim, float("inf")))
    return per_dim.sum(-1)


def _check_probs(name: str, probs: torch.Tensor) -> torch.Tensor:
    probs = check_finite_tensor(name, _as_tensor(name, probs))
    if probs.ndim == 0:
        raise ValueError(f"{name} must have a last (action) dimension, got a scalar")
    if not bool((probs >= 0).all()):
        raise ValueError(f"{name} must be non-negative")
    total = probs.sum(-1)
    tol = 1e-4 if probs.dtype in (torch.float16, torch.bfloat16, torch.float32) else 1e-8
    if not bool(((total - 1).abs() <= tol * max(1, probs.shape[-1])).all()):
        raise ValueError(f"{name} must sum to 1 over the last dimension")
    return probs


def log_d2_categorical(probs, probs_b) -> torch.Tensor:
    """Log of ``d2(P || Q) = Σ_h p_h² / q_h`` for categorical distributions (Eq. 16).

    Computed as ``logsumexp_h(2 log p_h - log q_h)``. Actions with ``p_h = 0`` contribute
    nothing (also when ``q_h = 0``); an action with ``q_h = 0 < p_h`` makes the
    divergence ``+inf``.

    Args:
        probs: target probabilities, shape ``[..., n]``, summing to 1 over the last dim.
        probs_b: behaviour probabilities, broadcastable with ``probs``.

    Returns:
        ``log d2`` of shape ``[...]``.

    Raises:
        ValueError: on NaN/inf or negative entries, rows not summing to one, or shapes
            that do not broadcast.

    Examples:
        >>> import torch
        >>> p = torch.tensor([0.5, 0.5]); q = torch.tensor([0.25, 0.75])
        >>> round(float(log_d2_categorical(p, q).exp()), 6)  # 0.25/0.25 + 0.25/0.75
        1.333333
    """
    probs = _check_probs("probs", probs)
    probs_b = _check_probs("probs_b", probs_b)
    p, q = _broadcast(("probs", "probs_b"), (probs, probs_b))
    p_pos = p > 0
    q_pos = q > 0
    ones = torch.ones_like(p)
    log_p = torch.where(p_pos, p, ones).log()
    log_q = torch.where(q_pos, q, ones).log()
    term = 2.0 * log_p - log_q
    term = torch.where(q_pos, term, torch.full_like(term, float("inf")))
    term = torch.where(p_pos, term, torch.full_like(term, float("-inf")))
    # logsumexp with a +inf entry would give NaN through (inf - inf): handle it apart
    infinite = (p_pos & ~q_pos).any(-1)
    finite_term = torch.where(infinite.unsqueeze(-1), torch.zeros_like(term), term)
    out = torch.logsumexp(finite_term, dim=-1)
    return torch.where(infinite, torch.full_like(out, float("inf")), out)
