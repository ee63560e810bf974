# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: -all
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Tutorial 4: PPO with NSD-RL on a drifting gymnasium task
#
# The paper pairs its detector with G(PO)MDP, but nothing in the test is specific to that learner:
# every k iterations it compares the episodes collected at iteration i with those of iteration
# i − k through importance sampling (a target policy π_μ close to both behaviour policies, Eq. 14),
# a bootstrap test Te (Eq. 10) and a windowed CUSUM m_i (Eq. 25–26). This tutorial puts
# `NonStationarityDetector` into the PPO you would write anyway:
#
# 1. a gymnasium task through torchrl (`Pendulum-v1`, a `SerialEnv` of gymnasium envs) whose
#    reward drifts (`DriftTransform` on `("next", "reward")`);
# 2. a `TanhNormal` actor, a value network, `GAE` and `ClipPPOLoss`, one Adam for the actor and
#    one for the critic;
# 3. a `Collector` with PPO's usual layout: no `reset_at_each_iter`, batches much shorter than an
#    episode, so episodes span several batches;
# 4. a plain loop: collect → `detector.step(batch)` → GAE → a few PPO epochs of minibatches →
#    `drift.step_clock()`.
#
# Then it shows the learning curve, m_i and the p-values, the onset and the alarm, and what the
# adaptation did to both optimizers.

# %%
import os
import time

import gymnasium as gym
import matplotlib.pyplot as plt
import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import Compose, GymWrapper, SerialEnv, StepCounter, TransformedEnv
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from torchrl_nsd import ClampedRamp, DriftTransform, NonStationarityDetector, arl0, expected_delay
from torchrl_nsd.estimators import EpisodeAssembler

torch.set_num_threads(1)  # tiny tensors: one thread is much faster on a busy machine
torch.manual_seed(0)
FAST = os.environ.get("NSD_TUTORIAL_FAST") == "1"  # the test suite runs a small budget
N_ENVS, FRAMES = 64 if not FAST else 32, 24  # a batch: FRAMES steps of each of N_ENVS envs
if FAST:
    # a short run with a hair-trigger CUSUM (K = 1: the first rejection alarms), so that the
    # adaptation below runs in seconds; its alarm may well be a false one
    ITERATIONS, ACTIVATION, ONSET, WINDOW, K, B, REARM, EPOCHS = 30, 8, 16, 4, 1, 300, 6, 4
else:
    # ~1.5 minutes on a busy 2-core machine: PPO learns for 80 iterations, then the detector arms
    ITERATIONS, ACTIVATION, ONSET, WINDOW, K, B, REARM, EPOCHS = 150, 80, 105, 10, 3, 500, 20, 10
