"""NSD-RL's adaptation (Section 5): on a detection, forget the optimizer's state and learn fast again.

While the detector is armed, the policy learns with a small *regime* learning rate (the
paper: 1e-5), so that consecutive policies stay close and the importance-sampling test has
power. On an alarm the optimizer's accumulated state (Adam's moments and step counts, SGD's
momentum buffer, RMSprop's square averages, ...) describes the old environment: it is erased
and the *adaptation* learning rate (the paper: 0.005) is restored (Algorithm 1, line 18).
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch

from .._validation import check_positive_real

__all__ = ["OptimizerReset", "reset_optimizer", "set_lr"]

# optimizers that create their per-parameter state lazily at the first step after state.clear()
_LAZY_STATE = (
    torch.optim.SGD, torch.optim.Adam, torch.optim.AdamW, torch.optim.Adamax, torch.optim.NAdam,
    torch.optim.RAdam, torch.optim.RMSprop, torch.optim.Adadelta, torch.optim.Rprop,
)


def _check_optimizer(optimizer) -> torch.optim.Optimizer:
    if not isinstance(optimizer, torch.optim.Optimizer):
        raise ValueError(f"expected a torch.optim.Optimizer, got {type(optimizer).__name__}")
    if not isinstance(optimizer, _LAZY_STATE):
        names = ", ".join(c.__name__ for c in _LAZY_STATE)
        raise ValueError(
            f"NSD-RL adapts by erasing the optimizer's state, which {type(optimizer).__name__} cannot "
            f"re-create by itself; use one of {names}, or pass adaptation= a strategy of your own"
        )
    return optimizer


def set_lr(optimizer: torch.optim.Optimizer, lr: float, groups: Iterable[int] | None = None) -> None:
    """Set the learning rate of ``optimizer``'s parameter groups (all, or the indices ``groups``).

    A tensor learning rate (``Adam(..., lr=torch.tensor(...))``) is filled in place.
    """
    for k, group in enumerate(optimizer.param_groups):
        if groups is not None and k not in groups:
            continue
        if isinstance(group["lr"], torch.Tensor):
            group["lr"].fill_(lr)
        else:
            group["lr"] = lr


def reset_optimizer(optimizer: torch.optim.Optimizer, lr: float | None = None) -> None:
    """Erase the per-parameter state of ``optimizer`` (Section 5); optionally set ``lr`` everywhere.

    Examples:
        >>> p = torch.nn.Parameter(torch.ones(2))
        >>> opt = torch.optim.Adam([p], lr=0.1)
        >>> p.grad = torch.ones(2); opt.step()
        >>> reset_optimizer(opt, lr=0.005)
        >>> len(opt.state), opt.param_groups[0]["lr"]
        (0, 0.005)
    """
    _check_optimizer(optimizer).state.clear()  # re-created lazily (zero moments, step 0) at the next step
    if lr is not None:
        set_lr(optimizer, lr)


class OptimizerReset:
    """The paper's adaptation as a strategy: regime learning rate while armed, state reset on alarm.

    Args:
        optimizers: the optimizer(s) to adapt (e.g. an actor's and a critic's); default:
            bound later by the detector (the trainer's optimizer).
        regime_lr: learning rate of the *policy's* parameter groups while armed (paper:
            1e-5); ``None`` leaves learning rates alone.
        adapt_lr: learning rate those groups get back on an alarm; default: each group's
            learning rate when the strategy was bound (the user's own).
        params: the policy's parameters; the learning rates are set only on the groups that
            hold one of them (a critic's groups keep theirs). Default: every group.

    On an alarm the state of **every** optimizer is erased (the critic's too: its value
    estimates describe the old environment as well).

    Examples:
        >>> actor, critic = torch.nn.Linear(2, 1), torch.nn.Linear(2, 1)
        >>> opt = torch.optim.Adam([{"params": actor.parameters(), "lr": 3e-4},
        ...                         {"params": critic.parameters(), "lr": 1e-3}])
        >>> adapt = OptimizerReset(opt, regime_lr=1e-5, params=actor.parameters())
        >>> adapt.on_arm(10); [g["lr"] for g in opt.param_groups]
        [1e-05, 0.001]
        >>> adapt.on_alarm(14); [g["lr"] for g in opt.param_groups]
        [0.0003, 0.001]
    """

    def __init__(
        self,
        optimizers: torch.optim.Optimizer | Sequence[torch.optim.Optimizer] | None = None,
        *,
        regime_lr: float | None = 1e-5,
        adapt_lr: float | None = None,
        params: Iterable[torch.Tensor] | None = None,
    ) -> None:
        self.regime_lr = None if regime_lr is None else check_positive_real("regime_lr", regime_lr)
        self.adapt_lr = None if adapt_lr is None else check_positive_real("adapt_lr", adapt_lr)
        self.optimizers: list[torch.optim.Optimizer] = []
        self._params = None if params is None else list(params)
        self._groups: list[list[int]] = []  # per optimizer: indices of the policy's groups
        self._adapt_lrs: list[list[float]] = []
        if optimizers is not None:
            self.bind(optimizers)

    @property
    def adapt_lrs(self) -> list[list[float]]:
        """Per optimizer, the learning rates its policy groups get back on an alarm."""
        return [list(x) for x in self._adapt_lrs]

    @property
    def bound(self) -> bool:
        return bool(self.optimizers)

    def bind(self, optimizers, params: Iterable[torch.Tensor] | None = None) -> None:
        """Attach the optimizer(s); ``params``: the policy's parameters, if not given at construction."""
        if isinstance(optimizers, torch.optim.Optimizer):
            optimizers = [optimizers]
        optimizers = [_check_optimizer(o) for o in optimizers]
        if not optimizers:
            raise ValueError("OptimizerReset needs at least one optimizer")
        if self._params is None and params is not None:
            self._params = list(params)
        ids = None if self._params is None else {id(p) for p in self._params}
        groups = []
        for opt in optimizers:
            idx = [k for k, g in enumerate(opt.param_groups) if ids is None or any(id(p) in ids for p in g["params"])]
            groups.append(idx)
        if ids is not None and not any(groups):
            raise ValueError("none of the optimizers holds a parameter of the policy")
        self.optimizers, self._groups = optimizers, groups
        self._adapt_lrs = [
            [float(self.adapt_lr if self.adapt_lr is not None else opt.param_groups[k]["lr"]) for k in idx]
            for opt, idx in zip(optimizers, groups)
        ]

    def _set_policy_lrs(self, lrs_per_opt) -> None:
        for opt, idx, lrs in zip(self.optimizers, self._groups, lrs_per_opt):
            for k, lr in zip(idx, lrs):
                set_lr(opt, lr, groups=[k])

    def on_arm(self, iteration: int) -> None:
        """The detector armed: the policy learns at the regime learning rate."""
        if self.regime_lr is not None:
            self._set_policy_lrs([[self.regime_lr] * len(idx) for idx in self._groups])

    def on_alarm(self, iteration: int) -> None:
        """A change was detected: erase every optimizer's state, restore the adaptation learning rates."""
        for opt in self.optimizers:
            opt.state.clear()
        self._set_policy_lrs(self._adapt_lrs)

    def restore(self, phase: str) -> None:
        """After a checkpoint is loaded: the learning rates of ``phase`` (``"armed"``, ``"adapting"``)."""
        if phase == "armed":
            self.on_arm(-1)
        elif phase == "adapting":
            self._set_policy_lrs(self._adapt_lrs)

    def current_lr(self) -> float | None:
        """The learning rate of the policy's first parameter group."""
        for opt, idx in zip(self.optimizers, self._groups):
            if idx:
                return float(opt.param_groups[idx[0]]["lr"])
        return None

    def state_dict(self) -> dict:
        return {"adapt_lrs": [list(x) for x in self._adapt_lrs]}

    def load_state_dict(self, state_dict: dict) -> None:
        lrs = state_dict.get("adapt_lrs")
        if lrs is not None and self.bound:
            self._adapt_lrs = [[float(v) for v in x] for x in lrs]
