"""Two-sample bootstrap test for equality of means (the ``Te`` of NSD-RL, Eq. 10).

Implements Efron & Tibshirani (1993), *An Introduction to the Bootstrap*,
Algorithm 16.2 (p. 224), vectorised over the ``B`` bootstrap resamples and over
any number of leading batch dimensions, so that thousands of independent tests
(for instance, to estimate a type I error) run in a single call.

Conventions:

* statistic: Welch ``t = (z̄ - ȳ) / sqrt(s_z²/n + s_y²/m)`` with unbiased
  (``ddof=1``) variances;
* both samples are shifted to the combined mean so that H0 holds exactly, then
  resampled independently with replacement;
* p-value: two-sided ``#{|t*| >= |t_obs|} / B`` by default (the book's one-sided
  ``#{t* >= t_obs} / B`` is ``alternative="greater"``), no ``+1`` unless
  ``plus_one=True`` which gives ``(k + 1) / (B + 1)``;
* degenerate variance (every value equal, frequent with RL returns): ``t = 0``
  if the numerator is 0, otherwise ``±inf``; never NaN.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from torchrl_nsd._validation import (
    check_choice,
    check_finite_tensor,
    check_positive_int,
    check_probability,
)

__all__ = ["BootstrapTestResult", "bootstrap_mean_test", "welch_statistic"]

_ALTERNATIVES = ("two-sided", "greater", "less")
# Upper bound on the number of resampled values held in memory at once; larger
# batches are processed in consecutive chunks of whole tests (never of resamples).
_MAX_CHUNK_ELEMENTS = 1 << 24


@dataclass(frozen=True)
class BootstrapTestResult:
    """Outcome of :func:`bootstrap_mean_test`.

    Attributes:
        statistic: observed Welch statistic ``t_obs`` (float64 tensor of the batch shape).
        pvalue: bootstrap p-value (float64 tensor of the batch shape).
        reject: ``pvalue <= alpha``; a Python ``bool`` for an unbatched test, a bool
            tensor of the batch shape otherwise.
    """

    statistic: torch.Tensor
    pvalue: torch.Tensor
    reject: bool | torch.Tensor

    @property
    def outcome(self) -> int | torch.Tensor:
        """``Te`` of Eq. 10: ``+1`` if H0 is rejected, ``-1`` otherwise (int or int64 tensor)."""
        if isinstance(self.reject, torch.Tensor):
            return self.reject.to(torch.int64) * 2 - 1
        return 1 if self.reject else -1


def _constant_mask(values: torch.Tensor) -> torch.Tensor:
    """True where every value along the last dimension is equal."""
    return values.amax(dim=-1) == values.amin(dim=-1)


def _ratio(numerator: torch.Tensor, variance_sum: torch.Tensor) -> torch.Tensor:
    """``numerator / sqrt(variance_sum)`` with the degenerate-variance convention.

    ``0 / 0 -> 0`` and ``c / 0 -> sign(c) * inf``, so the result is never NaN: IEEE
    division already gives ``±inf`` for ``c / 0``, and the only NaN (inputs are finite
    and ``variance_sum >= 0``) is ``0 / 0``, replaced by 0.
    """
    out = numerator / variance_sum.sqrt()
    return out.nan_to_num_(nan=0.0, posinf=float("inf"), neginf=float("-inf"))


def _moments(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and unbiased variance along the last dimension, exact for constant samples.

    For a constant sample the mean is its first value and the variance is exactly 0,
    so rounding in the sum cannot turn the degenerate ``0 / 0`` case into noise.
    """
    return _moments_and_mask(values)[:2]


