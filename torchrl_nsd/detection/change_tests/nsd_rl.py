"""NSD-RL's change test: the two-batch test Te of Eq. 10 on RL data (π_μ per state, PDIS, bootstrap).

Given the batch ``D_i`` collected by π_{θ_i} and the batch ``D_{i−k}`` collected by
π_{θ_{i−k}}, :func:`change_test`

1. evaluates both policies on the states of both batches (no environment interaction:
   "the missing parametrizations can be computed straightforwardly", Section 4);
2. builds the Rényi-optimal target π_μ for every state (Eq. 14; Gaussian: Section 4.1,
   categorical/Gibbs: Eq. 22–24; squashed Gaussians such as ``TanhNormal``: Section 4.1 on
   the base Gaussian of ``u = f^{-1}(a)``, see :mod:`~torchrl_nsd.detection.policy_support`);
3. computes the per-decision IS estimates of the undiscounted return of π_μ from each
   batch (Eq. 5–7);
4. compares them with the bootstrap test of Efron & Tibshirani (Eq. 10).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import distributions as D

from ..._trajectories import valid_step_mask
from ..bootstrap import bootstrap_mean_test
from ..policy_support import check_same_bijection, policy_distribution_params
from ..target_policy import optimal_target_categorical, optimal_target_gaussian

__all__ = [
    "BatchedChangeTestResult",
    "ChangeTestResult",
    "change_test",
    "change_test_from_distributions",
]


@dataclass
class ChangeTestResult:
    """Outcome of one Te(D_{μ/θ_i}, D_{μ/θ_{i−k}}, α) of Eq. 10."""

    reject: bool
    statistic: float
    pvalue: float
    estimate_new: float  # Ĵ_{μ/θ_i}, Eq. 7
    estimate_old: float  # Ĵ_{μ/θ_{i−k}}
    ess_new: float  # effective sample size N / d̂2 diagnostic of each batch
    ess_old: float

    @property
    def outcome(self) -> int:
        """Te of Eq. 10, +1 when H0 is rejected and −1 otherwise."""
        return 1 if self.reject else -1


def _evaluate(policy, params, td: TensorDictBase):
    # on a selection of the policy's inputs: get_dist writes the distribution's parameters
    # (loc, scale, logits) into the TensorDict it is given, and ``td`` may be the user's batch,
    # whose stored parameters a later loss (e.g. KL-penalised PPO) reads
    inputs = td.select(*policy.in_keys, strict=False)
    with torch.no_grad(), params.to_module(policy):
        return policy_distribution_params(policy.get_dist(inputs))


def _gaussian_log_density(loc, scale, action) -> torch.Tensor:
    """Elementwise ``log N(action; loc, scale)`` in float64: (a - μ)² / σ² overflows float32
    for wide policies."""
    loc, scale = (x.to(torch.float64) for x in (loc, scale))
    action = action.to(torch.float64)
    if action.shape != loc.shape and action.shape == loc.shape[:-1]:
        action = action.unsqueeze(-1)
    # π_μ's scale is positive by construction: skip the argument checks (the same
    # arithmetic as with them); NaN actions are caught by the estimator
    return D.Normal(loc, scale, validate_args=False).log_prob(action)


def _target_log_prob(kind: str, params: tuple, action: torch.Tensor) -> torch.Tensor:
    if kind == "gaussian":
        return _gaussian_log_density(params[0], params[1], action).sum(-1)
    if kind == "squashed_gaussian":  # π_μ on the base space, pushed through the shared f
        loc, scale, bijection = params
        if action.shape != loc.shape and action.shape == loc.shape[:-1]:
            action = action.unsqueeze(-1)
        return bijection.log_prob(lambda u: _gaussian_log_density(loc, scale, u), action)
    (probs,) = params
    if action.shape == probs.shape:  # one-hot actions
        action = action.argmax(-1)
    elif action.shape == probs.shape[:-1] + (1,):
        action = action.squeeze(-1)
    return torch.log(probs.gather(-1, action.long().unsqueeze(-1)).squeeze(-1))


def _bad_valid_steps(target_lp: torch.Tensor, td: TensorDictBase, estimator) -> bool:
    """Whether ``target_lp`` is NaN or +inf at a valid step of ``td`` (-inf is weight 0: allowed)."""
    valid = valid_step_mask(td, estimator.done_key, estimator.mask_key)
    return bool(((target_lp.isnan() | (target_lp == float("inf"))) & valid.reshape(target_lp.shape)).any())


def evaluate_pair(policy, params_new, params_old, batch_new: TensorDictBase, batch_old: TensorDictBase):
    """Step 1 of :func:`change_test`: both policies on the states of both batches.

    Returns ``(kind, on_new, on_old)`` as :func:`change_test_from_distributions` reads them.
    """
    evaluated = []
    for td in (batch_new, batch_old):
        kind, p_new = _evaluate(policy, params_new, td)
        kind_old, p_old = _evaluate(policy, params_old, td)
        if kind_old != kind:
            raise ValueError(f"change_test: the compared policies are of different kinds ({kind}, {kind_old})")
        evaluated.append((p_new, p_old))
    return kind, evaluated[0], evaluated[1]


def change_test(
    policy,
    batch_new: TensorDictBase,
    params_new: TensorDictBase,
    batch_old: TensorDictBase,
    params_old: TensorDictBase,
    *,
    estimator,
    alpha: float = 0.05,
    num_resamples: int = 1000,
    generator: torch.Generator | None = None,
    action_key="action",
) -> ChangeTestResult:
    """Te of Eq. 10 between ``batch_new`` (collected with ``params_new``) and ``batch_old``.

    Args:
        policy: a probabilistic actor exposing ``get_dist(td)`` (e.g. ``ProbabilisticActor``)
            with a Gaussian, squashed Gaussian or categorical distribution
            (:func:`~torchrl_nsd.detection.check_supported_policy`).
        batch_new: ``[N, T]`` batch of iteration i.
        params_new: parameters of π_{θ_i} (``TensorDict.from_module(policy)``).
        batch_old: ``[N', T']`` batch of iteration i − k.
        params_old: parameters of π_{θ_{i−k}}.
        estimator: a :class:`~torchrl_nsd.estimators.PerDecisionISEstimator`; the target
            log-probability is written under its ``target_log_prob_key``.
        alpha: level of the test.
        num_resamples: bootstrap resamples B.
        generator: random generator of the bootstrap.
        action_key: where the actions are stored.
    """
    kind, on_new, on_old = evaluate_pair(policy, params_new, params_old, batch_new, batch_old)
    res = change_test_from_distributions(
        kind, on_new, on_old, batch_new, batch_old, estimator=estimator, alpha=alpha,
        num_resamples=num_resamples, generator=generator, action_key=action_key,
    )
    return ChangeTestResult(
        reject=bool(res.reject),
        statistic=float(res.statistic),
        pvalue=float(res.pvalue),
        estimate_new=float(res.estimate_new),
        estimate_old=float(res.estimate_old),
        ess_new=float(res.ess_new),
        ess_old=float(res.ess_old),
    )


@dataclass
class BatchedChangeTestResult:
    """:class:`ChangeTestResult` of many tests at once: tensors of the batches' leading shape."""

    reject: torch.Tensor
    statistic: torch.Tensor
    pvalue: torch.Tensor
    estimate_new: torch.Tensor
    estimate_old: torch.Tensor
    ess_new: torch.Tensor
    ess_old: torch.Tensor

    def __getitem__(self, index: int) -> ChangeTestResult:
        """The result of one test of the batch (flat index over the leading dimensions)."""
        return ChangeTestResult(
            reject=bool(self.reject.reshape(-1)[index]),
            **{
                name: float(getattr(self, name).reshape(-1)[index])
                for name in ("statistic", "pvalue", "estimate_new", "estimate_old", "ess_new", "ess_old")
            },
        )


