"""NonStationarityDetector (hooks/detector.py): Algorithm 1 as a TorchRL trainer hook, and its
statistical validity (false-alarm run length, detection delay)."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.trainers import DefaultOptimizationStepper, Trainer

from torchrl_nsd import (
    ClampedRamp,
    GPOMDPLoss,
    NonStationarityDetector,
    VectorPendulumEnv,
    arl0,
    expected_delay,
    make_mlp_policy,
    make_nsd_trainer,
    threshold_for_arl0,
)
from torchrl_nsd.adaptation import reset_optimizer

N, T = 40, 6


@pytest.fixture
def batch(make_batch):
    """``batch(policy, shift=0.0, seed=0)``: this file's [N, T] batch, from a fresh generator
    seeded with ``seed``, without the policy's loc/scale keys."""
    return lambda policy, shift=0.0, seed=0: make_batch(policy, seed, shift, n=N, t=T, keep_loc_scale=False)


@pytest.fixture
def detector(make_detector):
    """``detector(policy, **kw)``: this file's detector, Adam at lr 5e-3 and adapt_lr 5e-3;
    returns ``(detector, optimizer)``."""

    def make(policy, **kw):
        det = make_detector(policy, lr=5e-3, adapt_lr=5e-3, **kw)
        return det, det.optimizer

    return make


class TestConstruction:
    def test_window_too_small(self, make_policy_small):
        with pytest.raises(ValueError, match="window"):
            NonStationarityDetector(make_policy_small(), window=1)

    def test_policy_without_log_prob(self):
        from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor
        from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule

        module = TensorDictModule(
            torch.nn.Sequential(MLP(in_features=3, out_features=1, num_cells=[4]), AddStateIndependentNormalScale(1)),
            in_keys=["observation"], out_keys=["loc", "scale"],
        )
        actor = ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=IndependentNormal)
        with pytest.raises(ValueError, match="return_log_prob"):
            NonStationarityDetector(actor)

    def test_not_a_policy(self):
        with pytest.raises(ValueError, match="get_dist"):
            NonStationarityDetector(torch.nn.Linear(3, 1))

    def test_optimizer_must_rebuild_its_state(self, make_policy_small):
        policy = make_policy_small()
        with pytest.raises(ValueError, match="Adagrad.*Adam"):
            NonStationarityDetector(policy, optimizer=torch.optim.Adagrad(policy.parameters(), lr=0.1))
        with pytest.raises(ValueError, match="Adagrad"):
            reset_optimizer(torch.optim.Adagrad(policy.parameters(), lr=0.1))
        NonStationarityDetector(policy, optimizer=torch.optim.SGD(policy.parameters(), lr=0.1, momentum=0.9))

    def test_threshold_from_arl0(self, make_policy_small):
        det = NonStationarityDetector(make_policy_small(), target_arl0=5000, alpha=0.05)
        assert det.threshold == threshold_for_arl0(5000, 0.05) == 3
        with pytest.raises(ValueError, match="threshold"):
            NonStationarityDetector(make_policy_small(), threshold=3, target_arl0=100)

    @pytest.mark.parametrize("kw", [{"alpha": 1.5}, {"threshold": 0}, {"num_resamples": 0}, {"activation": -1},
                                    {"regime_lr": -1.0}, {"on_detection": [3]}])
    def test_bad_arguments(self, make_policy_small, kw):
        with pytest.raises(ValueError):
            NonStationarityDetector(make_policy_small(), **kw)


