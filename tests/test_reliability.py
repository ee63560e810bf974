"""Reliability: exact resume, statistical validity, numerics and bad configurations.

* ``TestCheckpointResume``: a run stopped in the middle and resumed from the Trainer's
  checkpoint is bit-for-bit the uninterrupted run (detections, p-values, final policy, Adam).
* ``TestStatisticalValidity``: seeded, bounded simulations of the real
  :class:`NonStationarityDetector` on cheap synthetic batches: the false-alarm run length
  matches ARL0 (Eq. 27) and the detection delay on a ramp stays below a stated bound. The
  size of the bootstrap test itself on Gaussian data is checked in
  ``tests/test_bootstrap.py::TestSize::test_gaussian_unequal_variances``; here the size is
  measured at the detector level, on IS-weighted returns.
* ``TestNumerics``: identical, nearly deterministic and very distant policies, episodes of
  different lengths and broken (NaN/inf) rewards either work or raise a clear ValueError.
* ``TestBadConfigurations``: hypothesis tries bad arguments for every public constructor;
  only ``ValueError``/``TypeError`` or a working object are acceptable.
"""
from __future__ import annotations

import logging
import math
import os
import tempfile

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.modules import OneHotCategorical, ProbabilisticActor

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
    change_test,
    expected_delay,
    make_policy,
    make_nsd_trainer,
    threshold_for_arl0,
)
from torchrl_nsd._trajectories import valid_step_mask
from torchrl_nsd.engines import trainer as factory
from torchrl_nsd.hooks.rng import RNGStateHook, find_generators

N, T = 20, 5  # synthetic batches: N trajectories of T steps


# --------------------------------------------------------------------------- helpers
def _policy(seed=0):
    torch.manual_seed(seed)
    return make_policy(VectorPendulumEnv(num_envs=2))


def _params(policy):
    return TensorDict.from_module(policy).data.clone()


def _set(policy, log_scale=None, loc_bias=None):
    """Set the Gaussian policy's state-independent log-scale and its output bias (the mean shift)."""
    named = dict(policy.named_parameters())
    with torch.no_grad():
        if log_scale is not None:
            named["module.0.module.1.state_independent_scale"].fill_(log_scale)
        if loc_bias is not None:
            named["module.0.module.0.4.bias"].fill_(loc_bias)


def _batch(policy, g, shift=0.0, n=N, t=T, lengths=None):
    """A synthetic [n, t] batch collected by ``policy``: reward -a² + shift + noise per step.

    ``lengths`` (one per row) ends each row's episode early (``done`` at that step).
    """
    td = TensorDict({"observation": torch.randn(n, t, 3, generator=g)}, [n, t])
    with torch.no_grad():
        dist = policy.get_dist(td)
        action = dist.mean + dist.stddev * torch.randn(dist.mean.shape, generator=g)
        log_prob = dist.log_prob(action)
    done = torch.zeros(n, t, 1, dtype=torch.bool)
    if lengths is None:
        done[:, -1] = True
    else:
        for row, length in enumerate(lengths):
            done[row, length - 1] = True
    reward = -(action**2) + shift + 0.3 * torch.randn(n, t, 1, generator=g)
    td.update({"action": action, "action_log_prob": log_prob, "next": {"reward": reward, "done": done}})
    return td


def _test(policy, batch_new, p_new, batch_old, p_old, **kw):
    kw.setdefault("num_resamples", 200)
    return change_test(policy, batch_new, p_new, batch_old, p_old, estimator=PerDecisionISEstimator(),
                       generator=torch.Generator().manual_seed(0), **kw)


def _detector(policy, **kw):
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    kw.setdefault("window", 2)
    kw.setdefault("num_resamples", 200)
    kw.setdefault("regime_lr", None)
    return NonStationarityDetector(policy, optimizer=opt, **kw)


# ------------------------------------------------------------------ checkpoint and resume
# A Step of -10 per reward at i* = 6: with k = 2 and activation 0 the window [4, 7] stores
# 4, 5 and tests 6 vs 4 and 7 vs 5, both across the change: m = 2 = K at iteration 7.
RESUME = dict(iterations=12, num_envs=8, horizon=20, progress_bar=False, activation=0, window=2,
              threshold=2, alpha=0.05, num_resamples=50, rearm_after=4, drift_onset=6, checkpoint_every=100)


