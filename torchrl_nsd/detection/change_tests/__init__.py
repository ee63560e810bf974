"""The change tests of NSD-RL and its baseline, and the registry the detector picks them from.

* :func:`change_test` (:mod:`.nsd_rl`): NSD-RL's test Te of Eq. 10: per-decision
  importance-sampling estimates (Eq. 5-7) of the return of one Rényi-optimal target policy π_μ
  (Eq. 14-24) from both batches, compared by the bootstrap test;
* :func:`returns_change_test` (:mod:`.returns`): the baseline, the same two-sample test on the
  batches' plain returns, with no importance sampling;
* :func:`sentinel_change_test` (:mod:`.sentinel`): that test on the *sentinel* episodes only,
  the rows a policy frozen at arming acted in (exact size while the learner learns).
* :class:`ShortHorizonTest` (:mod:`.short_horizon`): NSD-RL's test on the return of the first H
  steps from the start distribution (Guo, Thomas & Brunskill, NIPS 2017), H chosen per test so
  that both batches keep an ESS floor: a test that keeps its sample while the policy learns.

A detector runs, at its test iterations, a callable with the signature of :func:`change_test`::

    test(policy, batch_new, params_new, batch_old, params_old, *, estimator, alpha,
         num_resamples, generator, action_key) -> ChangeTestResult

:func:`resolve_change_test` gives it by name (a key of :data:`CHANGE_TESTS`): ``"nsd_rl"`` is
:func:`change_test`; ``"returns"`` is :func:`returns_change_test` behind that signature (the
policies and their parameters are ignored, the keys are the estimator's); ``"sentinel"`` is
:func:`sentinel_test` (the same on the rows flagged under :data:`SENTINEL_KEY`); ``"short_horizon"`` is
``ShortHorizonTest()`` (its default grid and ESS floor).

>>> resolve_change_test("nsd_rl") is change_test, sorted(CHANGE_TESTS)
(True, ['nsd_rl', 'returns', 'sentinel', 'short_horizon'])
"""
from __future__ import annotations

from collections.abc import Callable

from .nsd_rl import BatchedChangeTestResult, ChangeTestResult, change_test, change_test_from_distributions
from .returns import returns_change_test
from .sentinel import SENTINEL_KEY, sentinel_change_test, sentinel_returns, sentinel_rows, sentinel_test
from .short_horizon import ShortHorizonResult, ShortHorizonTest

__all__ = [
    "BatchedChangeTestResult",
    "CHANGE_TESTS",
    "ChangeTestResult",
    "SENTINEL_KEY",
    "ShortHorizonResult",
    "ShortHorizonTest",
    "change_test",
    "change_test_from_distributions",
    "resolve_change_test",
    "returns_change_test",
    "sentinel_change_test",
    "sentinel_returns",
    "sentinel_rows",
    "sentinel_test",
]


def _returns_as_change_test(
    policy, batch_new, params_new, batch_old, params_old, *, estimator, alpha: float = 0.05,
    num_resamples: int = 1000, generator=None, action_key="action",
) -> ChangeTestResult:
    """:func:`returns_change_test` behind :func:`change_test`'s signature.

    The returns are read under the estimator's ``reward_key``, ``done_key`` and ``mask_key``;
    ``policy``, the parameters and ``action_key`` are unused.
    """
    return returns_change_test(
        batch_new, batch_old, alpha=alpha, num_resamples=num_resamples, generator=generator,
        reward_key=estimator.reward_key, done_key=estimator.done_key, mask_key=estimator.mask_key,
    )


CHANGE_TESTS: dict[str, Callable] = {
    "nsd_rl": change_test, "returns": _returns_as_change_test, "sentinel": sentinel_test,
    "short_horizon": ShortHorizonTest(),
}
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
