# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: -all
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.7
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Tutorial 1: drift on any TorchRL env
#
# NSD-RL ("Model-Free Non-Stationarity Detection and Adaptation in RL") studies tasks that
# change while the agent learns. Its experiments (Section 6) add a clamped ramp to one component
# of the observation, a *sensor fault* that grows from the onset iteration i* (Eq. 28–29).
#
# `torchrl_nsd` turns any TorchRL env into such a task with one transform:
# `DriftTransform(schedule, in_keys, index, clock=...)` adds `scale * ν(clock)` to the chosen
# entries (observations or rewards) and writes the added value as a ground-truth `"drift"` entry.
#
# * a **schedule** `ν` maps a clock value to a drift: `ClampedRamp` (the paper's Eq. 29),
#   `Step`, `Sinusoid`, `RandomWalk`, `Constant`, and sums of them;
# * the **clock** is the learning iteration (`"iteration"`, advanced once per collected batch,
#   the paper's i), the env step (`"steps"`) or the episode index (`"episodes"`).
#
# This tutorial plots the schedules, then drifts the observations and the rewards of a continuous
# gymnasium task (`Pendulum-v1`) and of a discrete one (`CartPole-v1`), through `torchrl.envs.GymEnv`.

# %%
import os

import matplotlib.pyplot as plt
import torch
from torchrl.envs import Compose, GymEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_nsd import ClampedRamp, DriftTransform, RandomWalk, Sinusoid, Step

torch.set_num_threads(1)  # tiny tensors: one thread is much faster on a busy machine
FAST = os.environ.get("NSD_TUTORIAL_FAST") == "1"  # the test suite runs a small budget
HORIZON = 60 if FAST else 200  # steps per Pendulum rollout
CARTPOLE_STEPS = 120 if FAST else 500  # random-action CartPole steps (episodes of ~20 steps)

# %% [markdown]
# ## 1. Schedules
#
# A schedule is a `torch.nn.Module` whose parameters are buffers, so it travels with the
# transform through `state_dict`, `.to()` and checkpoints. Schedules add up with `+` (and the
# builtin `sum`).

# %%
schedules = {
    "ClampedRamp(onset=30, slope=0.2, duration=20): the paper's Eq. 29": ClampedRamp(onset=30, slope=0.2, duration=20),
    "Step(onset=60, magnitude=-1.5): an abrupt fault": Step(onset=60, magnitude=-1.5),
    "Sinusoid(amplitude=1, period=25, onset=10): seasonality": Sinusoid(amplitude=1.0, period=25, onset=10),
    "RandomWalk(scale=0.15, seed=0): an ageing sensor": RandomWalk(scale=0.15, seed=0),
}
schedules["the sum of the four"] = sum(schedules.values())
print(schedules["the sum of the four"])

clock = torch.arange(120)
fig, axes = plt.subplots(len(schedules), 1, figsize=(8, 9), sharex=True)
for ax, (name, nu) in zip(axes, schedules.items()):
    ax.plot(clock, nu(clock), lw=1.5)
    ax.set_title(name, fontsize=9)
    ax.grid(alpha=0.3)
axes[-1].set_xlabel("clock t")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 2. Pendulum-v1 (continuous): a sensor fault on θ̇
#
# Pendulum observes `[cos θ, sin θ, θ̇]`. The paper perturbs θ̇ (index 2) with the clamped
# ramp, on the learning-iteration clock: inside one iteration the drift is constant, and a
# trainer advances it once per batch (`DriftClockHook`, Tutorial 2). Here we move the clock by hand.
#
# The perturbation is on what the agent *sees*: the physics is untouched. The transform widens
# the observation spec (a drifted θ̇ can leave the box `[-8, 8]`) and registers `"drift"`.

# %%
sensor_fault = DriftTransform(ClampedRamp(onset=30, slope=0.2, duration=20), in_keys="observation", index=2)
pendulum = TransformedEnv(GymEnv("Pendulum-v1"), sensor_fault)
check_env_specs(pendulum)
print(pendulum.observation_spec["observation"])
print(pendulum.observation_spec["drift"])


def no_torque(td):
    return td.set("action", torch.zeros(1))


fig, ax = plt.subplots(figsize=(8, 3.5))
for iteration in (0, 40, 60):
    sensor_fault.set_clock(iteration)
    pendulum.set_seed(0)  # the same initial state: the true trajectories are identical
    rollout = pendulum.rollout(HORIZON, policy=no_torque, break_when_any_done=False)
    drift = float(rollout["drift"][0])
    ax.plot(rollout["observation"][:, 2], label=f"iteration {iteration}: ν = {drift:.1f}")
