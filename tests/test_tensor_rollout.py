"""TensorRolloutCollector reproduces torchrl's Collector batch for batch (same seeds, same values)."""
from __future__ import annotations

import pytest
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import Compose, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType
from torchrl.modules import ProbabilisticActor, TanhNormal

from torchrl_nsd.collectors import TensorRolloutCollector, UnsupportedRolloutError
from torchrl_nsd.envs import ClampedRamp, Constant, DriftTransform, VectorMountainCarEnv, VectorPendulumEnv, Step
from torchrl_nsd import NSDConfig, make_mlp_policy, make_nsd_trainer, make_task_env

N, T = 6, 30


def _pendulum(seed=3):
    return TransformedEnv(
        VectorPendulumEnv(N, max_steps=T, seed=seed), DriftTransform(ClampedRamp(onset=1, slope=0.5, duration=5), index=2)
    )


def _mountain_car(seed=5):
    # a constant push on the velocity *state* makes cars reach the goal: episodes end mid-row
    return TransformedEnv(
        VectorMountainCarEnv(N, max_steps=40, seed=seed),
        Compose(
            DriftTransform(Constant(0.004), in_keys=["state"], index=1, drift_key="push"),
            DriftTransform(Step(1, 0.5), in_keys=["observation", "reward"]),
        ),
    )


def _collect(cls, make_env_fn, *, batches=3, horizon=T, policy_fn=make_mlp_policy, **kwargs):
    env = make_env_fn()
    torch.manual_seed(0)
    policy = policy_fn(env)
    extra = {"auto_register_policy_transforms": False} if cls is Collector else {}
    collector = cls(env, policy, frames_per_batch=N * horizon, total_frames=batches * N * horizon, **extra, **kwargs)
    torch.manual_seed(1)
    out = []
    for batch in collector:
        out.append(batch)
        for t in env.transform.transforms if isinstance(env.transform, Compose) else [env.transform]:
            t.step_clock(1)  # the drift changes between batches, as with DriftClockHook
    return out


def _assert_same(a, b):
    assert a.batch_size == b.batch_size and a.names == b.names
    keys_a, keys_b = set(a.keys(True, True)), set(b.keys(True, True))
    assert keys_a == keys_b, keys_a ^ keys_b
    for key in keys_a:
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape, key
        torch.testing.assert_close(x, y, rtol=0, atol=0, msg=lambda m, k=key: f"{k}: {m}")


class TestEquivalenceWithCollector:
    @pytest.mark.parametrize("reset_at_each_iter", [True, False])
    def test_pendulum_same_batches(self, reset_at_each_iter):
        kw = {"reset_at_each_iter": reset_at_each_iter}
        ref = _collect(Collector, _pendulum, **kw)
        fast = _collect(TensorRolloutCollector, _pendulum, **kw)
        for a, b in zip(ref, fast, strict=True):
            _assert_same(a, b)
        expected = {"observation", "action", "action_log_prob", "loc", "scale", "drift", "state", "step_count",
                    "done", "terminated", "truncated", ("collector", "traj_ids")}
        expected |= {("next", k) for k in ("observation", "reward", "done", "terminated", "truncated", "drift",
                                           "state", "step_count")}
        assert set(fast[0].keys(True, True)) == expected

    def test_drift_is_applied_per_iteration(self):
        fast = _collect(TensorRolloutCollector, _pendulum, batches=4, reset_at_each_iter=True)
        drifts = [float(b["next", "drift"][0, 0]) for b in fast]
        assert drifts == pytest.approx([0.0, 0.0, 0.5, 1.0])
        for b, nu in zip(fast, drifts):
            assert (b["drift"] == nu).all() and (b["next", "drift"] == nu).all()
            obs = b["next", "observation"]
            # theta_dot drifted, cos/sin untouched: the observation is the state's plus nu
            torch.testing.assert_close(obs[..., 2], b["next", "state"][..., 1] + nu)
            torch.testing.assert_close(obs[..., 0], b["next", "state"][..., 0].cos())

    @pytest.mark.parametrize("reset_at_each_iter", [True, False])
    def test_mountain_car_early_termination_and_auto_reset(self, reset_at_each_iter):
        kw = {"reset_at_each_iter": reset_at_each_iter, "horizon": 60}
        ref = _collect(Collector, _mountain_car, **kw)
        fast = _collect(TensorRolloutCollector, _mountain_car, **kw)
        for a, b in zip(ref, fast, strict=True):
            _assert_same(a, b)
        batch = fast[0]
        terminated = batch["next", "terminated"].squeeze(-1)
        assert terminated[:, :-1].any(), "the push should end episodes mid-row"
        row, t = terminated[:, :-1].nonzero()[0].tolist()
        # Collector's layout: the env resets and a new episode continues in the row
        assert batch["step_count"][row, t + 1].item() == 0
        assert batch["collector", "traj_ids"][row, t + 1] != batch["collector", "traj_ids"][row, t]
        assert not batch["done"].any()

    @pytest.mark.parametrize(
        "policy_fn, exploration",
        [(make_mlp_policy, ExplorationType.DETERMINISTIC), ("tanh", ExplorationType.RANDOM)],
    )
    def test_generic_policy_path(self, policy_fn, exploration):
        if policy_fn == "tanh":
            def policy_fn(env):
                net = nn.Sequential(nn.Linear(3, 2), NormalParamExtractor())
                return ProbabilisticActor(
                    TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
                    in_keys=["loc", "scale"], distribution_class=TanhNormal,
                    distribution_kwargs={"low": -2.0, "high": 2.0}, return_log_prob=True,
                )
        kw = {"batches": 2, "policy_fn": policy_fn, "exploration_type": exploration}
        ref = _collect(Collector, _pendulum, **kw)
        fast = _collect(TensorRolloutCollector, _pendulum, **kw)
        for a, b in zip(ref, fast, strict=True):
            _assert_same(a, b)


