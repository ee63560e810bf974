"""Engines: a plain TorchRL ``Trainer`` composed with the hooks, and many seeds as one batched program."""
from __future__ import annotations

from .branching import branch_point, run_branched
from .seed_batched import SeedBatchedRunner
from .trainer import NSDConfig, attach_nsd, make_env, make_mlp_policy, make_nsd_trainer, make_policy, make_task_env  # noqa: F401 (make_env, make_policy: deprecated)

__all__ = [
    "NSDConfig", "SeedBatchedRunner", "attach_nsd", "branch_point", "make_mlp_policy", "make_nsd_trainer",
    "make_task_env", "run_branched",
]
