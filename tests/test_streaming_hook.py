"""StreamingChangeDetector (hooks/streaming.py): Page–Hinkley / ADWIN on the mean return of a real
TorchRL collector's episodes, with NSD-RL's adaptation, in a plain loop and in a Trainer."""
from __future__ import annotations

import io
import warnings

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.trainers import DefaultOptimizationStepper, Trainer

from torchrl_nsd import (
    DriftTransform,
    GPOMDPLoss,
    Step,
    StreamingChangeDetector,
    VectorPendulumEnv,
    make_mlp_policy,
)
from torchrl_nsd.detection import ADWINDetector, PageHinkleyDetector

PH = {"threshold": 20.0, "min_instances": 3}
ONSET, ITERATIONS, N_ENVS, HORIZON = 8, 14, 16, 20


def _setup(magnitude=-5.0, onset=ONSET, iterations=ITERATIONS, n_envs=N_ENVS, horizon=HORIZON, reset_at_each_iter=True,
           seed=0):
    """A pendulum whose reward drops by ``magnitude`` per step from iteration ``onset`` on (iteration clock)."""
    torch.manual_seed(seed)
    drift = DriftTransform(Step(onset=onset, magnitude=magnitude), in_keys=["reward"])
    env = TransformedEnv(VectorPendulumEnv(num_envs=n_envs, max_steps=horizon, seed=seed), drift)
    policy = make_mlp_policy(env)
    frames = n_envs * horizon if reset_at_each_iter else n_envs * horizon // 2
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames * iterations,
                          reset_at_each_iter=reset_at_each_iter, auto_register_policy_transforms=False)
    return drift, policy, collector


def _train(det, drift, policy, collector, opt):
    """A plain loop: collect, detect, one G(PO)MDP step, advance the drift clock; logs and Adam's state sizes."""
    loss = GPOMDPLoss(policy)
    logs, state_sizes, sems = [], [], []
    for batch in collector:
        returns = batch["next", "reward"].to(torch.float64).sum(1).squeeze(-1)  # one whole episode per row
        sems.append(float(returns.std() / returns.numel() ** 0.5))
        logs.append(det.step(batch))
        state_sizes.append(len(opt.state))  # after the hook: 0 right after an alarm
        opt.zero_grad()
        loss(batch)["loss_objective"].backward()
        opt.step()
        drift.step_clock()
    collector.shutdown()
    return logs, state_sizes, sems


def test_detects_the_reward_step_after_its_onset_and_resets_adam():
    drift, policy, collector = _setup()
    opt = torch.optim.Adam(policy.parameters(), lr=5e-3)
    seen = []
    det = StreamingChangeDetector("page_hinkley", params=PH, activation=2, rearm_after=10, optimizer=opt,
                                  on_detection=[lambda d, i: seen.append((i, len(opt.state), opt.param_groups[0]["lr"]))])
    logs, state_sizes, sems = _train(det, drift, policy, collector, opt)
    assert det.detections and all(i >= ONSET for i in det.detections)
    first = det.detections[0]
    assert first <= ONSET + 4
    assert seen[0] == (first, 0, 5e-3)  # Adam's moments erased, the adaptation learning rate restored
    assert state_sizes[first - 1] > 0 and state_sizes[first] == 0
    assert [r.lr for r in det.history[2:first]] == [1e-5] * (first - 2)  # the regime lr while armed
    assert [log["streaming_alarm"] for log in logs].index(1.0) == first
    assert "streaming_value" not in logs[0] and "streaming_value" in logs[2]
    # σ: the standard error of the mean return of the last batch before ī = 2
    assert det.schedule.scale == pytest.approx(sems[1], rel=1e-6) and sems[1] != pytest.approx(sems[2], rel=1e-3)
    assert det.history[3].value == pytest.approx(det.history[3].mean_return / sems[1], rel=1e-6)


def test_no_alarm_without_a_change():
    drift, policy, collector = _setup(magnitude=0.0)
    det = StreamingChangeDetector("adwin", params={"delta": 0.002}, activation=2, rearm_after=10,
                                  optimizer=torch.optim.Adam(policy.parameters(), lr=5e-3))
    for batch in collector:
        det.step(batch)
        drift.step_clock()
    assert det.detections == [] and det.history[-1].phase == "armed"