ALPHA, MINIBATCH, LR = 0.05, 256, 1e-3
STEPS_PER_ITERATION = EPOCHS * -(-N_ENVS * FRAMES // MINIBATCH)  # PPO's optimizer steps per batch
REGIME_LR = 1e-5 / STEPS_PER_ITERATION  # the paper's 1e-5 is for one step per batch (see section 3)

# %% [markdown]
# ## 1. The task, and why its episodes end at random times
#
# A PPO collector runs `N_ENVS` envs side by side and hands over `FRAMES` steps of each per batch;
# it never resets between batches, so an episode of `Pendulum-v1` (200 steps) spans 8 to 9
# batches. The detector copes with that: it keeps the fragments of every env
# (`EpisodeAssembler`) and tests only the episodes that *complete* in iteration i. Half-finished
# episodes are never compared: a fragment is not a sample of the return.
#
# But gymnasium's `Pendulum-v1` has a fixed horizon, and envs that are reset together step in
# lockstep: **all** their episodes end in the same batch, and the other batches hold no complete
# episode at all. The cell below counts the complete episodes per batch for that layout. With it,
# the detector's test iterations whose batch (or the batch k iterations before) holds no episode
# are skipped: they are recorded with `insufficient=True` and stay out of the CUSUM, with one
# warning. Only the rare test iterations for which batch i *and* batch i − k both hold episode
# ends (fewer than one in eight) would test anything, so detection would take many times longer.
#
# The usual remedy is to make resets happen at different times. Here each env ends (truncates)
# its episode after 40 + Geometric(0.2) steps (45 on average, at most 200): a five-line gymnasium
# wrapper. It is still one task for every env (the same dynamics, reward and horizon
# distribution), so the episodes that end in a batch are distributed like any episode, and about
# `N_ENVS × FRAMES / 45` of them end in every batch once the resets have spread out (the first
# episodes still end close together, as the plot shows: one more reason to arm the detector after
# a warm-up). (Envs with *different fixed* horizons would
# not do: which envs complete in iteration i would depend on i.) PPO's `GAE` bootstraps through
# a truncation from the value of the next state, so the random end does not bias its advantages.
#
# Why gymnasium's envs and not the library's batched `VectorPendulumEnv` (the same dynamics, about
# ten times faster): at this budget the `SerialEnv` of gymnasium envs is fast enough (about
# 4 000 steps/s here) and is what your own code would use.


# %%
class RandomHorizon(gym.Wrapper):
    """Truncates each episode after ``min_steps + Geometric(p_end)`` steps (the env's own limit still applies)."""

    def __init__(self, env, min_steps=40, p_end=0.2):
        super().__init__(env)
        self.min_steps, self.p_end = min_steps, p_end

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.t, self.horizon = 0, self.min_steps + int(self.np_random.geometric(self.p_end))  # seeded with the env
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        return obs, reward, terminated, truncated or self.t >= self.horizon, info


def pendulum(n_envs, random_horizon=True):
    make = (lambda: GymWrapper(RandomHorizon(gym.make("Pendulum-v1")))) if random_horizon else (
        lambda: GymWrapper(gym.make("Pendulum-v1")))
    return SerialEnv(n_envs, make)


def episodes_per_batch(random_horizon, n_envs=8, batches=20):
    env = TransformedEnv(pendulum(n_envs, random_horizon), StepCounter())
    env.set_seed(0)
    collector = Collector(env, None, frames_per_batch=n_envs * FRAMES, total_frames=n_envs * FRAMES * batches)
    assembler = EpisodeAssembler()  # what the detector does with each batch
    counts = [int(assembler(batch).batch_size[0]) for batch in collector]
    collector.shutdown()
    # closing a SerialEnv hands its "workers'" threads back to torch (torchrl's ParallelEnv
    # bookkeeping, also done for SerialEnv): back to one thread, or PPO runs several times slower
    torch.set_num_threads(1)
    return counts


lockstep, desynced = episodes_per_batch(False), episodes_per_batch(True)
print("complete episodes per batch, Pendulum-v1 (200 steps, lockstep):", lockstep)
print("complete episodes per batch, random horizons:                   ", desynced)
fig, ax = plt.subplots(figsize=(8, 2.6))
ax.step(range(len(lockstep)), lockstep, where="mid", label="Pendulum-v1, fixed 200 steps: envs in lockstep")
ax.step(range(len(desynced)), desynced, where="mid", label="40 + Geometric(0.2) steps: resets spread out")
ax.set_xlabel(f"batch (8 envs × {FRAMES} steps)")
ax.set_ylabel("complete episodes")
ax.set_ylim(-0.5, 1.6 * max(lockstep + desynced))
ax.legend(fontsize=8, loc="upper right")
fig.tight_layout()
plt.show()

# %% [markdown]
# The drift is a change of the reward function: a penalty on every step that grows from the onset
# i* like the paper's clamped ramp (Eq. 29, e = 0.2, c = 20), ν(i) = −0.2·min(max(i − i*, 0), 20),
# i.e. −4 per step from i* + 20 on. Its clock is the learning iteration, advanced once per batch by
# `drift.step_clock()`. The transform sits on the outer env, so one clock drives every sub-env;
# `StepCounter` writes each env's `step_count`, which tells the assembler where episodes start
# (torchrl's collector also writes trajectory ids; either is enough).
#
# A constant penalty per step does not change the best policy of this task (the episode length
# does not depend on the actions), but it changes every value the critic has learned and every
# return: the change is real for PPO, and the detector should see it in the returns.

# %%
drift = DriftTransform(ClampedRamp(onset=ONSET, slope=-0.2, duration=20), in_keys=[("next", "reward")])
env = TransformedEnv(pendulum(N_ENVS), Compose(StepCounter(), drift))
env.set_seed(0)
action_spec = env.action_spec_unbatched  # Bounded([-2, 2])

# %% [markdown]
# ## 2. PPO: a TanhNormal actor, a critic, GAE and ClipPPOLoss
#
# The actor squashes a Gaussian into the action box `[-2, 2]` (`TanhNormal` with `low`/`high`) and
# stores the log-probability of each action it takes (`return_log_prob=True`, key
# `"action_log_prob"`). PPO needs it for its ratio, and NSD-RL needs it as the behaviour
# log-probability of its importance weights: an episode collected across batches, partly by older
# parameters, is weighted step by step with the log-probability stored at each step. For
# `TanhNormal` the detector computes π_μ through the base Gaussian.
#
# `TanhNormal` has no closed-form entropy, so the entropy bonus is off. γ = 0.9 is the usual
# choice for Pendulum: PPO learns it much faster than with γ = 0.99.

# %%
actor_net = nn.Sequential(
    MLP(in_features=3, out_features=1, num_cells=[64, 64], activation_class=nn.Tanh),
    AddStateIndependentNormalScale(1),
)
actor = ProbabilisticActor(
    TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
    in_keys=["loc", "scale"],
    distribution_class=TanhNormal,
    distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
    return_log_prob=True,
    spec=env.action_spec,
)
critic = ValueOperator(MLP(in_features=3, out_features=1, num_cells=[64, 64], activation_class=nn.Tanh),
                       in_keys=["observation"])
gae = GAE(gamma=0.9, lmbda=0.95, value_network=critic)
loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_bonus=False, normalize_advantage=True,
                   loss_critic_type="l2")
