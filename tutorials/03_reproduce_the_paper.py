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
# # Tutorial 3: reproducing the paper at small scale
#
# The paper's evidence (Table 4, Figure 1) is 50 seeds per configuration of PG-NSD-RL against
# the vanilla G(PO)MDP baseline. `torchrl_nsd.experiments` runs such sweeps for you:
#
# * `SweepSpec` lists the runs (the five configurations of Section 6, the two algorithms, the seeds);
# * `reproduce` runs them in parallel (one process per core, or Ray with `backend="ray"`), writes
#   one JSON file per finished run (re-running skips them), then Table 4 and Figure 1.
# * By default the seeds of one configuration train together as one batched tensor program
#   (`engine="batched"`, `torchrl_nsd.engines.seed_batched.SeedBatchedRunner`): every seed keeps its
#   own random streams, Adam and `NonStationarityDetector`, so its numbers do not depend on which
#   seeds share its batch. `engine="trainer"` runs one TorchRL `Trainer` per run instead.
#
# The command line does the same: `torchrl-nsd reproduce --configs a --seeds 3 --out results/a`.

# %%
import os
import tempfile

import torch
from IPython.display import Image, Markdown, display

from torchrl_nsd.experiments.reproduce import reproduce
from torchrl_nsd.experiments.scenarios import PAPER_SCENARIOS
from torchrl_nsd.experiments.sweep import SweepSpec

torch.set_num_threads(1)
FAST = os.environ.get("NSD_TUTORIAL_FAST") == "1"  # tiny budget for the test suite
list(PAPER_SCENARIOS)

# %% [markdown]
# Panel (a): Pendulum with e = 0.2, c = 20, i* = 300 and the paper's settings (500 iterations,
# detector armed at 250, K = 3, α = 0.05, k = 10), three seeds per algorithm: six runs, a few
# minutes on two cores. The fast budget used by the tests shrinks everything (and detects little).

# %%
if FAST:
    spec = SweepSpec(scenarios=["pendulum-e0.2-c20-i300"], seeds=2, overrides=dict(
        iterations=12, num_envs=8, horizon=20, drift_onset=6, activation=0, window=2, num_resamples=50))
else:
    spec = SweepSpec(scenarios=["pendulum-e0.2-c20-i300"], seeds=3)
out = tempfile.mkdtemp(prefix="nsd_tutorial3_")
rep = reproduce(spec, out, workers=0 if FAST else None, progress=not FAST)
print(f"{rep.outcome.executed} runs executed, {rep.outcome.skipped} skipped; files in {out}")

# %% [markdown]
# Table 4: false positive rate (a detection before i*), false negative rate (none by the last
# iteration) and the detection delay (detection − i*), next to the paper's numbers.

# %%
display(Markdown(rep.table4_markdown))

# %% [markdown]
# Figure 1, panel (a): mean undiscounted return per iteration over the seeds with 90 % Student-t
# bands, NSD-RL against the baseline; the dashed line is the onset i*, the dash-dotted one the end
# of the transient i* + c.

# %%
for path in rep.files["figure1"][:1]:
    display(Image(filename=str(path)))

# %% [markdown]
# Running the same cell again does no work: every run's result is already on disk, keyed by a
# hash of its full configuration.

# %%
again = reproduce(spec, out, workers=0, progress=False, plots=False)
print(f"second call: {again.outcome.executed} executed, {again.outcome.skipped} skipped")
