"""Trajectory layout shared by the estimators and the losses.

A batch collected for NSD-RL and G(PO)MDP has shape ``[n_traj, T]``: row ``j`` holds one
trajectory that starts at ``t = 0`` (collect with ``reset_at_each_iter=True`` and
``frames_per_batch = n_envs * T``). Steps after the first ``done`` of a row belong to a
new, incomplete episode and are treated as padding; so are steps where TorchRL's
``("collector", "mask")`` is ``False``.

Other collector layouts (episodes spanning batches, flat single-env batches, ``trajs_per_batch``)
are brought to this one by :class:`~torchrl_nsd.estimators.EpisodeAssembler`: a padded
``[n_episodes, T_max]`` batch of complete episodes, whose :func:`batch_mean_return` is then the
mean return over complete episodes.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

__all__ = ["batch_mean_return", "episode_returns", "first_episode_mask", "mean_return", "trajectory_returns", "valid_step_mask"]


def _squeeze_trailing(x: torch.Tensor, batch_ndim: int) -> torch.Tensor:
    while x.ndim > batch_ndim:
        if x.shape[-1] != 1:
            raise ValueError(f"expected a trailing singleton dimension, got shape {tuple(x.shape)}")
        x = x.squeeze(-1)
    return x


def first_episode_mask(done: torch.Tensor) -> torch.Tensor:
    """Boolean mask of the steps up to and including the first ``done`` of each row.

    Args:
        done: boolean tensor of shape ``[..., T]`` (squeeze any trailing singleton
            dimension first: :func:`valid_step_mask` does).

    Returns:
        A boolean tensor of shape ``[..., T]``.

    Examples:
        >>> first_episode_mask(torch.tensor([[False, True, False], [False, False, False]]))
        tensor([[ True,  True, False],
                [ True,  True,  True]])
    """
    if not bool(done[..., :-1].any()):  # common case: a done at most at the last step
        return torch.ones(done.shape, dtype=torch.bool, device=done.device)
    done = done.to(torch.long)
    # a step is valid iff no done happened strictly before it
    return (done.cumsum(-1) - done) == 0


def valid_step_mask(
    td: TensorDictBase,
    done_key=("next", "done"),
    mask_key=("collector", "mask"),
) -> torch.Tensor:
    """Mask of the steps that belong to the first episode of each row of ``td``.

    Combines :func:`first_episode_mask` of ``td[done_key]`` with ``td[mask_key]`` when
    that entry exists (``mask_key=None``: no such mask). The result has shape ``td.batch_size``.
    """
    if td.batch_dims < 1:
        raise ValueError("expected a tensordict with a time dimension, got batch_size=[]")
    done = _squeeze_trailing(td.get(done_key), td.batch_dims)
    mask = first_episode_mask(done)
    extra = None if mask_key is None else td.get(mask_key, None)
    if extra is not None:
        mask = mask & _squeeze_trailing(extra, td.batch_dims).to(torch.bool)
    return mask


def trajectory_returns(reward: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Undiscounted return ``Σ_t r_{j,t}`` of each ``[..., N, T]`` trajectory over its valid steps.

    Steps where ``mask`` is False (padding, later episodes) count as zero, whatever they hold.

    Examples:
        >>> trajectory_returns(torch.tensor([[1.0, 2.0], [3.0, float("nan")]]), torch.tensor([[True, True], [True, False]]))
        tensor([3., 3.])
    """
    return torch.where(mask, reward, torch.zeros((), dtype=reward.dtype, device=reward.device)).sum(-1)


def mean_return(reward: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean undiscounted return of ``[..., N, T]`` trajectories: ``(1/N) Σ_j Σ_t r_{j,t}`` over valid steps.

    Steps where ``mask`` is False (padding, later episodes) count as zero, whatever they hold.

    Examples:
        >>> mean_return(torch.tensor([[1.0, 2.0], [3.0, float("nan")]]), torch.tensor([[True, True], [True, False]]))
        tensor(3.)
    """
    return trajectory_returns(reward, mask).mean(-1)


def episode_returns(
    td: TensorDictBase,
    reward_key=("next", "reward"),
    done_key=("next", "done"),
    mask_key=("collector", "mask"),
    *,
    dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """Undiscounted return of the first episode of each row of a ``[..., N, T]`` batch.

    The one per-trajectory return of the library: :func:`trajectory_returns` over
    :func:`valid_step_mask` (steps after a row's first ``done`` and steps where ``mask_key`` is
    False are padding and count as zero; a row with no valid step has return 0).

    Args:
        td: batch with rewards and dones (trailing singleton dimensions allowed).
        reward_key: where the rewards are stored.
        done_key: where the done flags are stored.
        mask_key: optional validity mask (used when present).
        dtype: the dtype the rewards are summed in (e.g. ``torch.float64``); ``None``: theirs.

    Returns:
        A tensor of shape ``td.batch_size[:-1]``.

    Raises:
        KeyError: ``reward_key`` or ``done_key`` is missing.
        ValueError: a reward is NaN or inf at a valid step.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"next": {"reward": torch.tensor([[1.0, 2.0, 4.0], [1.0, 1.0, 1.0]]),
        ...                           "done": torch.tensor([[False, True, False], [False, False, True]])}},
        ...                 batch_size=[2, 3])
        >>> episode_returns(td, dtype=torch.float64)
        tensor([3., 3.], dtype=torch.float64)
    """
    if not isinstance(td, TensorDictBase):
        raise ValueError(f"expected a TensorDict, got {type(td).__name__}")
    reward = td.get(reward_key, None)
    if reward is None:
        raise KeyError(f"reward_key {reward_key!r} not found in the tensordict")
    if td.get(done_key, None) is None:
        raise KeyError(f"done_key {done_key!r} not found in the tensordict")
    mask = valid_step_mask(td, done_key, mask_key)
    reward = _squeeze_trailing(reward, td.batch_dims)
    if dtype is not None:
        reward = reward.to(dtype)
    if not bool(torch.isfinite(reward[mask]).all()):
        raise ValueError(
            f"the batch's {reward_key!r} holds NaN or inf values in valid steps (a broken env?); "
            "NSD-RL needs finite rewards"
        )
    return trajectory_returns(reward, mask)


def batch_mean_return(
    td: TensorDictBase,
    reward_key=("next", "reward"),
    done_key=("next", "done"),
    mask_key=("collector", "mask"),
) -> float:
    """:func:`mean_return` of an ``[N, T]`` batch over each row's first episode; raises on NaN/inf there."""
    return float(episode_returns(td, reward_key, done_key, mask_key).mean(-1))
