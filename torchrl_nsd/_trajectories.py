"""Trajectory layout shared by the estimators and the losses.

A batch collected for NSD-RL and G(PO)MDP has shape ``[n_traj, T]``: row ``j`` holds one
trajectory that starts at ``t = 0`` (collect with ``reset_at_each_iter=True`` and
``frames_per_batch = n_envs * T``). Steps after the first ``done`` of a row belong to a
new, incomplete episode and are treated as padding; so are steps where TorchRL's
``("collector", "mask")`` is ``False``.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

__all__ = ["first_episode_mask", "valid_step_mask"]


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
    that entry exists. The result has shape ``td.batch_size``.
    """
    if td.batch_dims < 1:
        raise ValueError("expected a tensordict with a time dimension, got batch_size=[]")
    done = _squeeze_trailing(td.get(done_key), td.batch_dims)
    mask = first_episode_mask(done)
    extra = td.get(mask_key, None)
    if extra is not None:
        mask = mask & _squeeze_trailing(extra, td.batch_dims).to(torch.bool)
    return mask