ax.set_xlabel("step")
ax.set_ylabel("observed θ̇")
ax.set_title("the same swing seen through a drifting θ̇ sensor")
ax.legend(fontsize=8)
fig.tight_layout()
plt.show()

# %% [markdown]
# ### A drift of the reward, on the step clock
#
# The same transform on `("next", "reward")` changes the reward function. With `clock="steps"`
# the clock ticks at every `env.step` (resets do not rewind it), so a `Sinusoid` makes the reward
# oscillate within an episode. The ground-truth entry gives back the unperturbed reward.

# %%
reward_wave = DriftTransform(Sinusoid(amplitude=2.0, period=50), in_keys=[("next", "reward")], clock="steps")
pendulum_r = TransformedEnv(GymEnv("Pendulum-v1"), reward_wave)
check_env_specs(pendulum_r)
reward_wave.set_clock(0)
pendulum_r.set_seed(0)
rollout = pendulum_r.rollout(HORIZON, policy=no_torque, break_when_any_done=False)
reward, drift = rollout["next", "reward"].squeeze(-1), rollout["next", "drift"].squeeze(-1)

fig, ax = plt.subplots(figsize=(8, 3.5))
ax.plot(reward, label="drifted reward")
ax.plot(reward - drift, "--", label="reward − drift (the task's own reward)")
ax.plot(drift, ":", label="drift ν(step)")
ax.set_xlabel("step")
ax.legend(fontsize=8)
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 3. CartPole-v1 (discrete): both at once
#
# Two transforms in a `Compose`, each with its own ground-truth key:
#
# * the reward of every step drops from 1 to 0.5 from the 4th episode on (`Step` on the
#   `"episodes"` clock: each reset after the first starts a new episode);
# * the cart-velocity sensor (index 1 of `[x, ẋ, θ, θ̇]`) drifts as a random walk, one tick per step.

# %%
reward_drop = DriftTransform(Step(onset=3, magnitude=-0.5), in_keys=[("next", "reward")], clock="episodes",
                             drift_key="reward_drift")
velocity_sensor = DriftTransform(RandomWalk(scale=0.05, seed=1), in_keys="observation", index=1, clock="steps",
                                 drift_key="sensor_drift")
cartpole = TransformedEnv(GymEnv("CartPole-v1"), Compose(reward_drop, velocity_sensor))
check_env_specs(cartpole)  # runs a rollout: it advances the clocks, so rewind them
reward_drop.set_clock(0)
velocity_sensor.set_clock(0)

torch.manual_seed(0)  # random actions from the one-hot action spec
cartpole.set_seed(0)
rollout = cartpole.rollout(CARTPOLE_STEPS, break_when_any_done=False)  # auto-resets between episodes
done = rollout["next", "done"].squeeze(-1).long()
episode = torch.cat([torch.zeros(1, dtype=torch.long), done.cumsum(0)[:-1]])  # episode of every step
returns = torch.zeros(int(episode.max()) + 1).index_add_(0, episode, rollout["next", "reward"].squeeze(-1))
lengths = torch.bincount(episode).float()

fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.5))
ax1.bar(range(len(returns)), returns / lengths)
ax1.axvline(2.5, ls="--", color="k", label="onset: 4th episode")
ax1.set_xlabel("episode")
ax1.set_ylabel("mean reward per step")
ax1.legend(fontsize=8)
ax2.plot(rollout["observation"][:, 1], lw=0.8, label="observed ẋ")
ax2.plot(rollout["sensor_drift"].squeeze(-1), label="sensor drift")
ax2.set_xlabel("step")
ax2.legend(fontsize=8)
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 4. Batched envs and training loops
#
# Put a stateful transform on the **outer** env of a batched env, so that one clock drives every
# sub-env: `TransformedEnv(SerialEnv(n, make_env), DriftTransform(...))`. An `"iteration"`
# clock inside a `SerialEnv`/`ParallelEnv` worker is refused with a clear error, because
# `step_clock` could not reach the workers' copies.
#
# In a TorchRL `Trainer`, `DriftClockHook(transform).register(trainer)` advances the clock once per
# collected batch and checkpoints it: batch i is then collected at drift clock i, the paper's
# learning iteration. Tutorial 2 does exactly that, with the NSD-RL detector.

# %%
batched = TransformedEnv(SerialEnv(2, lambda: GymEnv("Pendulum-v1")),
                         DriftTransform(ClampedRamp(onset=30, slope=0.2, duration=20), index=2))
batched.transform.step_clock(40)  # what DriftClockHook does after each batch
print(batched.rollout(3)["drift"].squeeze(-1))  # [2 envs, 3 steps], ν(40) = 0.2 * 10
batched.close()
