"""Change detection for NSD-RL: the bootstrap test ``Te`` (Eq. 10), the windowed CUSUM
(Eq. 25-27), the Rényi-optimal target policy used for importance sampling (Eq. 14-24) and
the policy distributions they support (Gaussian, squashed Gaussian such as TanhNormal,
categorical: :func:`check_supported_policy`).

>>> from torchrl_nsd.detection import WindowedCUSUM, arl0, threshold_for_arl0
>>> threshold_for_arl0(5000, 0.05), arl0(3, 0.05)
(3, 8040.0)
"""
from __future__ import annotations

from .._trajectories import episode_returns
from .change_tests import (
    CHANGE_TESTS, ChangeTestResult, ShortHorizonResult, ShortHorizonTest, change_test, resolve_change_test,
    returns_change_test, sentinel_change_test,
)
from .policy_support import (
    SquashingBijection,
    SupportedPolicy,
    check_supported_policy,
    policy_distribution_params,
)
from .bootstrap import BootstrapTestResult, bootstrap_mean_test, welch_statistic
from .conformal import ConformalRule, ConformalSchedule, ConformalShiryaevRoberts, conformal_pvalue
from .cusum import WindowedCUSUM, arl0, expected_delay, threshold_for_arl0
from .protocol import DecisionRule, Schedule, ScheduleDriver
from .record import ScheduleRecord, SkippedTest
from .schedule import MIN_EFFECTIVE_SAMPLE_SIZE, NSDSchedule, WindowedCUSUMRule
from .streaming import ADWINDetector, CalibrationResult, PageHinkleyDetector, StreamingDetector
from .streaming_schedule import StreamingRule, StreamingSchedule
from .renyi import log_d2_categorical, log_d2_gaussian
from .target_policy import optimal_target_categorical, optimal_target_gaussian

__all__ = [
    "ADWINDetector",
    "BootstrapTestResult",
    "CHANGE_TESTS",
    "CalibrationResult",
    "ChangeTestResult",
    "ConformalRule",
    "ConformalSchedule",
    "ConformalShiryaevRoberts",
    "DecisionRule",
    "MIN_EFFECTIVE_SAMPLE_SIZE",
    "NSDSchedule",
    "PageHinkleyDetector",
    "Schedule",
    "ScheduleDriver",
    "ScheduleRecord",
    "ShortHorizonResult",
    "ShortHorizonTest",
    "SkippedTest",
    "SquashingBijection",
    "StreamingDetector",
    "StreamingRule",
    "StreamingSchedule",
    "SupportedPolicy",
    "WindowedCUSUM",
    "WindowedCUSUMRule",
    "arl0",
    "bootstrap_mean_test",
    "change_test",
    "check_supported_policy",
    "conformal_pvalue",
    "episode_returns",
    "expected_delay",
    "log_d2_categorical",
    "log_d2_gaussian",
    "optimal_target_categorical",
    "optimal_target_gaussian",
    "policy_distribution_params",
    "resolve_change_test",
    "returns_change_test",
    "sentinel_change_test",
    "threshold_for_arl0",
    "welch_statistic",
]
