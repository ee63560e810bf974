"""Adaptation after a detection (Section 5): strategies the detector calls when it arms and on an alarm."""
from __future__ import annotations

from .optimizer_reset import OptimizerReset, reset_optimizer, set_lr
from .shrink_perturb import ShrinkAndPerturb

__all__ = ["OptimizerReset", "ShrinkAndPerturb", "reset_optimizer", "set_lr"]