def _reward_drift_env(cfg):
    """make_env with a reward drift: a change that a random policy's returns show at once."""
    base = VectorPendulumEnv(num_envs=cfg.num_envs, max_steps=cfg.horizon, seed=cfg.seed)
    return TransformedEnv(base, DriftTransform(Step(onset=cfg.drift_onset, magnitude=-10.0), in_keys=[("next", "reward")]))


class _StopAfter:
    """Stops the trainer after ``n`` batches (``request_stop``: the trainer saves, then returns)."""

    def __init__(self, n):
        self.n, self.seen = n, 0

    def __call__(self, *args, **kwargs):
        self.seen += 1
        if self.seen == self.n:
            self.trainer.request_stop("interrupted by the test")

    def register(self, trainer, name=None):
        self.trainer = trainer
        trainer.register_op("post_steps", self)  # an op only: not part of the checkpoint


def _outcome(trainer, hooks):
    det = hooks["detector"]
    opt_state = trainer.optimizer.state_dict()["state"]
    return {
        "params": [p.detach().clone() for p in hooks["policy"].parameters()],
        "detections": list(det.detections),
        "history": [dict(r) for r in det.history],
        "rows": [dict(r) for r in hooks["recorder"].rows],
        "adam": [(s["step"].clone(), s["exp_avg"].clone(), s["exp_avg_sq"].clone()) for s in opt_state.values()],
        "lr": trainer.optimizer.param_groups[0]["lr"],
        "clock": hooks["drift_clock"].state_dict()["clock"],
    }


_REFERENCE: dict = {}


def _uninterrupted(fast):
    if fast not in _REFERENCE:
        trainer, hooks = make_nsd_trainer(fast_collector=fast, **RESUME)
        trainer.train()
        _REFERENCE[fast] = _outcome(trainer, hooks)
    return _REFERENCE[fast]


def _interrupted(tmp_path, fast, stop_after):
    path = str(tmp_path / "ckpt")
    trainer, hooks = make_nsd_trainer(hooks=[_StopAfter(stop_after)], fast_collector=fast, checkpoint_path=path, **RESUME)
    trainer.train()
    assert hooks["detector"].iteration == stop_after  # really stopped in the middle
    del trainer, hooks
    # a fresh process-like start: new objects, the full budget, the same seed
    trainer, hooks = make_nsd_trainer(fast_collector=fast, checkpoint_path=path, **RESUME)
    trainer.load_from_file(path)
    assert hooks["detector"].iteration == stop_after
    trainer.train()
    return _outcome(trainer, hooks)


def _assert_same(a, b):
    assert a["detections"] == b["detections"]
    assert a["history"] == b["history"]  # roles, m_i, p-values, statistics: exactly
    assert a["rows"] == b["rows"]
    assert a["lr"] == b["lr"] and a["clock"] == b["clock"]
    for x, y in zip(a["params"], b["params"], strict=True):
        assert torch.equal(x, y)
    for x, y in zip(a["adam"], b["adam"], strict=True):
        assert all(torch.equal(u, v) for u, v in zip(x, y))


@pytest.mark.slow
class TestCheckpointResume:
    @pytest.fixture(autouse=True)
    def _reward_drift(self, monkeypatch):
        monkeypatch.setattr(factory, "make_env", _reward_drift_env)

    @pytest.mark.parametrize(
        "fast, stop_after",
        [
            (True, 6),  # mid-window: iterations 4, 5 are stored, the tests 6, 7 run after the resume
            (False, 6),  # the same with torchrl's Collector
            (True, 9),  # during the adaptation after the detection (Adam reset, lr restored)
        ],
    )
    def test_resume_is_the_uninterrupted_run(self, tmp_path, fast, stop_after):
        ref = _uninterrupted(fast)
        assert ref["detections"] == [7]  # the scenario detects, after the stop at 6 and before 9
        assert ref["history"][11]["role"] == "store"  # re-armed after rearm_after = 4
        _assert_same(_interrupted(tmp_path, fast, stop_after), ref)

    def test_rng_state_is_what_makes_it_exact(self, tmp_path, monkeypatch):
        """Without restoring the random streams the resumed run diverges (the test is sensitive)."""
        ref = _uninterrupted(True)
        monkeypatch.setattr(RNGStateHook, "load_state_dict", lambda self, sd: None)
        out = _interrupted(tmp_path, True, 6)
        assert not all(torch.equal(x, y) for x, y in zip(out["params"], ref["params"]))


