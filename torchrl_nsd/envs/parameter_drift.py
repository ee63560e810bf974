"""Dynamics changes: a physical parameter of a :class:`~torchrl_nsd.envs.pendulum.VectorControlEnv` on a schedule.

:class:`~torchrl_nsd.envs.DriftTransform` perturbs what the agent observes or is rewarded
(sensor drift, reward change); :class:`EnvParameterDrift` changes the *dynamics*: it sets a
numeric attribute the env's pure-tensor ``dynamics`` reads (Pendulum's ``g``, ``m``, ``l``,
``max_torque``; Mountain Car's ``power``) to ``base + schedule(clock)``. An actuator
fault (a weaker motor) is ``EnvParameterDrift("max_torque", Step(onset, -1.0))`` on Pendulum
(torques clipped to ±1 instead of ±2; the action spec's bounds are left as they were).

Call :meth:`EnvParameterDrift.set_clock` with the iteration before each collection (the
benchmark does it for :class:`~torchrl_nsd.engines.SeedBatchedRunner`, whose seeds share one
``dynamics``).

Examples:
    >>> import torch
    >>> from torchrl_nsd.envs import Step, VectorPendulumEnv
    >>> env = VectorPendulumEnv(num_envs=2)
    >>> fault = EnvParameterDrift("max_torque", Step(onset=5, magnitude=-1.0))
    >>> fault.set_clock(env, 4); env.max_torque
    2.0
    >>> fault.set_clock(env, 5); env.max_torque
    1.0
    >>> _, reward, _ = env.dynamics(torch.zeros(2, 2), torch.full((2, 1), 3.0))
    >>> [round(r, 6) for r in reward.flatten().tolist()]  # the clipped torque enters the cost: -0.001 u²
    [-0.001, -0.001]
"""
from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["EnvParameterDrift"]


class EnvParameterDrift:
    """``env.<name> = base + schedule(clock)``, with ``base`` the attribute's value at the first call.

    Args:
        name: the env attribute (a float read by ``dynamics``).
        schedule: ``schedule(torch.tensor([clock]))`` → the offset (e.g. :class:`~torchrl_nsd.envs.Step`).
    """

    def __init__(self, name: str, schedule: Callable[[torch.Tensor], torch.Tensor]):
        if not isinstance(name, str) or not name.isidentifier():
            raise ValueError(f"name must be an attribute name, got {name!r}")
        if not callable(schedule):
            raise ValueError(f"schedule must be callable, got {type(schedule).__name__}")
        self.name, self.schedule = name, schedule
        self._base: dict[int, float] = {}  # id(env) -> the attribute's undrifted value

    def value(self, base: float, clock: int) -> float:
        """The attribute's value at ``clock``."""
        return float(base + float(self.schedule(torch.tensor([int(clock)], device="cpu"))[0]))

    def set_clock(self, env, clock: int) -> None:
        """Set ``env``'s attribute to its value at ``clock``."""
        current = getattr(env, self.name, None)
        if isinstance(current, bool) or not isinstance(current, (int, float)):
            raise ValueError(f"{type(env).__name__}.{self.name} is not a number: {current!r}")
        base = self._base.setdefault(id(env), float(current))
        setattr(env, self.name, self.value(base, clock))