actor_opt = torch.optim.Adam(actor.parameters(), lr=LR)
critic_opt = torch.optim.Adam(critic.parameters(), lr=LR)
collector = Collector(env, actor, frames_per_batch=N_ENVS * FRAMES, total_frames=N_ENVS * FRAMES * ITERATIONS,
                      auto_register_policy_transforms=False)

# %% [markdown]
# ## 3. The detector, and what the regime learning rate means for PPO
#
# `NonStationarityDetector(actor, optimizer=[actor_opt, critic_opt], ...)` takes both optimizers.
#
# * **While armed** (from iteration `ACTIVATION` on) the *policy's* parameter groups learn at the
#   regime learning rate (`REGIME_LR`, see below): every PPO step still runs, but the actor barely
#   moves. This is what makes the test powerful: π_{θ_i} and π_{θ_{i−k}} are nearly the same
#   policy, π_μ sits between them, the importance weights stay close to 1 and the effective sample
#   size stays close to the number of episodes. A change in the estimated returns then cannot come
#   from learning: it comes from the environment. The price is that PPO does not improve the policy
#   while armed, so arm once it has converged (a fixed iteration here; `activation="auto"` arms when
#   the mean return has settled).
# * The regime rate is per **optimizer step**. The paper's G(PO)MDP takes one Adam step per batch;
#   PPO takes `EPOCHS × minibatches` of them (60 in the full mode), and Adam moves every parameter by
#   about the learning rate at each step, whatever the gradient's size. So this tutorial divides the
#   paper's 1e-5 by the number of steps per batch (`REGIME_LR`). Measured here: with 1e-5 per step the
#   actor drifted enough within k iterations that the effective sample size of the tests fell to
#   about half the episodes (15–27 of 31–37) and the run did not detect the change within 150
#   iterations; with 1e-5 / 60 it stays at the number of episodes and the change is found.
# * The critic's groups hold no policy parameter and keep their learning rate: the critic goes on
#   fitting values, which changes no action.
# * **On an alarm** the state of *every* optimizer is erased (Adam's moments and step counts; the
#   critic's too, since its values describe the old reward) and the actor's learning rate returns
#   to its value when the detector was built (`LR`). After `rearm_after` iterations the detector
#   re-arms at the regime rate.

# %%
detector = NonStationarityDetector(actor, optimizer=[actor_opt, critic_opt], window=WINDOW, alpha=ALPHA,
                                   threshold=K, num_resamples=B, activation=ACTIVATION, regime_lr=REGIME_LR,
                                   rearm_after=REARM)
print(f"window k = {WINDOW}, threshold K = {K}, alpha = {ALPHA}, armed at iteration {ACTIVATION}, onset i* = {ONSET}")
print(f"{STEPS_PER_ITERATION} PPO steps per batch: regime learning rate {REGIME_LR:.1e} per step (1e-5 per batch)")
print(f"expected tests to a false alarm (ARL0, Eq. 27): {arl0(K, ALPHA):.0f}; "
      f"expected delay with power 0.8: {expected_delay(K, 0.8):.1f} tests")
