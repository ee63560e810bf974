"""VectorMountainCarEnv against gymnasium's MountainCarContinuous-v0 dynamics, plus the paper's reward."""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from torchrl_nsd.envs import Step
from torchrl_nsd.envs.parameter_drift import EnvParameterDrift
from torchrl_nsd.envs.mountain_car import (
    PAPER_VELOCITY_SCALE,
    VALLEY_FLOOR,
    VectorMountainCarEnv,
)

# (x, x_dot): valley floor, against the left wall moving left, fast near the goal, ...
STARTS = [(-0.5, 0.0), (-1.19, -0.06), (0.3, 0.07), (-0.9, 0.03), (0.0, -0.02), (-0.6, 0.0)]


def _set_state(env: VectorMountainCarEnv, states) -> TensorDict:
    state = torch.tensor(states, dtype=env.dtype)
    return env.reset(TensorDict({"state": state}, env.batch_size), set_state=True)


def _energy_pumping(td: TensorDict) -> TensorDict:
    """Push along the velocity (a classic swing-up heuristic that reaches the goal)."""
    v = td["observation"][..., 1:]
    return td.set("action", torch.where(v >= 0, 1.0, -1.0).to(v.dtype))


class TestMountainCarDynamics:
    @pytest.mark.parametrize("dtype, power", [(torch.float32, None), (torch.float64, None), (torch.float64, 0.001125)])
    def test_matches_gymnasium(self, dtype, power):
        env = VectorMountainCarEnv(len(STARTS), max_steps=300, dtype=dtype, seed=0)
        if power is not None:  # the benchmark's dynamics change, against gymnasium's env of that power
            EnvParameterDrift("power", Step(onset=0, magnitude=power - env.power)).set_clock(env, 0)
        td = _set_state(env, STARTS)
        gyms = []
        for s in STARTS:
            g = gym.make("MountainCarContinuous-v0").unwrapped
            g.reset(seed=0)
            g.state = np.array(s, dtype=np.float32)
            if power is not None:
                g.power = power
            gyms.append(g)
        rng = np.random.default_rng(0)
        alive = np.ones(len(STARTS), dtype=bool)
        for _ in range(300):
            actions = rng.uniform(-1.5, 1.5, size=(len(STARTS), 1)).astype(np.float32)
            td.set("action", torch.tensor(actions, dtype=dtype))
            nxt = env.step(td)["next"]
            out = [g.step(a) for g, a in zip(gyms, actions)]
            obs = np.stack([o[0] for o in out])
            terminated = np.array([o[2] for o in out])
            height = np.array([g._height(o[0][0]) for g, o in zip(gyms, out)])
            # gymnasium stores its state in float32 each step: agree to ~1e-5
            np.testing.assert_allclose(nxt["state"].double().numpy()[alive], obs[alive], atol=2e-5)
            scaled = obs[alive] / np.array([1.0, PAPER_VELOCITY_SCALE])  # observed x_dot in paper m/s
            np.testing.assert_allclose(nxt["observation"].double().numpy()[alive], scaled, atol=2e-5 / PAPER_VELOCITY_SCALE)
            np.testing.assert_allclose(
                nxt["reward"].double().numpy()[alive, 0], (height - 1.0)[alive], atol=2e-5
            )
            assert np.array_equal(nxt["terminated"].numpy()[alive, 0], terminated[alive])
            alive &= ~terminated
            td = nxt
        assert alive.sum() >= 3  # most cars ran the whole 300 steps

    def test_left_wall_is_inelastic(self):
        env = VectorMountainCarEnv(1, dtype=torch.float64, seed=0)
        td = _set_state(env, [(-1.19, -0.07)])
        td.set("action", torch.tensor([[-1.0]], dtype=torch.float64))
        state = env.step(td)["next", "state"]
        torch.testing.assert_close(state, torch.tensor([[-1.2, 0.0]], dtype=torch.float64))

    def test_reward_is_minus_one_plus_height_after_the_step(self):
        env = VectorMountainCarEnv(200, seed=0)
        td = env.rollout(100, _energy_pumping, break_when_any_done=False)
        x = td["next", "observation"][..., :1]
        torch.testing.assert_close(td["next", "reward"], torch.sin(3 * x) * 0.45 + 0.55 - 1.0)
        assert (td["next", "reward"] <= 0).all() and (td["next", "reward"] >= -0.9 - 1e-6).all()

