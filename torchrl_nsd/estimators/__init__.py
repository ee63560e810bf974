"""Off-policy return estimators for NSD-RL, and the complete episodes they read."""
from __future__ import annotations

from torchrl_nsd.estimators.episodes import EpisodeAssembler
from torchrl_nsd.estimators.pdis import PerDecisionISEstimator

__all__ = ["EpisodeAssembler", "PerDecisionISEstimator"]