print("learning rates restored on an alarm (per optimizer, the policy's groups):", detector.adaptation.adapt_lrs)

# %% [markdown]
# ## 4. The loop
#
# The detector must see each batch after it is collected and before PPO updates the policy
# (Algorithm 1: the batch of iteration i is compared as collected by θ_i). One extra line of
# bookkeeping per iteration records both learning rates and Adam's step counts after the detector
# ran, to see the adaptation afterwards.


# %%
def adam_steps(optimizer):
    state = next(iter(optimizer.state.values()), None)
    return 0 if state is None else int(state["step"])


trace = []  # per iteration, after detector.step: learning rates and Adam step counts
start = time.perf_counter()
for batch in collector:
    detector.step(batch)  # Algorithm 1, lines 5-20: may reset both optimizers
    trace.append({"actor_lr": actor_opt.param_groups[0]["lr"], "critic_lr": critic_opt.param_groups[0]["lr"],
                  "actor_steps": adam_steps(actor_opt), "critic_steps": adam_steps(critic_opt),
                  "drift": float(batch["next", "drift"].mean())})
    with torch.no_grad():
        gae(batch)  # advantages and value targets over [N_ENVS, FRAMES]
    flat = batch.reshape(-1)
    for _ in range(EPOCHS):
        for idx in torch.randperm(flat.numel()).split(MINIBATCH):
            out = loss(flat[idx])
            actor_opt.zero_grad()
            critic_opt.zero_grad()
            (out["loss_objective"] + out["loss_critic"]).backward()
            actor_opt.step()
            critic_opt.step()
    drift.step_clock()  # the next batch is collected at iteration i + 1
collector.shutdown()
elapsed = time.perf_counter() - start
print(f"{ITERATIONS} iterations ({ITERATIONS * N_ENVS * FRAMES} steps) in {elapsed:.0f} s; "
      f"detections at iterations {detector.detections} (onset i* = {ONSET})")

# %% [markdown]
# ## 5. The detector's log
#
# `detector.history` holds one record per iteration: its role in the current window (`idle`,
# `store` for the first k iterations, `test` for the last k, each tested against i − k), the
# number of complete episodes, their mean return, m_i, the p-value of Te and the effective sample
# size of the importance weights (at most the number of episodes). After an alarm m restarts at 0,
# and that is the value recorded at the alarm iteration.
#
# The first test after arming has a lower effective sample size: the episodes of its reference
# batch began before the detector armed, partly collected by parameters that still moved fast.
#
# Measured here in the full mode (`MPLBACKEND=Agg python tutorials/04_ppo_with_nsd.py`, the
# notebook's code, on a busy 2-core machine): PPO's mean return rose from about −270 to about −155 by
# iteration 70 and stayed there, the detector armed at 80, the ramp started at i* = 105, and the
# detector alarmed at iteration **114** (a delay of 9 iterations: rejections at 112, 113 and 114),
# with 150 iterations (230 400 steps) in 73–85 s (three runs; 81 s for the whole notebook). The FAST run of the test suite (K = 1, 30 iterations)
# takes about 15 s and its alarm may be a false one.

# %%
h = detector.history
first = detector.detections[0] if detector.detections else ONSET
print(f"{'iter':>4} {'role':>5} {'drift':>6} {'episodes':>8} {'return':>8} {'p-value':>8} {'ESS':>6} {'m':>2} {'alarm':>5} {'actor lr':>8}")
for r in h[max(0, first - WINDOW - 2): first + 3]:
    i = r.iteration
    pvalue, ess = (f"{r.pvalue:.3f}", f"{r.ess:.1f}") if r.pvalue is not None else ("", "")
    print(f"{i:>4} {r.role:>5} {trace[i]['drift']:>6.2f} {r.episodes:>8} {r.mean_return:>8.1f} {pvalue:>8} "
          f"{ess:>6} {r.m:>2} {str(r.alarm):>5} {r.lr:>8.0e}")

# %%
it = [r.iteration for r in h]
tests = [r for r in h if r.pvalue is not None]
fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
ax1.plot(it, [r.mean_return for r in h], lw=1.2, label="mean return of the episodes completed in batch i")
ax1b = ax1.twinx()
ax1b.plot(it, [t["drift"] for t in trace], color="tab:orange", lw=1, label="reward drift ν(i) per step")
ax1b.set_ylabel("ν(i)", color="tab:orange")
ax2.scatter([r.iteration for r in tests], [max(r.pvalue, 1e-3) for r in tests], s=12,
            c=["tab:red" if r.reject else "tab:blue" for r in tests], label="p-value of Te (red: rejected)")
