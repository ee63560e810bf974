"""Scoring detector alarms against known change onsets, and the false-alarm rates theory predicts.

Definitions (per scenario × detector × adaptation arm, per change ``c_j`` when there are several):

* **fpr**: fraction of runs with an alarm in ``[ī, c_1)`` (stationary scenario: ``[ī, I)``);
* **fnr**: fraction of runs with no alarm in the change's horizon ``[c_j, min(c_j + H, c_{j+1}, I))``;
* **delay**: first alarm in that horizon minus ``c_j`` (mean and sample sd over the runs that
  detect);
* **false alarms per 1000**: ``1000 × Σ alarms in [ī, c_1) / Σ (c_1 − ī)`` over runs;
* **regret**: mean over runs and over the change's horizon of ``R_oracle − R_arm``, the per-seed
  gap of the mean return to the ``oracle_reset`` arm (the same seeds).

Examples:
    >>> score_alarms([[12, 31], [55]], changes=[30], activation=10, iterations=80, horizon=20)
    [{'change': 1, 'onset': 30, 'fpr': 0.5, 'fnr': 0.5, 'delay_mean': 1.0, 'delay_sd': nan, 'false_alarms_per_1000': 25.0}]
"""
from __future__ import annotations

import math
import random
import statistics

from ...detection.cusum import WindowedCUSUM

__all__ = ["change_horizons", "regret", "score_alarms", "simulate_cusum_false_alarms", "simulate_stream_false_alarms"]


def change_horizons(changes, iterations: int, horizon: int) -> list[tuple[int, int]]:
    """``[c_j, min(c_j + H, c_{j+1}, I))`` for each change onset ``c_j``."""
    changes = list(changes)
    ends = changes[1:] + [iterations]
    return [(c, min(c + horizon, nxt, iterations)) for c, nxt in zip(changes, ends)]


def _mean_sd(values: list[float]) -> tuple[float, float]:
    if not values:
        return math.nan, math.nan
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else math.nan)


def score_alarms(alarms: list[list[int]], *, changes, activation: int, iterations: int, horizon: int) -> list[dict]:
    """The detection metrics of one detector over runs (``alarms[r]``: run ``r``'s alarm iterations).

    Returns one dict per change (``change`` = 1, 2, ...), or one with ``change = 0`` for a
    stationary scenario (no onsets): fpr, fnr, delay_mean, delay_sd, false_alarms_per_1000.
    """
    end = changes[0] if changes else iterations
    pre = [[a for a in run if activation <= a < end] for run in alarms]
    runs = len(alarms)
    common = {
        "fpr": sum(bool(p) for p in pre) / runs if runs else math.nan,
        "false_alarms_per_1000": 1000.0 * sum(map(len, pre)) / (runs * (end - activation)) if runs and end > activation else math.nan,
    }
    if not changes:
        return [{"change": 0, "onset": None, **{"fpr": common["fpr"]}, "fnr": math.nan, "delay_mean": math.nan,
                 "delay_sd": math.nan, "false_alarms_per_1000": common["false_alarms_per_1000"]}]
    rows = []
    for j, (lo, hi) in enumerate(change_horizons(changes, iterations, horizon), start=1):
        delays = []
        for run in alarms:
            hit = next((a for a in sorted(run) if lo <= a < hi), None)
            if hit is not None:
                delays.append(hit - lo)
        mean, sd = _mean_sd(delays)
        rows.append({"change": j, "onset": lo, "fpr": common["fpr"], "fnr": 1 - len(delays) / runs if runs else math.nan,
                     "delay_mean": mean, "delay_sd": sd, "false_alarms_per_1000": common["false_alarms_per_1000"]})
    return rows


def regret(returns: list[list[float]], oracle: list[list[float]], *, changes, iterations: int, horizon: int) -> list[float]:
    """Per change, the mean over runs and horizon iterations of ``oracle − returns`` (paired by run)."""
    out = []
    for lo, hi in change_horizons(changes, iterations, horizon):
        gaps = [statistics.fmean(o[lo:hi]) - statistics.fmean(r[lo:hi]) for r, o in zip(returns, oracle)]
        out.append(statistics.fmean(gaps) if gaps else math.nan)
    return out


def simulate_cusum_false_alarms(length: int, *, window: int, threshold: int, alpha: float, rearm_after: int,
                                reps: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Alarms per 1000 iterations of NSD-RL's schedule over ``length`` armed iterations under H0.

    The windowed CUSUM (:class:`~torchrl_nsd.detection.WindowedCUSUM`, Eq. 25–26) fed independent
    tests of size ``alpha`` (the model of :func:`~torchrl_nsd.detection.arl0`), armed at 0,
    re-armed ``rearm_after`` iterations after each alarm. Returns the Monte Carlo mean and its
    standard error.

    >>> mean, se = simulate_cusum_false_alarms(2000, window=10, threshold=2, alpha=0.2, rearm_after=50, reps=50)
    >>> 8 < mean < 10, se < 0.5
    (True, True)
    """
    rng = random.Random(seed)
    counts = []
    for _ in range(reps):
        cusum, n, i = WindowedCUSUM(window, threshold), 0, 0
        cusum.activate(0)
        while i < length:
            if cusum.active and cusum.role(i) == "test":
                if cusum.update(i, rng.random() < alpha):
                    n += 1
                    i += rearm_after
                    if i < length:
                        cusum.activate(i)
                    continue
            i += 1
        counts.append(1000.0 * n / length)
    mean, sd = _mean_sd(counts)
    return mean, (sd / math.sqrt(reps) if reps > 1 else math.nan)


def simulate_stream_false_alarms(detector_cls, params: dict, length: int, *, rearm_after: int, value_scale: float = 1.0,
                                 reps: int = 500, seed: int = 0) -> tuple[float, float]:
    """The same rate for a streaming detector fed i.i.d. N(0, value_scale²) values, paused after alarms."""
    rng = random.Random(seed)
    counts = []
    for _ in range(reps):
        det, n, i = detector_cls(**params), 0, 0
        while i < length:
            if det.update(rng.gauss(0.0, value_scale)):
                n += 1
                i += rearm_after  # silent until then, like NSD-RL before it re-arms
                det = detector_cls(**params)
                continue
            i += 1
        counts.append(1000.0 * n / length)
    mean, sd = _mean_sd(counts)
    return mean, (sd / math.sqrt(reps) if reps > 1 else math.nan)
