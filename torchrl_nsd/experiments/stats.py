"""Student-t quantiles and confidence bands for Figure 1 (90 % t-student intervals over seeds).

Thin wrappers over :mod:`scipy.stats` and :mod:`scipy.special` that keep the library's argument
checks. scipy belongs to the ``plot`` extra (Figure 1 is the only user), so it is imported inside
each function: importing this module, or the core library, does not need it.
"""
from __future__ import annotations

import math

import numpy as np

from .._validation import check_positive_real, check_probability

__all__ = ["regularized_incomplete_beta", "student_t_cdf", "student_t_ppf", "mean_confidence_band"]


def regularized_incomplete_beta(a: float, b: float, x: float) -> float:
    """I_x(a, b) = B(x; a, b) / B(a, b) for a, b > 0 and 0 ≤ x ≤ 1 (``scipy.special.betainc``).

    Examples:
        >>> round(regularized_incomplete_beta(2.0, 3.0, 0.4), 10)  # P(Binomial(4, 0.4) >= 2)
        0.5248
    """
    from scipy.special import betainc

    a, b = check_positive_real("a", a), check_positive_real("b", b)
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"x must be in [0, 1], got {x!r}")
    return float(betainc(a, b, float(x)))


def student_t_cdf(t: float, df: float) -> float:
    """P(T ≤ t) for Student's t with ``df`` degrees of freedom (any real ``df > 0``).

    Examples:
        >>> student_t_cdf(0.0, 5)
        0.5
        >>> round(student_t_cdf(1.0, 1), 12)  # Cauchy: 1/2 + arctan(1)/π
        0.75
    """
    from scipy.stats import t as student_t

    df = check_positive_real("df", df)
    return float(student_t.cdf(float(t), df))


def student_t_ppf(p: float, df: float) -> float:
    """The quantile t_p of Student's t with ``df`` degrees of freedom: P(T ≤ t_p) = p.

    Args:
        p: probability in (0, 1).
        df: degrees of freedom (> 0, need not be an integer).

    Examples:
        >>> round(student_t_ppf(0.95, 9), 6)  # textbook table: t_{0.95, 9}
        1.833113
        >>> round(student_t_ppf(0.95, 49), 4)  # the 90 % two-sided quantile over 50 seeds
        1.6766
        >>> round(student_t_ppf(0.975, 1e9), 4)  # the normal limit
        1.96
    """
    from scipy.stats import t as student_t

    p = check_probability("p", p)
    df = check_positive_real("df", df)
    return float(student_t.ppf(p, df))


def mean_confidence_band(curves, level: float = 0.9) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over runs and the two-sided Student-t confidence interval of the mean, per column.

    ``mean ± t_{(1 + level) / 2, n − 1} · s / √n`` with ``s`` the sample standard deviation
    (ddof = 1) of the ``n`` runs; with one run the band collapses onto the mean.

    Args:
        curves: array-like ``[n_runs, n_iterations]`` (e.g. the mean return of each seed).
        level: confidence level (Figure 1: 0.9).

    Returns:
        ``(mean, lower, upper)``, each of length ``n_iterations``.

    Examples:
        >>> mean, lo, hi = mean_confidence_band([[0.0, 1.0], [2.0, 3.0]], level=0.9)
        >>> mean.tolist(), [round(v, 4) for v in (hi - mean).tolist()]
        ([1.0, 2.0], [6.3138, 6.3138])
    """
    level = check_probability("level", level)
    x = np.asarray(curves, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"curves must be a non-empty 2-D array [n_runs, n_iterations], got shape {x.shape}")
    n = x.shape[0]
    mean = x.mean(axis=0)
    if n < 2:
        return mean, mean.copy(), mean.copy()
    half = student_t_ppf(0.5 * (1.0 + level), n - 1) * x.std(axis=0, ddof=1) / math.sqrt(n)
    return mean, mean - half, mean + half
