"""The "plain test on the returns" baseline: NSD-RL's two-batch test without importance sampling.

:func:`~torchrl_nsd.detection.change_test` compares the per-decision importance-sampling
estimates of the return of one target policy π_μ from ``D_i`` and ``D_{i−k}`` (Eq. 10), so
that a difference between the batches can only come from the environment.
:func:`returns_change_test` applies the same two-sample test to the undiscounted returns of
the trajectories themselves: it also rejects when the *policy* changed between ``i − k`` and
``i`` (learning), which is what importance sampling is there to factor out. The return of a
row is the sum of its rewards over its first episode (:func:`~torchrl_nsd._trajectories.valid_step_mask`,
as everywhere in the library: steps after the first ``done`` and steps where
``("collector", "mask")`` is False are padding).
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from .._trajectories import trajectory_returns, valid_step_mask
from .._validation import check_choice, check_key, check_positive_int, check_probability
from .batch_comparison import BatchedChangeTestResult, ChangeTestResult
from .bootstrap import bootstrap_mean_test, welch_statistic

__all__ = ["episode_returns", "returns_change_test"]

_METHODS = ("bootstrap", "welch")


def episode_returns(
    td: TensorDictBase, *, reward_key=("next", "reward"), done_key=("next", "done"),
    mask_key=("collector", "mask"),
) -> torch.Tensor:
    """Undiscounted return of the first episode of each row of a ``[..., N, T]`` batch.

    Args:
        td: batch with rewards and dones (trailing singleton dimensions allowed).
        reward_key: where the rewards are stored.
        done_key: where the done flags are stored.
        mask_key: optional validity mask (used when present).

    Returns:
        A float64 tensor of shape ``td.batch_size[:-1]``. A row whose every step is masked
        out has return 0 (as in the per-decision IS estimator).

    >>> from tensordict import TensorDict
    >>> td = TensorDict({"next": {"reward": torch.tensor([[1.0, 2.0, 4.0], [1.0, 1.0, 1.0]]),
    ...                           "done": torch.tensor([[False, True, False], [False, False, True]])}},
    ...                 batch_size=[2, 3])
    >>> episode_returns(td)
    tensor([3., 3.], dtype=torch.float64)
    """
    if not isinstance(td, TensorDictBase):
        raise ValueError(f"expected a TensorDict, got {type(td).__name__}")
    if td.batch_dims < 2:
        raise ValueError(f"expected a batch of shape [..., N, T], got batch_size={list(td.batch_size)}")
    reward = td.get(check_key("reward_key", reward_key), None)
    if reward is None:
        raise KeyError(f"reward_key {reward_key!r} not found in the tensordict")
    if td.get(check_key("done_key", done_key), None) is None:
        raise KeyError(f"done_key {done_key!r} not found in the tensordict")
    while reward.ndim > td.batch_dims:
        if reward.shape[-1] != 1:
            raise ValueError(f"reward must have shape {list(td.batch_size)} (or a trailing 1), got {list(reward.shape)}")
        reward = reward.squeeze(-1)
    valid = valid_step_mask(td, done_key, check_key("mask_key", mask_key))
    returns = trajectory_returns(reward.to(torch.float64), valid)
    if not bool(returns.isfinite().all()):
        raise ValueError(f"entry {reward_key!r} contains NaN or inf values in valid steps")
    return returns


def _welch(new: torch.Tensor, old: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Welch's t statistic and two-sided p-value, ``scipy.stats.ttest_ind(equal_var=False)``.

    Degenerate samples (both variances 0) follow the bootstrap test's convention instead of
    scipy's NaN: ``t = 0, p = 1`` for equal means, ``t = ±inf, p = 0`` otherwise.
    """
    try:
        from scipy import stats
    except ImportError as err:  # pragma: no cover - scipy ships with the dev extra
        raise ImportError("method='welch' needs scipy: pip install scipy") from err
    shape = new.shape[:-1]
    statistic = welch_statistic(new, old).reshape(-1)
    new, old = new.reshape(-1, new.shape[-1]), old.reshape(-1, old.shape[-1])
    constant = (new.amax(-1) == new.amin(-1)) & (old.amax(-1) == old.amin(-1))
    regular = ~constant & statistic.isfinite()
    # degenerate tests: p = 1 for equal means (t = 0), 0 otherwise (t = ±inf)
    pvalue = (statistic == 0).to(torch.float64)
    if bool(regular.any()):  # scipy only on the regular tests (it warns and gives NaN on the others)
        res = stats.ttest_ind(new[regular].cpu().numpy(), old[regular].cpu().numpy(), axis=-1, equal_var=False)
        statistic[regular] = torch.as_tensor(res.statistic, dtype=torch.float64, device=statistic.device).reshape(-1)
        pvalue[regular] = torch.as_tensor(res.pvalue, dtype=torch.float64, device=pvalue.device).reshape(-1)
    statistic, pvalue = statistic.reshape(shape), pvalue.reshape(shape)
    return statistic, pvalue


