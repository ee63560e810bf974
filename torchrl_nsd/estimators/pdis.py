"""Per-decision importance sampling (PDIS) of the undiscounted return (paper Eq. 5-7).

NSD-RL compares the expected undiscounted return ``J̄(π_μ)`` of one target policy
estimated from the batches of two iterations (Eq. 5, 6). Per-decision IS weights the
reward of step ``t`` only by the likelihood ratio of the actions up to ``t`` (Sec. 2.2):

    PDIS_j = Σ_t (Π_{t'≤t} π_μ(a_t'|s_t') / π_b(a_t'|s_t')) r_t,

and ``Ĵ = mean_j PDIS_j`` (Eq. 7). It is unbiased and has lower variance than weighting
the whole return by the full-trajectory ratio.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_nsd._keys import KeyedMixin, key_property
from torchrl_nsd._trajectories import valid_step_mask

__all__ = ["PerDecisionISEstimator"]


def _step_values(td: TensorDictBase, key, name: str) -> torch.Tensor:
    """``td[key]`` with shape ``td.batch_size`` (trailing singleton dims squeezed)."""
    value = td.get(key, None)
    if value is None:
        raise KeyError(f"{name} {key!r} not found in the tensordict (keys: {list(td.keys(True))})")
    while value.ndim > td.batch_dims:
        if value.shape[-1] != 1:
            raise ValueError(
                f"{name} {key!r} must have shape {tuple(td.batch_size)} (optionally with a "
                f"trailing singleton dim), got {tuple(value.shape)}; sum per-dimension "
                "log-probabilities over the action dimensions first"
            )
        value = value.squeeze(-1)
    return value


def _weighted_sum(cum: torch.Tensor, reward: torch.Tensor) -> torch.Tensor:
    """``Σ_t exp(cum_t) r_t`` over the last dim, stable: inf only when the sum itself overflows.

    The terms with ``r_t != 0`` are rescaled by their largest log-weight ``M``:
    ``Σ_t exp(cum_t) r_t = ± exp(M + log|S|)`` with ``S = Σ_t exp(cum_t - M) r_t``, whose
    terms are bounded by ``|r_t|``. Terms with ``r_t = 0`` (padding included) are masked
    out before the exponential, so a huge weight on a zero reward neither overflows nor
    sets the scale. A row without any such term sums to 0.
    """
    z = cum.masked_fill(reward == 0, float("-inf"))
    top = z.amax(dim=-1, keepdim=True)
    top = top.masked_fill(top == float("-inf"), 0.0)  # no term: every exp below is 0
    total = z.sub_(top).exp_().mul_(reward).sum(dim=-1)
    # ±exp(M + log|S|): exp(-inf) = 0 when S == 0; overflows only with the sum itself
    return total.sign() * total.abs().log_().add_(top.squeeze(-1)).exp_()


class PerDecisionISEstimator(KeyedMixin, TensorDictModuleBase):
    """Per-decision IS estimate of a target policy's undiscounted return (Eq. 5-7).

    Reads a ``[..., n_traj, T]`` batch in the layout of :mod:`torchrl_nsd._trajectories`
    (one trajectory per row starting at ``t = 0``; steps after the first ``done`` or with
    ``("collector", "mask")`` False are padding, with log-ratio 0 and reward 0).
    Everything is computed in float64 and in log space: the cumulative log-ratios are
    exponentiated only together with the rewards, so a product of large ratios gives
    ``inf`` only when the PDIS value itself overflows, never NaN. A target log-prob of
    ``-inf`` (an action the target never takes) is allowed and gives weight 0.

    The entries read and written are renamed with :meth:`set_keys`, as in TorchRL's losses
    (see :class:`_AcceptedKeys`; ``reward`` and ``done`` are leaf names read under ``"next"``).
    :attr:`reward_key`, :attr:`done_key`, ... are the full keys in use.

    Keyword Args:
        target_log_prob_key, behaviour_log_prob_key, reward_key, done_key, mask_key, out_key,
        log_weight_key: full nested keys, kept for compatibility: ``reward_key=("next", "r")``
            is ``set_keys(reward="r")``. ``None`` (the default) keeps :class:`_AcceptedKeys`'s.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({
        ...     "target_log_prob": torch.log(torch.tensor([[2.0, 0.5]])),
        ...     "action_log_prob": torch.zeros(1, 2),
        ...     "next": {"reward": torch.ones(1, 2, 1),
        ...              "done": torch.zeros(1, 2, 1, dtype=torch.bool)},
        ... }, batch_size=[1, 2])
        >>> est = PerDecisionISEstimator()
        >>> est(td)["pdis_return"]  # 2·1 + (2·0.5)·1
        tensor([3.])
        >>> est.estimate(td)
        tensor(3.)
        >>> td["next", "r"] = td["next"].pop("reward")
        >>> est.set_keys(reward="r")
        >>> est.reward_key, est(td)["pdis_return"]
        (('next', 'r'), tensor([3.]))
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys, set with ``set_keys(name=key)``.

        Attributes:
            target_log_prob (NestedKey): per-step ``log π_target(a_t|s_t)``. Defaults to
                ``"target_log_prob"``.
            sample_log_prob (NestedKey): per-step behaviour ``log π_b(a_t|s_t)``; TorchRL
                collectors store it as ``"action_log_prob"`` with
                ``ProbabilisticActor(return_log_prob=True)`` (TorchRL's losses' name for it).
                Defaults to ``"action_log_prob"``.
            reward (NestedKey): leaf name of the per-step reward, read under ``"next"`` (a
                trailing singleton dim is allowed). Defaults to ``"reward"``.
            done (NestedKey): leaf name of the done flags, read under ``"next"``: the end of each
                row's first episode. Defaults to ``"done"``.
            mask (NestedKey): optional validity mask (used when present). Defaults to
                ``("collector", "mask")``.
            pdis_return (NestedKey): output entry holding the per-trajectory PDIS value.
                Defaults to ``"pdis_return"``.
            log_weight (NestedKey): output entry holding the log full-trajectory weight.
                Defaults to ``"log_weight"``.
        """

        target_log_prob: NestedKey = "target_log_prob"
        sample_log_prob: NestedKey = "action_log_prob"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        mask: NestedKey = ("collector", "mask")
        pdis_return: NestedKey = "pdis_return"
        log_weight: NestedKey = "log_weight"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    _next_keys = frozenset({"reward", "done"})
    _inputs_names = ("target_log_prob", "sample_log_prob", "reward", "done", "mask")

    def __init__(
        self,
        *,
        target_log_prob_key=None,
        behaviour_log_prob_key=None,
        reward_key=None,
        done_key=None,
        mask_key=None,
        out_key=None,
        log_weight_key=None,
    ) -> None:
        super().__init__()
        self._keys_changed()
        self._set_full_keys(
            target_log_prob=target_log_prob_key, sample_log_prob=behaviour_log_prob_key, reward=reward_key,
            done=done_key, mask=mask_key, pdis_return=out_key, log_weight=log_weight_key,
        )

    def _keys_changed(self) -> None:
        keys = {name: self.key(name) for name in (*self._inputs_names, "pdis_return", "log_weight")}
        for group in (self._inputs_names, ("pdis_return", "log_weight")):
            for i, a in enumerate(group):
                for b in group[i + 1 :]:
                    ka, kb = ((k,) if isinstance(k, str) else k for k in (keys[a], keys[b]))
                    if len(ka) != len(kb) and ka[: len(kb)] == kb[: len(ka)]:
                        raise ValueError(
                            f"the keys {a}={keys[a]!r} and {b}={keys[b]!r} clash: one is nested inside the other"
                        )
        if keys["pdis_return"] == keys["log_weight"]:
            raise ValueError("the keys pdis_return (out_key) and log_weight (log_weight_key) must differ")
        # the mask entry is optional, so it is not listed among the required in_keys
        self.in_keys = [keys[name] for name in self._inputs_names[:-1]]
        self.out_keys = [keys["pdis_return"], keys["log_weight"]]

    target_log_prob_key = key_property("target_log_prob", "Full key of the target log-probability.")
    behaviour_log_prob_key = key_property("sample_log_prob", "Full key of the behaviour log-probability.")
    reward_key = key_property("reward", 'Full key of the reward, ``("next", tensor_keys.reward)``.')
    done_key = key_property("done", 'Full key of the done flags, ``("next", tensor_keys.done)``.')
    mask_key = key_property("mask", "Full key of the optional validity mask.")
    out_key = key_property("pdis_return", "Full key of the per-trajectory PDIS value written.")
    log_weight_key = key_property("log_weight", "Full key of the log full-trajectory weight written.")

    def _inputs(self, td: TensorDictBase):
        if not isinstance(td, TensorDictBase):
            raise ValueError(f"td must be a TensorDict, got {type(td).__name__}")
        if td.batch_dims < 1:
            raise ValueError("td must have a time dimension: batch_size [..., n_traj, T]")
        lp_t = _step_values(td, self.target_log_prob_key, "target_log_prob_key")
        lp_b = _step_values(td, self.behaviour_log_prob_key, "behaviour_log_prob_key")
        reward = _step_values(td, self.reward_key, "reward_key")
        if td.get(self.done_key, None) is None:
            raise KeyError(f"done_key {self.done_key!r} not found in the tensordict")
        valid = valid_step_mask(td, self.done_key, self.mask_key)
        out_dtype = torch.promote_types(reward.dtype, torch.promote_types(lp_t.dtype, lp_b.dtype))
        if not out_dtype.is_floating_point:
            out_dtype = torch.get_default_dtype()
        # float64 differences (lp_b is promoted exactly inside the subtraction)
        log_ratio = lp_t.to(torch.float64) - lp_b
        reward = reward.to(torch.float64)
        # fast path: finite sums mean finite entries (NaN and inf propagate, and a finite
        # log-ratio means two finite log-probs), and then nothing is invalid; otherwise
        # look at the valid steps of each entry
        if not bool((log_ratio.sum() + reward.sum()).isfinite()):
            checks = (
                (self.target_log_prob_key, lp_t.isnan() | (lp_t == float("inf"))),
                (self.behaviour_log_prob_key, ~lp_b.isfinite()),
                (self.reward_key, ~reward.isfinite()),
            )
            for key, bad in checks:
                if bool((bad & valid).any()):
                    raise ValueError(f"entry {key!r} contains NaN or inf values in valid steps")
        # padded steps: log-ratio 0 and reward 0 (masked_fill also drops NaN garbage there)
        if not bool(valid.all()):
            log_ratio.masked_fill_(~valid, 0.0)
            reward = reward.masked_fill(~valid, 0.0)
        return log_ratio, reward, out_dtype

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """Per-trajectory PDIS values and log full-trajectory weights.

        Args:
            td: batch of shape ``[..., n_traj, T]``.

        Returns:
            A new TensorDict of batch size ``td.batch_size[:-1]`` with ``out_key``
            (PDIS_j) and ``log_weight_key`` (``Σ_t`` of the valid log-ratios).
        """
        log_ratio, reward, out_dtype = self._inputs(td)
        cum = log_ratio.cumsum(-1)  # log Π_{t'≤t} π_μ/π_b (Eq. 4, per decision)
        pdis = _weighted_sum(cum, reward)  # PDIS_j = Σ_t exp(cum_t) r_t
        out = TensorDict({}, batch_size=td.batch_size[:-1], device=td.device)
        out.set(self.out_key, pdis.to(out_dtype))
        out.set(self.log_weight_key, cum[..., -1].to(out_dtype))
        return out

    def estimate(self, td: TensorDictBase) -> torch.Tensor:
        """Ĵ = mean over trajectories of the PDIS values (Eq. 7).

        Args:
            td: batch of shape ``[..., n_traj, T]``.

        Returns:
            A tensor of shape ``td.batch_size[:-2]`` (a scalar for ``[n_traj, T]``).
        """
        if td.batch_dims < 2:
            raise ValueError("estimate needs a batch of trajectories: batch_size [..., n_traj, T]")
        return self(td).get(self.out_key).mean(-1)

    @staticmethod
    def effective_sample_size(log_weight: torch.Tensor) -> torch.Tensor:
        """Kish effective sample size ``(Σw)² / Σw²`` over the last dim, in log space.

        Args:
            log_weight: log importance weights ``[..., n]`` (``-inf`` means weight 0).

        Returns:
            ESS of shape ``[...]``, in ``[1, n]`` (0 if every weight is 0).

        Examples:
            >>> PerDecisionISEstimator.effective_sample_size(torch.zeros(4))
            tensor(4.)
        """
        if not isinstance(log_weight, torch.Tensor) or log_weight.ndim == 0:
            raise ValueError("log_weight must be a tensor with at least one dimension")
        if not log_weight.is_floating_point():
            log_weight = log_weight.to(torch.get_default_dtype())
        if bool((log_weight.isnan() | (log_weight == float("inf"))).any()):
            raise ValueError("log_weight contains NaN or +inf values")
        lw = log_weight.to(torch.float64)
        num = 2.0 * torch.logsumexp(lw, dim=-1)
        den = torch.logsumexp(2.0 * lw, dim=-1)
        empty = den == float("-inf")
        ess = (num - torch.where(empty, torch.zeros_like(den), den)).exp()
        return torch.where(empty, torch.zeros_like(ess), ess).to(log_weight.dtype)
