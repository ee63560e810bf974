"""Warnings that name their cause and its fix (issue 18, item 8), on real torchrl ``Collector`` runs.

* Rows that a ``reset_at_each_iter=True`` collector cuts and resets are dropped by the detector;
  the warning says so and names ``set_truncated=True`` / ``layout='rows'``.
* A ``DriftTransform`` with an iteration clock that nothing ticks warns after a few iterations,
  before a drift's onset at iteration 3 matters; a ticked run does not warn.
* On a real torchrl ``Trainer``, a detector (NSD-RL or streaming) whose collector's env (or probe's
  env) holds an iteration clock that no hook ticks says so at iteration 1, naming the transform and
  ``DriftClockHook(transform).register(trainer)``, whichever order the hooks were registered in;
  a clock ticked by a ``DriftClockHook`` or by the user's own hook is not reported.
"""
from __future__ import annotations

import warnings

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import Compose, StepCounter, TransformedEnv
from torchrl.trainers import DefaultOptimizationStepper, Trainer

from torchrl_nsd import (
    ClampedRamp,
    DriftClockHook,
    DriftTransform,
    GPOMDPLoss,
    NonStationarityDetector,
    StreamingChangeDetector,
    VectorPendulumEnv,
    make_mlp_policy,
)
from torchrl_nsd.collectors import SentinelProbe, TensorRolloutCollector
from torchrl_nsd.envs import Step, drift_transforms, unticked_iteration_clocks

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


# -- a forgotten iteration clock on a Trainer (issue 18, item 8) --------------------------------
FORGOTTEN = "no hook of the trainer ticks"


def _ramp():
    # stale_after_episodes=None: only the detector's check can report it within these 4 iterations
    return DriftTransform(ClampedRamp(onset=3, slope=0.2, duration=20), index=2, stale_after_episodes=None)


def _trainer_run(*, clock: str | None, detector: str = "nsd_rl", probe_clock: str | None = None, iterations: int = 4):
    """A hand-built Trainer (4 pendulums, one 50-step episode each per batch, G(PO)MDP) with a detector and a ramp from iteration 3 on the collector's env. ``clock``: None (forgotten),
    ``"hook_before"`` / ``"hook_after"`` (a DriftClockHook registered before / after the detector)
    or ``"own"`` (the user's own post_steps callable ticks it). ``probe_clock``: the same for the
    clock of a SentinelProbe's env (None: no probe). Returns the forgotten-clock messages and the
    collector env's clock at the end."""
    torch.manual_seed(0)
    drift = _ramp()
    env = TransformedEnv(VectorPendulumEnv(num_envs=N_ENVS, max_steps=HORIZON, seed=0), drift)
    policy = make_mlp_policy(env)
    frames = N_ENVS * HORIZON
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames * iterations,
                          reset_at_each_iter=True, auto_register_policy_transforms=False)
    loss = GPOMDPLoss(policy)
    trainer = Trainer(collector=collector, total_frames=frames * iterations, frame_skip=1, optim_steps_per_batch=1,
                      loss_module=loss, optimizer=torch.optim.Adam(loss.parameters(), lr=5e-3),
                      optimization_stepper=DefaultOptimizationStepper(), progress_bar=False, log_interval=1)
    clocks = [(drift, clock)]
    kw = {}
    if probe_clock is not None:
        probe_drift = _ramp()
        probe_env = TransformedEnv(VectorPendulumEnv(num_envs=4, max_steps=HORIZON, seed=1),
                                   Compose(StepCounter(), probe_drift))  # a Compose is walked too
        kw["probe"] = SentinelProbe(probe_env, policy, horizon=10)
        clocks.append((probe_drift, probe_clock))
    if detector == "nsd_rl":
        det = NonStationarityDetector(policy, window=2, activation=0, num_resamples=20, **kw)
    else:
        det = StreamingChangeDetector("page_hinkley", policy=policy, activation=0)
    for transform, how in clocks:
        if how == "hook_before":
            DriftClockHook(transform).register(trainer, name=f"clock_{id(transform)}")
    det.register(trainer)
    for transform, how in clocks:
        if how == "hook_after":
            DriftClockHook(transform).register(trainer, name=f"clock_{id(transform)}")
        elif how == "own":
            trainer.register_op("post_steps", lambda transform=transform: transform.step_clock())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        trainer.train()
    return [str(w.message) for w in caught if FORGOTTEN in str(w.message)], drift.clock


class TestForgottenClockOnATrainer:
    @pytest.mark.parametrize("detector", ["nsd_rl", "streaming"])
    def test_a_clock_no_hook_ticks_is_named_with_its_fix_before_the_onset(self, detector):
        messages, clock = _trainer_run(clock=None, detector=detector)
        assert clock == 0  # the ramp from iteration 3 never happened
        assert len(messages) == 1, messages
        (message,) = messages
        assert "iteration 1:" in message  # reported at the second batch, before the onset at 3
        assert "DriftTransform(schedule=ClampedRamp(" in message and "the collector's env" in message
        assert "DriftClockHook(transform).register(trainer)" in message

    @pytest.mark.parametrize("clock", ["hook_before", "hook_after", "own"])
    def test_a_ticked_clock_is_not_reported(self, clock):
        messages, value = _trainer_run(clock=clock)
        assert value == 4 and messages == []

    def test_the_probe_env_clock_is_checked_too(self):
        messages, _ = _trainer_run(clock="hook_after", probe_clock=None)
        assert messages == []
        messages, value = _trainer_run(clock="hook_after", probe_clock="forgotten")
        assert value == 4 and len(messages) == 1 and "the probe's env" in messages[0]
        messages, _ = _trainer_run(clock="hook_after", probe_clock="hook_after")
        assert messages == []


def test_unticked_iteration_clocks_walks_nested_envs_and_skips_other_clocks():
    inner = DriftTransform(Step(2, 1.0), index=2)
    outer = DriftTransform(Step(2, 1.0), index=1, drift_key="drift_outer")
    steps = DriftTransform(Step(2, 1.0), index=0, clock="steps", drift_key="drift_steps")
    env = TransformedEnv(TransformedEnv(VectorPendulumEnv(num_envs=2, seed=0), inner),
                         Compose(StepCounter(), outer, steps), auto_unwrap=False)  # a nested TransformedEnv
    assert drift_transforms(env) == [outer, steps, inner]

    class _Trainer:  # the stages a Trainer keeps its hooks in
        def __init__(self, *hooks):
            self._post_steps_ops = [(hook, {}) for hook in hooks]
            self.collector = type("C", (), {"env": env})()

    assert [t for _, t in unticked_iteration_clocks(_Trainer())] == [outer, inner]
    assert [t for _, t in unticked_iteration_clocks(_Trainer(DriftClockHook(inner)))] == [outer]
    assert drift_transforms(None) == [] and drift_transforms(VectorPendulumEnv(num_envs=2)) == []
