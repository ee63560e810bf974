"""The change tests a detector can run at its test iterations, by name or as a callable.

A change test has the signature of :func:`~torchrl_nsd.detection.change_test`::

    test(policy, batch_new, params_new, batch_old, params_old, *, estimator, alpha,
         num_resamples, generator, action_key) -> ChangeTestResult

* ``"nsd_rl"``: :func:`~torchrl_nsd.detection.change_test`, NSD-RL's test (Eq. 10): per-decision
  importance-sampling estimates of the return of one target policy π_μ on both batches;
* ``"returns"``: :func:`returns_test`, the plain two-sample bootstrap test of the batches'
  returns (:func:`~torchrl_nsd.detection.returns_change_test`), with no importance sampling:
  the policies and their parameters are ignored.

>>> resolve_change_test("nsd_rl") is change_test, resolve_change_test("returns") is returns_test
(True, True)
"""
from __future__ import annotations

from collections.abc import Callable

from .batch_comparison import ChangeTestResult, change_test
from .returns_test import returns_change_test

__all__ = ["CHANGE_TESTS", "resolve_change_test", "returns_test"]


def returns_test(
    policy, batch_new, params_new, batch_old, params_old, *, estimator, alpha: float = 0.05,
    num_resamples: int = 1000, generator=None, action_key="action",
) -> ChangeTestResult:
    """:func:`~torchrl_nsd.detection.returns_change_test` behind :func:`change_test`'s signature.

    The returns are read under the estimator's ``reward_key``, ``done_key`` and ``mask_key``;
    ``policy``, the parameters and ``action_key`` are unused.
    """
    return returns_change_test(
        batch_new, batch_old, alpha=alpha, num_resamples=num_resamples, generator=generator,
        reward_key=estimator.reward_key, done_key=estimator.done_key, mask_key=estimator.mask_key,
    )


CHANGE_TESTS: dict[str, Callable] = {"nsd_rl": change_test, "returns": returns_test}
"""The named change tests."""


def resolve_change_test(test) -> Callable:
    """The change test ``test`` names (a key of :data:`CHANGE_TESTS`), or ``test`` itself if callable."""
    if isinstance(test, str):
        if test not in CHANGE_TESTS:
            raise ValueError(f"test must be one of {sorted(CHANGE_TESTS)} or a callable, got {test!r}")
        return CHANGE_TESTS[test]
    if not callable(test):
        raise ValueError(f"test must be one of {sorted(CHANGE_TESTS)} or a callable, got {test!r}")
    return test
