"""Warnings that name their cause and its fix (issue 18, item 8), on real torchrl ``Collector`` runs.

* Rows that a ``reset_at_each_iter=True`` collector cuts and resets are dropped by the detector;
  the warning says so and names ``set_truncated=True`` / ``layout='rows'``.
* A ``DriftTransform`` with an iteration clock that nothing ticks warns after a few iterations,
  before a drift's onset at iteration 3 matters; a ticked run does not warn.
"""
from __future__ import annotations

import warnings

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv

from torchrl_nsd import ClampedRamp, DriftTransform, NonStationarityDetector, VectorPendulumEnv, make_mlp_policy
from torchrl_nsd.collectors import TensorRolloutCollector

N_ENVS, HORIZON = 4, 50


def _detector_run(frames_per_row: int, batches: int, **collector_kw):
    """A detector stepped on ``batches`` batches of ``N_ENVS x frames_per_row`` frames of 50-step
    pendulum episodes: (complete episodes per batch, warning messages)."""
    torch.manual_seed(0)
    env = VectorPendulumEnv(num_envs=N_ENVS, max_steps=HORIZON, seed=0)
    policy = make_mlp_policy(env)
    detector = NonStationarityDetector(policy, window=2, activation=0, num_resamples=20, regime_lr=None)
    frames = N_ENVS * frames_per_row
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames * batches,
                          auto_register_policy_transforms=False, **collector_kw)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        episodes = [int(detector.step(batch)["nsd_episodes"]) for batch in collector]
    return episodes, [str(w.message) for w in caught]


class TestRowsCutByTheCollector:
    def test_cut_rows_name_the_cause_and_the_fix(self):
        # 20-frame rows of 50-step episodes, reset at each batch: every row is cut, none completes
        episodes, messages = _detector_run(20, 4, reset_at_each_iter=True)
        assert episodes == [0, 0, 0, 0]
        cut = [m for m in messages if "cut" in m]
        assert len(cut) == 1, messages
        assert f"{N_ENVS} episodes under way" in cut[0] and "reset their envs" in cut[0]
        assert "set_truncated=True" in cut[0] and "layout='rows'" in cut[0]

    def test_set_truncated_makes_every_row_an_episode(self):
        episodes, messages = _detector_run(20, 4, reset_at_each_iter=True, set_truncated=True)
        assert episodes == [N_ENVS] * 4  # each cut row ends truncated: one episode per row
        assert not [m for m in messages if "cut" in m], messages

    def test_episodes_spanning_batches_are_not_cut(self):
        # no reset between batches: the fragments continue, the 50-step episodes complete in batch 2
        episodes, messages = _detector_run(20, 5, reset_at_each_iter=False)
        assert episodes == [0, 0, N_ENVS, 0, N_ENVS]
        assert not [m for m in messages if "cut" in m], messages


def _drift_run(collector_class, *, tick: bool, reset_at_each_iter: bool, iterations: int):
    """The issue's run: 30 iterations x 4 envs x 50 steps, a ramp from iteration 3, stopped after
    ``iterations``. Returns the iteration during whose collection the stale-clock warning came
    (None: never) and the clock."""
    torch.manual_seed(0)
    drift = DriftTransform(ClampedRamp(onset=3, slope=0.2, duration=20), index=2)
    env = TransformedEnv(VectorPendulumEnv(num_envs=N_ENVS, max_steps=HORIZON, seed=0), drift)
    policy = make_mlp_policy(env)
    frames = N_ENVS * HORIZON
    kw = {"auto_register_policy_transforms": False} if collector_class is Collector else {}
    collector = collector_class(env, policy, frames_per_batch=frames, total_frames=frames * 30,
                                reset_at_each_iter=reset_at_each_iter, **kw)
    warned_at = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for i, _batch in enumerate(collector):
            if warned_at is None and any("never moves" in str(w.message) for w in caught):
                warned_at = i
            if tick:
                drift.step_clock()
            if i + 1 == iterations:
                break
    collector.shutdown()
    return warned_at, drift.clock


COLLECTORS = pytest.mark.parametrize("collector_class", [Collector, TensorRolloutCollector])


@COLLECTORS
@pytest.mark.parametrize("reset_at_each_iter", [False, True])
def test_forgotten_drift_clock_warns_before_the_onset(collector_class, reset_at_each_iter):
    warned_at, clock = _drift_run(collector_class, tick=False, reset_at_each_iter=reset_at_each_iter, iterations=4)
    assert clock == 0  # the drift never happened
    assert warned_at is not None and warned_at < 3


@COLLECTORS
@pytest.mark.parametrize("reset_at_each_iter", [False, True])
def test_ticked_drift_clock_does_not_warn(collector_class, reset_at_each_iter):
    warned_at, clock = _drift_run(collector_class, tick=True, reset_at_each_iter=reset_at_each_iter, iterations=10)
    assert clock == 10 and warned_at is None