def _moments_and_mask(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_moments` and the :func:`_constant_mask` of ``values``."""
    var, mean = torch.var_mean(values, dim=-1, correction=1)
    constant = _constant_mask(values)
    mean = torch.where(constant, values[..., 0], mean)
    var = var.masked_fill(constant, 0.0)
    return mean, var, constant


def _as_sample(name: str, value) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        try:
            value = torch.as_tensor(value, dtype=torch.float64, device="cpu")  # data from nothing: CPU
        except (TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"{name} must be a tensor of real numbers: {err}") from None
    if value.is_complex():
        raise ValueError(f"{name} must be real-valued")
    value = check_finite_tensor(name, value)
    if value.dim() < 1 or value.shape[-1] < 2:
        raise ValueError(
            f"{name} must have at least 2 samples along its last dimension, "
            f"got shape {tuple(value.shape)}"
        )
    return value.to(torch.float64)


def _check_pair(x, y) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate two samples ``[..., n]`` and ``[..., m]``; return them as float64 tensors."""
    x = _as_sample("x", x)
    y = _as_sample("y", y)
    if x.shape[:-1] != y.shape[:-1]:
        raise ValueError(
            "x and y must have the same batch shape (all but the last dimension), "
            f"got {tuple(x.shape)} and {tuple(y.shape)}"
        )
    if x.device != y.device:
        raise ValueError(f"x and y must be on the same device, got {x.device} and {y.device}")
    return x, y


def welch_statistic(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Welch two-sample statistic along the last dimension (step 1 of Algorithm 16.2).

    Args:
        x: first sample, shape ``[..., n]`` with ``n >= 2``.
        y: second sample, shape ``[..., m]`` with ``m >= 2`` and the same batch shape.

    Returns:
        ``(x̄ - ȳ) / sqrt(s_x²/n + s_y²/m)`` with ``ddof=1`` variances, of the batch
        shape; ``0`` if both variances and the mean difference are 0, ``±inf`` if only
        the variances are.

    >>> t = welch_statistic(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([0.0, 1.0]))
    >>> round(float(t), 4)
    1.964
    """
    x, y = _check_pair(x, y)
    mean_x, var_x = _moments(x)
    mean_y, var_y = _moments(y)
    return _ratio(mean_x - mean_y, var_x / x.shape[-1] + var_y / y.shape[-1])


def _resample_moments(
    dev: torch.Tensor, num_resamples: int, generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and unbiased variance of ``B`` resamples with replacement of each row of ``dev``.

    Returns two ``[rows, B]`` tensors. The ``[rows, B, n]`` indices are drawn with one
    ``torch.randint`` call (int32 indices: the same draws as int64, half the memory) and
    the values picked with one ``index_select`` on the flattened sample, which is faster
    than ``gather`` on an expanded view. Moments in one pass,
    ``(Σx² - n x̄²) / (n - 1)``: accurate here because the values are deviations from
    the original mean (the resample mean is small compared to the spread); several times
    faster than ``torch.var_mean``. Clamped at 0 against rounding.

    The indices are drawn on the generator's device (the global CPU generator's for None)
    and moved to ``dev``'s: the same draws whatever the device of the data.
    """
    rows, n = dev.shape
    dtype = torch.int32 if rows * n < 2**31 else torch.int64
    draw_device = torch.device("cpu") if generator is None else generator.device
    idx = torch.randint(n, (rows, num_resamples, n), generator=generator, device=draw_device,
                        dtype=dtype).to(dev.device)
    if rows > 1:
        idx += torch.arange(0, rows * n, n, device=dev.device, dtype=dtype).view(rows, 1, 1)
    star = dev.reshape(-1).index_select(0, idx.view(-1)).view(idx.shape)
    del idx
    total = star.sum(dim=-1)
    mean = total / n
    sumsq = star.square_().sum(dim=-1)
    var = sumsq.sub_(total * mean).clamp_min_(0.0).div_(n - 1)
    return mean, var


def _bootstrap_statistics(
    dev_x: torch.Tensor, dev_y: torch.Tensor, num_resamples: int, generator
) -> torch.Tensor:
    """Welch statistics of ``B`` resamples of the H0-shifted samples, shape ``[rows, B]``.

    ``dev_*`` are the centred samples ``z - z̄`` (shape ``[rows, n]``). The shifted sample
    of step 2 is ``z̃ = dev_z + x̄``; the common shift ``x̄`` cancels in the numerator
    and does not change the variances, so it is never added (no rounding from it).
    """
    n, m = dev_x.shape[-1], dev_y.shape[-1]
    # Step 3: independent resampling with replacement, one index draw per sample (x first)
    if isinstance(generator, (list, tuple)):  # per test: x, then y, from that test's generator
        parts = [_bootstrap_statistics(dev_x[r : r + 1], dev_y[r : r + 1], num_resamples, g)
                 for r, g in enumerate(generator)]
        return torch.cat(parts)
    mean_x, var_x = _resample_moments(dev_x, num_resamples, generator)
    mean_y, var_y = _resample_moments(dev_y, num_resamples, generator)
    return _ratio(mean_x.sub_(mean_y), var_x.div_(n).add_(var_y.div_(m)))


def bootstrap_mean_test(
    x,
    y,
    *,
    alpha: float = 0.05,
    num_resamples: int = 1000,
    alternative: str = "two-sided",
    plus_one: bool = False,
    generator: torch.Generator | None = None,
) -> BootstrapTestResult:
    """Bootstrap test of ``H0: E[x] = E[y]`` (Efron & Tibshirani, Algorithm 16.2).

    This is the hypothesis test ``Te`` of Eq. 10 of the NSD-RL paper: applied to the
    importance-weighted returns of two iterations, ``result.outcome`` is ``+1`` when
    H0 is rejected at level ``alpha`` and ``-1`` otherwise, the increment of the
    CUSUM statistic of Eq. 25.

    Leading dimensions are batch dimensions: ``x`` of shape ``[..., n]`` and ``y`` of
    shape ``[..., m]`` with equal batch shapes give one independent test per batch
    element, all computed in one vectorised call.

    Args:
        x: first sample, shape ``[..., n]``, ``n >= 2``, finite values.
        y: second sample, shape ``[..., m]``, ``m >= 2``, same batch shape as ``x``.
        alpha: level of the test, in ``(0, 1)``; reject iff ``pvalue <= alpha``.
        num_resamples: number ``B`` of bootstrap resamples, ``>= 1``.
        alternative: ``"two-sided"`` (``#{|t*| >= |t_obs|}``, default), ``"greater"``
            (``#{t* >= t_obs}``, the book's version: mean of ``x`` larger) or
            ``"less"`` (``#{t* <= t_obs}``).
        plus_one: if True the p-value is ``(k + 1) / (B + 1)`` instead of ``k / B``.
        generator: optional ``torch.Generator`` for reproducible resampling, or a sequence
            of generators, one per test of the batch (in the flattened order of the leading
            dimensions): test ``r`` then draws from ``generator[r]`` exactly what a call on
            that test alone with that generator draws, so a test's p-value does not depend
            on the other tests it is batched with.

    Returns:
        A :class:`BootstrapTestResult` with the observed Welch statistic, the p-value,
        the rejection decision and the ``outcome`` property (``Te``).

    >>> treatment = torch.tensor([94.0, 197, 16, 38, 99, 141, 23])
    >>> control = torch.tensor([52.0, 104, 146, 10, 51, 30, 40, 27, 46])
    >>> g = torch.Generator().manual_seed(0)
    >>> res = bootstrap_mean_test(treatment, control, num_resamples=2000, generator=g)
    >>> round(float(res.statistic), 4), res.reject, res.outcome
    (1.0587, False, -1)
    """
    alpha = check_probability("alpha", alpha)
    num_resamples = check_positive_int("num_resamples", num_resamples)
    check_choice("alternative", alternative, _ALTERNATIVES)
    if not isinstance(plus_one, bool):
        raise ValueError(f"plus_one must be a bool, got {plus_one!r}")
    per_test = isinstance(generator, (list, tuple))
    if per_test:
        if not all(isinstance(g, torch.Generator) for g in generator):
            raise ValueError("generator must be a torch.Generator, a sequence of them, or None")
    elif generator is not None and not isinstance(generator, torch.Generator):
        raise ValueError(f"generator must be a torch.Generator or None, got {generator!r}")
    x, y = _check_pair(x, y)
    batch_shape = x.shape[:-1]
    n, m = x.shape[-1], y.shape[-1]
    if per_test and len(generator) != batch_shape.numel():
        raise ValueError(
            f"generator lists {len(generator)} generators for {batch_shape.numel()} tests "
            f"(batch shape {tuple(batch_shape)}): give one per test"
        )

    # Step 1: observed Welch statistic.
    mean_x, var_x, const_x = _moments_and_mask(x)
    mean_y, var_y, const_y = _moments_and_mask(y)
    t_obs = _ratio(mean_x - mean_y, var_x / n + var_y / m)

    # Step 2: centre both samples (shift to the combined mean, which cancels later).
    # Constant samples are centred to exact zeros so their resamples stay degenerate.
    dev_x = (x - mean_x.unsqueeze(-1)).masked_fill_(const_x.unsqueeze(-1), 0.0)
    dev_y = (y - mean_y.unsqueeze(-1)).masked_fill_(const_y.unsqueeze(-1), 0.0)
    dev_x = dev_x.reshape(-1, n)
    dev_y = dev_y.reshape(-1, m)
    t_flat = t_obs.reshape(-1, 1)

    # Steps 3-4, in chunks of whole tests to bound memory; one chunk for small inputs.
    rows = dev_x.shape[0]
    chunk = max(1, _MAX_CHUNK_ELEMENTS // (num_resamples * (n + m)))
    counts = []
    for start in range(0, rows, chunk):
        stop = min(rows, start + chunk)
        t_star = _bootstrap_statistics(
            dev_x[start:stop], dev_y[start:stop], num_resamples,
            list(generator[start:stop]) if per_test else generator,
        )
        t_ref = t_flat[start:stop]
        if alternative == "two-sided":
            exceed = t_star.abs() >= t_ref.abs()
        elif alternative == "greater":
            exceed = t_star >= t_ref
        else:
            exceed = t_star <= t_ref
        counts.append(exceed.sum(dim=-1, dtype=torch.float64))
    count = torch.cat(counts) if counts else torch.zeros(0, dtype=torch.float64, device=x.device)
    count = count.reshape(batch_shape)
    if plus_one:
        pvalue = (count + 1.0) / (num_resamples + 1.0)
    else:
        pvalue = count / num_resamples

    reject_t = pvalue <= alpha
    reject: bool | torch.Tensor = bool(reject_t) if x.dim() == 1 else reject_t
    return BootstrapTestResult(statistic=t_obs, pvalue=pvalue, reject=reject)
