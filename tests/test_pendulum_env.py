"""VectorPendulumEnv against gymnasium's Pendulum-v1 (the oracle), plus TorchRL env contracts."""
from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from torchrl_nsd.envs import Step
from torchrl_nsd.envs.parameter_drift import EnvParameterDrift
from torchrl_nsd.envs.pendulum import VectorPendulumEnv, angle_normalize

# (theta, theta_dot): rest, upright, near both speed limits, several turns away from 0
STARTS = [(0.0, 0.0), (math.pi, 0.0), (-2.5, 7.9), (1.0, -8.0), (3.0, 1.0), (12.0, -3.0)]


def _set_state(env: VectorPendulumEnv, states) -> TensorDict:
    state = torch.tensor(states, dtype=env.dtype)
    return env.reset(TensorDict({"state": state}, env.batch_size), set_state=True)


def _gym_pendulums(states, params=None):
    envs = []
    for s in states:
        g = gym.make("Pendulum-v1").unwrapped
        g.reset(seed=0)
        g.state = np.array(s, dtype=np.float64)
        for name, value in (params or {}).items():
            setattr(g, name, value)
        envs.append(g)
    return envs


def _compare_with_gym(dtype: torch.dtype, steps: int, seed: int = 0, params=None, gym_params=None):
    """Max |obs - gym obs|, |reward - gym reward|, |state - gym state| over ``steps``.

    ``params``: physical parameters set on gymnasium's env and, on ours, by an
    :class:`EnvParameterDrift` step at clock 0 (the benchmark's dynamics changes); ``gym_params``
    (default ``params``): on gymnasium's only.
    """
    env = VectorPendulumEnv(len(STARTS), max_steps=steps, dtype=dtype, seed=0)
    for name, value in (params or {}).items():
        EnvParameterDrift(name, Step(onset=0, magnitude=value - getattr(env, name))).set_clock(env, 0)
    td = _set_state(env, STARTS)
    gyms = _gym_pendulums(STARTS, params if gym_params is None else gym_params)
    rng = np.random.default_rng(seed)
    err = np.zeros(3)
    for _ in range(steps):
        actions = rng.uniform(-3.0, 3.0, size=(len(STARTS), 1))  # beyond +-2: tests the clip
        td.set("action", torch.tensor(actions, dtype=dtype))
        td = env.step(td)
        out = [g.step(a) for g, a in zip(gyms, actions)]
        nxt = td["next"]
        obs = np.stack([o[0] for o in out])
        reward = np.array([o[1] for o in out])
        state = np.stack([g.state for g in gyms])
        err = np.maximum(
            err,
            [
                np.abs(nxt["observation"].double().numpy() - obs).max(),
                np.abs(nxt["reward"].double().numpy()[:, 0] - reward).max(),
                np.abs(nxt["state"].double().numpy() - state).max(),
            ],
        )
        assert not nxt["terminated"].any()
        td = nxt
    return err


class TestPendulumDynamics:
    def test_matches_gymnasium_float64(self):
        obs_err, reward_err, state_err = _compare_with_gym(torch.float64, 200)
        assert state_err < 1e-9
        assert reward_err < 1e-9
        assert obs_err < 1e-6  # gymnasium casts its observation to float32

    @pytest.mark.parametrize("params", [{"g": 12.5}, {"m": 1.25}, {"l": 1.25}, {"max_torque": 1.0},
                                        {"g": 8.0, "m": 0.7, "l": 1.4}])
    def test_parameter_drift_matches_gymnasium_with_the_same_parameters(self, params):
        # 1e-5: with l = 1.4 (not a binary fraction) round-off grows along the chaotic swing (state 2.5e-7,
        # reward 1.2e-6 measured; exact parameters agree to 1e-9)
        obs_err, reward_err, state_err = _compare_with_gym(torch.float64, 200, params=params)
        assert state_err < 1e-5 and reward_err < 1e-5 and obs_err < 1e-5
        # the oracle can tell: gymnasium with the changed parameters is far from our unchanged env
        assert _compare_with_gym(torch.float64, 200, gym_params=params)[2] > 1e-2

    def test_matches_gymnasium_float32_short_horizon(self):
        # float32 round-off grows along the (chaotic) swing-up; 20 steps stay tight
        obs_err, reward_err, _ = _compare_with_gym(torch.float32, 20, seed=1)
        assert obs_err < 1e-4 and reward_err < 1e-4

    def test_reward_uses_pre_step_state_and_clipped_action(self):
        env = VectorPendulumEnv(2, dtype=torch.float64, seed=0)
        td = _set_state(env, [(4.0, 3.0), (-1.0, -2.0)])
        td.set("action", torch.tensor([[5.0], [-0.5]], dtype=torch.float64))
        reward = env.step(td)["next", "reward"][:, 0]
        th = torch.tensor([4.0, -1.0], dtype=torch.float64)
        thdot = torch.tensor([3.0, -2.0], dtype=torch.float64)
        u = torch.tensor([2.0, -0.5], dtype=torch.float64)
        expected = -(angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * u**2)
        torch.testing.assert_close(reward, expected)

    def test_observation_is_cos_sin_thdot(self):
        env = VectorPendulumEnv(3, seed=0)
        td = env.reset()
        th, thdot = td["state"].unbind(-1)
        expected = torch.stack((th.cos(), th.sin(), thdot), -1)
        torch.testing.assert_close(td["observation"], expected)

    def test_reset_distribution(self):
        td = VectorPendulumEnv(4000, seed=0).reset()
        th, thdot = td["state"].unbind(-1)
        assert th.abs().max() <= math.pi and thdot.abs().max() <= 1.0
        assert th.min() < -3.0 and th.max() > 3.0 and thdot.min() < -0.99 and thdot.max() > 0.99
        assert abs(float(th.mean())) < 0.15 and abs(float(thdot.mean())) < 0.05


