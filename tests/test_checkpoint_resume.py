"""Exact resume: the Trainer's checkpoint (engines/trainer.py) and the random streams (hooks/rng.py).

* ``TestCheckpointResume``: a run stopped in the middle and resumed from the Trainer's
  checkpoint is bit-for-bit the uninterrupted run (detections, p-values, final policy, Adam).
* ``TestRNGStateHook``: RNGStateHook finds, saves and restores every generator the run draws from.
"""
from __future__ import annotations

import pytest
import torch
from torchrl.envs import SerialEnv, TransformedEnv

from torchrl_nsd import DriftTransform, Step, VectorPendulumEnv, make_nsd_trainer
from torchrl_nsd.engines import trainer as factory
from torchrl_nsd.hooks.rng import RNGStateHook, find_generators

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
        "history": [r.to_dict() for r in det.history],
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
