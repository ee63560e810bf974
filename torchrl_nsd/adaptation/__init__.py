"""Adaptation after a detection (Section 5): strategies the detector calls when it arms and on an alarm."""
from __future__ import annotations

from .optimizer_reset import OptimizerReset, reset_optimizer, set_lr

__all__ = ["OptimizerReset", "reset_optimizer", "set_lr"]
