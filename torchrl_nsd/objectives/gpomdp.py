"""G(PO)MDP policy-gradient loss with the average discounted reward baseline.

G(PO)MDP (Baxter & Bartlett, 2001) is the learning algorithm of both the non-adaptive
baseline and PG-NSD-RL in "Model-Free Non-Stationarity Detection and Adaptation in RL"
(Sections 2.1 and 6). It refines REINFORCE by crediting the reward at time ``t`` only to
the actions taken up to ``t``, and is paired with the average discounted reward baseline.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams, is_tensor_collection
from tensordict.nn import (
    CompositeDistribution,
    ProbabilisticTensorDictSequential,
    dispatch,
)
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import _maybe_get_or_select, _sum_td_features

from torchrl_nsd._trajectories import _squeeze_trailing, valid_step_mask
from torchrl_nsd._validation import check_bool, check_choice, check_positive_real

__all__ = ["GPOMDPLoss", "gpomdp_surrogate", "gpomdp_weights", "reverse_cumsum"]

_BASELINES = (None, "average", "leave_one_out")
_REDUCTIONS = ("mean", "sum", "none")


def reverse_cumsum(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Undiscounted reward-to-go ``y_t = sum_{t' >= t} x_t'`` along ``dim``.

    The G(PO)MDP loss applies it to rewards already discounted from the trajectory start
    (``x_t = gamma^t r_t``). TorchRL's :func:`~torchrl.objectives.value.functional.reward2go`
    with ``gamma=1`` computes the same sum through an ``O(T^2)`` convolution over
    split-and-padded episodes, so the plain flip-cumsum is used here.

    Args:
        x: tensor to sum.
        dim: dimension along which to sum (the time dimension). Defaults to ``-1``.

    Returns:
        A tensor of the shape of ``x``.

    Examples:
        >>> reverse_cumsum(torch.tensor([[1.0, 2.0, 3.0]]))
        tensor([[6., 5., 3.]])
    """
    return x.flip(dim).cumsum(dim).flip(dim)


def _discount(reward: torch.Tensor, gamma: float | torch.Tensor) -> torch.Tensor:
    """``γ^t r_t``, with ``t`` counted from the start of the trajectory (the last dimension)."""
    t = torch.arange(reward.shape[-1], device=reward.device, dtype=reward.dtype)
    return reward * torch.as_tensor(gamma, device=reward.device).to(reward) ** t


def gpomdp_weights(
    reward: torch.Tensor, mask: torch.Tensor, gamma: float | torch.Tensor, baseline: str | None = "average"
) -> torch.Tensor:
    """The weight of ``log π(a_{j,t}|s_{j,t})`` in the G(PO)MDP estimator (Eq. 2), ``[..., N, T]``.

    ``w_{j,t} = Σ_{t' = t}^{T-1} (x_{j,t'} − b_{t'})`` with ``x_{j,t} = γ^t r_{j,t}`` and the
    average discounted reward baseline ``b_t = (1/N) Σ_j x_{j,t}`` over all ``N`` trajectories
    (``"leave_one_out"``: each trajectory's own term left out, ``b_t`` over the other
    ``N − 1``; ``None``: no baseline).

    A trajectory that ends before ``T`` sits in an absorbing state with zero reward up to
    the horizon: ``x = 0`` there, yet it counts in ``N`` and its ``−b_t`` terms keep
    counting, which keeps the estimate unbiased (see :class:`GPOMDPLoss`). Rows with no
    valid step are not trajectories (not in ``N``, weights ``0``). Leading dimensions are
    independent batches (e.g. seeds); the trajectories are dimension ``-2``.

    Args:
        reward: rewards ``r_{j,t}``, ``[..., N, T]``; values at padding are ignored.
        mask: boolean validity mask of the same shape (``False`` = padding).
        gamma: discount factor ``γ``.
        baseline: ``"average"`` (default), ``"leave_one_out"`` or ``None``.

    Returns:
        A tensor of the shape of ``reward``.

    Examples:
        >>> r = torch.tensor([[1.0, 1.0], [0.0, 1.0]])
        >>> gpomdp_weights(r, torch.ones(2, 2, dtype=torch.bool), gamma=0.5)
        tensor([[ 0.5000,  0.0000],
                [-0.5000,  0.0000]])
        >>> # a constant alive reward: row 1 terminates after t=0, so surviving is credited
        >>> alive = torch.tensor([[True, True], [True, False]])
        >>> gpomdp_weights(torch.ones(2, 2), alive, gamma=1.0)
        tensor([[ 0.5000,  0.5000],
                [-0.5000, -0.5000]])
    """
    # Eq. 2 with the G(PO)MDP g(tau_j); x_{j,t} = gamma^t r_{j,t}, zero in the absorbing state
    x = _discount(torch.where(mask, reward, torch.zeros_like(reward)), gamma)
    if baseline is not None:
        counted = mask.any(-1, keepdim=True)  # [..., N, 1]: rows holding a trajectory
        n_traj = counted.sum(-2, keepdim=True)  # N of Eq. 2, shape [..., 1, 1]
        b = x.sum(-2, keepdim=True) / n_traj.clamp_min(1)  # average discounted reward baseline
        # -b_t counts at every t < T for every trajectory, terminated or not
        centred = torch.where(counted, x - b, torch.zeros_like(x))
        if baseline == "leave_one_out":
            # x - (N b - x) / (N - 1) = N / (N - 1) (x - b)
            scale = n_traj / (n_traj - 1).clamp_min(1)
            centred = centred * torch.where(n_traj > 1, scale, torch.ones_like(scale))
        x = centred
    return reverse_cumsum(x)


