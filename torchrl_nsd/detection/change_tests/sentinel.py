"""The sentinel test: the plain returns test on the episodes of a frozen reference policy.

While the policy learns, neither the plain returns test (the returns move with the learning) nor
NSD-RL (Eq. 10: the importance weights between θ_i and θ_{i−k} collapse over a 200-step horizon,
Chatterjee & Diaconis, arXiv:1511.01437) is a usable two-sample test. *Sentinel episodes* keep one
that is exact whatever the learner does: a share ε of the envs act with a copy of the policy
frozen before the first batch of an arming or of a 2k window (the defensive mixture of Owen,
*Monte Carlo theory, methods and examples*, §9.11, with its reference component kept apart). Under
H0 (the environment did not change) the sentinel episodes of ``D_i`` and of ``D_{i−k}`` are i.i.d.
draws of one trajectory distribution, so the two-sample bootstrap test of their returns
(:func:`~torchrl_nsd.detection.returns_change_test`) has its nominal size, and, the batches of one
2k window being disjoint, the windowed CUSUM's ARL0 (Eq. 27) holds as for i.i.d. tests. Measured
on ``pendulum-learning-fast`` (``docs/benchmark/sentinel.md``, 48 seeds, ε = 10 %): 4.3 % rejections
of 3360 no-change tests at α = 5 %, the paper's ramp detected within 20 iterations in 47 of 48 runs.

The rows of a batch that a sentinel acted in carry ``True`` under ``sentinel_key`` (per step, as
:class:`~torchrl_nsd.collectors.sentinel.SentinelPolicy` writes it; a row is a sentinel episode
when its first step is); the learner must leave those rows out of its loss (they are not
on-policy for it).

>>> import torch
>>> from tensordict import TensorDict
>>> reward = torch.tensor([[1.0, 1.0], [5.0, 5.0], [2.0, 2.0], [9.0, 9.0]])
>>> td = TensorDict({"next": {"reward": reward, "done": torch.tensor([[False, True]] * 4)},
...                  "sentinel": torch.tensor([[True, True], [False, False], [True, True], [False, False]])},
...                 batch_size=[4, 2])
>>> sentinel_returns(td)
tensor([2., 4.], dtype=torch.float64)
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from ..._trajectories import episode_returns
from ..._validation import check_key
from .nsd_rl import ChangeTestResult
from .returns import returns_change_test

__all__ = ["SENTINEL_KEY", "sentinel_change_test", "sentinel_returns", "sentinel_rows", "sentinel_test"]

SENTINEL_KEY = "sentinel"
"""Where a batch says, per step, whether the frozen reference policy acted."""


def sentinel_rows(td: TensorDictBase, sentinel_key=SENTINEL_KEY) -> torch.Tensor:
    """The ``[N]`` boolean mask of the rows of an ``[N, T]`` batch that are sentinel episodes (their first step)."""
    if not isinstance(td, TensorDictBase) or td.batch_dims != 2:
        raise ValueError(f"expected an [N, T] TensorDict, got {type(td).__name__} "
                         f"{list(getattr(td, 'batch_size', []))}")
    flag = td.get(check_key("sentinel_key", sentinel_key), None)
    if flag is None:
        raise KeyError(f"sentinel_key {sentinel_key!r} not found in the batch: was it collected with a SentinelPolicy?")
    while flag.ndim > 2:
        flag = flag.squeeze(-1)
    return flag[:, 0].to(torch.bool)


def _sentinel_part(td: TensorDictBase, sentinel_key) -> TensorDictBase:
    return td[sentinel_rows(td, sentinel_key)]


def sentinel_returns(td: TensorDictBase, *, sentinel_key=SENTINEL_KEY, reward_key=("next", "reward"),
                     done_key=("next", "done"), mask_key=("collector", "mask")) -> torch.Tensor:
    """The float64 returns (first episode of each row) of the sentinel rows of an ``[N, T]`` batch."""
    part = _sentinel_part(td, sentinel_key)
    return episode_returns(part, reward_key, done_key, mask_key, dtype=torch.float64)


def sentinel_change_test(
    batch_new: TensorDictBase, batch_old: TensorDictBase, *, alpha: float = 0.05, num_resamples: int = 1000,
    generator=None, method: str = "bootstrap", sentinel_key=SENTINEL_KEY, reward_key=("next", "reward"),
    done_key=("next", "done"), mask_key=("collector", "mask"),
) -> ChangeTestResult:
    """:func:`~torchrl_nsd.detection.returns_change_test` on the sentinel rows of two ``[N, T]`` batches.

    ``ess_new`` / ``ess_old`` are the numbers of sentinel episodes; with fewer than 2 on a side
    nothing is tested (``reject=False``, ``pvalue=1``, NaN estimates where a side is empty):
    the schedule counts such a test as degenerate
    (:data:`~torchrl_nsd.detection.MIN_EFFECTIVE_SAMPLE_SIZE`).

    >>> import torch
    >>> from tensordict import TensorDict
    >>> def batch(sentinel_mean, learner_mean, seed):
    ...     g = torch.Generator().manual_seed(seed)
    ...     mean = torch.tensor([sentinel_mean] * 20 + [learner_mean] * 20).unsqueeze(-1)
    ...     return TensorDict({"next": {"reward": mean + torch.randn(40, 5, generator=g),
    ...                                 "done": torch.zeros(40, 5, dtype=torch.bool)},
    ...                        "sentinel": (torch.arange(40) < 20).unsqueeze(-1).expand(40, 5)}, batch_size=[40, 5])
    >>> g = torch.Generator().manual_seed(0)
    >>> sentinel_change_test(batch(0.0, 3.0, 1), batch(0.0, 0.0, 2), generator=g).reject  # the learner moved
    False
    >>> res = sentinel_change_test(batch(1.0, 0.0, 1), batch(0.0, 0.0, 2), generator=g)  # the environment did
    >>> res.reject, res.ess_new
    (True, 20.0)
    """
    keys = {"reward_key": reward_key, "done_key": done_key, "mask_key": mask_key}
    new, old = _sentinel_part(batch_new, sentinel_key), _sentinel_part(batch_old, sentinel_key)
    n_new, n_old = new.batch_size[0], old.batch_size[0]
    if min(n_new, n_old) < 2:
        def est(part):
            return float(sentinel_returns(part, sentinel_key=sentinel_key, **keys).mean()) if part.batch_size[0] \
                else math.nan
        return ChangeTestResult(reject=False, statistic=0.0, pvalue=1.0, estimate_new=est(batch_new),
                                estimate_old=est(batch_old), ess_new=float(n_new), ess_old=float(n_old))
    return returns_change_test(new, old, alpha=alpha, num_resamples=num_resamples, generator=generator,
                               method=method, **keys)


def sentinel_test(
    policy, batch_new, params_new, batch_old, params_old, *, estimator, alpha: float = 0.05,
    num_resamples: int = 1000, generator=None, action_key="action",
) -> ChangeTestResult:
    """:func:`sentinel_change_test` behind :func:`~torchrl_nsd.detection.change_test`'s signature (``test="sentinel"``).

    The returns are read under the estimator's keys, the flags under :data:`SENTINEL_KEY`;
    ``policy``, the parameters and ``action_key`` are unused (the sentinel episodes need no
    importance weights).
    """
    return sentinel_change_test(
        batch_new, batch_old, alpha=alpha, num_resamples=num_resamples, generator=generator,
        reward_key=estimator.reward_key, done_key=estimator.done_key, mask_key=estimator.mask_key,
    )


sentinel_test.batch_keys = (SENTINEL_KEY,)  # what the detector must keep of each batch for this test