class TestRNGStateHook:
    def test_finds_env_generators(self):
        env = TransformedEnv(VectorPendulumEnv(num_envs=2, seed=0), DriftTransform(Step(1, 1.0), index=2))
        assert set(find_generators(env)) == {"base_env.rng"}
        assert find_generators(env)["base_env.rng"] is env.base_env.rng
        serial = SerialEnv(2, lambda: VectorPendulumEnv(num_envs=1, seed=0))
        serial.start()
        assert set(find_generators(serial)) == {"_envs.0.rng", "_envs.1.rng"}
        serial.close()

    def test_round_trip_restores_every_stream(self):
        env = VectorPendulumEnv(num_envs=3, seed=0)
        extra = torch.Generator().manual_seed(5)
        hook = RNGStateHook(env, generators={"extra": extra})
        sd = hook.state_dict()
        first = (torch.rand(2), env.reset()["state"], torch.rand(2, generator=extra))
        hook.load_state_dict(sd)
        again = (torch.rand(2), env.reset()["state"], torch.rand(2, generator=extra))
        for a, b in zip(first, again):
            assert torch.equal(a, b)

    def test_follows_a_reseeded_env(self):
        env = VectorPendulumEnv(num_envs=2, seed=0)
        hook = RNGStateHook(env)
        env.set_seed(3)  # VectorPendulumEnv replaces its generator object
        assert hook.generators["rng"] is env.rng

    def test_mismatch_is_a_clear_error(self):
        sd = RNGStateHook(VectorPendulumEnv(num_envs=2, seed=0)).state_dict()
        with pytest.raises(ValueError, match="generators"):
            RNGStateHook(None).load_state_dict(sd)
        with pytest.raises(ValueError, match="generators"):
            RNGStateHook(generators={"g": 3})
        with pytest.raises(ValueError, match="already used"):
            RNGStateHook(VectorPendulumEnv(num_envs=2), generators={"rng": torch.Generator()})

    def test_make_trainer_registers_it(self):
        trainer, hooks = make_nsd_trainer(iterations=1, num_envs=2, horizon=2, progress_bar=False)
        assert trainer._modules["rng_state"] is hooks["rng_state"]


# ------------------------------------------------------------------ statistical validity
def _drive(det, policy, g, iterations, shift=lambda i: 0.0, drift_params=1e-3, stop_at_alarm=False):
    """Feed ``iterations`` synthetic batches; the policy moves slightly each iteration
    (like the regime learning rate), so π_μ differs from both behaviour policies."""
    for i in range(iterations):
        with torch.no_grad():
            for p in policy.parameters():
                p.add_(drift_params * torch.randn(p.shape, generator=g))
        det(_batch(policy, g, shift=float(shift(i))))
        if stop_at_alarm and det.detections:
            return


@pytest.mark.slow
class TestStatisticalValidity:
    def test_false_alarm_run_length_matches_arl0(self):
        """No drift, α = 0.3, K = 2: mean tests to a false alarm vs Eq. 27 (14.4 tests)."""
        alpha, k_thr = 0.3, 2
        policy = _policy()
        det = _detector(policy, alpha=alpha, threshold=k_thr, activation=0, rearm_after=1, num_resamples=100, seed=1)
        _drive(det, policy, torch.Generator().manual_seed(2), 700)
        tests = [r for r in det.history if r["role"] == "test"]
        runs, n = [], 0
        for r in tests:  # re-armed right after each alarm: consecutive runs are independent
            n += 1
            if r["alarm"]:
                runs.append(n)
                n = 0
        size = sum(r["reject"] for r in tests) / len(tests)
        mean = sum(runs) / len(runs)
        se = math.sqrt(sum((x - mean) ** 2 for x in runs) / (len(runs) - 1) / len(runs))
        theory = arl0(k_thr, alpha)
        assert len(tests) > 300 and len(runs) >= 15
        # the detector-level size of Te on IS-weighted returns: within 4 binomial SE of α
        assert abs(size - alpha) < 4 * math.sqrt(alpha * (1 - alpha) / len(tests)), size
        assert theory / 3 < mean < 3 * theory, (mean, theory)  # the criterion
        assert abs(mean - arl0(k_thr, size)) < 4 * se, (mean, se, arl0(k_thr, size))  # and a sharper one

    def test_detection_delay_on_a_ramp_is_bounded(self):
        """A reward ramp (Eq. 29) of 1 per step per iteration, α = 0.05, K = 3, k = 2.

        Each test across the transient rejects (power ≈ 1 at this signal-to-noise ratio) and any
        2k consecutive iterations hold k tests, so K rejections, hence the alarm, come at most
        2k·⌈K/k⌉ = 8 iterations after the onset, whatever its phase in the windows. The
        expected delay in tests is ``expected_delay(K, 1) = K``.
        """
        k, k_thr = 2, 3
        bound = 2 * k * math.ceil(k_thr / k)
        delays = []
        for onset in range(6, 14):  # two full cycles of window phases
            policy = _policy(seed=onset)
            det = _detector(policy, window=k, alpha=0.05, threshold=k_thr, activation=0, seed=onset)
            ramp = ClampedRamp(onset=onset, slope=1.0, duration=20)
            _drive(det, policy, torch.Generator().manual_seed(onset), onset + bound + 4,
                   shift=lambda i: ramp(i), stop_at_alarm=True)
            assert det.detections, f"no detection for onset {onset}"
            assert det.detections[0] > onset, "false alarm before the change"
            delays.append(det.detections[0] - onset)
        assert max(delays) <= bound, delays
        assert expected_delay(k_thr, 1.0) == k_thr


