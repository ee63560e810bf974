"""Change detection for NSD-RL: the bootstrap test ``Te`` (Eq. 10), the windowed CUSUM
(Eq. 25-27), the Rényi-optimal target policy used for importance sampling (Eq. 14-24) and
the policy distributions they support (Gaussian, squashed Gaussian such as TanhNormal,
categorical: :func:`check_supported_policy`).

>>> from torchrl_nsd.detection import WindowedCUSUM, arl0, threshold_for_arl0
>>> threshold_for_arl0(5000, 0.05), arl0(3, 0.05)
(3, 8040.0)
"""
from __future__ import annotations

from .batch_comparison import ChangeTestResult, change_test
from .change_tests import CHANGE_TESTS, resolve_change_test, returns_test
from .policy_support import (
    SquashingBijection,
    SupportedPolicy,
    check_supported_policy,
    policy_distribution_params,
)
from .bootstrap import BootstrapTestResult, bootstrap_mean_test, welch_statistic
from .cusum import WindowedCUSUM, arl0, expected_delay, threshold_for_arl0
from .protocol import DecisionRule, Schedule, ScheduleDriver
from .record import ScheduleRecord, SkippedTest
from .schedule import MIN_EFFECTIVE_SAMPLE_SIZE, NSDSchedule, WindowedCUSUMRule
from .returns_test import episode_returns, returns_change_test
from .streaming import ADWINDetector, CalibrationResult, PageHinkleyDetector, StreamingDetector
from .streaming_schedule import StreamingRule, StreamingSchedule
from .renyi import log_d2_categorical, log_d2_gaussian
from .target_policy import optimal_target_categorical, optimal_target_gaussian

__all__ = [
    "CHANGE_TESTS",
    "resolve_change_test",
    "returns_test",
    "ADWINDetector",
    "CalibrationResult",
    "PageHinkleyDetector",
    "StreamingDetector",
    "StreamingRule",
    "StreamingSchedule",
    "DecisionRule",
    "Schedule",
    "ScheduleDriver",
    "ScheduleRecord",
    "SkippedTest",
    "WindowedCUSUMRule",
    "episode_returns",
    "returns_change_test",
    "MIN_EFFECTIVE_SAMPLE_SIZE",
    "NSDSchedule",
    "BootstrapTestResult",
    "ChangeTestResult",
    "change_test",
    "check_supported_policy",
    "policy_distribution_params",
    "SquashingBijection",
    "SupportedPolicy",
    "WindowedCUSUM",
    "arl0",
    "bootstrap_mean_test",
    "expected_delay",
    "log_d2_categorical",
    "log_d2_gaussian",
    "optimal_target_categorical",
    "optimal_target_gaussian",
    "threshold_for_arl0",
    "welch_statistic",
]
