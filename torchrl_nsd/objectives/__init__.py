"""Policy-gradient objectives used by NSD-RL (G(PO)MDP, Section 6 of the paper)."""
from __future__ import annotations

from torchrl_nsd.objectives.gpomdp import GPOMDPLoss, gpomdp_surrogate, gpomdp_weights, reverse_cumsum

__all__ = ["GPOMDPLoss", "gpomdp_surrogate", "gpomdp_weights", "reverse_cumsum"]