class TestAlgorithm1:
    def test_roles_and_regime_lr(self, make_policy_small, batch, detector):
        policy = make_policy_small()
        det, opt = detector(policy, activation=1, regime_lr=1e-5)
        roles = []
        for i in range(7):
            det(batch(policy, seed=i))
            roles.append(det.history[-1].role)
        assert roles == ["idle", "store", "store", "test", "test", "store", "store"]
        assert opt.param_groups[0]["lr"] == 1e-5
        # the store iterations keep a snapshot of (D_i, θ_i); tested ones are released
        assert det.schedule.stored_iterations == [5, 6]

    def test_detects_a_reward_shift_and_resets_adam(self, make_policy_small, batch, detector):
        policy = make_policy_small()
        calls = []
        det, opt = detector(policy, activation=0, threshold=2, rearm_after=4, on_detection=[lambda d, i: calls.append(i)])
        # give Adam some state
        policy(TensorDict({"observation": torch.randn(4, 3)}, [4]))["loc"].sum().backward()
        opt.step()
        assert opt.state
        shifts = [0.0, 0.0, 5.0, 5.0, 5.0, 5.0]  # window k = 2: store 0,1; test 2,3 against 0,1
        for i, s in enumerate(shifts[:4]):
            det(batch(policy, shift=s, seed=i))
        assert det.detections == [3]  # two rejections: m = 2 = K at iteration 3 (Eq. 26)
        assert calls == [3]
        assert not opt.state  # moments and step count erased
        assert opt.param_groups[0]["lr"] == 5e-3
        assert det.history[-1].alarm and det.history[-1].pvalue < 0.05
        # adaptation: idle until rearm_after iterations have passed, then armed at regime lr
        for i in range(4, 8):
            det(batch(policy, shift=5.0, seed=i))
        assert [r.role for r in det.history[4:8]] == ["idle", "idle", "idle", "store"]
        assert opt.param_groups[0]["lr"] == 1e-5

    def test_the_users_batch_is_left_as_it_was(self, make_policy_small, make_batch, detector):
        """A test evaluates both policies on D_i; the batch's own loc/scale (the behaviour's, which
        e.g. KL-penalised PPO reads) and every other entry stay as collected."""
        policy = make_policy_small()
        det, _ = detector(policy, activation=0)
        for i in range(3):
            det(make_batch(policy, i, n=N, t=T))
        with torch.no_grad():
            for p in policy.parameters():  # the current policy is not the one that stored D_{i-k}
                p.add_(0.1)
        new = make_batch(policy, 3, n=N, t=T)
        before = new.clone()
        det(new)
        assert det.history[-1].role == "test" and "loc" in before.keys()
        assert set(new.keys(True)) == set(before.keys(True))
        assert all(torch.equal(new[k], before[k]) for k in before.keys(True, True))

    def test_stationary_batches_do_not_alarm(self, make_policy_small, batch, detector):
        policy = make_policy_small()
        det, _ = detector(policy, activation=0, threshold=3, alpha=0.05)
        for i in range(24):
            det(batch(policy, seed=100 + i))
        tested = [r for r in det.history if r.role == "test"]
        assert len(tested) == 12 and not det.detections
        assert all(0.0 <= r.pvalue <= 1.0 for r in tested)
        # identical policies in both batches: π_μ = π_b, every weight is 1, ESS = N
        assert tested[0].ess == pytest.approx(N, rel=1e-6)

    def test_auto_activation_waits_for_convergence(self, make_policy_small, batch, detector):
        policy = make_policy_small()
        det, _ = detector(policy, activation="auto", convergence_window=4, convergence_rtol=1e-9)
        for i in range(6):
            det(batch(policy, shift=float(i), seed=i))  # returns keep moving: never converged
        assert all(r.role == "idle" for r in det.history)
        det2, _ = detector(policy, activation="auto", convergence_window=4, convergence_rtol=0.5)
        for i in range(6):
            det2(batch(policy, seed=0))  # the same batch: converged after 4 iterations
        assert [r.role for r in det2.history] == ["idle"] * 3 + ["store"] * 2 + ["test"]

    def test_state_dict_round_trip(self, make_policy_small, batch, detector):
        policy = make_policy_small()
        det, _ = detector(policy, activation=0, seed=3)
        for i in range(3):
            det(batch(policy, seed=i))
        sd = det.state_dict()
        det2, _ = detector(policy, activation=0, seed=99)
        det2.load_state_dict(sd)
        for i in range(3, 8):
            b = batch(policy, shift=0.5 * i, seed=i)
            det(b)
            det2(b)
        for a, b in zip(det.history, det2.history):
            assert a == b


def _hand_trainer(iterations=3, n=4, horizon=5):
    """A TorchRL Trainer built by hand, as a user would, with the detector appended."""
    torch.manual_seed(0)
    env = VectorPendulumEnv(num_envs=n, max_steps=horizon, seed=0)
    policy = make_mlp_policy(env)
    frames = n * horizon
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames * iterations,
                          reset_at_each_iter=True, auto_register_policy_transforms=False)
    loss = GPOMDPLoss(policy)
    opt = torch.optim.Adam(loss.parameters(), lr=5e-3)
    trainer = Trainer(collector=collector, total_frames=frames * iterations, frame_skip=1, optim_steps_per_batch=1,
                      loss_module=loss, optimizer=opt, optimization_stepper=DefaultOptimizationStepper(),
                      progress_bar=False, log_interval=1)
    return trainer, policy