# ------------------------------------------------------------------------------ numerics

def _separated_pair(log_scale: float, shift: float):
    """A policy with scale exp(log_scale), a batch at mean 0, then one at mean ``shift``."""
    policy = _policy()
    g = torch.Generator().manual_seed(0)
    _set(policy, log_scale=log_scale, loc_bias=0.0)
    old = _params(policy), _batch(policy, g)
    _set(policy, loc_bias=shift)
    return policy, g, old, (_params(policy), _batch(policy, g))

class TestNumerics:
    def test_identical_policies_and_batches(self):
        policy = _policy()
        b = _batch(policy, torch.Generator().manual_seed(0))
        res = _test(policy, b, _params(policy), b, _params(policy))
        assert (res.statistic, res.pvalue, res.reject) == (0.0, 1.0, False)
        assert res.ess_new == pytest.approx(N) and res.ess_old == pytest.approx(N)

    @pytest.mark.parametrize("log_scale", [0.0, math.log(1e-2), math.log(1e-4)])
    def test_identical_policies_any_scale(self, log_scale):
        """π_μ = π_b: every weight is 1 even for a nearly deterministic policy."""
        policy = _policy()
        _set(policy, log_scale=log_scale)
        g = torch.Generator().manual_seed(0)
        b_old, b_new = _batch(policy, g), _batch(policy, g)
        res = _test(policy, b_new, _params(policy), b_old, _params(policy))
        assert 0.0 <= res.pvalue <= 1.0 and math.isfinite(res.statistic)
        assert res.ess_new == pytest.approx(N) and res.ess_old == pytest.approx(N)

    @pytest.mark.parametrize(
        "log_scale, shift",
        [(math.log(1e-4), 0.1), (0.0, 1e3)],  # nearly deterministic (the actor floors σ at 1e-4); very distant (log d2 ~ 1e6)
        ids=["nearly_deterministic", "very_distant"],
    )
    def test_degenerate_weights_are_finite_and_reported(self, log_scale, shift, caplog):
        """Policies too far apart for IS: the weights underflow to (nearly) one trajectory.
        The test is finite, does not reject, reports ESS ≈ 1, and the detector warns."""
        policy, g, (p_old, b_old), (p_new, b_new) = _separated_pair(log_scale, shift)
        res = _test(policy, b_new, p_new, b_old, p_old)
        values = (res.statistic, res.pvalue, res.estimate_new, res.estimate_old, res.ess_new, res.ess_old)
        assert all(math.isfinite(v) for v in values)
        assert not res.reject and min(res.ess_new, res.ess_old) < 2
        # the same pair through the detector: a logged warning, a finite record
        det = _detector(policy, activation=0, window=2)
        _set(policy, loc_bias=0.0)
        det(_batch(policy, g))
        det(_batch(policy, g))
        _set(policy, loc_bias=shift)
        with caplog.at_level(logging.WARNING, logger="torchrl_nsd.hooks.detector"):
            det(_batch(policy, g))
        assert "degenerate change test" in caplog.text
        rec = det.history[-1]
        assert rec["role"] == "test" and math.isfinite(rec["pvalue"]) and rec["ess"] < 2

    @pytest.mark.parametrize("log_scale, shift", [(math.log(1e-4), 1e3), (0.0, 1e7), (math.log(1e-4), 1e30)],
                             ids=["tiny_scale_far", "ratio_1e7", "beyond_float32"])
    def test_extreme_separation_works_or_is_a_clear_error(self, log_scale, shift):
        """Means 1e7 to 1e34 scales apart: the target scale may underflow. Either the test is
        finite and uninformative (ESS < 2, no rejection) or it stops with a ValueError that names
        the cause; never NaN, never another exception."""
        policy, g, (p_old, b_old), (p_new, b_new) = _separated_pair(log_scale, shift)
        b_new["next", "reward"] = torch.randn(b_new["next", "reward"].shape, generator=g)  # -a² overflows
        try:
            res = _test(policy, b_new, p_new, b_old, p_old)
        except ValueError as err:
            assert "importance sampling" in str(err) or "NaN or inf" in str(err), err
        else:
            values = (res.statistic, res.pvalue, res.estimate_new, res.estimate_old, res.ess_new, res.ess_old)
            assert all(math.isfinite(v) for v in values)
            assert not res.reject and min(res.ess_new, res.ess_old) < 2

    def test_episodes_of_different_lengths(self):
        """Rows ending at different steps, garbage (NaN) after the end, batches of different shapes."""
        policy = _policy()
        g = torch.Generator().manual_seed(0)
        lengths = torch.randint(1, 9, (N,), generator=g).tolist()
        clean = _batch(policy, g, t=8, lengths=lengths)
        dirty = clean.clone()
        after_end = ~valid_step_mask(clean)
        dirty["next", "reward"][after_end] = float("nan")
        dirty["action_log_prob"][after_end] = float("inf")
        p_old = _params(policy)
        _set(policy, loc_bias=0.05)
        other = _batch(policy, g, n=12, t=5)  # another shape [N', T']
        p_new = _params(policy)
        a = _test(policy, other, p_new, clean, p_old)
        b = _test(policy, other, p_new, dirty, p_old)
        assert a == b and math.isfinite(a.statistic) and 0 <= a.pvalue <= 1

    @pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
    def test_broken_rewards_stop_with_a_clear_error(self, bad):
        policy = _policy()
        g = torch.Generator().manual_seed(0)
        broken = _batch(policy, g)
        broken["next", "reward"][3, 2] = bad
        good = _batch(policy, g)
        with pytest.raises(ValueError, match="NaN or inf"):
            _test(policy, broken, _params(policy), good, _params(policy))
        det = _detector(policy, activation=0)
        det(good)
        with pytest.raises(ValueError, match="NaN or inf"):  # at once, in a store iteration
            det(broken)
        assert len(det.history) == 1 and all(math.isfinite(r["mean_return"]) for r in det.history)
        idle = _detector(policy, activation=100)
        with pytest.raises(ValueError, match="NaN or inf"):  # and before the detector is armed
            idle(broken)

    def test_broken_behaviour_log_prob_is_a_clear_error(self):
        policy = _policy()
        g = torch.Generator().manual_seed(0)
        broken, good = _batch(policy, g), _batch(policy, g)
        broken["action_log_prob"][0, 0] = float("nan")
        with pytest.raises(ValueError, match="NaN or inf"):
            _test(policy, broken, _params(policy), good, _params(policy))

    def test_categorical_policies(self):
        """Nearly deterministic categorical policies work; disjoint supports are a clear error."""
        torch.manual_seed(0)
        net = nn.Linear(3, 3)
        actor = ProbabilisticActor(TensorDictModule(net, in_keys=["observation"], out_keys=["logits"]),
                                   in_keys=["logits"], distribution_class=OneHotCategorical, return_log_prob=True)
        g = torch.Generator().manual_seed(0)

        def batch():
            td = TensorDict({"observation": torch.randn(N, T, 3, generator=g)}, [N, T])
            with torch.no_grad():
                td = actor(td)
            done = torch.zeros(N, T, 1, dtype=torch.bool)
            done[:, -1] = True
            reward = td["action"].argmax(-1, keepdim=True).float() + 0.1 * torch.randn(N, T, 1, generator=g)
            td.set("next", TensorDict({"reward": reward, "done": done}, [N, T]))
            return td

        with torch.no_grad():
            net.weight.mul_(30.0)  # logits of tens: probabilities down to ~1e-30
        p_old, b_old = _params(actor), batch()
        with torch.no_grad():
            net.bias.add_(torch.tensor([0.5, 0.0, -0.5]))
        p_new, b_new = _params(actor), batch()
        res = _test(actor, b_new, p_new, b_old, p_old)
        assert all(math.isfinite(v) for v in (res.statistic, res.pvalue, res.ess_new, res.ess_old))
        with torch.no_grad():  # one-hot policies on different actions: disjoint supports
            net.weight.zero_()
            net.bias.copy_(torch.tensor([1e4, 0.0, 0.0]))
        p_a, b_a = _params(actor), batch()
        with torch.no_grad():
            net.bias.copy_(torch.tensor([0.0, 1e4, 0.0]))
        p_b, b_b = _params(actor), batch()
        with pytest.raises(ValueError, match="disjoint supports"):
            _test(actor, b_b, p_b, b_a, p_a)




