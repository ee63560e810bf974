"""Collectors: whole-horizon batched rollouts with torchrl ``Collector``'s batch layout."""
from __future__ import annotations

from torchrl_nsd.collectors.sentinel import SentinelPolicy, SentinelProbe
from torchrl_nsd.collectors.tensor_rollout import TensorRolloutCollector, UnsupportedRolloutError

__all__ = ["SentinelPolicy", "SentinelProbe", "TensorRolloutCollector", "UnsupportedRolloutError"]
