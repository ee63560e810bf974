"""The policy of a :class:`~torchrl_nsd.collectors.TensorRolloutCollector` as plain-tensor calls."""
from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import (
    AddStateIndependentNormalScale,
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictSequential,
)
from torch import distributions as D
from torch import nn
from torch.nn import functional as F
from torch.nn.modules import module as _module
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, IndependentNormal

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


# the scale mappings of tensordict's AddStateIndependentNormalScale that are pure elementwise
# functions (a custom mapping may be anything: its scale is recomputed at every step)
_PURE_SCALE_MAPPINGS = ("exp", "softplus", "relu", "none", "expln")
_ACTIVATIONS = {nn.Tanh: torch.tanh, nn.Sigmoid: torch.sigmoid, nn.Identity: lambda x: x}


def _has_hooks(module: nn.Module) -> bool:
    return bool(
        module._forward_hooks or module._forward_pre_hooks or module._backward_hooks or module._backward_pre_hooks
    )


def _global_hooks() -> bool:
    """Whether torch has global module hooks (then every module is called through ``__call__``)."""
    return bool(
        _module._global_forward_hooks or _module._global_forward_pre_hooks
        or _module._global_backward_hooks or _module._global_backward_pre_hooks
    )


def _kernel(module) -> Callable:
    """``module`` as a plain-tensor function for one rollout: the same ops, without the calls.

    ``nn.Module.__call__`` and the ``forward`` of the containers cost more than the maths of
    a ``[N, 32]`` layer; what this returns runs the very kernels that ``module(x)`` runs
    (``F.linear`` with the layer's weight and bias, ``torch.tanh``, ...) in the same order,
    so its outputs are bitwise those of ``module(x)``. The parameters are bound when it is
    built: build it again for every rollout (the optimiser updates them between rollouts,
    ``to_module`` may swap them). A state-independent scale
    (``AddStateIndependentNormalScale`` with a pure mapping) is computed by the module itself
    at the first step and reused for the following steps of the same ``loc`` shape (the
    same parameters, the same shape: the same values). Any other module (subclasses and
    parametrized modules included), one with hooks or with a ``forward`` set on the instance,
    is called as it is.
    """
    if _has_hooks(module) or "forward" in vars(module):  # hooks, or a forward patched on the instance
        return module
    kind = type(module)
    if kind is nn.Linear:
        weight, bias = module.weight, module.bias
        return lambda x: F.linear(x, weight, bias)
    if kind in _ACTIVATIONS:
        return _ACTIVATIONS[kind]
    if kind is nn.ReLU and not module.inplace:
        return torch.relu
    if kind is nn.Sequential or (kind is MLP and not module._reshape_out):
        chain = [_kernel(m) for m in module]
        cat = kind is MLP  # MLP.forward concatenates several inputs

        def sequential(*inputs):
            if cat and len(inputs) > 1:
                inputs = (torch.cat([*inputs], -1),)
            (x,) = inputs  # nn.Sequential.forward takes one input
            for f in chain:
                x = f(x)
            return x

        return sequential
    if kind is AddStateIndependentNormalScale and module.scale_mapping in _PURE_SCALE_MAPPINGS:
        cache: dict = {}

        def state_independent_scale(loc, *others):
            scale = cache.get(loc.shape)
            if scale is None:  # the module's own call (and its shape check) at the first step
                _, scale, *_ = module(loc)
                cache[loc.shape] = scale
            return (loc, scale, *others)

        return state_independent_scale
    return module


class _PolicyPlan:
    """The policy as plain-tensor calls: its ``nn.Module`` steps, then the distribution.

    ``lean``: a Gaussian sampled at random with no custom generator, for which a step draws
    ``eps`` exactly as ``Normal.rsample`` does and the log-probabilities are computed once
    for the whole batch by the actor's own :meth:`log_prob`. Otherwise each step calls the
    probabilistic module on a small tensordict of its parameters.

    Between :meth:`begin` and :meth:`end` (one rollout) the modules run as the
    plain-tensor kernels of :func:`_kernel` (bitwise the same outputs, without the per-call
    overhead of ``nn.Module``, ~0.7x the time of a paper-sized rollout).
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
        self._calls = None

    def begin(self) -> None:
        """Binds the modules' current parameters for one rollout (:func:`_kernel`); call it
        before the first :meth:`act` of every rollout (without it, :meth:`act` calls the modules)."""
        if _global_hooks():
            self._calls = None
            return
        self._calls = [(_kernel(module), in_keys, out_keys) for module, in_keys, out_keys in self.steps]

    def end(self) -> None:
        """Releases what :meth:`begin` bound (the next :meth:`act` calls the modules again)."""
        self._calls = None

    def act(self, values: dict) -> None:
        """Writes the policy outputs for one step into ``values`` (a dict of ``[N, ...]`` tensors)."""
        for module, in_keys, out_keys in self.steps if self._calls is None else self._calls:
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