# ------------------------------------------------------------------ bad configurations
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


def _run_schedule(s):
    out = s(torch.arange(5))
    assert out.shape == (5,)
    s(3)


def _run_drift(t):
    env = TransformedEnv(VectorPendulumEnv(num_envs=2, max_steps=3, seed=0), t)
    env.rollout(2, break_when_any_done=False)


def _run_env(env):
    td = env.rollout(2, break_when_any_done=False)
    assert td.batch_size == (env.num_envs, 2)


def _run_estimator(est):
    td = TensorDict({}, [2, 3])
    for key in est.in_keys:
        td.set(key, torch.zeros(2, 3))
    out = est(td)
    assert torch.isfinite(out.get(est.out_key)).all()


def _run_loss(loss):
    out = loss(_batch(_LOSS_POLICY, torch.Generator().manual_seed(0), n=4, t=3))
    out["loss_objective"].backward()


def _run_detector(det):
    g = torch.Generator().manual_seed(0)
    for _ in range(4):
        det(_batch(det.policy, g, n=6, t=3))


def _run_cusum(c):
    c.activate(0)
    for i in range(c.window, 2 * c.window):
        c.update(i, True)


def _run_config(cfg):
    trainer, hooks = make_nsd_trainer(cfg)
    try:
        if cfg.iterations * cfg.frames_per_batch <= 400:
            trainer.train()
    finally:
        torch.set_num_threads(1)