def gpomdp_surrogate(
    log_prob: torch.Tensor, reward: torch.Tensor, mask: torch.Tensor, gamma: float | torch.Tensor,
    baseline: str | None = "average",
) -> torch.Tensor:
    """Per-trajectory G(PO)MDP surrogate loss ``-Σ_t w_{j,t} log π(a_{j,t}|s_{j,t})``, ``[..., N]``.

    Its mean over the trajectories (the ``1/N`` of Eq. 2) has gradient ``-∇̂_N J``. The
    weights :func:`gpomdp_weights` are detached, and only valid steps (``mask`` True)
    contribute: padding is selected out, not multiplied by zero, because log-probabilities
    there may be non-finite. Leading dimensions are independent batches (e.g. seeds).

    Args:
        log_prob: ``log π(a_{j,t}|s_{j,t})`` under the current parameters, ``[..., N, T]``.
        reward, mask, gamma, baseline: as in :func:`gpomdp_weights`.

    Returns:
        A tensor of shape ``[..., N]``.

    Examples:
        >>> log_prob = torch.zeros(2, 2, requires_grad=True)
        >>> alive = torch.tensor([[True, True], [True, False]])
        >>> loss = gpomdp_surrogate(log_prob, torch.ones(2, 2), alive, gamma=1.0)
        >>> loss.mean().backward()
        >>> log_prob.grad
        tensor([[-0.2500, -0.2500],
                [ 0.2500,  0.0000]])
    """
    weight = gpomdp_weights(reward, mask, gamma, baseline).detach()
    return torch.where(mask, -log_prob * weight, torch.zeros_like(log_prob)).sum(-1)


def _sum_event(x: torch.Tensor, batch_dims: int) -> torch.Tensor:
    """Sums the dimensions of ``x`` beyond the first ``batch_dims``."""
    if x.ndim <= batch_dims:
        return x
    return x.reshape(*x.shape[:batch_dims], -1).sum(-1)


