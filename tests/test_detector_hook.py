"""NonStationarityDetector: Algorithm 1 as a TorchRL trainer hook."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.trainers import DefaultOptimizationStepper, Trainer

from torchrl_nsd import (
    GPOMDPLoss,
    NonStationarityDetector,
    VectorPendulumEnv,
    make_policy,
    make_nsd_trainer,
    threshold_for_arl0,
)
from torchrl_nsd.adaptation import reset_optimizer

N, T = 40, 6


def _policy(seed=0):
    torch.manual_seed(seed)
    return make_policy(VectorPendulumEnv(num_envs=2))


def _batch(policy, shift=0.0, seed=0):
    """A synthetic [N, T] batch collected by ``policy``; reward = -a² + shift."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(N, T, 3, generator=g)
    td = TensorDict({"observation": obs}, [N, T])
    with torch.no_grad():
        loc, scale = policy.module[0](td.copy()).get("loc"), policy.module[0](td.copy()).get("scale")
        action = loc + scale * torch.randn(loc.shape, generator=g)
        lp = torch.distributions.Normal(loc, scale).log_prob(action).sum(-1)
    done = torch.zeros(N, T, 1, dtype=torch.bool)
    done[:, -1] = True
    td.update(
        {
            "action": action,
            "action_log_prob": lp,
            "next": {"reward": -(action**2) + shift + 0.3 * torch.randn(N, T, 1, generator=g), "done": done},
        }
    )
    return td


def _detector(policy, **kw):
    opt = torch.optim.Adam(policy.parameters(), lr=5e-3)
    kw.setdefault("window", 2)
    kw.setdefault("num_resamples", 200)
    return NonStationarityDetector(policy, optimizer=opt, adapt_lr=5e-3, **kw), opt


class TestConstruction:
    def test_window_too_small(self):
        with pytest.raises(ValueError, match="window"):
            NonStationarityDetector(_policy(), window=1)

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

    def test_optimizer_must_rebuild_its_state(self):
        policy = _policy()
        with pytest.raises(ValueError, match="Adagrad.*Adam"):
            NonStationarityDetector(policy, optimizer=torch.optim.Adagrad(policy.parameters(), lr=0.1))
        with pytest.raises(ValueError, match="Adagrad"):
            reset_optimizer(torch.optim.Adagrad(policy.parameters(), lr=0.1))
        NonStationarityDetector(policy, optimizer=torch.optim.SGD(policy.parameters(), lr=0.1, momentum=0.9))

    def test_threshold_from_arl0(self):
        det = NonStationarityDetector(_policy(), target_arl0=5000, alpha=0.05)
        assert det.threshold == threshold_for_arl0(5000, 0.05) == 3
        with pytest.raises(ValueError, match="threshold"):
            NonStationarityDetector(_policy(), threshold=3, target_arl0=100)

    @pytest.mark.parametrize("kw", [{"alpha": 1.5}, {"threshold": 0}, {"num_resamples": 0}, {"activation": -1},
                                    {"regime_lr": -1.0}, {"on_detection": [3]}])
    def test_bad_arguments(self, kw):
        with pytest.raises(ValueError):
            NonStationarityDetector(_policy(), **kw)


class TestAlgorithm1:
    def test_roles_and_regime_lr(self):
        policy = _policy()
        det, opt = _detector(policy, activation=1, regime_lr=1e-5)
        roles = []
        for i in range(7):
            det(_batch(policy, seed=i))
            roles.append(det.history[-1]["role"])
        assert roles == ["idle", "store", "store", "test", "test", "store", "store"]
        assert opt.param_groups[0]["lr"] == 1e-5
        # the store iterations keep a snapshot of (D_i, θ_i); tested ones are released
        assert det.schedule.stored_iterations == [5, 6]

    def test_detects_a_reward_shift_and_resets_adam(self):
        policy = _policy()
        calls = []
        det, opt = _detector(policy, activation=0, threshold=2, rearm_after=4, on_detection=[lambda d, i: calls.append(i)])
        # give Adam some state
        policy(TensorDict({"observation": torch.randn(4, 3)}, [4]))["loc"].sum().backward()
        opt.step()
        assert opt.state
        shifts = [0.0, 0.0, 5.0, 5.0, 5.0, 5.0]  # window k = 2: store 0,1; test 2,3 against 0,1
        for i, s in enumerate(shifts[:4]):
            det(_batch(policy, shift=s, seed=i))
        assert det.detections == [3]  # two rejections: m = 2 = K at iteration 3 (Eq. 26)
        assert calls == [3]
        assert not opt.state  # moments and step count erased
        assert opt.param_groups[0]["lr"] == 5e-3
        assert det.history[-1]["alarm"] and det.history[-1]["pvalue"] < 0.05
        # adaptation: idle until rearm_after iterations have passed, then armed at regime lr
        for i in range(4, 8):
            det(_batch(policy, shift=5.0, seed=i))
        assert [r["role"] for r in det.history[4:8]] == ["idle", "idle", "idle", "store"]
        assert opt.param_groups[0]["lr"] == 1e-5

    def test_stationary_batches_do_not_alarm(self):
        policy = _policy()
        det, _ = _detector(policy, activation=0, threshold=3, alpha=0.05)
        for i in range(24):
            det(_batch(policy, seed=100 + i))
        tested = [r for r in det.history if r["role"] == "test"]
        assert len(tested) == 12 and not det.detections
        assert all(0.0 <= r["pvalue"] <= 1.0 for r in tested)
        # identical policies in both batches: π_μ = π_b, every weight is 1, ESS = N
        assert tested[0]["ess"] == pytest.approx(N, rel=1e-6)

    def test_auto_activation_waits_for_convergence(self):
        policy = _policy()
        det, _ = _detector(policy, activation="auto", convergence_window=4, convergence_rtol=1e-9)
        for i in range(6):
            det(_batch(policy, shift=float(i), seed=i))  # returns keep moving: never converged
        assert all(r["role"] == "idle" for r in det.history)
        det2, _ = _detector(policy, activation="auto", convergence_window=4, convergence_rtol=0.5)
        for i in range(6):
            det2(_batch(policy, seed=0))  # the same batch: converged after 4 iterations
        assert [r["role"] for r in det2.history] == ["idle"] * 3 + ["store"] * 2 + ["test"]

    def test_state_dict_round_trip(self):
        policy = _policy()
        det, _ = _detector(policy, activation=0, seed=3)
        for i in range(3):
            det(_batch(policy, seed=i))
        sd = det.state_dict()
        det2, _ = _detector(policy, activation=0, seed=99)
        det2.load_state_dict(sd)
        for i in range(3, 8):
            b = _batch(policy, shift=0.5 * i, seed=i)
            det(b)
            det2(b)
        for a, b in zip(det.history, det2.history):
            assert a == b


def _hand_trainer(iterations=3, n=4, horizon=5):
    """A TorchRL Trainer built by hand, as a user would, with the detector appended."""
    torch.manual_seed(0)
    env = VectorPendulumEnv(num_envs=n, max_steps=horizon, seed=0)
    policy = make_policy(env)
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
        assert [r["role"] for r in det.history] == ["idle", "store", "store", "test", "test", "store"]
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
