"""Tests of DriftTransform (Eq. 28) and DriftClockHook on gymnasium and mock envs.

Oracle: the same seeded env run with and without the transform under the same actions;
the drifted observation must equal the raw one plus the schedule value on the chosen
components, and be identical elsewhere (the dynamics are untouched).
"""
from __future__ import annotations

import io

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded, LazyTensorStorage, ReplayBuffer, Unbounded
from torchrl.envs import Compose, GymEnv, RewardSum, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.objectives import LossModule
from torchrl.testing.mocking_classes import MultiAgentCountingEnv, NestedCountingEnv
from torchrl.trainers import DefaultOptimizationStepper, Trainer

from torchrl_nsd.envs import ClampedRamp, Constant, DriftClockHook, DriftTransform, RandomWalk, Step

RAMP = dict(onset=2, slope=0.25, duration=4)  # nu = 0, 0, 0, .25, .5, .75, 1, 1, ...


def ramp(t: int) -> float:
    return 0.25 * min(max(t - 2, 0), 4)  # Eq. 29 by hand


def pendulum() -> GymEnv:
    return GymEnv("Pendulum-v1")


def cartpole() -> GymEnv:
    return GymEnv("CartPole-v1")


def twin_rollouts(make_raw, make_drifted, steps: int, seed: int = 0):
    """Steps a raw and a drifted env with the same seed and the same actions."""
    raw, drifted = make_raw(), make_drifted()
    raw.set_seed(seed)
    drifted.set_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    td_raw, td_drift = raw.reset(), drifted.reset()
    pairs = [(td_raw.clone(), td_drift.clone())]
    for _ in range(steps):
        action = raw.full_action_spec.rand()  # placeholder for shape / dtype
        if action["action"].dtype == torch.int64:  # one-hot CartPole
            choice = torch.randint(0, 2, action["action"].shape[:-1], generator=generator)
            act = nn.functional.one_hot(choice, 2)
        else:
            act = 4 * torch.rand(action["action"].shape, generator=generator) - 2
        td_raw["action"], td_drift["action"] = act, act.clone()
        step_raw, td_raw = raw.step_and_maybe_reset(td_raw)
        step_drift, td_drift = drifted.step_and_maybe_reset(td_drift)
        pairs.append((step_raw.clone(), step_drift.clone()))
    return pairs


class TestConstruction:
    @pytest.mark.parametrize(
        "kwargs",
        [
            dict(clock="epoch"),
            dict(index=1.5),
            dict(index=True),
            dict(index=[]),
            dict(index=[1, 1]),
            dict(in_keys=[]),
            dict(in_keys=["observation", ("next", "observation")]),
            dict(drift_key="observation"),
            dict(scale=float("nan")),
            dict(in_keys="next"),
        ],
    )
    def test_rejects_bad_arguments(self, kwargs):
        with pytest.raises(ValueError):
            DriftTransform(Step(0, 1.0), **kwargs)

    def test_rejects_non_callable_schedule(self):
        with pytest.raises(ValueError):
            DriftTransform(3.0)

    def test_rejects_negative_ramp_duration(self):
        with pytest.raises(ValueError, match="duration"):
            DriftTransform(ClampedRamp(onset=0, slope=0.2, duration=-1))

    @pytest.mark.parametrize(
        "in_keys, expected",
        [
            ("observation", ["observation"]),
            (("observation",), ["observation"]),
            (("next", "reward"), ["reward"]),
            (["reward", ("next", "data", "states")], ["reward", ("data", "states")]),
        ],
    )
    def test_key_normalisation(self, in_keys, expected):
        transform = DriftTransform(Step(0, 1.0), in_keys=in_keys)
        assert transform.in_keys == expected
        assert transform.out_keys == [*expected, "drift"]

    def test_clock_control_and_repr(self):
        transform = DriftTransform(ClampedRamp(**RAMP), index=2)
        transform.set_clock(4)
        transform.step_clock()
        transform.step_clock(2)
        assert transform.clock == 7
        assert float(transform.current_drift()) == ramp(7)
        assert "ClampedRamp(onset=2, slope=0.25, duration=4)" in repr(transform)
        assert "clock_value=7" in repr(transform)
        with pytest.raises(ValueError):
            transform.set_clock(-1)
        with pytest.raises(ValueError):
            transform.step_clock(-2)