with torch.random.fork_rng():  # building it at import must not move the global RNG
    _LOSS_POLICY = _policy()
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
                                 alternative="two-sided", plus_one=False, generator=None), lambda r: None),
    "arl0": (arl0, dict(threshold=2, alpha=0.1), lambda r: None),
    "threshold_for_arl0": (threshold_for_arl0, dict(target=100.0, alpha=0.1), lambda r: None),
    "expected_delay": (expected_delay, dict(threshold=2, power=0.5), lambda r: None),
    "NSDConfig": (NSDConfig,
                      dict(iterations=2, num_envs=2, horizon=3, num_resamples=5, window=2, drift_onset=1,
                           activation=0, progress_bar=False, seed=0), _run_config),
}
# every field of NSDConfig is fuzzed, not only the ones set above
_CONFIG_FIELDS = sorted(set(NSDConfig.__dataclass_fields__) | set(CASES["NSDConfig"][1]))
_SLOW_CASES = {"NSDConfig", "NonStationarityDetector"}


def _try(name, data):
    ctor, valid, exercise = CASES[name]
    names = _CONFIG_FIELDS if name == "NSDConfig" else sorted(valid)
    bad = data.draw(st.lists(st.sampled_from(names), min_size=1, max_size=2, unique=True), label="arguments")
    kwargs = dict(valid)
    for arg in bad:
        kwargs[arg] = data.draw(BAD, label=arg)
    try:
        obj = ctor(**kwargs)
        exercise(obj)  # a working object must also work
    except (ValueError, TypeError):
        pass


class TestBadConfigurations:
    @pytest.mark.parametrize("name", sorted(set(CASES) - _SLOW_CASES))
    @settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
    @given(data=st.data())
    def test_only_value_or_type_errors(self, name, data):
        _try(name, data)

    @pytest.mark.slow
    @pytest.mark.parametrize("name", sorted(_SLOW_CASES))
    @settings(max_examples=80, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
    @given(data=st.data())
    def test_only_value_or_type_errors_slow(self, name, data):
        cwd = os.getcwd()
        with tempfile.TemporaryDirectory(prefix="rel_helper_cfg_") as tmp:  # checkpoint_path="x" writes here
            os.chdir(tmp)
            try:
                _try(name, data)
            finally:
                os.chdir(cwd)