class GPOMDPLoss(LossModule):
    """G(PO)MDP loss: minimising it ascends the expected discounted return ``J``.

    The input is a batch of shape ``[N, T]`` whose row ``j`` is one trajectory started at
    ``t = 0`` (see :mod:`torchrl_nsd._trajectories`: steps after the first ``done`` are
    padding, and so are the steps where a mask that TorchRL's
    :attr:`~torchrl.objectives.LossModule.loss_mask_key` finds is ``False``: by default
    (``"auto"``) ``("collector", "mask")`` and ``"shifted_valid"``; set ``loss.loss_mask_key``
    to one key, or to ``None`` to use no mask). With the discounted
    rewards ``x_{j,t} = gamma^t r_{j,t}`` (exact ``gamma^t`` from the trajectory start) and
    the baseline ``b_t``, the G(PO)MDP estimate of the policy gradient (Eq. 2 of the
    paper, Baxter & Bartlett 2001) over the horizon ``T`` is::

        g = 1/N sum_j sum_{t<T} (sum_{t' <= t, valid} grad log pi(a_{j,t'} | s_{j,t'})) (x_{j,t} - b_t)

    and the loss is its surrogate (:func:`gpomdp_surrogate`), whose gradient is ``-g``::

        loss_objective = -1/N sum_j sum_{t valid} log pi(a_{j,t}|s_{j,t}) sum_{t<=t'<T} (x_{j,t'} - b_t')

    The log-probabilities are recomputed under the current actor parameters from the
    stored actions (never re-sampled) and count at valid steps only; the behaviour
    log-prob that the collector stores is not read.

    Baselines:
        - ``"average"``: the average discounted reward baseline of the paper,
          ``b_t = 1/N sum_j x_{j,t}`` over all ``N`` trajectories. Because ``b_t``
          contains sample ``j`` itself, the estimate has expectation ``(1 - 1/N) grad J``:
          the usual small shrinkage of a batch-mean baseline.
        - ``"leave_one_out"``: ``b_t`` averages the other ``N - 1`` trajectories only,
          which makes the estimate exactly unbiased; it equals ``"average"`` rescaled by
          ``N / (N - 1)``.
        - ``None``: no baseline (``b_t = 0``), unbiased.

        Rows that end before ``T`` (e.g. CartPole) are finished trajectories of the
        finite-horizon MDP, in an absorbing state with zero reward until ``T``: their
        ``x_{j,t}`` is 0 after the end, they still count in ``N`` and in ``b_t``, and their
        ``-b_t`` terms keep counting up to ``T``. This keeps the estimate unbiased: the
        baseline term of row ``j`` is ``sum_t S_{j,t} b_t``, ``S_{j,t}`` the score summed
        over the steps taken up to ``t``; each score has zero mean given the history before
        it (whether a step is taken depends on the past only) and the leave-one-out
        ``b_t`` is independent of row ``j``. Dropping ``-b_t`` after a row's end would
        multiply it by ``1[t <= end_j]``, which depends on later actions: a bias that, with
        a constant alive reward, cancels every reward and zeroes the gradient.

    Args:
        actor_network (ProbabilisticTensorDictSequential): the policy; it must expose
            ``get_dist`` (e.g. a :class:`~torchrl.modules.ProbabilisticActor`).

    Keyword Args:
        gamma (float): discount factor in ``[0, 1]``. Defaults to ``0.99`` (Table 3).
        baseline (str or None): ``"average"`` (default), ``"leave_one_out"`` or ``None``.
        reduction (str, optional): how the per-trajectory terms are combined:
            ``"mean"`` (default, the ``1/N`` of Eq. 2, ``N`` counting rows with at least
            one valid step, as the baseline does), ``"sum"``, or ``"none"`` (one value per trajectory, shape
            ``[N]``).
        functional (bool): whether the actor is functionalised, as in TorchRL's losses.
            Defaults to ``True``.

    The output holds ``"loss_objective"`` (the only ``loss*`` entry, so TorchRL's
    optimisation steppers add nothing else to the objective) and the detached
    diagnostics ``"mean_return"`` (undiscounted), ``"mean_discounted_return"``,
    ``"mean_episode_length"`` and ``"entropy"`` (per valid step; a Monte Carlo estimate
    ``-log pi(a|s)`` when the distribution has no closed-form entropy).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import NormalParamExtractor, ProbabilisticActor
        >>> net = torch.nn.Sequential(torch.nn.Linear(3, 2), NormalParamExtractor())
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=torch.distributions.Normal)
        >>> loss = GPOMDPLoss(actor, gamma=0.99)
        >>> N, T = 4, 5
        >>> data = TensorDict({
        ...     "observation": torch.randn(N, T, 3),
        ...     "action": torch.randn(N, T, 1),
        ...     "next": {"reward": torch.randn(N, T, 1),
        ...              "done": torch.zeros(N, T, 1, dtype=torch.bool)},
        ... }, [N, T])
        >>> out = loss(data)
        >>> out["loss_objective"].backward()
        >>> sorted(out.keys())
        ['entropy', 'loss_objective', 'mean_discounted_return', 'mean_episode_length', 'mean_return']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys, set with ``set_keys(name=key)``.

        As in :class:`~torchrl.objectives.ReinforceLoss`, ``reward``, ``done`` and ``terminated``
        are leaf names read under ``"next"``: after ``set_keys(reward="my_r")`` the loss reads
        ``("next", "my_r")``. The padding mask is not one of these keys: it is TorchRL's
        :attr:`~torchrl.objectives.LossModule.loss_mask_key` (see :class:`GPOMDPLoss`).

        Attributes:
            action (NestedKey): the stored action, scored under the current policy.
                Defaults to ``"action"``.
            reward (NestedKey): the reward of each step, read under ``"next"``. Defaults to ``"reward"``.
            done (NestedKey): end of an episode, read under ``"next"``; the first ``done`` of a
                row closes its trajectory. Defaults to ``"done"``.
            terminated (NestedKey): accepted for symmetry with TorchRL's losses but not
                read: G(PO)MDP does not bootstrap, so termination and truncation both
                end the Monte Carlo return. Defaults to ``"terminated"``.
            step_count (NestedKey): optional per-step counter (torchrl's ``StepCounter``);
                when present, a row whose first step is not an episode start is refused.
                Defaults to ``"step_count"``.
        """

        action: NestedKey = "action"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        step_count: NestedKey = "step_count"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = None
    _schedulable_buffers = frozenset({"gamma"})
    out_keys = [
        "loss_objective",
        "mean_return",
        "mean_discounted_return",
        "mean_episode_length",
        "entropy",
    ]

    actor_network: ProbabilisticTensorDictSequential
    actor_network_params: TensorDictParams | None
    target_actor_network_params: TensorDictParams | None

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        *,
        gamma: float = 0.99,
        baseline: str | None = "average",
        reduction: str | None = None,
        functional: bool = True,
    ) -> None:
        if not callable(getattr(actor_network, "get_dist", None)):
            raise ValueError(
                "actor_network must expose get_dist() (e.g. a torchrl ProbabilisticActor); "
                f"got {type(actor_network).__name__}, which has no distribution"
            )
        gamma = check_positive_real("gamma", gamma, allow_zero=True)
        if gamma > 1.0:
            raise ValueError(f"gamma must be a number in [0, 1], got {gamma!r}")
        if baseline is not None:
            check_choice("baseline", baseline, _BASELINES[1:])
        self._functional = check_bool("functional", functional)
        super().__init__()
        self.baseline = baseline
        reduction = "mean" if reduction is None else reduction
        self.reduction = check_choice("reduction", reduction, _REDUCTIONS)
        self.register_buffer("gamma", torch.tensor(gamma, dtype=torch.float64))
        self._in_keys = None
        if functional:
            self.convert_to_functional(actor_network, "actor_network", create_target_params=False)
        else:
            self.actor_network = actor_network

    @property
    def functional(self) -> bool:
        return self._functional

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # no value estimator: only the in_keys depend on the tensor keys
        self._in_keys = None

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            keys = [self.tensor_keys.action, self._next_key("reward"), self._next_key("done")]
            keys += [key for key in self.actor_network.in_keys if key not in keys]
            self._in_keys = keys
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    def _next_key(self, name: str) -> NestedKey:
        """``("next", leaf)`` for the leaf name ``tensor_keys.<name>`` (TorchRL's convention)."""
        return unravel_key(("next", getattr(self.tensor_keys, name)))

    def _valid_steps(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The ``[N, T]`` steps of each row's first episode, and-ed with every mask that
        :attr:`loss_mask_key` finds (``"auto"``: TorchRL's ``("collector", "mask")`` and
        ``"shifted_valid"``; ``None``: none)."""
        mask = valid_step_mask(tensordict, self._next_key("done"), None)
        for key in self._loss_mask_keys():
            extra = tensordict.get(key, None)
            if extra is not None:
                mask = mask & _squeeze_trailing(extra, tensordict.batch_dims).to(torch.bool)
        return mask

    def _log_prob(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Log-prob of the stored actions and entropy under the current actor, ``[N, T]``."""
        params = self.actor_network_params if self.functional else None
        ctx = (
            params.to_module(self.actor_network, preserve_module_state=False)
            if params is not None
            else contextlib.nullcontext()
        )
        with ctx:
            dist = self.actor_network.get_dist(tensordict)
        if isinstance(dist, CompositeDistribution):
            action = tensordict
        else:
            action = _maybe_get_or_select(tensordict, self.tensor_keys.action)
        log_prob = dist.log_prob(action)
        if is_tensor_collection(log_prob):
            log_prob = _sum_td_features(log_prob)
        try:
            entropy = dist.entropy().detach()
            if is_tensor_collection(entropy):
                entropy = _sum_td_features(entropy)
        except NotImplementedError:
            entropy = -log_prob.detach()  # Monte Carlo estimate: E_pi[-log pi]
        # factorised action components (e.g. torch Normal over [..., d]) add up
        batch_dims = tensordict.batch_dims
        return _sum_event(log_prob, batch_dims), _sum_event(entropy, batch_dims)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes the G(PO)MDP surrogate loss and the batch diagnostics.

        Args:
            tensordict: batch of shape ``[N, T]`` (trajectories x time).

        Returns:
            A tensordict with empty batch size holding ``"loss_objective"`` and the
            detached diagnostics.
        """
        if tensordict.batch_dims != 2:
            raise ValueError(
                "GPOMDPLoss expects a batch of shape [N, T] (trajectories x time, each row "
                f"starting at t=0), got batch_size={list(tensordict.batch_size)}; reshape "
                "a flat collector batch to [n_envs, T]"
            )
        first = tensordict.get(self.tensor_keys.step_count, None)
        if first is not None and bool((first[:, 0] != 0).any()):
            raise ValueError(
                "GPOMDPLoss needs every row to start an episode (Eq. 2 discounts by γ^t from the start), "
                f"but {int((first[:, 0] != 0).sum())} rows start mid-episode (step_count > 0): collect with "
                "Collector(..., reset_at_each_iter=True, frames_per_batch=n_envs * horizon)"
            )
        mask = self._valid_steps(tensordict)
        if mask.shape != tensordict.batch_size:
            raise ValueError(
                f"valid_step_mask returned shape {list(mask.shape)} for a batch of shape "
                f"{list(tensordict.batch_size)}"
            )
        reward = _squeeze_trailing(tensordict.get(self._next_key("reward")), 2)
        reward = torch.where(mask, reward, torch.zeros_like(reward))
        x = _discount(reward, self.gamma)  # x_{j,t} = gamma^t r_{j,t} (diagnostics)

        log_prob, entropy = self._log_prob(tensordict)
        # -sum_t w_{j,t} log pi(a_{j,t}|s_{j,t}): the per-trajectory surrogate of Eq. 2
        per_traj = gpomdp_surrogate(log_prob, reward, mask, self.gamma, self.baseline)  # [N]
        row_valid = mask.any(-1)
        if self.reduction == "none":
            loss = per_traj
        else:
            loss = self._reduce_loss(per_traj, mask=row_valid)  # 1/N of Eq. 2 for "mean"

        n_traj = row_valid.sum().clamp_min(1)
        n_valid = mask.sum().clamp_min(1)
        td_out = TensorDict(
            {
                "loss_objective": loss,
                "mean_return": reward.sum() / n_traj,
                "mean_discounted_return": x.sum() / n_traj,
                "mean_episode_length": mask.sum().to(reward.dtype) / n_traj,
                "entropy": torch.where(mask, entropy, torch.zeros_like(entropy)).sum() / n_valid,
            },
            batch_size=[],
        )
        for key in ("mean_return", "mean_discounted_return", "mean_episode_length", "entropy"):
            td_out.set(key, td_out.get(key).detach())
        self._clear_weakrefs(
            tensordict, td_out, "actor_network_params", "target_actor_network_params"
        )
        return td_out