class TestAttachValidation:
    @pytest.mark.parametrize(
        "kwargs, match",
        [
            (dict(in_keys="obs"), "neither an observation nor a reward"),
            (dict(index=3), "out of range"),
            (dict(index=[0, -4]), "out of range"),
            (dict(in_keys="done"), "neither an observation nor a reward"),
        ],
    )
    def test_transformed_env_raises(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            TransformedEnv(pendulum(), DriftTransform(Step(0, 1.0), **kwargs))

    def test_integer_entry_raises(self):
        with pytest.raises(ValueError, match="floating"):
            TransformedEnv(pendulum(), Compose(StepCounter(), DriftTransform(Step(0, 1.0), in_keys="step_count")))

    def test_append_transform_raises(self):
        env = TransformedEnv(pendulum())
        with pytest.raises(ValueError, match="out of range"):
            env.append_transform(DriftTransform(Step(0, 1.0), index=5))

    def test_detached_compose_checked_at_attach(self):
        compose = Compose(RewardSum(), DriftTransform(Step(0, 1.0), in_keys="obs"))
        with pytest.raises(ValueError, match="neither"):
            TransformedEnv(cartpole(), compose)

    def test_two_drifts_need_distinct_drift_keys(self):
        with pytest.raises(ValueError, match="drift_key"):
            TransformedEnv(
                pendulum(), Compose(DriftTransform(Step(0, 1.0)), DriftTransform(Step(0, 1.0), in_keys="reward"))
            )
        env = TransformedEnv(
            pendulum(),
            Compose(DriftTransform(Step(0, 1.0)), DriftTransform(Step(0, 2.0), in_keys="reward", drift_key="reward_drift")),
        )
        check_env_specs(env)


class TestSpecs:
    @pytest.mark.parametrize(
        "make_env, kwargs",
        [
            (pendulum, dict(index=2)),
            (cartpole, dict(index=[0, 1])),
            (cartpole, dict(in_keys=("next", "reward"))),
            (lambda: SerialEnv(2, pendulum), dict(index=2, clock="steps")),
            (lambda: MultiAgentCountingEnv(n_agents=2), dict(in_keys=("agents", "agent_1", "observation"), index=-1)),
            (lambda: NestedCountingEnv(nested_dim=3), dict(in_keys=("data", "reward"), clock="episodes")),
        ],
    )
    def test_check_env_specs(self, make_env, kwargs):
        torch.manual_seed(0)
        env = TransformedEnv(make_env(), DriftTransform(Constant(0.5), **kwargs))
        check_env_specs(env, seed=0)
        drift_spec = env.observation_spec["drift"]
        assert isinstance(drift_spec, Unbounded)
        assert drift_spec.shape == (*env.batch_size, 1)

    def test_bounded_observation_widened(self):
        base = pendulum()
        assert isinstance(base.observation_spec["observation"], Bounded)
        spec = TransformedEnv(base, DriftTransform(Step(0, 9.0), index=2)).observation_spec["observation"]
        assert isinstance(spec, Unbounded)
        assert spec.shape == (3,) and spec.dtype == torch.float32


class TestDriftValues:
    @pytest.mark.parametrize("index", [2, [0, 2], None])
    @pytest.mark.parametrize("clock_value", [0, 3, 50])
    def test_pendulum_iteration_clock_matches_schedule(self, index, clock_value):
        def make():
            transform = DriftTransform(ClampedRamp(**RAMP), index=index)
            transform.set_clock(clock_value)
            return TransformedEnv(pendulum(), transform)

        mask = torch.zeros(3, dtype=torch.bool)
        mask[[2] if index == 2 else ([0, 2] if index else [0, 1, 2])] = True
        for raw, drifted in twin_rollouts(pendulum, make, steps=8):
            for prefix in ((), ("next",)):
                if prefix and "next" not in raw.keys():
                    continue
                obs_raw, obs_drift = raw[(*prefix, "observation")], drifted[(*prefix, "observation")]
                d = drifted[(*prefix, "drift")]
                assert float(d) == pytest.approx(ramp(clock_value))
                assert torch.equal(obs_drift[~mask], obs_raw[~mask])  # untouched components
                assert torch.equal(obs_drift[mask], obs_raw[mask] + d)  # exactly + nu
            if "next" in raw.keys():
                assert torch.equal(drifted["next", "reward"], raw["next", "reward"])  # same dynamics

    def test_steps_clock(self):
        def make():
            return TransformedEnv(pendulum(), DriftTransform(ClampedRamp(**RAMP), index=2, clock="steps"))

        pairs = twin_rollouts(pendulum, make, steps=9)
        assert float(pairs[0][1]["drift"]) == ramp(0)
        for k, (raw, drifted) in enumerate(pairs[1:], start=1):
            diff = drifted["next", "observation"][2] - raw["next", "observation"][2]
            assert float(drifted["next", "drift"]) == pytest.approx(ramp(k))
            assert float(diff) == pytest.approx(ramp(k), abs=1e-6)

    def test_episodes_clock(self):
        transform = DriftTransform(ClampedRamp(**RAMP), clock="episodes", index=0)
        env = TransformedEnv(cartpole(), transform)
        env.set_seed(0)
        for episode in range(7):
            rollout = env.rollout(5, break_when_any_done=True)
            assert (rollout["drift"] == ramp(episode)).all()
            assert (rollout["next", "drift"] == ramp(episode)).all()
        assert transform.clock == 6
        transform.set_clock(1)  # the next episode uses the clock as set
        assert (env.rollout(3)["drift"] == ramp(1)).all()

    def test_iteration_clock_is_external(self):
        transform = DriftTransform(ClampedRamp(**RAMP), index=2)
        env = TransformedEnv(pendulum(), transform)
        for iteration in range(8):
            rollout = env.rollout(4)
            assert (rollout["next", "drift"] == ramp(iteration)).all()
            transform.step_clock()
        assert transform.clock == 8

    def test_cartpole_reward_drift(self):
        def make():
            transform = DriftTransform(Step(onset=0, magnitude=-0.75), in_keys=("next", "reward"))
            return TransformedEnv(cartpole(), transform)

        for raw, drifted in twin_rollouts(cartpole, make, steps=30)[1:]:
            assert torch.equal(drifted["next", "reward"], raw["next", "reward"] - 0.75)
            assert torch.equal(drifted["next", "observation"], raw["next", "observation"])

    def test_partial_resets_in_serial_env(self):
        def make_raw():
            return SerialEnv(2, cartpole)

        def make():
            return TransformedEnv(SerialEnv(2, cartpole), DriftTransform(ClampedRamp(0, 0.1, 100), index=1, clock="steps"))

        partial = 0
        pairs = twin_rollouts(make_raw, make, steps=60)
        for k, (raw, drifted) in enumerate(pairs[1:], start=1):
            done = raw["next", "done"].squeeze(-1)
            partial += int(done.any() and not done.all())
            d = drifted["next", "drift"]
            assert torch.allclose(d, torch.full((2, 1), 0.1 * k))
            assert torch.equal(drifted["next", "observation"][:, 1:2], raw["next", "observation"][:, 1:2] + d)
        assert partial > 0  # the seeded episodes end at different steps
        # after step_and_maybe_reset the reset sub-env's new observation is drifted too
        raw_env, drifted_env = make_raw(), make()
        for env in (raw_env, drifted_env):
            env.set_seed(0)
        td_raw, td_drift = raw_env.reset(), drifted_env.reset()
        reset = torch.tensor([[True], [False]])
        td_raw["_reset"], td_drift["_reset"] = reset, reset.clone()
        drifted_env.transform.set_clock(10)
        before = td_drift["observation"].clone()
        out_raw, out_drift = raw_env.reset(td_raw), drifted_env.reset(td_drift)
        assert torch.equal(out_drift["observation"][1], before[1])  # not reset: kept as it was
        assert torch.allclose(out_drift["observation"][0, 1], out_raw["observation"][0, 1] + 1.0)
        assert torch.equal(out_drift["drift"], torch.tensor([[1.0], [0.0]]))

    @pytest.mark.parametrize("nested", ["observation", "reward"])
    def test_nested_keys(self, nested):
        if nested == "observation":
            def make_raw():
                return MultiAgentCountingEnv(n_agents=2)
            key, kwargs = ("agents", "agent_0", "observation"), dict(index=[1, 3])
        else:
            def make_raw():
                return NestedCountingEnv(nested_dim=3)
            key, kwargs = ("data", "reward"), {}

        def make():
            transform = DriftTransform(Constant(2.0), in_keys=key, scale=-0.5, **kwargs)
            return TransformedEnv(make_raw(), transform)

        torch.manual_seed(1)
        raw = make_raw().rollout(4)
        torch.manual_seed(1)
        drifted = make().rollout(4)
        full = ("next", *key)
        delta = drifted[full] - raw[full]
        if nested == "observation":
            assert torch.equal(drifted[full][..., [0, 2]], raw[full][..., [0, 2]])
            assert torch.allclose(delta[..., [1, 3]], torch.tensor(-1.0))
        else:
            assert torch.allclose(delta, torch.tensor(-1.0))
        assert (drifted["next", "drift"] == -1.0).all()

    def test_compose_with_other_transforms(self):
        transform = DriftTransform(Step(0, 1.0), in_keys="reward")
        env = TransformedEnv(cartpole(), Compose(StepCounter(max_steps=5), transform, RewardSum()))
        env.set_seed(0)
        rollout = env.rollout(10)
        assert rollout.shape[-1] <= 5
        assert (rollout["next", "reward"] == 2.0).all()  # CartPole pays 1 per step
        assert rollout["next", "episode_reward"][-1].item() == pytest.approx(2.0 * rollout.shape[-1])
        check_env_specs(env)


class TestStateAndOffline:
    def test_state_dict_roundtrip(self):
        source = DriftTransform(ClampedRamp(**RAMP), index=2, scale=2.0)
        source.set_clock(5)
        keys = set(source.state_dict())
        assert {"_clock", "scale", "schedule.onset", "schedule.slope", "schedule.duration"} <= keys
        buffer = io.BytesIO()
        torch.save(TransformedEnv(pendulum(), source).state_dict(), buffer)
        buffer.seek(0)
        target = DriftTransform(ClampedRamp(0, 0.0, 0), index=2)
        env = TransformedEnv(pendulum(), target)
        env.load_state_dict(torch.load(buffer))
        assert target.clock == 5
        assert float(target.current_drift()) == pytest.approx(2.0 * ramp(5))
        assert float(env.reset()["drift"]) == pytest.approx(2.0 * ramp(5))
        target.to("cpu")
        assert target.clock == 5

    def test_random_walk_schedule_reloads(self):
        source = DriftTransform(RandomWalk(scale=0.2, seed=4), clock="steps")
        target = DriftTransform(RandomWalk(scale=0.2, seed=9), clock="steps")
        target.set_clock(30)
        target.current_drift()  # caches the walk of seed 9
        source.set_clock(30)
        target.load_state_dict(source.state_dict())
        assert torch.equal(target.current_drift(), source.current_drift())

    def test_clone_shares_clock(self):
        transform = DriftTransform(Step(1, 1.0))
        clone = transform.clone()
        transform.step_clock()
        assert clone.clock == 1

    def test_forward_offline(self):
        transform = DriftTransform(Step(3, 0.5), index=0)
        transform.set_clock(4)
        obs = torch.zeros(6, 2)
        data = TensorDict({"observation": obs, "next": {"observation": obs + 1}}, [6])
        out = transform(data.clone())
        assert torch.equal(out["observation"][:, 0], torch.full((6,), 0.5))
        assert torch.equal(out["next", "observation"][:, 0], torch.full((6,), 1.5))
        assert torch.equal(out["observation"][:, 1], obs[:, 1])
        assert (out["drift"] == 0.5).all() and (out["next", "drift"] == 0.5).all()
        assert transform.clock == 4  # forward never advances the clock
        with pytest.raises(KeyError):
            transform(TensorDict({"other": obs}, [6]))

    def test_replay_buffer_transform(self):
        transform = DriftTransform(Constant(1.0), in_keys="reward", scale=3.0)
        buffer = ReplayBuffer(storage=LazyTensorStorage(16), transform=transform, batch_size=4)
        data = TensorDict({"observation": torch.zeros(8, 2), "next": {"reward": torch.ones(8, 1)}}, [8])
        buffer.extend(data)
        sample = buffer.sample()
        assert torch.equal(sample["next", "reward"], torch.full((4, 1), 4.0))
        assert torch.equal(sample["observation"], torch.zeros(4, 2))
        assert torch.equal(buffer.storage[:8]["next", "reward"], torch.ones(8, 1))  # storage untouched

    @pytest.mark.parametrize("clock, raises", [("iteration", True), ("steps", False)])
    def test_batched_worker(self, clock, raises):
        def make():
            return TransformedEnv(pendulum(), DriftTransform(Step(0, 1.0), index=2, clock=clock))

        if raises:
            with pytest.raises(RuntimeError, match="outer env"):
                SerialEnv(2, make).reset()
        else:
            rollout = SerialEnv(2, make).rollout(3)
            assert (rollout["next", "drift"] == 1.0).all()


class _QuadraticLoss(LossModule):
    def __init__(self):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(1))

    def forward(self, tensordict):
        return TensorDict({"loss_objective": (self.weight**2).sum()}, [])