def test_episodes_spanning_batches_and_too_few_episodes():
    drift, policy, collector = _setup(iterations=6, reset_at_each_iter=False)
    det = StreamingChangeDetector("page_hinkley", params=PH, optimizer=torch.optim.Adam(policy.parameters(), lr=1e-3))
    with pytest.warns(UserWarning, match="0 complete episodes") as record:
        for batch in collector:
            det.step(batch)
    assert len([w for w in record if "min_episodes" in str(w.message)]) == 1  # warned once
    # episodes of 20 steps, batches of 10: they complete in every second batch
    assert [r.episodes for r in det.history] == [0, 16, 0, 16, 0, 16]
    assert [r.value is None for r in det.history] == [True, False] * 3
    assert det.history[0].skipped.startswith("0 complete episodes")


def test_target_arl0_calibrates_on_unit_noise():
    det = StreamingChangeDetector("page_hinkley", target_arl0=30, params={"min_instances": 5})
    expected = PageHinkleyDetector.from_arl0(30, noise_scale=1.0, min_instances=5).params
    assert det.params == expected and det.params["threshold"] != 50.0
    inst = ADWINDetector(delta=0.01)
    assert StreamingChangeDetector(inst).params == inst.params


@pytest.mark.parametrize("args, kw, match", [
    (("cusum",), {}, "detector must be one of"),
    ((3,), {}, "detector must be one of"),
    ((PageHinkleyDetector(),), {"target_arl0": 100}, "not both"),
    ((PageHinkleyDetector(),), {"params": {"threshold": 3.0}}, "not both"),
    (("page_hinkley",), {"params": {"bogus": 1}}, "bogus"),
    (("page_hinkley",), {"activation": -1}, "activation"),
    (("page_hinkley",), {"rearm_after": 0}, "rearm_after"),
    (("page_hinkley",), {"min_episodes": 1}, "min_episodes"),
    (("page_hinkley",), {"layout": "flat"}, "layout"),
    (("page_hinkley",), {"scale": -1.0}, "scale"),
    (("page_hinkley",), {"target_arl0": -5}, "target_arl0"),
    (("page_hinkley",), {"regime_lr": 0.0}, "regime_lr"),
    (("page_hinkley",), {"adaptation": object()}, "on_arm"),
    (("page_hinkley",), {"on_detection": [1]}, "on_detection"),
    (("page_hinkley",), {"reward_key": ""}, "reward_key"),
    (("page_hinkley",), {"optimizer": "adam"}, "Optimizer"),
])
def test_bad_inputs(args, kw, match):
    with pytest.raises(ValueError, match=match):
        StreamingChangeDetector(*args, **kw)


def test_register_needs_an_optimizer():
    class _Bare:
        optimizer = None

    with pytest.raises(ValueError, match="pass optimizer= to StreamingChangeDetector"):
        StreamingChangeDetector().register(_Bare())


def test_checkpoint_resume_continues_identically():
    drift, policy, collector = _setup(iterations=14, reset_at_each_iter=False)
    batches = []
    for batch in collector:
        batches.append(batch.clone())
        drift.step_clock()
    collector.shutdown()

    def make():
        opt = torch.optim.Adam(policy.parameters(), lr=5e-3)
        return StreamingChangeDetector("page_hinkley", params={"threshold": 8.0, "min_instances": 2}, activation=3,
                                       rearm_after=3, optimizer=opt), opt

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        full, _ = make()
        logs = [full.step(b) for b in batches]
        part, _ = make()
        for b in batches[:9]:
            part.step(b)
        assert part.schedule.detector is not None and part.schedule.detector.n_seen > 0  # mid-stream
        buf = io.BytesIO()
        torch.save(part.state_dict(), buf)  # a checkpoint on disk: the river detector travels pickled
        buf.seek(0)
        resumed, opt = make()
        resumed.load_state_dict(torch.load(buf, weights_only=False))
        assert opt.param_groups[0]["lr"] == part._current_lr()  # the learning rate of the restored phase
        assert [resumed.step(b) for b in batches[9:]] == logs[9:]
    assert resumed.history == full.history and resumed.detections == full.detections
    assert full.detections and any(r.value is not None for r in full.history[9:])


def test_registers_in_a_trainer():
    torch.manual_seed(0)
    iterations, n, horizon = 5, 8, 10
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
    det = StreamingChangeDetector("page_hinkley", activation=1, policy=policy)
    det.register(trainer)
    assert det.optimizer is opt and det.adaptation.adapt_lrs == [[5e-3]]
    trainer.train()
    assert len(det.history) == iterations and [r.phase for r in det.history] == ["warmup"] + ["armed"] * 4
    assert opt.param_groups[0]["lr"] == 1e-5
    assert "streaming_value" in trainer._log_dict and "streaming_alarm" in trainer._log_dict
    assert trainer._modules["streaming_detector"] is det
