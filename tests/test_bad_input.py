"""Bad input to every public constructor: hypothesis tries bad arguments for each of them;
only ``ValueError``/``TypeError`` or a working object are acceptable.

``TestBadConfigurations``: schedules, DriftTransform, the environments, PerDecisionISEstimator,
GPOMDPLoss, NonStationarityDetector, WindowedCUSUM, the bootstrap and ARL functions, NSDConfig.
Each case's ``exercise(obj, make_batch)`` checks that an object built without an error works.
"""
from __future__ import annotations

import os
import tempfile

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from torchrl_nsd import (
    ClampedRamp,
    Constant,
    DriftTransform,
    GPOMDPLoss,
    VectorMountainCarEnv,
    NonStationarityDetector,
    VectorPendulumEnv,
    PerDecisionISEstimator,
    RandomWalk,
    Sinusoid,
    Step,
    SumSchedule,
    NSDConfig,
    WindowedCUSUM,
    arl0,
    bootstrap_mean_test,
    expected_delay,
    make_mlp_policy,
    make_nsd_trainer,
    threshold_for_arl0,
)

_ODD = object()
BAD = st.one_of(
    st.sampled_from([
        None, -1, 0, 1, 2, 1.5, -0.5, 0.5, float("nan"), float("inf"), -float("inf"), True, False,
        "", "x", "auto", "next", [], [1], [None], (), (1,), ("a", 1), {}, 2**70, -(2**70), 1e308, -1e308,
        _ODD, torch.tensor(0.5), torch.tensor([1.0, 2.0]), torch.float64, torch.int64,
    ]),
    st.integers(-3, 40),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=3),
)


def _nothing(obj, make_batch):
    pass


def _run_schedule(s, make_batch):
    out = s(torch.arange(5))
    assert out.shape == (5,)
    s(3)


def _run_drift(t, make_batch):
    env = TransformedEnv(VectorPendulumEnv(num_envs=2, max_steps=3, seed=0), t)
    env.rollout(2, break_when_any_done=False)


def _run_env(env, make_batch):
    td = env.rollout(2, break_when_any_done=False)
    assert td.batch_size == (env.num_envs, 2)


def _run_estimator(est, make_batch):
    td = TensorDict({}, [2, 3])
    for key in est.in_keys:
        td.set(key, torch.zeros(2, 3))
    out = est(td)
    assert torch.isfinite(out.get(est.out_key)).all()


def _run_loss(loss, make_batch):
    out = loss(make_batch(_LOSS_POLICY, torch.Generator().manual_seed(0), n=4, t=3))
    out["loss_objective"].backward()


def _run_detector(det, make_batch):
    g = torch.Generator().manual_seed(0)
    for _ in range(4):
        det(make_batch(det.policy, g, n=6, t=3))


def _run_cusum(c, make_batch):
    c.activate(0)
    for i in range(c.window, 2 * c.window):
        c.update(i, True)


def _run_config(cfg, make_batch):
    trainer, hooks = make_nsd_trainer(cfg)
    try:
        if cfg.iterations * cfg.frames_per_batch <= 400:
            trainer.train()
    finally:
        torch.set_num_threads(1)


with torch.random.fork_rng():  # building it at import must not move the global RNG
    torch.manual_seed(0)  # make_policy_small() (a fixture cannot serve at import)
    _LOSS_POLICY = make_mlp_policy(VectorPendulumEnv(num_envs=2))
