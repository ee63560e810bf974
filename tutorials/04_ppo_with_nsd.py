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
# # Tutorial 4: PPO with a change detector, at the learner's own rate
#
# The paper's detector compares, every k iterations, the episodes of iteration i with those of
# i − k through importance sampling: it needs a policy that barely moves while armed (the regime
# learning rate, 1e-5) and whole episodes in every batch. PPO, as you would write it, has neither:
# Adam at 3e-4 the whole run, and a vectorised env whose fixed-horizon episodes run in lockstep
# and span several batches. This tutorial keeps that PPO as it is and gives the detector
# **sentinel episodes of its own**: a `SentinelProbe`, a second small batched env of the same task
# on which the detector rolls out a *frozen copy* of the actor at each iteration it stores or
# tests. Both batches of a test come from one frozen policy, so under H0 (no change) their
# returns are i.i.d. whatever PPO does, and the two-sample test (Eq. 10 on plain returns) and the
# windowed CUSUM m_i (Eq. 25–26) keep their nominal false-alarm rates.
#
# 1. a gymnasium task through torchrl (`Pendulum-v1`, a `SerialEnv` of gymnasium envs, fixed
#    200-step episodes) whose reward drifts (`DriftTransform` on `("next", "reward")`);
# 2. PPO: a `TanhNormal` actor, a value network, `GAE` and `ClipPPOLoss`, one Adam for the actor
#    and one for the critic, at 3e-4 throughout;
# 3. a `Collector` in PPO's usual layout: no reset between batches, episodes spanning batches;
# 4. a plain loop: collect → `detector.step(batch)` → PPO's epochs of minibatches →
#    `drift.step_clock()`.
#
# Then the learning curve, the sentinel returns, the p-values and m_i, the onset and the alarm,
# and what the adaptation did (and did not do) to the optimizers.

# %%
import os
import time

import matplotlib.pyplot as plt
import torch
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv

from torchrl_nsd import ClampedRamp, DriftTransform, NonStationarityDetector, VectorPendulumEnv, arl0
from torchrl_nsd.collectors import SentinelProbe
from torchrl_nsd.experiments.ppo import PPOLearner, gym_pendulum

torch.set_num_threads(1)  # tiny tensors: one thread is much faster on a busy machine
torch.manual_seed(0)
FAST = os.environ.get("NSD_TUTORIAL_FAST") == "1"  # the test suite runs a small budget
LR = 3e-4  # PPO's usual Adam rate, for the whole run
if not FAST:
    N_ENVS, FRAMES, EPOCHS = 16, 64, 10  # 1024 steps per batch, 10 epochs of 4 minibatches
    ITERATIONS, ACTIVATION, ONSET, WINDOW, K, B, REARM = 120, 20, 60, 10, 3, 1000, 20
    PROBE_ENVS, HORIZON = 16, 50
else:
    # a short run with a hair-trigger CUSUM (K = 1: the first rejection alarms); its alarm may be a false one
    N_ENVS, FRAMES, EPOCHS = 8, 32, 2
    ITERATIONS, ACTIVATION, ONSET, WINDOW, K, B, REARM = 24, 2, 8, 3, 1, 300, 4
    PROBE_ENVS, HORIZON = 16, 20
ALPHA = 0.05

# %% [markdown]
# ## 1. The task, and why the learner's own batches are hard to test
#
# `gym_pendulum(n, *transforms)` is `n` gymnasium `Pendulum-v1` envs in a `SerialEnv` with a
# `StepCounter` and the given transforms on the outer env (where a drift's iteration clock must
# sit: one clock for every sub-env). PPO's collector hands over `FRAMES` steps of each env per
# batch and never resets between batches, so a 200-step episode spans about three batches, and
# since the envs were reset together, **all** their episodes end in the same batch: most batches
# hold no complete episode at all (the trace below counts them). NSD-RL tests only complete
# episodes, and only between policies that barely moved: on this layout, at this learning rate, it
# would skip most tests and have no valid ones. The probe needs neither.
#
# The drift is a change of the reward function: a penalty on every step that grows from the
# onset i* like the paper's clamped ramp (Eq. 29, e = 0.2, c = 20), ν(i) = −0.2·min(max(i − i*, 0), 20),
# i.e. −4 per step from i* + 20 on. Its clock is the learning iteration, advanced once per batch by
# `drift.step_clock()`. A constant penalty per step does not change the best policy here (the
# episode length does not depend on the actions), but it changes every return and every value the
# critic has learned: the change is real for PPO.