ax2.axhline(ALPHA, color="tab:red", ls=":", label=f"α = {ALPHA}")
ax2.set_yscale("log")
# m_i restarts at 0 right after an alarm and the record holds the restarted value: draw m = K there
ax3.step(it, [K if r.alarm else r.m for r in h], where="post", label="CUSUM m_i")
ax3.axhline(K, color="tab:red", ls=":", label=f"threshold K = {K}")
for ax in (ax1, ax2, ax3):
    ax.axvline(ONSET, ls="--", color="k", label="onset i*")
    ax.axvline(ACTIVATION, ls=":", color="grey", label="armed")
    for j, d in enumerate(detector.detections):
        ax.axvline(d, color="tab:red", lw=1.5, label="alarm" if j == 0 else None)
    ax.legend(fontsize=7, loc="lower left")
ax1b.legend(fontsize=7, loc="upper left")
ax1.set_ylabel("return")
ax2.set_ylabel("p-value")
ax3.set_ylabel("m_i")
ax3.set_xlabel("iteration")
ax1.set_title("PPO + NSD-RL on Pendulum-v1 (gymnasium), reward drift from i*")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 6. What the adaptation did
#
# At the alarm, inside `detector.step`, both Adams lost their state (step counts back to 0, moments
# erased; they are re-created at the next PPO step) and the actor's learning rate went from the
# regime rate back to `LR`; the critic's never changed. `rearm_after` iterations later the
# detector re-armed and the actor's rate dropped to `REGIME_LR` again.

# %%
if detector.detections:
    d = detector.detections[0]
    for name in ("actor", "critic"):
        print(f"{name:>6}: learning rate {trace[d - 1][name + '_lr']:.1e} -> {trace[d][name + '_lr']:.1e}, "
              f"Adam steps {trace[d - 1][name + '_steps']} -> {trace[d][name + '_steps']} (at iteration {d}), "
              f"then {trace[d + 1][name + '_steps'] if d + 1 < len(trace) else 'n/a'}")
    rearm = next((r.iteration for r in h[d + 1:] if r.role != "idle"), None)
    print(f"re-armed at iteration {rearm}" + (f" with actor learning rate {trace[rearm]['actor_lr']:.1e}" if rearm is not None else " (after the run)"))
else:
    print("no detection in this run")

fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 4.5), sharex=True)
ax1.semilogy(it, [t["actor_lr"] for t in trace], label="actor learning rate")
ax1.semilogy(it, [t["critic_lr"] for t in trace], ls="--", label="critic learning rate")
ax2.plot(it, [t["actor_steps"] for t in trace], label="actor Adam step count")
ax2.plot(it, [t["critic_steps"] for t in trace], ls="--", label="critic Adam step count")
for ax in (ax1, ax2):
    ax.axvline(ONSET, ls="--", color="k", label="onset i*")
    for j, d in enumerate(detector.detections):
        ax.axvline(d, color="tab:red", lw=1.5, label="alarm" if j == 0 else None)
    ax.legend(fontsize=7, loc="upper left")
ax1.set_ylabel("lr")
ax2.set_ylabel("Adam steps")
ax2.set_xlabel("iteration (values right after detector.step)")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 7. In your own PPO
#
# * Call `detector.step(batch)` on every batch, before the update; pass every optimizer whose
#   state should be forgotten on an alarm (`optimizer=[actor_opt, critic_opt]`, or one optimizer
#   with parameter groups: the regime rate goes to the groups holding the policy's parameters).
# * Give the detector enough complete episodes per batch: the effective sample size of a test is at
#   most their number (it warns below 10). With lockstep fixed-horizon envs, spread the resets out
#   as above, or collect whole episodes per batch.
# * A step change is seen only by the tests that compare a batch after it with a batch before it;
#   a change that keeps moving for a while (the ramp here, the paper's drifts) is seen by every
#   window it spans.
# * Arm after PPO has converged: while armed the policy learns at the regime rate, and set that
#   rate per optimizer step (divide by PPO's steps per batch); watch the `ess` of the tests: far
#   below the number of episodes, the actor moves too much between i − k and i.