CASES = {
    "ClampedRamp": (ClampedRamp, dict(onset=1, slope=0.5, duration=3), _run_schedule),
    "Step": (Step, dict(onset=1, magnitude=1.0), _run_schedule),
    "Sinusoid": (Sinusoid, dict(amplitude=1.0, period=4.0, phase=0.0, onset=0), _run_schedule),
    "RandomWalk": (RandomWalk, dict(scale=0.1, seed=0, onset=0), _run_schedule),
    "Constant": (Constant, dict(value=1.0), _run_schedule),
    "SumSchedule": (lambda a, b: SumSchedule(a, b), dict(a=Step(1, 1.0), b=Constant(0.5)), _run_schedule),
    "DriftTransform": (DriftTransform,
                       dict(schedule=Step(1, 1.0), in_keys="observation", index=2, clock="iteration",
                            drift_key="drift", scale=1.0), _run_drift),
    "VectorPendulumEnv": (VectorPendulumEnv, dict(num_envs=2, max_steps=3, device="cpu", dtype=torch.float32, seed=0), _run_env),
    "VectorMountainCarEnv": (VectorMountainCarEnv, dict(num_envs=2, max_steps=3, device="cpu", dtype=torch.float32, seed=0),
                       _run_env),
    "PerDecisionISEstimator": (PerDecisionISEstimator,
                               dict(target_log_prob_key="target_log_prob", behaviour_log_prob_key="action_log_prob",
                                    reward_key=("next", "reward"), done_key=("next", "done"),
                                    mask_key=("collector", "mask"), out_key="pdis_return",
                                    log_weight_key="log_weight"), _run_estimator),
    "GPOMDPLoss": (GPOMDPLoss, dict(actor_network=_LOSS_POLICY, gamma=0.99, baseline="average", reduction="mean",
                                    functional=True), _run_loss),
    "NonStationarityDetector": (
        NonStationarityDetector,
        dict(policy=_LOSS_POLICY, window=2, alpha=0.05, threshold=2, num_resamples=20, activation=0,
             regime_lr=1e-5, adapt_lr=5e-3, rearm_after=2, on_detection=(), action_key="action",
             convergence_window=4, convergence_rtol=0.05, seed=0,
             optimizer=torch.optim.Adam(_LOSS_POLICY.parameters(), lr=5e-3)),
        _run_detector),
    "WindowedCUSUM": (WindowedCUSUM, dict(window=2, threshold=2), _run_cusum),
    "bootstrap_mean_test": (bootstrap_mean_test,
                            dict(x=torch.randn(5), y=torch.randn(6), alpha=0.05, num_resamples=50,
                                 alternative="two-sided", plus_one=False, generator=None), _nothing),
    "arl0": (arl0, dict(threshold=2, alpha=0.1), _nothing),
    "threshold_for_arl0": (threshold_for_arl0, dict(target=100.0, alpha=0.1), _nothing),
    "expected_delay": (expected_delay, dict(threshold=2, power=0.5), _nothing),
    "NSDConfig": (NSDConfig,
                      dict(iterations=2, num_envs=2, horizon=3, num_resamples=5, window=2, drift_onset=1,
                           activation=0, progress_bar=False, seed=0), _run_config),
}
# every field of NSDConfig is fuzzed, not only the ones set above
_CONFIG_FIELDS = sorted(set(NSDConfig.__dataclass_fields__) | set(CASES["NSDConfig"][1]))
_SLOW_CASES = {"NSDConfig", "NonStationarityDetector"}


def _try(name, data, make_batch):
    ctor, valid, exercise = CASES[name]
    names = _CONFIG_FIELDS if name == "NSDConfig" else sorted(valid)
    bad = data.draw(st.lists(st.sampled_from(names), min_size=1, max_size=2, unique=True), label="arguments")
    kwargs = dict(valid)
    for arg in bad:
        kwargs[arg] = data.draw(BAD, label=arg)
    try:
        obj = ctor(**kwargs)
        exercise(obj, make_batch)  # a working object must also work
    except (ValueError, TypeError):
        pass


class TestBadConfigurations:
    @pytest.mark.parametrize("name", sorted(set(CASES) - _SLOW_CASES))
    @settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
    @given(data=st.data())
    def test_only_value_or_type_errors(self, make_batch, name, data):
        _try(name, data, make_batch)

    @pytest.mark.slow
    @pytest.mark.parametrize("name", sorted(_SLOW_CASES))
    @settings(max_examples=80, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
    @given(data=st.data())
    def test_only_value_or_type_errors_slow(self, make_batch, name, data):
        cwd = os.getcwd()
        with tempfile.TemporaryDirectory(prefix="rel_helper_cfg_") as tmp:  # checkpoint_path="x" writes here
            os.chdir(tmp)
            try:
                _try(name, data, make_batch)
            finally:
                os.chdir(cwd)