# %%
def reward_drift():
    return DriftTransform(ClampedRamp(onset=ONSET, slope=-0.2, duration=20), in_keys=[("next", "reward")])


drift = reward_drift()
env = gym_pendulum(N_ENVS, drift)
env.set_seed(0)

# %% [markdown]
# ## 2. PPO
#
# `PPOLearner(env, lr=LR, epochs=EPOCHS)` (`torchrl_nsd/experiments/ppo.py`, a page of plain
# torchrl: read it, or paste it into your code) builds what a torchrl PPO for a box action space
# holds: an actor that squashes a Gaussian into `[-2, 2]` (`TanhNormal`) and stores the
# log-probability of each action it takes (`return_log_prob=True`, PPO's ratio needs it), a
# value network, `GAE` (γ = 0.9, λ = 0.95, bootstrapping through truncations) and `ClipPPOLoss`
# (ε = 0.2), one Adam for the actor and one for the critic. `learner.update(batch)` runs GAE and
# `EPOCHS` passes of shuffled 256-step minibatches, one step of both Adams each.

# %%
learner = PPOLearner(env, lr=LR, epochs=EPOCHS)
actor = learner.actor
collector = Collector(env, actor, frames_per_batch=N_ENVS * FRAMES, total_frames=N_ENVS * FRAMES * ITERATIONS,
                      auto_register_policy_transforms=False)
print(f"{N_ENVS} envs x {FRAMES} steps per batch, {learner.steps_per_batch(N_ENVS * FRAMES)} Adam steps per batch "
      f"at lr {LR:g}")

# %% [markdown]
# ## 3. The probe and the detector
#
# The probe's env is a second instance of the same task: `PROBE_ENVS` pendulums of
# `VectorPendulumEnv`, gymnasium's `Pendulum-v1` dynamics and reward reproduced step for step on
# a batch in one tensor op (a `gym_pendulum(PROBE_ENVS, ...)` works too, at several times the cost:
# `docs/speed.md`, "The detector's cost on PPO"). Its own `DriftTransform` must move with the
# learner's clock: in the real world the probe would run in the learner's environment, in a
# simulation it is a second instance, ticked together with the first.
#
# At each iteration the detector stores or tests, it resets the probe's envs and rolls out
# `HORIZON` steps of its frozen copy of the actor: `PROBE_ENVS` sentinel returns J_H from the start
# distribution. The copy is re-taken at the first stored batch of each 2k window, so the sentinels
# lag PPO by at most 2k iterations and both batches of every test come from one frozen policy.
#
# `NonStationarityDetector(actor, probe=probe, ...)` then runs `test="sentinel"` with
# `regime_lr=None` (the default with a probe): **the actor keeps learning at `LR`**. The learner's
# own batches only give the mean return in the log. On an alarm the adaptation erases the state of
# both Adams (the critic's values describe the old reward) and sets the actor's rate to its value
# at construction, `LR`: it never changes.
#
# Since the test is valid while PPO learns, the detector can arm early (`ACTIVATION`), long before
# PPO has converged.

# %%
probe_drift = reward_drift()
probe = SentinelProbe(TransformedEnv(VectorPendulumEnv(num_envs=PROBE_ENVS, max_steps=200, seed=1), probe_drift),
                      actor, horizon=HORIZON)
