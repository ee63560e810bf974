"""Which policy distributions the change test Te (Eq. 10) supports, and how it reads them.

π_μ of Eq. 14 is built from the two compared policies' distributions in every state:
diagonal Gaussians (Section 4.1), categorical/Gibbs policies (Eq. 22–24), and Gaussians
pushed through a shared invertible squashing map ``a = f(u)`` such as TorchRL's
:class:`~torchrl.modules.TanhNormal` (the standard PPO actor). For the latter, π_μ is
built on the base Gaussian of ``u = f^{-1}(a)``: for any two such policies the density
ratio on the squashed action is the ratio of the base densities,

    π(a)/π_b(a) = p_base(u) |det J_f(u)|^{-1} / (p_base,b(u) |det J_f(u)|^{-1}) = p_base(u)/p_base,b(u),

because the Jacobians cancel. So the per-decision IS weights of Eq. 4–7 and the
Rényi-optimal π_μ of Eq. 14–15 are those of the base Gaussians, provided both policies
share the same bijection ``f`` (checked: same transforms, same bounds).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import ProbabilisticTensorDictModule
from torch import distributions as D
from torch.distributions.utils import _sum_rightmost

__all__ = [
    "SquashingBijection",
    "SupportedPolicy",
    "check_same_bijection",
    "check_supported_policy",
    "policy_distribution_params",
]

_SUPPORTED = (
    "NSD-RL's change test supports Gaussian (Normal, IndependentNormal), squashed Gaussian "
    "(TanhNormal) and categorical (Categorical, OneHotCategorical) policies"
)


def _flat_parts(transforms) -> list[D.Transform]:
    parts = []
    for t in transforms:
        parts.extend(_flat_parts(t.parts) if isinstance(t, D.ComposeTransform) else [t])
    return parts


@dataclass(frozen=True, eq=False)
class SquashingBijection:
    """The invertible map ``a = f(u)`` of a transformed Gaussian policy.

    Args:
        transforms: the ``transforms`` of the :class:`~torch.distributions.TransformedDistribution`.
        event_dim: ``len(event_shape)`` of the transformed distribution.
        outer_dims: event dimensions added by ``Independent`` wrappers around it.
    """

    transforms: tuple
    event_dim: int
    outer_dims: int = 0

    def inverse(self, value: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | float, int]:
        """``(u, -log|det J_f(u)|, event_dim)`` for actions ``value``.

        The same operations, in the same order, as
        :meth:`torch.distributions.TransformedDistribution.log_prob` (TanhNormal's
        clamped ``atanh`` near the bounds included), so that a log-prob assembled from
        them matches the policy's own ``log_prob`` bitwise.
        """
        event_dim = self.event_dim
        neg_log_det: torch.Tensor | float = 0.0
        y = value
        for transform in reversed(self.transforms):
            x = transform.inv(y)
            event_dim += transform.domain.event_dim - transform.codomain.event_dim
            neg_log_det = neg_log_det - _sum_rightmost(
                transform.log_abs_det_jacobian(x, y), event_dim - transform.domain.event_dim
            )
            y = x
        return y, neg_log_det, event_dim

    def log_prob(self, base_log_prob, value: torch.Tensor) -> torch.Tensor:
        """Log-density of ``f(U)`` at ``value`` given ``base_log_prob(u)``, the elementwise
        log-density of the base Gaussian U (float64 results)."""
        u, neg_log_det, event_dim = self.inverse(value)
        if isinstance(neg_log_det, torch.Tensor):
            neg_log_det = neg_log_det.to(torch.float64)
        lp = neg_log_det + _sum_rightmost(base_log_prob(u), event_dim)
        return _sum_rightmost(lp, self.outer_dims)

    def matches(self, other: SquashingBijection) -> bool:
        """True iff ``other`` is the same map: same transform types and parameters."""
        mine, theirs = _flat_parts(self.transforms), _flat_parts(other.transforms)
        if (self.event_dim, self.outer_dims, len(mine)) != (other.event_dim, other.outer_dims, len(theirs)):
            return False
        return all(type(a) is type(b) and bool(a == b) for a, b in zip(mine, theirs))


def check_same_bijection(*bijections: SquashingBijection) -> None:
    """Raise a ValueError unless every policy squashes its Gaussian with the same map."""
    first = bijections[0]
    for other in bijections[1:]:
        if not first.matches(other):
            raise ValueError(
                "change_test: the two compared squashed-Gaussian policies use different "
                f"bijections ({_describe(first)} vs {_describe(other)}): the Jacobians do not "
                "cancel, so the importance ratios are not those of the base Gaussians. Give "
                "both policies the same transform (for TanhNormal: the same low/high)"
            )


def _describe(bijection: SquashingBijection) -> str:
    parts = []
    for t in _flat_parts(bijection.transforms):
        if isinstance(t, D.AffineTransform):
            parts.append(f"{type(t).__name__}(loc={t.loc}, scale={t.scale})")
        else:
            parts.append(type(t).__name__)
    return "[" + ", ".join(parts) + "]"


def _strip_independent(dist: D.Distribution) -> tuple[D.Distribution, int]:
    dims = 0
    while isinstance(dist, D.Independent):
        dims += dist.reinterpreted_batch_ndims
        dist = dist.base_dist
    return dist, dims


def _is_gaussian(base: D.Distribution) -> bool:
    return type(base) is D.Normal or (isinstance(base, D.Normal) and not hasattr(base, "upscale"))


def policy_distribution_params(dist: D.Distribution) -> tuple[str, tuple]:
    """The kind and parameters of a policy's distribution, as the change test uses them.

    Returns ``("gaussian", (loc, scale))`` for ``Normal`` / ``Independent(Normal)`` (e.g.
    :class:`torchrl.modules.IndependentNormal`), ``("categorical", (probs,))`` for
    ``Categorical`` / ``OneHotCategorical`` (masked ones included), and
    ``("squashed_gaussian", (loc, scale, bijection))`` for a
    :class:`~torch.distributions.TransformedDistribution` of a Gaussian by bijective
    transforms (e.g. :class:`torchrl.modules.TanhNormal`): ``loc`` and ``scale`` are those
    of the base Gaussian and ``bijection`` is a :class:`SquashingBijection`.

    Examples:
        >>> import torch
        >>> from torchrl.modules import TanhNormal
        >>> kind, (loc, scale, f) = policy_distribution_params(
        ...     TanhNormal(torch.zeros(1), torch.ones(1), low=-2.0, high=2.0))
        >>> kind, loc, scale
        ('squashed_gaussian', tensor([0.]), tensor([1.]))
    """
    base, outer = _strip_independent(dist)
    if _is_gaussian(base):
        return "gaussian", (base.loc, base.scale)
    if isinstance(base, (D.Categorical, D.OneHotCategorical)):
        return "categorical", (base.probs,)
    if isinstance(base, D.TransformedDistribution):
        root, _ = _strip_independent(base.base_dist)
        if _is_gaussian(root) and all(t.bijective for t in _flat_parts(base.transforms)):
            bijection = SquashingBijection(tuple(base.transforms), len(base.event_shape), outer)
            return "squashed_gaussian", (root.loc, root.scale, bijection)
    raise ValueError(
        f"{_SUPPORTED}, got {type(dist).__name__}: transformed distributions are supported only "
        "over a Normal base with bijective transforms"
    )


@dataclass(frozen=True)
class SupportedPolicy:
    """What :func:`check_supported_policy` found in an actor."""

    kind: str  # "gaussian", "squashed_gaussian" or "categorical"
    distribution_class: type
    log_prob_key: object  # where the collector stores the behaviour log-prob


# classes refused with a specific advice (checked first: TruncatedNormal is an Independent)
def _refusals():
    from torchrl.modules.distributions import Delta, TanhDelta, TruncatedNormal

    return (
        (TruncatedNormal, "its truncation changes the normaliser with the parameters, so π_μ of "
         "Section 4.1 is not defined for it; use TanhNormal with the same low/high (bounded "
         "actions) or IndependentNormal"),
        ((Delta, TanhDelta), "a deterministic policy has no density ratio for importance "
         "sampling; use IndependentNormal or TanhNormal"),
    )


def check_supported_policy(policy) -> SupportedPolicy:
    """Check, before any data is collected, that the change test can handle ``policy``.

    Finds the single :class:`~tensordict.nn.ProbabilisticTensorDictModule` of a
    ``ProbabilisticActor`` / ``ProbabilisticTensorDictSequential`` and checks its
    ``distribution_class`` (see :func:`policy_distribution_params` for what each kind
    means) and that it stores the behaviour log-prob (``return_log_prob=True``), which the
    per-decision IS estimator (Eq. 5–7) reads.

    Args:
        policy: the actor the detector will test.

    Returns:
        A :class:`SupportedPolicy` with the kind, the distribution class and the key of
        the stored behaviour log-prob.

    Raises:
        ValueError: with what to change, for unsupported distributions, composite or
            missing probabilistic modules, or ``return_log_prob=False``.

    Examples:
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torch import nn
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal
        >>> net = TensorDictModule(nn.Sequential(nn.Linear(3, 2), NormalParamExtractor()),
        ...                        in_keys=["observation"], out_keys=["loc", "scale"])
        >>> actor = ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=TanhNormal,
        ...                            distribution_kwargs={"low": -2.0, "high": 2.0},
        ...                            return_log_prob=True)
        >>> check_supported_policy(actor).kind
        'squashed_gaussian'
    """
    if isinstance(policy, ProbabilisticTensorDictModule):
        modules = [policy]
    elif isinstance(policy, torch.nn.Module):
        modules = [m for m in policy.modules() if isinstance(m, ProbabilisticTensorDictModule)]
    else:
        modules = []
    if len(modules) != 1:
        raise ValueError(
            f"NSD-RL needs a probabilistic actor with one distribution (a ProbabilisticActor or "
            f"ProbabilisticTensorDictSequential), got {type(policy).__name__} with {len(modules)} "
            "ProbabilisticTensorDictModule(s)"
        )
    (module,) = modules
    cls = module.distribution_class
    name = getattr(cls, "__name__", repr(cls))
    for refused, advice in _refusals():
        if isinstance(cls, type) and issubclass(cls, refused):
            raise ValueError(f"{_SUPPORTED}, got {name}: {advice}")
    from torchrl.modules.distributions import IndependentNormal, TanhNormal

    if not isinstance(cls, type):
        kind = None
    elif issubclass(cls, TanhNormal):
        kind = "squashed_gaussian"
    elif issubclass(cls, (D.Normal, IndependentNormal)):
        kind = "gaussian"
    elif issubclass(cls, (D.Categorical, D.OneHotCategorical)):
        kind = "categorical"
    else:
        kind = None
    if kind is None:
        raise ValueError(
            f"{_SUPPORTED}, got {name}: use IndependentNormal or TanhNormal (continuous actions) "
            "or OneHotCategorical / Categorical (discrete actions)"
        )
    if not module.return_log_prob:
        raise ValueError(
            "NSD-RL's importance sampling reads the behaviour log-prob stored by the collector: "
            "build the actor with return_log_prob=True"
        )
    return SupportedPolicy(kind=kind, distribution_class=cls, log_prob_key=module.log_prob_key)