class TestCollectorInterface:
    def test_frames_length_and_stop(self):
        collector = TensorRolloutCollector(_pendulum(), make_mlp_policy(_pendulum()), frames_per_batch=N * 5,
                                            total_frames=N * 5 * 3)
        assert len(collector) == 3 and collector.frames_per_batch == 5
        assert [b.batch_size for b in collector] == [torch.Size([N, 5])] * 3

    def test_seeding_reproduces(self):
        def run(seed):
            env = _pendulum()
            torch.manual_seed(0)
            collector = TensorRolloutCollector(env, make_mlp_policy(env), frames_per_batch=N * 10, total_frames=N * 20)
            out_seed = collector.set_seed(seed)
            torch.manual_seed(seed)
            return out_seed, [b["next", "observation"] for b in collector]

        (s1, a), (s2, b), (_, c) = run(7), run(7), run(8)
        assert s1 == s2 == _pendulum().set_seed(7)
        assert all(torch.equal(x, y) for x, y in zip(a, b))
        assert not torch.equal(a[0], c[0])

    def test_state_dict_round_trip(self):
        env = _pendulum()
        collector = TensorRolloutCollector(env, make_mlp_policy(env), frames_per_batch=N * 5, total_frames=N * 50)
        it = iter(collector)
        next(it), next(it)
        env.transform.set_clock(4)
        sd = collector.state_dict()
        ref = Collector(_pendulum(), make_mlp_policy(_pendulum()), frames_per_batch=N * 5, total_frames=N * 50,
                        auto_register_policy_transforms=False)
        assert set(sd) == set(ref.state_dict())
        env2 = _pendulum()
        restored = TensorRolloutCollector(env2, make_mlp_policy(env2), frames_per_batch=N * 5, total_frames=N * 50)
        restored.load_state_dict(sd)
        assert restored._frames == collector._frames and restored._iter == collector._iter
        assert env2.transform.clock == 4
        for p, q in zip(restored.policy.parameters(), collector.policy.parameters()):
            assert torch.equal(p, q)
        # traj ids continue from the saved counter, as with Collector.load_state_dict
        first = int(sd["traj_pool"]["traj_id"])
        assert restored.rollout()["collector", "traj_ids"][:, 0].tolist() == list(range(first, first + N))

    def test_update_policy_weights(self):
        env = _pendulum()
        policy = make_mlp_policy(env)
        collector = TensorRolloutCollector(env, policy, frames_per_batch=N * 5)
        collector.update_policy_weights_()  # in place: a no-op
        other = make_mlp_policy(env)
        collector.update_policy_weights_(other)
        for p, q in zip(policy.parameters(), other.parameters()):
            assert torch.equal(p, q)

    @pytest.mark.parametrize(
        "make_bad",
        [
            lambda: (TransformedEnv(VectorPendulumEnv(N, max_steps=T), StepCounter()), None),
            lambda: (TransformedEnv(VectorPendulumEnv(N), DriftTransform(Step(1, 1.0), clock="steps")), None),
            lambda: (_pendulum(), TensorDictModule(nn.Linear(3, 1), in_keys=["observation"], out_keys=["action"])),
        ],
        ids=["other-transform", "steps-clock", "deterministic-module"],
    )
    def test_unsupported_raises(self, make_bad):
        env, policy = make_bad()
        policy = make_mlp_policy(env) if policy is None else policy
        with pytest.raises(UnsupportedRolloutError, match="Collector"):
            TensorRolloutCollector(env, policy, frames_per_batch=N * 5)
        assert not TensorRolloutCollector.supports(env, policy)


class TestInTrainer:
    def test_same_training_as_collector(self):
        kwargs = dict(num_envs=8, horizon=20, iterations=4, activation=0, window=2, progress_bar=False,
                      drift_onset=1, drift_slope=1.0)
        results = {}
        for fast in (True, False):
            trainer, hooks = make_nsd_trainer(NSDConfig(fast_collector=fast, **kwargs))
            assert isinstance(trainer.collector, TensorRolloutCollector) == fast
            trainer.train()
            params = [p.detach().clone() for p in hooks["policy"].parameters()]
            results[fast] = (hooks["recorder"].rows, params, hooks["detector"].history)
        rows_fast, params_fast, hist_fast = results[True]
        rows_ref, params_ref, hist_ref = results[False]
        assert [r["mean_return"] for r in rows_fast] == [r["mean_return"] for r in rows_ref]
        assert [r["drift"] for r in rows_fast] == [r["drift"] for r in rows_ref] == pytest.approx([0, 0, 1, 2])
        assert [h.pvalue for h in hist_fast] == [h.pvalue for h in hist_ref]
        for p, q in zip(params_fast, params_ref):
            assert torch.equal(p, q)

    def test_mountain_car_trainer_runs(self):
        trainer, hooks = make_nsd_trainer(env="mountain_car", num_envs=4, horizon=30, iterations=2, progress_bar=False)
        assert isinstance(trainer.collector, TensorRolloutCollector)
        trainer.train()
        assert len(hooks["recorder"].rows) == 2

    def test_factory_env_is_supported(self):
        for env_name in ("pendulum", "mountain_car"):
            env = make_task_env(NSDConfig(env=env_name, num_envs=2, horizon=5))
            assert TensorRolloutCollector.supports(env, make_mlp_policy(env))