class TestInTrainer:
    def test_appended_by_hand(self):
        trainer, policy = _hand_trainer(iterations=6)
        det = NonStationarityDetector(policy, window=2, activation=1, num_resamples=100)
        det.register(trainer)
        assert det.optimizer is trainer.optimizer and det.adaptation.adapt_lrs == [[5e-3]]
        trainer.train()
        assert [r.role for r in det.history] == ["idle", "store", "store", "test", "test", "store"]
        assert "nsd_m" in trainer._log_dict and "nsd_pvalue" in trainer._log_dict
        assert trainer._modules["nsd_detector"] is det

    def test_register_rejects_an_optimizer_without_lazy_state(self):
        trainer, policy = _hand_trainer()
        trainer.optimizer = torch.optim.Adagrad(policy.parameters(), lr=0.1)
        with pytest.raises(ValueError, match="Adagrad"):
            NonStationarityDetector(policy).register(trainer)

    def test_trainer_checkpoint_round_trip(self, tmp_path):
        kw = dict(iterations=5, num_envs=4, horizon=5, progress_bar=False, activation=0, window=2,
                  num_resamples=50, drift_onset=2)
        trainer, hooks = make_nsd_trainer(checkpoint_path=str(tmp_path / "ckpt"), **kw)
        trainer.train()
        fresh, fresh_hooks = make_nsd_trainer(seed=1, **kw)
        fresh.load_from_file(tmp_path / "ckpt")
        for a, b in zip(hooks["policy"].parameters(), fresh_hooks["policy"].parameters()):
            torch.testing.assert_close(a, b)
        det, det2 = hooks["detector"], fresh_hooks["detector"]
        assert det2.iteration == det.iteration == 5
        assert det2.history == det.history
        assert det2.schedule.stored_iterations == det.schedule.stored_iterations
        assert fresh_hooks["drift_clock"].state_dict() == hooks["drift_clock"].state_dict()
        assert len(fresh_hooks["recorder"].rows) == 5


# ------------------------------------------------------------------ statistical validity
# Seeded, bounded simulations of the real detector on cheap synthetic batches: the false-alarm
# run length matches ARL0 (Eq. 27) and the detection delay on a ramp stays below a stated bound.
# The size of the bootstrap test itself on Gaussian data is checked in
# tests/test_bootstrap.py::TestSize::test_gaussian_unequal_variances; here the size is measured
# at the detector level, on IS-weighted returns.
def _drive(make_batch, det, policy, g, iterations, shift=lambda i: 0.0, drift_params=1e-3, stop_at_alarm=False):
    """Feed ``iterations`` synthetic batches; the policy moves slightly each iteration
    (like the regime learning rate), so π_μ differs from both behaviour policies."""
    for i in range(iterations):
        with torch.no_grad():
            for p in policy.parameters():
                p.add_(drift_params * torch.randn(p.shape, generator=g))
        det(make_batch(policy, g, shift=float(shift(i))))  # [20, 5], loc/scale kept
        if stop_at_alarm and det.detections:
            return


@pytest.mark.slow
class TestStatisticalValidity:
    def test_false_alarm_run_length_matches_arl0(self, make_policy_small, make_batch, make_detector):
        """No drift, α = 0.3, K = 2: mean tests to a false alarm vs Eq. 27 (14.4 tests)."""
        alpha, k_thr = 0.3, 2
        policy = make_policy_small()
        det = make_detector(policy, regime_lr=None, alpha=alpha, threshold=k_thr, activation=0, rearm_after=1,
                            num_resamples=100, seed=1)
        _drive(make_batch, det, policy, torch.Generator().manual_seed(2), 700)
        tests = [r for r in det.history if r.role == "test"]
        runs, n = [], 0
        for r in tests:  # re-armed right after each alarm: consecutive runs are independent
            n += 1
            if r.alarm:
                runs.append(n)
                n = 0
        size = sum(r.reject for r in tests) / len(tests)
        mean = sum(runs) / len(runs)
        se = math.sqrt(sum((x - mean) ** 2 for x in runs) / (len(runs) - 1) / len(runs))
        theory = arl0(k_thr, alpha)
        assert len(tests) > 300 and len(runs) >= 15
        # the detector-level size of Te on IS-weighted returns: within 4 binomial SE of α
        assert abs(size - alpha) < 4 * math.sqrt(alpha * (1 - alpha) / len(tests)), size
        assert theory / 3 < mean < 3 * theory, (mean, theory)  # the criterion
        assert abs(mean - arl0(k_thr, size)) < 4 * se, (mean, se, arl0(k_thr, size))  # and a sharper one

    def test_detection_delay_on_a_ramp_is_bounded(self, make_policy_small, make_batch, make_detector):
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
            policy = make_policy_small(seed=onset)
            det = make_detector(policy, regime_lr=None, window=k, alpha=0.05, threshold=k_thr, activation=0, seed=onset)
            ramp = ClampedRamp(onset=onset, slope=1.0, duration=20)
            _drive(make_batch, det, policy, torch.Generator().manual_seed(onset), onset + bound + 4,
                   shift=lambda i: ramp(i), stop_at_alarm=True)
            assert det.detections, f"no detection for onset {onset}"
            assert det.detections[0] > onset, "false alarm before the change"
            delays.append(det.detections[0] - onset)
        assert max(delays) <= bound, delays
        assert expected_delay(k_thr, 1.0) == k_thr