class TestDriftClockHook:
    def test_registers_at_post_steps(self):
        class FakeTrainer:
            def __init__(self):
                self.ops, self.modules = [], {}

            def register_op(self, stage, op):
                self.ops.append((stage, op))

            def register_module(self, name, module):
                self.modules[name] = module

        transform = DriftTransform(Step(2, 1.0))
        hook, trainer = DriftClockHook(transform, n=2), FakeTrainer()
        hook.register(trainer)
        assert trainer.ops == [("post_steps", hook)] and trainer.modules == {"drift_clock": hook}
        hook()
        assert transform.clock == 2 and hook.state_dict() == {"clock": 2}
        other = DriftTransform(Step(2, 1.0))
        DriftClockHook(other).load_state_dict(hook.state_dict())
        assert other.clock == 2
        with pytest.raises(ValueError):
            DriftClockHook(transform, n=0)

    def test_trainer_iterations(self):
        torch.manual_seed(0)
        transform = DriftTransform(ClampedRamp(**RAMP), index=2)
        env = TransformedEnv(pendulum(), transform)
        env.set_seed(0)
        policy = TensorDictModule(nn.Linear(3, 1), in_keys=["observation"], out_keys=["action"])
        collector = Collector(env, policy, frames_per_batch=5, total_frames=40, auto_register_policy_transforms=False)
        loss = _QuadraticLoss()
        trainer = Trainer(
            collector=collector,
            total_frames=40,
            frame_skip=1,
            optim_steps_per_batch=1,
            loss_module=loss,
            optimizer=torch.optim.SGD(loss.parameters(), lr=0.1),
            optimization_stepper=DefaultOptimizationStepper(),
            progress_bar=False,
        )
        DriftClockHook(transform).register(trainer)
        seen = []
        trainer.register_op("batch_process", lambda batch: seen.append(batch["next", "drift"].unique().tolist()))
        trainer.train()
        assert seen == [[ramp(i)] for i in range(8)]  # batch i is collected at clock i
        assert transform.clock == 8


