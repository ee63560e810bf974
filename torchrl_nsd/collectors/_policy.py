"""The policy of a :class:`~torchrl_nsd.collectors.TensorRolloutCollector` as plain-tensor calls."""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictSequential,
)
from torch import distributions as D
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import IndependentNormal

__all__ = ["UnsupportedRolloutError"]

_GAUSSIANS = (D.Normal, IndependentNormal)


class UnsupportedRolloutError(NotImplementedError):
    """The env, its transforms or the policy are outside what the fast rollout reproduces."""


def _leaf_modules(module) -> list[TensorDictModule]:
    """Plain ``TensorDictModule``\\ s of a (nested) ``TensorDictSequential``, in call order."""
    if module._forward_hooks or module._forward_pre_hooks:
        raise UnsupportedRolloutError(f"{type(module).__name__} has forward hooks; use torchrl's Collector")
    if type(module) is TensorDictSequential:
        return [leaf for m in module.module for leaf in _leaf_modules(m)]
    if type(module) is not TensorDictModule or module.method is not None or module._kwargs is not None:
        raise UnsupportedRolloutError(
            f"the policy must be made of plain TensorDictModules; got {type(module).__name__}. "
            "Use torchrl's Collector."
        )
    return [module]


class _PolicyPlan:
    """The policy as plain-tensor calls: its ``nn.Module``\\ s, then the distribution.

    ``lean``: a Gaussian sampled at random with no custom generator, for which a step draws
    ``eps`` exactly as ``Normal.rsample`` does and the log-probabilities are computed once
    for the whole batch by the actor's own :meth:`log_prob`. Otherwise each step calls the
    probabilistic module on a small tensordict of its parameters.
    """

    def __init__(self, policy, exploration_type: ExplorationType):
        if not isinstance(policy, ProbabilisticTensorDictSequential):
            raise UnsupportedRolloutError(
                f"the policy must be a ProbabilisticActor, got {type(policy).__name__}. Use torchrl's Collector."
            )
        if policy._forward_hooks or policy._forward_pre_hooks:
            raise UnsupportedRolloutError("the policy has forward hooks; use torchrl's Collector")
        *body, prob = list(policy.module)
        if not isinstance(prob, ProbabilisticTensorDictModule) or getattr(prob, "safe", False):
            raise UnsupportedRolloutError("the policy must end with a (non-safe) ProbabilisticTensorDictModule")
        self.steps = [(m.module, list(m.in_keys), list(m.out_keys)) for b in body for m in _leaf_modules(b)]
        self.prob = prob
        self.exploration_type = exploration_type
        self.action_key = prob.out_keys[0]
        self.log_prob_key = prob.log_prob_key if prob.return_log_prob else None
        kwargs = dict(prob.distribution_kwargs)
        self.lean = (
            prob.distribution_class in _GAUSSIANS
            and set(prob.dist_keys) == {"loc", "scale"}
            and not kwargs.get("tanh_loc", False)
            and exploration_type == ExplorationType.RANDOM
            and prob.num_samples is None
            and prob._generator is None
            and prob._generator_key is None
        )
        if self.lean:
            params = dict(zip(prob.dist_keys, prob.in_keys))
            self.loc_key, self.scale_key = params["loc"], params["scale"]
        # keys written per step (stored in the batch as Collector stores the policy outputs)
        self.out_keys = [k for _, _, out in self.steps for k in out] + [
            k for k in prob.out_keys if not (self.lean and k == self.log_prob_key)
        ]
        self.in_keys = list(policy.in_keys)

    def act(self, values: dict) -> None:
        """Writes the policy outputs for one step into ``values`` (a dict of ``[N, ...]`` tensors)."""
        for module, in_keys, out_keys in self.steps:
            out = module(*[values[k] for k in in_keys])
            values.update(zip(out_keys, out if isinstance(out, tuple) else (out,)))
        if self.lean:  # Normal.rsample: loc + eps * scale, eps = empty(shape).normal_() (= randn)
            loc, scale = values[self.loc_key], values[self.scale_key]
            if loc.shape != scale.shape:
                loc, scale = torch.broadcast_tensors(loc, scale)
            eps = torch.randn(loc.shape, dtype=loc.dtype, device=loc.device)
            values[self.action_key] = loc + eps * scale
            return
        params = TensorDict._new_unsafe(
            {k: values[k] for k in self.prob.in_keys}, batch_size=values["step_count"].shape[:1]
        )
        with set_exploration_type(self.exploration_type):
            out = self.prob(params)
        values.update((k, out.get(k)) for k in self.prob.out_keys)

    def finish(self, batch: TensorDictBase) -> None:
        """Adds the behaviour log-probabilities of the lean path (one call on ``[N, T]``)."""
        if self.lean and self.log_prob_key is not None:
            batch.set(self.log_prob_key, self.prob.log_prob(batch))
