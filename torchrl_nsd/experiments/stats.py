"""Confidence bands for Figure 1 (90 % t-student intervals over seeds).

The Student-t quantile is :mod:`scipy.stats`'s. scipy belongs to the ``plot`` extra (Figure 1 is
the only user), so it is imported inside the function: importing this module, or the core
library, does not need it.
"""
from __future__ import annotations

import math

import numpy as np

from .._validation import check_probability

__all__ = ["mean_confidence_band"]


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
    from scipy.stats import t as student_t

    level = check_probability("level", level)
    x = np.asarray(curves, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"curves must be a non-empty 2-D array [n_runs, n_iterations], got shape {x.shape}")
    n = x.shape[0]
    mean = x.mean(axis=0)
    if n < 2:
        return mean, mean.copy(), mean.copy()
    half = float(student_t.ppf(0.5 * (1.0 + level), n - 1)) * x.std(axis=0, ddof=1) / math.sqrt(n)
    return mean, mean - half, mean + half
