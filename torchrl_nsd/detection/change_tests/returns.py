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

from ..._trajectories import episode_returns
from ..._validation import check_choice, check_key, check_positive_int, check_probability
from ..bootstrap import bootstrap_mean_test, welch_statistic
from .nsd_rl import BatchedChangeTestResult, ChangeTestResult

__all__ = ["returns_change_test"]

_METHODS = ("bootstrap", "welch")


def _float64_returns(td: TensorDictBase, keys: list) -> torch.Tensor:
    """:func:`~torchrl_nsd._trajectories.episode_returns` of a ``[..., N, T]`` batch, summed in float64."""
    if isinstance(td, TensorDictBase) and td.batch_dims < 2:
        raise ValueError(f"expected a batch of shape [..., N, T], got batch_size={list(td.batch_size)}")
    return episode_returns(td, *keys, dtype=torch.float64)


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
        :class:`~torchrl_nsd.detection.change_tests.BatchedChangeTestResult` (tensors of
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
    keys = [check_key(name, key) for name, key in (("reward_key", reward_key), ("done_key", done_key),
                                                   ("mask_key", mask_key))]
    new, old = (_float64_returns(td, keys) for td in (batch_new, batch_old))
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
