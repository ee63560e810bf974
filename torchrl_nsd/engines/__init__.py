"""Engines: a plain TorchRL ``Trainer`` composed with the hooks, and many seeds as one batched program."""
from __future__ import annotations

from .seed_batched import SeedBatchedRunner
from .trainer import NSDConfig, attach_nsd, make_env, make_nsd_trainer, make_policy

__all__ = ["NSDConfig", "SeedBatchedRunner", "attach_nsd", "make_env", "make_nsd_trainer", "make_policy"]