def target_log_prob(kind: str, p_new: tuple, p_old: tuple, td: TensorDictBase, estimator,
                    action_key="action") -> torch.Tensor:
    """``log π_μ(a_t | s_t)`` at every step of ``td``: steps 2–3 of :func:`change_test` on one batch.

    π_μ is the Rényi-optimal target between the two policies whose distribution parameters on
    the states of ``td`` are ``p_new`` and ``p_old`` (Eq. 14–15 per state for ``"gaussian"`` and,
    on the base Gaussians, ``"squashed_gaussian"``; Eq. 22–24 for ``"categorical"``). Raises
    ValueError when it is NaN or +inf at a valid step (a degenerate target scale).
    """
    if kind == "gaussian":  # Eq. 14–15, per state
        target = optimal_target_gaussian(p_new[0], p_new[1], p_old[0], p_old[1])
    elif kind == "squashed_gaussian":  # Eq. 14–15 on the base Gaussians of u = f^{-1}(a)
        target = (*optimal_target_gaussian(p_new[0], p_new[1], p_old[0], p_old[1]), p_new[2])
    else:  # Eq. 22–24
        target = (optimal_target_categorical(p_new[0], p_old[0]),)
    target_lp = _target_log_prob(kind, target, td.get(action_key))
    # a finite sum means finite entries (NaN and inf propagate): then nothing to look at
    if not bool(target_lp.sum().isfinite()) and _bad_valid_steps(target_lp, td, estimator):
        raise ValueError(
            "change_test: the target policy π_μ has NaN or +inf log-probabilities (a degenerate "
            "target scale): the two compared policies are too far apart, too concentrated or "
            "too wide for importance sampling"
        )
    return target_lp