class TestStaleClock:
    """A drift whose iteration clock never moves is impossible to miss."""

    def test_forgotten_clock_hook_warns_once(self):
        import warnings

        from torchrl.envs import TransformedEnv

        from torchrl_nsd.envs import ClampedRamp, DriftTransform, VectorPendulumEnv

        drift = DriftTransform(ClampedRamp(onset=3, slope=0.2, duration=5), index=2, stale_after=50)
        env = TransformedEnv(VectorPendulumEnv(num_envs=2, max_steps=20, seed=0), drift)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            env.rollout(40, break_when_any_done=False)
            env.rollout(40, break_when_any_done=False)
        stale = [w for w in caught if "never moves" in str(w.message)]
        assert len(stale) == 1 and "DriftClockHook" in str(stale[0].message)

    def test_no_warning_when_the_clock_moves(self):
        import warnings

        from torchrl.envs import TransformedEnv

        from torchrl_nsd.envs import ClampedRamp, DriftTransform, VectorPendulumEnv

        drift = DriftTransform(ClampedRamp(onset=3, slope=0.2, duration=5), index=2, stale_after=50)
        env = TransformedEnv(VectorPendulumEnv(num_envs=2, max_steps=20, seed=0), drift)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            for _ in range(5):
                env.rollout(40, break_when_any_done=False)
                drift.step_clock()

    def test_fast_collector_counts_its_steps(self):
        import pytest

        from torchrl.envs import TransformedEnv

        from torchrl_nsd import make_mlp_policy
        from torchrl_nsd.collectors import TensorRolloutCollector
        from torchrl_nsd.envs import DriftTransform, Step, VectorPendulumEnv

        drift = DriftTransform(Step(onset=2, magnitude=1.0), index=2, stale_after=30)
        env = TransformedEnv(VectorPendulumEnv(num_envs=2, max_steps=10, seed=0), drift)
        collector = TensorRolloutCollector(env, make_mlp_policy(env), frames_per_batch=20, total_frames=80)
        with pytest.warns(UserWarning, match="never moves"):
            list(collector)
