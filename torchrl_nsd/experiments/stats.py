"""Student-t quantiles and confidence bands for Figure 1 (90 % t-student intervals over seeds).

scipy is not a runtime dependency, so the t distribution is written out: its CDF through the
regularized incomplete beta function (continued fraction, evaluated by the modified Lentz
method) and its quantile by bisection on that CDF, which is monotone, so the bisection always
converges to double precision.
"""
from __future__ import annotations

import math

import numpy as np

from .._validation import check_positive_real, check_probability

__all__ = ["regularized_incomplete_beta", "student_t_cdf", "student_t_ppf", "mean_confidence_band"]

_EPS = 4e-16  # a few ulps: the Lentz factors settle at 1 ± 2.2e-16
_TINY = 1e-300


def _beta_continued_fraction(a: float, b: float, x: float) -> float:
    """Continued fraction of I_x(a, b) (Abramowitz & Stegun 26.5.8), modified Lentz method."""
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > _TINY else _TINY)
    h = d
    for m in range(1, 100_000):  # O(sqrt(max(a, b))) terms near the switch point
        m2 = 2 * m
        for num in (m * (b - m) * x / ((qam + m2) * (a + m2)), -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > _TINY else _TINY)
            c = 1.0 + num / c
            c = c if abs(c) > _TINY else _TINY
            delta = c * d
            h *= delta
        if abs(delta - 1.0) < _EPS:
            break
    return h


def _lgamma_ratio(a: float, b: float) -> float:
    """log Γ(a + b) − log Γ(a) without the cancellation of two huge lgamma values (large a)."""
    if a < 100.0:
        return math.lgamma(a + b) - math.lgamma(a)

    def corr(z):  # Stirling series of log Γ(z) − [(z − ½) log z − z + ½ log 2π]
        z2 = z * z
        return (1.0 / 12.0 - (1.0 / 360.0 - 1.0 / (1260.0 * z2)) / z2) / z

    return (a - 0.5) * math.log1p(b / a) + b * math.log(a + b) - b + corr(a + b) - corr(a)


def _ibeta(a: float, b: float, x: float, y: float) -> float:
    """I_x(a, b) with ``y = 1 − x`` given separately (so that x close to 1 keeps its digits)."""
    if x <= 0.0:
        return 0.0
    if y <= 0.0:
        return 1.0
    if a >= b:
        log_beta = math.lgamma(b) - _lgamma_ratio(a, b)
    else:
        log_beta = math.lgamma(a) - _lgamma_ratio(b, a)
    log_x = math.log1p(-y) if y < 0.5 else math.log(x)  # keep the digits of the smaller of x, y
    log_y = math.log1p(-x) if x < 0.5 else math.log(y)
    log_front = a * log_x + b * log_y - log_beta
    # the continued fraction converges fast for x < (a + 1) / (a + b + 2); use the symmetry otherwise
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _beta_continued_fraction(a, b, x) / a
    return 1.0 - math.exp(log_front) * _beta_continued_fraction(b, a, y) / b


def regularized_incomplete_beta(a: float, b: float, x: float) -> float:
    """I_x(a, b) = B(x; a, b) / B(a, b) for a, b > 0 and 0 ≤ x ≤ 1.

    Examples:
        >>> round(regularized_incomplete_beta(2.0, 3.0, 0.4), 10)  # P(Binomial(4, 0.4) >= 2)
        0.5248
    """
    a, b = check_positive_real("a", a), check_positive_real("b", b)
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"x must be in [0, 1], got {x!r}")
    return _ibeta(a, b, float(x), 1.0 - float(x))


def _t_tail(t: float, df: float) -> float:
    """P(T > |t|) = I_{df / (df + t²)}(df / 2, 1 / 2) / 2."""
    t2 = t * t
    return 0.5 * _ibeta(df / 2.0, 0.5, df / (df + t2), t2 / (df + t2))


def student_t_cdf(t: float, df: float) -> float:
    """P(T ≤ t) for Student's t with ``df`` degrees of freedom (any real ``df > 0``).

    Uses P(|T| > |t|) = I_{df / (df + t²)}(df / 2, 1 / 2).

    Examples:
        >>> student_t_cdf(0.0, 5)
        0.5
        >>> round(student_t_cdf(1.0, 1), 12)  # Cauchy: 1/2 + arctan(1)/π
        0.75
    """
    df = check_positive_real("df", df)
    t = float(t)
    if math.isinf(t):
        return 1.0 if t > 0 else 0.0
    if t == 0.0:
        return 0.5
    tail = _t_tail(t, df)
    return 1.0 - tail if t > 0 else tail


def student_t_ppf(p: float, df: float) -> float:
    """The quantile t_p of Student's t with ``df`` degrees of freedom: P(T ≤ t_p) = p.

    Bisection on :func:`student_t_cdf` after bracketing the root by doubling; accurate to
    about 1e-12 relative (tested against ``scipy.stats.t.ppf``).

    Args:
        p: probability in (0, 1).
        df: degrees of freedom (> 0, need not be an integer).

    Examples:
        >>> round(student_t_ppf(0.95, 49), 4)  # the 90 % two-sided quantile over 50 seeds
        1.6766
        >>> round(student_t_ppf(0.975, 1e9), 4)  # the normal limit
        1.96
    """
    p = check_probability("p", p)
    df = check_positive_real("df", df)
    if p == 0.5:
        return 0.0
    # bisect on the smaller tail q = min(p, 1 − p) (exact in floating point), by symmetry
    q, sign = (p, -1.0) if p < 0.5 else (1.0 - p, 1.0)
    lo, hi = 0.0, 1.0
    while _t_tail(hi, df) > q:
        lo, hi = hi, 2.0 * hi
    for _ in range(2000):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if _t_tail(mid, df) > q:
            lo = mid
        else:
            hi = mid
    return sign * 0.5 * (lo + hi)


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