class TestPendulumEnvContract:
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_check_env_specs(self, dtype):
        env = VectorPendulumEnv(5, max_steps=7, dtype=dtype, seed=0)
        check_env_specs(env, seed=0)
        assert env.action_spec.shape == (5, 1) and env.action_spec.dtype is dtype
        assert env.observation_spec["observation"].shape == (5, 3)
        assert env.reward_spec.shape == (5, 1)
        for key in ("done", "terminated", "truncated"):
            assert env.full_done_spec[key].shape == (5, 1)
            assert env.full_done_spec[key].dtype is torch.bool

    def test_truncation_at_horizon_and_auto_reset(self):
        env = VectorPendulumEnv(3, seed=0)  # horizon 200
        td = env.rollout(450, break_when_any_done=False)
        truncated = td["next", "truncated"][..., 0]
        assert truncated[:, [199, 399]].all()
        assert truncated.sum() == 3 * 2
        assert not td["next", "terminated"].any()
        assert torch.equal(td["next", "done"], td["next", "truncated"])
        steps = td["step_count"][0, :, 0]
        assert torch.equal(steps, torch.arange(450) % 200)
        # the auto-reset draws a new state instead of continuing the old one
        assert not torch.equal(td["state"][:, 200], td["next", "state"][:, 199])

    def test_partial_reset_only_touches_masked_envs(self):
        env = VectorPendulumEnv(4, max_steps=50, seed=0)
        td = env.rollout(5, break_when_any_done=False)[:, -1]["next"].clone()
        mask = torch.tensor([[True], [False], [True], [False]])
        before = td.clone()
        out = env.reset(td.set("_reset", mask), set_state=False)
        keep = ~mask[:, 0]
        assert torch.equal(out["state"][keep], before["state"][keep])
        assert torch.equal(out["step_count"][keep], before["step_count"][keep])
        assert (out["step_count"][mask[:, 0]] == 0).all()
        assert not torch.equal(out["state"][mask[:, 0]], before["state"][mask[:, 0]])
        assert not out["done"].any()

    def test_collector_resets_after_truncation(self):
        env = VectorPendulumEnv(4, max_steps=30, seed=0)
        collector = Collector(
            env,
            lambda td: td.set("action", torch.zeros(4, 1)),
            frames_per_batch=4 * 75,
            total_frames=4 * 75,
            auto_register_policy_transforms=False,
        )
        batch = next(iter(collector))
        collector.shutdown()
        assert torch.equal(batch["step_count"][0, :, 0], torch.arange(75) % 30)
        assert batch["next", "truncated"].sum() == 4 * 2

    def test_set_state_reset(self):
        env = VectorPendulumEnv(2, dtype=torch.float64, seed=0)
        td = _set_state(env, [(0.5, -0.25), (2.0, 1.0)])
        torch.testing.assert_close(
            td["state"], torch.tensor([(0.5, -0.25), (2.0, 1.0)], dtype=torch.float64)
        )
        assert (td["step_count"] == 0).all()


class TestPendulumSeeding:
    def test_same_seed_same_rollout(self):
        actions = torch.rand(6, 4, 1) * 4 - 2

        def run(seed):
            env = VectorPendulumEnv(4, max_steps=3, seed=seed)
            td, out = env.reset(), []
            for a in actions:
                td.set("action", a)
                td, td_next = env.step_and_maybe_reset(td)
                out.append(td["next", "observation"])
                td = td_next
            return torch.stack(out)

        torch.testing.assert_close(run(7), run(7), rtol=0, atol=0)  # resets at 3 included
        assert not torch.equal(run(7), run(8))

    def test_set_seed_reproduces_and_generator_is_owned(self):
        env = VectorPendulumEnv(5, seed=1)
        first = env.reset()["state"]
        env.set_seed(1)
        torch.manual_seed(123)  # the global RNG must not matter
        torch.testing.assert_close(env.reset()["state"], first, rtol=0, atol=0)

    def test_seed_none_follows_global_rng(self):
        torch.manual_seed(5)
        a = VectorPendulumEnv(3).reset()["state"]
        torch.manual_seed(5)
        b = VectorPendulumEnv(3).reset()["state"]
        torch.testing.assert_close(a, b, rtol=0, atol=0)


class TestPendulumValidation:
    @pytest.mark.parametrize(
        "kwargs",
        [{"num_envs": 0}, {"num_envs": 2.5}, {"max_steps": 0}, {"dtype": torch.int64}, {"seed": -1}],
    )
    def test_bad_arguments(self, kwargs):
        with pytest.raises(ValueError):
            VectorPendulumEnv(**kwargs)

    def test_no_future_warning_in_rollout(self):
        with warnings.catch_warnings():
            warnings.simplefilter("error", FutureWarning)
            VectorPendulumEnv(2, max_steps=3, seed=0).rollout(7, break_when_any_done=False)