def returns_change_test(
    batch_new: TensorDictBase,
    batch_old: TensorDictBase,
    *,
    alpha: float = 0.05,
    num_resamples: int = 1000,
    generator=None,
    method: str = "bootstrap",
    reward_key=("next", "reward"),
    done_key=("next", "done"),
    mask_key=("collector", "mask"),
) -> ChangeTestResult | BatchedChangeTestResult:
    """Two-sample test of equal mean returns between ``batch_new`` (``D_i``) and ``batch_old`` (``D_{i−k}``).

    The baseline of NSD-RL's :func:`~torchrl_nsd.detection.change_test` without importance
    sampling: the same :func:`~torchrl_nsd.detection.bootstrap_mean_test` (two-sided, ``k / B``
    p-value), or Welch's t-test, on the undiscounted first-episode returns of the rows.

    Args:
        batch_new: ``[..., N, T]`` batch of iteration i.
        batch_old: ``[..., N', T']`` batch of iteration i − k, with the same leading dimensions
            (each leading element is an independent test, e.g. one per seed).
        alpha: level of the test; reject iff ``pvalue <= alpha``.
        num_resamples: bootstrap resamples B (``method="bootstrap"``).
        generator: ``torch.Generator`` of the bootstrap, or one per test (see
            :func:`~torchrl_nsd.detection.bootstrap_mean_test`); unused by ``"welch"``.
        method: ``"bootstrap"`` (Efron & Tibshirani, as NSD-RL) or ``"welch"``
            (``scipy.stats.ttest_ind(equal_var=False)``, two-sided).
        reward_key: where the rewards are stored.
        done_key: where the done flags are stored.
        mask_key: optional validity mask (used when present).

    Returns:
        A :class:`~torchrl_nsd.detection.ChangeTestResult` for ``[N, T]`` batches, a
        :class:`~torchrl_nsd.detection.batch_comparison.BatchedChangeTestResult` (tensors of
        the leading shape) otherwise. ``estimate_*`` are the mean returns; ``ess_*`` are the
        numbers of trajectories ``N`` and ``N'`` (no importance weights).

    >>> from tensordict import TensorDict
    >>> def batch(mean, seed):
    ...     g = torch.Generator().manual_seed(seed)
    ...     reward = mean + torch.randn(50, 10, generator=g)
    ...     return TensorDict({"next": {"reward": reward, "done": torch.zeros(50, 10, dtype=torch.bool)}},
    ...                       batch_size=[50, 10])
    >>> res = returns_change_test(batch(1.0, 0), batch(0.0, 1), generator=torch.Generator().manual_seed(0))
    >>> res.reject, res.outcome, res.ess_new, round(res.estimate_new - res.estimate_old, 2)
    (True, 1, 50.0, 10.59)
    >>> returns_change_test(batch(0.0, 0), batch(0.0, 1), method="welch").reject
    False
    """
    alpha = check_probability("alpha", alpha)
    num_resamples = check_positive_int("num_resamples", num_resamples)
    check_choice("method", method, _METHODS)
    keys = {"reward_key": reward_key, "done_key": done_key, "mask_key": mask_key}
    new = episode_returns(batch_new, **keys)
    old = episode_returns(batch_old, **keys)
    if new.shape[:-1] != old.shape[:-1]:
        raise ValueError(
            "batch_new and batch_old must have the same leading dimensions, got batch sizes "
            f"{list(batch_new.batch_size)} and {list(batch_old.batch_size)}"
        )
    if method == "bootstrap":
        res = bootstrap_mean_test(new, old, alpha=alpha, num_resamples=num_resamples, generator=generator)
        statistic, pvalue = res.statistic, res.pvalue
    else:
        if min(new.shape[-1], old.shape[-1]) < 2:
            raise ValueError("each batch needs at least 2 trajectories")
        statistic, pvalue = _welch(new, old)
    shape = statistic.shape
    result = BatchedChangeTestResult(
        reject=pvalue <= alpha,
        statistic=statistic,
        pvalue=pvalue,
        estimate_new=new.mean(-1),
        estimate_old=old.mean(-1),
        ess_new=torch.full(shape, float(new.shape[-1]), dtype=torch.float64, device=new.device),
        ess_old=torch.full(shape, float(old.shape[-1]), dtype=torch.float64, device=old.device),
    )
    return result[0] if new.dim() == 1 else result
