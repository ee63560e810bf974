"""engines/trainer.py: make_nsd_trainer's hooks and logger, attach_nsd on any env, the baseline's lr schedule."""
from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import GymEnv, SerialEnv
from torchrl.record.loggers import CSVLogger
from torchrl.trainers import DefaultOptimizationStepper, Trainer

from torchrl_nsd import GPOMDPLoss, NSDConfig, attach_nsd, make_nsd_trainer, make_mlp_policy
from torchrl_nsd.engines.trainer import baseline_lr_scheduler

SMALL = dict(num_envs=4, horizon=10, progress_bar=False, num_resamples=50)


def _rows(log_dir: Path, key: str) -> list[str]:
    files = list(log_dir.rglob(f"{key}.txt")) + list(log_dir.rglob(f"{key}.csv"))
    assert files, f"no log file for {key} under {log_dir}: {sorted(p.name for p in log_dir.rglob('*'))}"
    with files[0].open() as fh:
        return [line for line in fh if line.strip()]


def test_csv_logger_gets_one_row_per_iteration(tmp_path):
    iterations = 6
    logger = CSVLogger(exp_name="nsd", log_dir=str(tmp_path))
    trainer, hooks = make_nsd_trainer(iterations=iterations, activation=0, window=2, logger=logger, **SMALL)
    trainer.train()
    assert len(_rows(tmp_path, "nsd_m")) == iterations
    assert len(_rows(tmp_path, "nsd_alarm")) == iterations
    assert len(_rows(tmp_path, "mean_return")) == iterations
    tests = sum(r.role == "test" for r in hooks["detector"].history)
    assert tests == 2 and len(_rows(tmp_path, "nsd_pvalue")) == tests


def test_extra_hooks_are_registered_after_nsds():
    calls = []

    class Counter:
        def register(self, trainer):
            trainer.register_op("post_steps", lambda: calls.append(1))

    trainer, _ = make_nsd_trainer(iterations=3, hooks=[Counter()], **SMALL)
    trainer.train()
    assert len(calls) == 3
    with pytest.raises(ValueError, match="hooks"):
        make_nsd_trainer(iterations=3, hooks=[object()], **SMALL)


def test_attach_nsd_on_cartpole_keeps_the_users_learning_rate():
    torch.manual_seed(0)
    env = SerialEnv(6, lambda: GymEnv("CartPole-v1"))
    env.set_seed(0)
    policy = make_mlp_policy(env)
    loss = GPOMDPLoss(policy, baseline=None)
    opt = torch.optim.Adam(loss.parameters(), lr=0.01)
    frames = 6 * 30
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames * 8, reset_at_each_iter=True,
                          auto_register_policy_transforms=False)
    trainer = Trainer(collector=collector, total_frames=frames * 8, frame_skip=1, optim_steps_per_batch=1,
                      loss_module=loss, optimizer=opt, optimization_stepper=DefaultOptimizationStepper(),
                      progress_bar=False)
    hooks = attach_nsd(trainer, policy, env, window=2, activation=0, threshold=1, alpha=0.99, num_resamples=20,
                       rearm_after=2)
    assert "drift_clock" not in hooks  # no DriftTransform on this env
    trainer.train()
    det = hooks["detector"]
    assert det.detections, "alpha=0.99 and K=1: the first test alarms"
    lr = opt.param_groups[0]["lr"]
    assert lr == (1e-5 if det.cusum.active else 0.01)  # the user's 0.01, not a config's 0.005
    assert det.adaptation.adapt_lrs == [[0.01]]


def test_baseline_lr_schedule_is_the_regime_lr_from_the_activation_on():
    cfg = NSDConfig(activation=3, detector=False, baseline_regime_lr=True)
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.Adam([p], lr=cfg.lr)
    sched = baseline_lr_scheduler(opt, cfg)
    lrs = []
    for _ in range(6):
        lrs.append(opt.param_groups[0]["lr"])  # the lr of this iteration's update
        p.grad = torch.ones(1)
        opt.step()
        sched.step()
    assert lrs[:3] == [cfg.lr] * 3 and lrs[3:] == pytest.approx([cfg.regime_lr] * 3, rel=1e-12)


def test_baseline_regime_lr_trainer_path():
    trainer, hooks = make_nsd_trainer(iterations=4, detector=False, baseline_regime_lr=True, activation=2, **SMALL)
    trainer.train()
    assert "lr_schedule" in hooks
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(1e-5, rel=1e-12)