class TestMountainCarEpisodes:
    def test_termination_at_goal(self):
        env = VectorMountainCarEnv(2, seed=0)
        td = _set_state(env, [(0.44, 0.05), (0.40, 0.02)])
        td.set("action", torch.ones(2, 1))
        nxt = env.step(td)["next"]
        assert nxt["terminated"][:, 0].tolist() == [True, False]
        assert torch.equal(nxt["done"], nxt["terminated"])
        assert not nxt["truncated"].any()

    def test_truncation_after_max_steps(self):
        env = VectorMountainCarEnv(3, seed=0)  # horizon 500; a zero force never escapes
        td = env.rollout(500, lambda td: td.set("action", torch.zeros(3, 1)), break_when_any_done=False)
        assert not td["next", "terminated"].any()
        truncated = td["next", "truncated"][..., 0]
        assert truncated[:, -1].all() and not truncated[:, :-1].any()

    def test_auto_reset_after_termination_in_collector(self):
        env = VectorMountainCarEnv(8, max_steps=500, seed=0)
        collector = Collector(
            env, _energy_pumping, frames_per_batch=8 * 300, total_frames=8 * 300,
            auto_register_policy_transforms=False,
        )
        batch = next(iter(collector))
        collector.shutdown()
        done = batch["next", "done"][..., 0]
        assert batch["next", "terminated"].sum() >= 8  # every car escaped at least once
        # the step after a done is a fresh episode: step 0, the valley floor, |x_dot| <= 1 m/s
        after = torch.zeros_like(done)
        after[:, 1:] = done[:, :-1]
        assert (batch["step_count"][after] == 0).all()
        assert (batch["step_count"][~after & (torch.arange(300) > 0)] > 0).all()
        x, v = batch["state"][after].unbind(-1)
        assert torch.allclose(x, torch.tensor(VALLEY_FLOOR)) and (v.abs() <= PAPER_VELOCITY_SCALE).all()

    def test_partial_reset_only_touches_masked_envs(self):
        env = VectorMountainCarEnv(4, seed=0)
        td = env.rollout(10, _energy_pumping, break_when_any_done=False)[:, -1]["next"].clone()
        before = td.clone()
        mask = torch.tensor([[False], [True], [True], [False]])
        out = env.reset(td.set("_reset", mask), set_state=False)
        keep = ~mask[:, 0]
        assert torch.equal(out["state"][keep], before["state"][keep])
        assert torch.equal(out["step_count"][keep], before["step_count"][keep])
        assert (out["step_count"][mask[:, 0]] == 0).all()
        assert torch.allclose(out["state"][mask[:, 0], 0], torch.tensor(VALLEY_FLOOR))

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_check_env_specs(self, dtype):
        env = VectorMountainCarEnv(4, max_steps=20, dtype=dtype, seed=0)
        check_env_specs(env, seed=0)
        assert env.action_spec.shape == (4, 1)
        assert env.observation_spec["observation"].shape == (4, 2)

    def test_seeding(self):
        a = VectorMountainCarEnv(5, seed=3).reset()["state"]
        b = VectorMountainCarEnv(5, seed=3).reset()["state"]
        c = VectorMountainCarEnv(5, seed=4).reset()["state"]
        assert torch.equal(a, b) and not torch.equal(a, c)


class TestPaperDriftScale:
    def test_scale_is_the_ratio_of_escape_speeds(self):
        rllab = math.sqrt(2 * 10 * (1 - math.cos(0.3 * math.pi)))  # track y = 1 - cos(pi x / 2)
        gym_speed = math.sqrt(2 * 0.0025 / 3 * (1 + math.sin(1.35)))
        assert PAPER_VELOCITY_SCALE == pytest.approx(gym_speed / rllab)
        assert VectorMountainCarEnv.velocity_scale() == PAPER_VELOCITY_SCALE
        assert 0.015 < PAPER_VELOCITY_SCALE < 0.025

    def test_escape_speed_reaches_the_goal_in_this_env(self):
        # from the valley floor, ~GYM_ESCAPE_SPEED (plus 5% for the Euler steps) escapes
        env = VectorMountainCarEnv(2, dtype=torch.float64, seed=0)
        floor = -math.pi / 6
        speed = 0.0574
        td = _set_state(env, [(floor, speed * 1.05), (floor, speed * 0.9)])
        td = env.rollout(200, lambda td: td.set("action", torch.zeros(2, 1, dtype=torch.float64)),
                         tensordict=td, auto_reset=False, break_when_any_done=False)
        assert td["next", "terminated"][0].any() and not td["next", "terminated"][1].any()

    def test_reset_and_observation_in_paper_units(self):
        td = VectorMountainCarEnv(2000, seed=0).reset()
        x, v = td["state"].unbind(-1)
        obs = td["observation"]
        assert torch.equal(x, torch.full_like(x, -math.pi / 6))  # rllab: the valley floor
        torch.testing.assert_close(obs[:, 1], v / PAPER_VELOCITY_SCALE)
        # x_dot ~ U(-1, 1) m/s: range and moments of the uniform
        assert obs[:, 1].abs().max() <= 1.0 and obs[:, 1].abs().max() > 0.99
        assert abs(float(obs[:, 1].mean())) < 0.05 and float(obs[:, 1].var()) == pytest.approx(1 / 3, rel=0.1)