detector = NonStationarityDetector(actor, probe=probe, optimizer=learner.optimizers, window=WINDOW, alpha=ALPHA,
                                   threshold=K, num_resamples=B, activation=ACTIVATION, rearm_after=REARM)
print(f"test {detector.change_test.__name__}, regime learning rate {detector.adaptation.regime_lr}")
print(f"window k = {WINDOW}, threshold K = {K}, alpha = {ALPHA}, armed at iteration {ACTIVATION}, onset i* = {ONSET}")
print(f"probe: {PROBE_ENVS} envs x {HORIZON} steps per stored or tested iteration; "
      f"expected tests to a false alarm (ARL0, Eq. 27): {arl0(K, ALPHA):.0f}")

# %% [markdown]
# ## 4. The loop
#
# The detector sees each batch after it is collected and before PPO updates the policy
# (Algorithm 1: the step of iteration i, then line 21's update). One line of bookkeeping records
# the learning rates, Adam's step counts and the complete episodes of the learner's batch.


# %%
def adam_steps(optimizer):
    state = next(iter(optimizer.state.values()), None)
    return 0 if state is None else int(state["step"])


trace = []  # per iteration, after detector.step
start = time.perf_counter()
for batch in collector:
    detector.step(batch)  # Algorithm 1, lines 5-20: may reset both optimizers
    trace.append({"actor_lr": learner.actor_opt.param_groups[0]["lr"], "critic_lr": learner.critic_opt.param_groups[0]["lr"],
                  "actor_steps": adam_steps(learner.actor_opt), "critic_steps": adam_steps(learner.critic_opt),
                  "episodes": int(batch["next", "done"].sum()), "reward": float(batch["next", "reward"].mean()),
                  "drift": float(batch["next", "drift"].mean())})
    learner.update(batch)  # line 21: PPO's epochs of minibatches at lr LR
    drift.step_clock()  # the next batch is collected at iteration i + 1, by the learner and by the probe
    probe_drift.step_clock()
collector.shutdown()
elapsed = time.perf_counter() - start
lrs = [t["actor_lr"] for t in trace]
print(f"{ITERATIONS} iterations ({ITERATIONS * N_ENVS * FRAMES} steps) in {elapsed:.0f} s; "
      f"detections at iterations {detector.detections} (onset i* = {ONSET})")
print(f"actor learning rate over the run: {min(lrs):.1e} to {max(lrs):.1e}")
print("complete episodes in the learner's batches, first 12 iterations:", [t["episodes"] for t in trace[:12]])

# %% [markdown]
# ## 5. The detector's log
#
# `detector.history` holds one record per iteration: its role in the current window (`idle`,
# `store` for the first k iterations, `test` for the last k, each tested against i − k), m_i,
# the p-value of the test, and for a tested iteration the mean sentinel returns of both batches
# (`estimate_new`, `estimate_old`). After an alarm m restarts at 0 (the value recorded at the
# alarm) and the detector re-arms `REARM` iterations later.

# %%
h = detector.history
first = detector.detections[0] if detector.detections else ONSET
print(f"{'iter':>4} {'role':>5} {'drift':>6} {'sentinel J_H':>12} {'vs i-k':>8} {'p-value':>8} {'m':>2} {'alarm':>5} {'actor lr':>8}")
for r in h[max(0, first - WINDOW - 2): first + 3]:
    i = r.iteration
    new, old = (f"{r.estimate_new:.1f}", f"{r.estimate_old:.1f}") if r.pvalue is not None else ("", "")
    pvalue = f"{r.pvalue:.3f}" if r.pvalue is not None else ""
    print(f"{i:>4} {r.role:>5} {trace[i]['drift']:>6.2f} {new:>12} {old:>8} {pvalue:>8} {r.m:>2} {str(r.alarm):>5} "
          f"{trace[i]['actor_lr']:>8.0e}")

