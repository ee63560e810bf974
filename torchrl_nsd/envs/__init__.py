"""Environments and non-stationarity: tasks, drift schedules and the drift transform (Section 6)."""
from __future__ import annotations

from torchrl_nsd.envs.drift import CLOCKS, DriftClockHook, DriftTransform, drift_transforms, unticked_iteration_clocks
from torchrl_nsd.envs.mountain_car import VectorMountainCarEnv
from torchrl_nsd.envs.pendulum import VectorPendulumEnv
from torchrl_nsd.envs.parameter_drift import EnvParameterDrift
from torchrl_nsd.envs.tasks import TASKS, Task
from torchrl_nsd.envs.schedules import (
    ClampedRamp,
    Constant,
    RandomWalk,
    Schedule,
    Sinusoid,
    Step,
    SumSchedule,
)

__all__ = [
    "CLOCKS",
    "ClampedRamp",
    "Constant",
    "DriftClockHook",
    "DriftTransform",
    "EnvParameterDrift",
    "RandomWalk",
    "Schedule",
    "Sinusoid",
    "Step",
    "SumSchedule",
    "TASKS",
    "Task",
    "VectorMountainCarEnv",
    "VectorPendulumEnv",
    "drift_transforms",
    "unticked_iteration_clocks",
]
