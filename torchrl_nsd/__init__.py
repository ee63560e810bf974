"""torchrl_nsd: model-free non-stationarity detection and adaptation (NSD-RL) for TorchRL.

Public names live here; import them from ``torchrl_nsd``:

>>> from torchrl_nsd import arl0, threshold_for_arl0
>>> arl0(3, 0.05), threshold_for_arl0(5000, 0.05)
(8040.0, 3)
"""
from __future__ import annotations

from ._torchrl_compat import guard_weight_sync_finalizer
from .adaptation import OptimizerReset, ShrinkAndPerturb, reset_optimizer
from .detection import (
    ADWINDetector,
    BootstrapTestResult,
    ChangeTestResult,
    NSDSchedule,
    PageHinkleyDetector,
    WindowedCUSUM,
    arl0,
    bootstrap_mean_test,
    change_test,
    check_supported_policy,
    expected_delay,
    log_d2_categorical,
    log_d2_gaussian,
    optimal_target_categorical,
    optimal_target_gaussian,
    returns_change_test,
    threshold_for_arl0,
)
from .envs import (
    ClampedRamp,
    Constant,
    DriftClockHook,
    DriftTransform,
    EnvParameterDrift,
    VectorMountainCarEnv,
    VectorPendulumEnv,
    RandomWalk,
    Schedule,
    Sinusoid,
    Step,
    SumSchedule,
)
from .estimators import PerDecisionISEstimator
from .objectives import GPOMDPLoss
from .engines import (
    NSDConfig,
    SeedBatchedRunner,
    attach_nsd,
    make_env,  # deprecated name of make_task_env
    make_mlp_policy,
    make_nsd_trainer,
    make_policy,  # deprecated name of make_mlp_policy
    make_task_env,
)
from .hooks import ConformalChangeDetector, IterationRecorder, NonStationarityDetector, RNGStateHook, StreamingChangeDetector

guard_weight_sync_finalizer()  # a script with a multi-process torchrl collector exits (see _torchrl_compat)

__version__ = "0.1.0"

__all__ = [
    "ADWINDetector",
    "BootstrapTestResult",
    "ChangeTestResult",
    "ClampedRamp",
    "ConformalChangeDetector",
    "Constant",
    "DriftClockHook",
    "DriftTransform",
    "EnvParameterDrift",
    "GPOMDPLoss",
    "IterationRecorder",
    "NSDConfig",
    "NSDSchedule",
    "NonStationarityDetector",
    "OptimizerReset",
    "PageHinkleyDetector",
    "PerDecisionISEstimator",
    "RNGStateHook",
    "RandomWalk",
    "Schedule",
    "SeedBatchedRunner",
    "ShrinkAndPerturb",
    "Sinusoid",
    "Step",
    "StreamingChangeDetector",
    "SumSchedule",
    "VectorMountainCarEnv",
    "VectorPendulumEnv",
    "WindowedCUSUM",
    "arl0",
    "attach_nsd",
    "bootstrap_mean_test",
    "change_test",
    "check_supported_policy",
    "expected_delay",
    "log_d2_categorical",
    "log_d2_gaussian",
    "make_mlp_policy",
    "make_nsd_trainer",
    "make_task_env",
    "optimal_target_categorical",
    "optimal_target_gaussian",
    "reset_optimizer",
    "returns_change_test",
    "threshold_for_arl0",
]
