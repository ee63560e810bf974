"""Plasticity on a detection: shrink and perturb the policy's weights (Ash & Adams, 2020).

An optimizer reset (:class:`~torchrl_nsd.adaptation.OptimizerReset`) forgets Adam's moments but
keeps the weights, which after a long stationary phase may have lost plasticity. Shrink and
perturb moves them towards a fresh initialisation on an alarm: ``θ ← λ θ + σ ε`` with
``ε ~ N(0, I)`` drawn from the strategy's own generator (seeded, checkpointed), then the optimizer
reset and the learning-rate handling of :class:`OptimizerReset` (it is its subclass).
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch

from .._validation import check_seed
from .optimizer_reset import OptimizerReset

__all__ = ["ShrinkAndPerturb"]


def _check_real(name: str, value, *, low: float, high: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not (value >= low and (high is None or value <= high)):
        raise ValueError(f"{name} must be in [{low}, {high if high is not None else 'inf'}], got {value}")
    return value


class ShrinkAndPerturb(OptimizerReset):
    """On an alarm ``θ ← shrink · θ + noise · ε`` (ε standard normal), then :meth:`OptimizerReset.on_alarm`.

    Args:
        optimizers: as :class:`OptimizerReset` (default: bound later by the detector).
        shrink: λ in ``[0, 1]`` (1: no shrinking).
        noise: σ ≥ 0, the standard deviation of the perturbation.
        params: the parameters to shrink and perturb (the policy's); the learning rates are
            handled on the optimizer groups holding them, as in :class:`OptimizerReset`.
            Default: those passed to :meth:`bind` (the detector passes the policy's).
        regime_lr, adapt_lr: as :class:`OptimizerReset`.
        seed: seed of the strategy's generator of ε (its state is in :meth:`state_dict`).

    ε is drawn parameter by parameter, in the order of ``params``, with ``torch.randn(p.shape,
    generator=...)`` (float32, then cast to the parameter's dtype).

    Examples:
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> net = torch.nn.Linear(2, 1)
        >>> opt = torch.optim.Adam(net.parameters(), lr=5e-3)
        >>> adapt = ShrinkAndPerturb(opt, shrink=0.5, noise=0.0, params=net.parameters())
        >>> before = net.weight.detach().clone()
        >>> adapt.on_arm(3); adapt.on_alarm(7)
        >>> torch.equal(net.weight, 0.5 * before), opt.param_groups[0]["lr"]
        (True, 0.005)
    """

    def __init__(
        self,
        optimizers: torch.optim.Optimizer | Sequence[torch.optim.Optimizer] | None = None,
        *,
        shrink: float = 0.8,
        noise: float = 0.01,
        params: Iterable[torch.Tensor] | None = None,
        regime_lr: float | None = 1e-5,
        adapt_lr: float | None = None,
        seed: int = 0,
    ) -> None:
        self.shrink = _check_real("shrink", shrink, low=0.0, high=1.0)
        self.noise = _check_real("noise", noise, low=0.0)
        self.seed = int(check_seed("seed", seed))
        self.generator = torch.Generator().manual_seed(self.seed)
        super().__init__(optimizers, regime_lr=regime_lr, adapt_lr=adapt_lr, params=params)

    def perturb(self) -> None:
        """``θ ← shrink · θ + noise · ε`` on every parameter of ``params`` (in place, no graph)."""
        if self._params is None:
            raise ValueError("ShrinkAndPerturb has no parameters: pass params= or bind(optimizers, params)")
        with torch.no_grad():
            for p in self._params:
                eps = torch.randn(p.shape, generator=self.generator, device=self.generator.device)
                eps = eps.to(dtype=p.dtype, device=p.device)
                p.copy_(self.shrink * p + self.noise * eps)

    def on_alarm(self, iteration: int) -> None:
        """Shrink and perturb the weights, erase the optimizers' state, restore the adaptation learning rates."""
        self.perturb()
        super().on_alarm(iteration)

    def state_dict(self) -> dict:
        return {**super().state_dict(), "generator": self.generator.get_state()}

    def load_state_dict(self, state_dict: dict) -> None:
        super().load_state_dict(state_dict)
        if "generator" in state_dict:
            self.generator.set_state(state_dict["generator"])