def change_test_from_distributions(
    kind: str,
    on_new: tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]],
    on_old: tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]],
    batch_new: TensorDictBase,
    batch_old: TensorDictBase,
    *,
    estimator,
    alpha: float = 0.05,
    num_resamples: int = 1000,
    generator=None,
    action_key="action",
) -> BatchedChangeTestResult:
    """Steps 2–4 of :func:`change_test` from the two policies' distributions on both batches.

    The policy evaluation (step 1) is the caller's; everything else is shared with
    :func:`change_test`. The batches may carry leading dimensions (``[..., N, T]``, e.g.
    one test per seed): every leading element is an independent test.

    Args:
        kind: ``"gaussian"``, ``"squashed_gaussian"`` or ``"categorical"``
            (:func:`policy_distribution_params`).
        on_new: ``(params of π_{θ_i}, params of π_{θ_{i−k}})`` on the states of ``batch_new``,
            e.g. ``((loc, scale), (loc, scale))`` of shape ``[..., N, T, d]``; for
            ``"squashed_gaussian"``, ``(loc, scale, bijection)`` of the base Gaussians, with
            one :class:`~torchrl_nsd.detection.policy_support.SquashingBijection` shared by
            all four (else ValueError): π_μ and the importance ratios are those of the base
            Gaussians of ``u = f^{-1}(a)`` (the Jacobians cancel), and the target log-prob
            carries the same Jacobian term as the stored behaviour log-prob.
        on_old: the same on the states of ``batch_old``.
        batch_new: ``[..., N, T]`` batch of iteration i (actions, behaviour log-probs, rewards, dones).
        batch_old: ``[..., N', T']`` batch of iteration i − k.
        estimator: a :class:`~torchrl_nsd.estimators.PerDecisionISEstimator`.
        alpha: level of each test.
        num_resamples: bootstrap resamples B.
        generator: a ``torch.Generator``, or one per test (see :func:`bootstrap_mean_test`).
        action_key: where the actions are stored.
    """
    if kind == "squashed_gaussian":  # the Jacobians cancel only for one shared bijection
        check_same_bijection(*(params[2] for pair in (on_new, on_old) for params in pair))
    estimates, ess = [], []
    for td, (p_new, p_old) in ((batch_new, on_new), (batch_old, on_old)):
        td = td.copy()
        td.set(estimator.target_log_prob_key, target_log_prob(kind, p_new, p_old, td, estimator, action_key))
        out = estimator(td)
        pdis = out.get(estimator.out_key)
        if not bool(torch.isfinite(pdis).all()):
            raise ValueError(
                "change_test: the per-decision IS estimates overflow (inf importance weights): the "
                "two compared policies are too far apart for importance sampling"
            )
        estimates.append(pdis)
        ess.append(estimator.effective_sample_size(out.get(estimator.log_weight_key)))
    res = bootstrap_mean_test(
        estimates[0], estimates[1], alpha=alpha, num_resamples=num_resamples, generator=generator
    )
    reject = res.reject if isinstance(res.reject, torch.Tensor) else torch.tensor(res.reject, device=res.pvalue.device)
    return BatchedChangeTestResult(
        reject=reject,
        statistic=res.statistic,
        pvalue=res.pvalue,
        estimate_new=estimates[0].mean(-1),
        estimate_old=estimates[1].mean(-1),
        ess_new=ess[0],
        ess_old=ess[1],
    )
