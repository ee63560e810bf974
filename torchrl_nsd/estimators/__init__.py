"""Off-policy return estimators for NSD-RL."""
from __future__ import annotations

from torchrl_nsd.estimators.pdis import PerDecisionISEstimator

__all__ = ["PerDecisionISEstimator"]
