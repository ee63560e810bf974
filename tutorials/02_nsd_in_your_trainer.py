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
# # Tutorial 2: NSD-RL in your own TorchRL Trainer
#
# PG-NSD-RL (Algorithm 1 of the paper) is a policy-gradient learner plus a change detector:
# every k iterations it compares the batch of iteration i with the batch of iteration i − k
# through importance sampling (a target policy π_μ close to both behaviour policies, Eq. 14),
# a bootstrap test Te (Eq. 10) and a windowed CUSUM m_i (Eq. 25–26). While armed it learns with a
# tiny learning rate (regime 1e-5); on an alarm it **resets Adam** (moments and step count) and
# restores the adaptation learning rate (0.005), then re-arms.
#
# `torchrl_nsd.make_nsd_trainer` builds all of this in one call. This tutorial builds the pieces **by
# hand**, as you would in your own project, and appends NSD-RL to a plain `torchrl.trainers.Trainer`:
#
# 1. env: the batched `VectorPendulumEnv` with the paper's drift on θ̇ (`DriftTransform`, Eq. 28–29);
# 2. a Gaussian policy, torchrl's `Collector`, the G(PO)MDP loss (`GPOMDPLoss`) and Adam;
# 3. the hooks: `NonStationarityDetector`, `DriftClockHook` and `IterationRecorder`.

# %%
import os

import matplotlib.pyplot as plt
import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor
from torchrl.trainers import DefaultOptimizationStepper, Trainer

from torchrl_nsd import (
    ClampedRamp,
    DriftClockHook,
    DriftTransform,
    GPOMDPLoss,
    IterationRecorder,
    NonStationarityDetector,
    VectorPendulumEnv,
    arl0,
    expected_delay,
)

torch.set_num_threads(1)  # tiny tensors: one thread is much faster on a busy machine
torch.manual_seed(0)
FAST = os.environ.get("NSD_TUTORIAL_FAST") == "1"  # the test suite runs a small budget
if FAST:
    # a tiny run with a hair-trigger detector (K = 1, α = 0.2): its alarms are mostly false,
    # but they exercise the adaptation below in seconds
    N, T, ITERATIONS, ONSET, ACTIVATION = 16, 50, 24, 12, 2
    WINDOW, ALPHA, K, B, REARM = 2, 0.2, 1, 200, 6
else:
    # Section 6 of the paper, shortened (500 -> 160 iterations, i* = 300 -> 100): a few minutes
    N, T, ITERATIONS, ONSET, ACTIVATION = 100, 200, 160, 100, 70
    WINDOW, ALPHA, K, B, REARM = 10, 0.05, 3, 1000, 50

# %% [markdown]
# ## 1. The non-stationary task
#
# `N` pendulums stepped as one batch; every row of a batch is one trajectory of `T` steps. The
# paper's anomaly adds the clamped ramp ν (slope e = 0.2 per iteration, transient c = 20) to the
# observed θ̇ from the onset i* on.

# %%
drift = DriftTransform(ClampedRamp(onset=ONSET, slope=0.2, duration=20), in_keys="observation", index=2)
env = TransformedEnv(VectorPendulumEnv(num_envs=N, max_steps=T, seed=0), drift)

# %% [markdown]
# ## 2. Policy, collector, loss, optimizer and a plain Trainer
#
# The policy is a 32-32 tanh network with a state-independent scale, as in the paper (Table 3).
# NSD-RL needs the behaviour log-probability of every action: `return_log_prob=True` stores it as
# `"action_log_prob"`. `reset_at_each_iter=True` makes every row of a batch a trajectory from
# t = 0, which G(PO)MDP and per-decision importance sampling need.

# %%
net = nn.Sequential(
    MLP(in_features=3, out_features=1, num_cells=[32, 32], activation_class=nn.Tanh),
    AddStateIndependentNormalScale(1),
)
policy = ProbabilisticActor(
    TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
    in_keys=["loc", "scale"],
    distribution_class=IndependentNormal,
    return_log_prob=True,
    spec=env.action_spec,
)
frames = N * T
collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames * ITERATIONS,
                      reset_at_each_iter=True, auto_register_policy_transforms=False)
loss = GPOMDPLoss(policy, gamma=0.99)
optimizer = torch.optim.Adam(loss.parameters(), lr=5e-3)
trainer = Trainer(
    collector=collector,
    total_frames=frames * ITERATIONS,
    frame_skip=1,
    optim_steps_per_batch=1,  # one G(PO)MDP step on the whole [N, T] batch
    loss_module=loss,
    optimizer=optimizer,
    optimization_stepper=DefaultOptimizationStepper(),
    progress_bar=False,
    log_interval=frames,
)

# %% [markdown]
# ## 3. Appending NSD-RL
#
# Three hooks, registered in this order:
#
# * `NonStationarityDetector(...).register(trainer)` runs at `"pre_steps_log"`: after batch i is
#   collected and before the policy update. It takes the trainer's Adam and remembers its learning
#   rate (0.005) as the adaptation rate. `on_detection` callbacks run after each alarm.
# * `DriftClockHook(drift)` advances the drift clock at `"post_steps"`: batch i is collected at clock i.
# * `IterationRecorder(detector=...)` keeps one row per iteration: the mean return, the true
#   drift and the detector's m_i, p-value and learning rate.
#
# A tiny extra hook reads Adam's step count before the detector runs, to see the reset.
# Every hook's state goes into `trainer.state_dict()`, so a checkpointed run resumes exactly.