# %%
it = [r.iteration for r in h]
tests = [r for r in h if r.pvalue is not None]
fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
ax1.plot(it, [t["reward"] for t in trace], lw=1.2, label="learner: mean reward per step of batch i")
ax1.plot([r.iteration for r in tests], [r.estimate_new / HORIZON for r in tests], ".", ms=5,
         label=f"probe: mean sentinel return / {HORIZON} (tested iterations)")
ax1b = ax1.twinx()
ax1b.plot(it, [t["drift"] for t in trace], color="tab:orange", lw=1, label="reward drift ν(i) per step")
ax1b.set_ylabel("ν(i)", color="tab:orange")
ax2.scatter([r.iteration for r in tests], [max(r.pvalue, 1e-3) for r in tests], s=12,
            c=["tab:red" if r.reject else "tab:blue" for r in tests], label="p-value (red: rejected)")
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
ax1.set_ylabel("reward per step")
ax2.set_ylabel("p-value")
ax3.set_ylabel("m_i")
ax3.set_xlabel("iteration")
ax1.set_title("PPO (Adam 3e-4) + sentinel probe on Pendulum-v1 (gymnasium), reward drift from i*")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 6. What the adaptation did
#
# At an alarm, inside `detector.step`, both Adams lost their state (step counts back to 0, moments
# erased; they are re-created at the next PPO step). The learning rates did not change: there is
# no regime rate to leave, and the rate restored is the one PPO had.

# %%
if detector.detections:
    d = detector.detections[0]
    for name in ("actor", "critic"):
        print(f"{name:>6}: learning rate {trace[d - 1][name + '_lr']:.1e} -> {trace[d][name + '_lr']:.1e}, "
              f"Adam steps {trace[d - 1][name + '_steps']} -> {trace[d][name + '_steps']} (at iteration {d})")
else:
    print("no detection in this run")

fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 4.5), sharex=True)
ax1.plot(it, [t["actor_lr"] for t in trace], label="actor learning rate")
ax1.plot(it, [t["critic_lr"] for t in trace], ls="--", label="critic learning rate")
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
# ## 7. What this run shows, and in your own PPO
#
# Measured here in the full mode (`make notebooks`, the outputs above; a 2-core machine shared with
# other jobs, load average near 10): 120 iterations (122 880 steps) in 251 s. PPO's actor learned at
# 3e-4 from the first to the last iteration; the learner's batches held complete episodes only every
# third iteration (16 at a time: the lockstep layout). The detector armed at 20, the ramp started at
# i* = 60, and the alarm came at iteration **71**, a delay of 11: the store half of the window that
# began at 60 could not see a change against itself, and the first tests that compare a batch after
# the onset with one before it (70 against 60, ...) rejected at once (p = 0.038, 0.004; the sentinel
# return J_H fell by about 93 of its 50-step value). Honestly counted, m was already 1 when that window
# began: the test at iteration 59, before the onset, had rejected (p = 0.012, one of the 5 % of
# rejections expected under H0), and m carries over from window to window (Eq. 25); without it the
# alarm needs a third rejection, one test later. The reset then erased both Adams' state (2 800 steps
# each) and left both learning rates at 3e-4. The FAST run of the test suite (K = 1, 24 iterations,
# 8 envs, a 20-step probe) takes about 25 s and checks the layout and the rates, not a detection.
#
# * Call `detector.step(batch)` on every batch, before the update; pass every optimizer whose
#   state should be forgotten on an alarm (`optimizer=learner.optimizers`).
# * A probe costs `PROBE_ENVS × HORIZON` env steps and policy evaluations per stored or tested
#   iteration, and nothing of the learner's data. Give it an env of the same task whose drift clock
#   moves with the learner's (on a `Trainer`, a `DriftClockHook` for each clock: the detector warns
#   at its second step about an iteration clock nothing ticks).
# * A sentinel return is J_H of a frozen policy from the start distribution: a change the first
#   `HORIZON` steps of an episode do not see is not seen.
