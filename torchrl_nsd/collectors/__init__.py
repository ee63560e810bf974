"""Collectors: whole-horizon batched rollouts with torchrl ``Collector``'s batch layout."""
from __future__ import annotations

from torchrl_nsd.collectors.batched_rollout import BatchedRolloutCollector, UnsupportedRolloutError

__all__ = ["BatchedRolloutCollector", "UnsupportedRolloutError"]