# %%
adam_steps = []  # Adam's step count when batch i arrives (before the detector)


def count_adam_steps(batch):
    state = next(iter(optimizer.state.values()), None)
    adam_steps.append(0 if state is None else int(state["step"]))


adaptations = []


def on_detection(detector, iteration):  # runs right after the reset
    adaptations.append({"iteration": iteration, "adam_state_entries": len(detector.optimizer.state),
                        "lr": detector.optimizer.param_groups[0]["lr"]})


trainer.register_op("pre_steps_log", count_adam_steps)
detector = NonStationarityDetector(policy, window=WINDOW, alpha=ALPHA, threshold=K, num_resamples=B,
                                   activation=ACTIVATION, regime_lr=1e-5, rearm_after=REARM,
                                   on_detection=[on_detection])
detector.register(trainer)
DriftClockHook(drift).register(trainer)
recorder = IterationRecorder(detector=detector)
recorder.register(trainer)
print(f"adaptation lr {detector.adaptation.adapt_lrs[0][0]}, window k = {WINDOW}, threshold K = {K}, alpha = {ALPHA}")
print(f"expected tests to a false alarm (ARL0, Eq. 27): {arl0(K, ALPHA):.0f}; "
      f"expected delay with power 0.8: {expected_delay(K, 0.8):.1f} tests")

# %%
trainer.train()
print("detections at iterations", detector.detections)

# %% [markdown]
# ## 4. The detector's log
#
# `detector.history` holds one record per iteration: its role in the current window (`idle`,
# `store` for the first k iterations, `test` for the last k, each tested against i − k), m_i,
# the p-value of Te, the effective sample size of the importance weights and the learning rate.
# The trainer also logs `nsd_m`, `nsd_pvalue` and `nsd_alarm` (to your logger, if it has one).
# After an alarm m restarts at 0, and that is the value recorded at the alarm iteration.

# %%
first = detector.detections[0] if detector.detections else ONSET
print(f"{'iter':>4} {'role':>5} {'drift':>6} {'return':>9} {'m':>2} {'p-value':>8} {'ESS':>6} {'alarm':>5} {'lr':>8}")
for row in recorder.rows[max(0, first - 2 * WINDOW): first + 3]:
    pvalue = f"{row['pvalue']:.3f}" if "pvalue" in row else ""
    ess = f"{detector.history[row['iteration']].ess:.1f}" if "pvalue" in row else ""
    print(f"{row['iteration']:>4} {row['role']:>5} {row['drift']:>6.2f} {row['mean_return']:>9.1f} {row['m']:>2} "
          f"{pvalue:>8} {ess:>6} {str(row['alarm']):>5} {row['lr']:>8.0e}")

# %% [markdown]
# ## 5. The adaptation
#
# On an alarm (Algorithm 1, lines 16–18) the detector erases Adam's moments and step count and
# restores the adaptation learning rate; after `rearm_after` iterations it re-arms at the regime rate.

# %%
if detector.detections:
    d = detector.detections[0]
    print("right after the alarm:", adaptations[0])
    print(f"Adam's step count seen at iterations {d}, {d + 1}: {adam_steps[d]}, {adam_steps[d + 1]}  (reset to 0, then one update)")
    print(f"learning rate at iterations {d - 1}, {d}: {detector.history[d - 1].lr:.0e} -> {detector.history[d].lr:.0e}")
    rearm = next((r.iteration for r in detector.history[d + 1:] if r.role != "idle"), None)
    print(f"re-armed at iteration {rearm} with learning rate "
          f"{detector.history[rearm].lr if rearm is not None else float('nan'):.0e}")
else:
    print("no detection in this run")

# %%
rows = recorder.rows
it = [r["iteration"] for r in rows]
fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
ax1.plot(it, [r["mean_return"] for r in rows], lw=1.2, label="mean undiscounted return")
# m_i restarts at 0 right after an alarm and the record holds the restarted value: draw m = K there
ax2.step(it, [K if r["alarm"] else r["m"] for r in rows], where="post", label="CUSUM m_i")
ax2.axhline(K, color="tab:red", ls=":", label=f"threshold K = {K}")
for ax in (ax1, ax2):
    ax.axvline(ONSET, ls="--", color="k", label="onset i*")
    ax.axvline(ACTIVATION, ls=":", color="grey", label="armed")
    for j, d in enumerate(detector.detections):
        ax.axvline(d, color="tab:red", lw=1.5, label="detection" if j == 0 else None)
    ax.legend(fontsize=8, loc="best")
ax1.set_ylabel("return")
ax2.set_ylabel("m_i")
ax2.set_xlabel("iteration")
ax1.set_title(f"PG-NSD-RL on Pendulum, drift on θ̇ from i* = {ONSET}")
fig.tight_layout()
plt.show()
