"""A short-horizon change test: NSD-RL's Te (Eq. 10) on the return of the first H steps.

NSD-RL's test compares per-decision importance-sampling (PDIS, Eq. 5–7) estimates of the
undiscounted return ``J(π_μ)`` of one target policy from ``D_i`` and ``D_{i−k}``. While the policy
learns, the trajectory weights of the full horizon T collapse: the variance of an importance
weight grows like ``exp`` of the trajectory's Rényi divergence (Eq. 9; Chatterjee & Diaconis,
"The sample size required in importance sampling", 2018), which is the sum of the per-step
divergences, so it grows linearly with the horizon. :class:`ShortHorizonTest` tests instead the
**H-step return from the start distribution** (Guo, Thomas & Brunskill, "Using options and
covariance testing for long horizon off-policy policy evaluation", NIPS 2017, whose point is that
the truncated estimand's IS variance shrinks with H):

    J_H(π_μ) = E_{π_μ}[ Σ_{t<H} r_t ],
    Ĵ_H = (1/n) Σ_j Σ_{t<H} (Π_{t'≤t} π_μ(a_{j,t'}|s_{j,t'}) / π_b(a_{j,t'}|s_{j,t'})) r_{j,t}

(PDIS of Eq. 5–7 truncated at H). The start distribution is the environment's, the same for every
policy, so under H0 (no change) both estimates are unbiased for the same ``J_H(π_μ)`` whatever
the two behaviour policies are, and the bootstrap test of Eq. 10 compares them. The π_μ of each
state is NSD-RL's Rényi-optimal target (Eq. 14–24), as in
:func:`~torchrl_nsd.detection.change_test`.

**Which H.** Each test picks H from a grid (``horizons``) on its own two batches: the largest H
such that it and every shorter H of the grid keep the Kish effective sample sizes
``ESS_H = (Σw)² / Σw²`` of the H-step weights ``w_j = Π_{t<H} π_μ/π_b`` at
``min(ESS_H(D_i)/n_i, ESS_H(D_{i−k})/n_{i−k}) ≥ min_ess_ratio`` (n: the rows counted at H);
if the smallest H does not, the smallest (an H with fewer than 2 rows on a side is passed over). The rule reads only the log-ratios (actions and
states), never the rewards; it is still a choice on the same data, whose effect on the size is
measured against the fixed-H tests on the same batches (the repository's
``docs/benchmark/short_horizon.md``: 4.2 ± 0.5 % at α = 0.05 over 1439 tests while G(PO)MDP learns).

**Which rows.** A row counts at H when it starts an episode (every row does, in the library's
``[N, T]`` layout) and at least H of its steps were *observed*: the steps its ``mask_key``
(TorchRL's ``("collector", "mask")``) allows, all T without one. Steps after its episode ended
are observed (they are the first-episode mask's padding, reward 0), so an episode that ended
before H counts with its whole return, and a fragment that a batch cut after H steps counts
whether or not its episode completed. A row is never selected by its content (its length, its
end), only by its window, so the counted rows are distributed like any episode start.
(A collector that marks its cuts ``done``, e.g. ``set_truncated=True``, ends the row there: keep
H at most the rows' cut length, or the cut rows' returns are cut.)

The blind spot: a change that acts only after step H is invisible to the test.

Examples:
    Two batches of a 1-d Gaussian policy whose mean moved (learning), in an unchanged
    environment whose reward is −a²; the behaviour log-probs are the policies' own:

    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_nsd.estimators import PerDecisionISEstimator
    >>> def batch(mean, seed, n=200, t=30):
    ...     g = torch.Generator().manual_seed(seed)
    ...     loc, scale = torch.full((n, t, 1), mean), torch.ones(n, t, 1)
    ...     action = loc + torch.randn(n, t, 1, generator=g)
    ...     log_prob = torch.distributions.Normal(loc, scale).log_prob(action).sum(-1)
    ...     td = TensorDict({"action": action, "action_log_prob": log_prob,
    ...                      "next": {"reward": -action.square(), "done": torch.zeros(n, t, 1, dtype=torch.bool)}},
    ...                     batch_size=[n, t])
    ...     return td, (loc, scale)
    >>> (new, p_new), (old, p_old) = batch(0.3, 0), batch(0.0, 1)
    >>> est = PerDecisionISEstimator(behaviour_log_prob_key="action_log_prob")
    >>> test = ShortHorizonTest(horizons=(5, 10, 30), min_ess_ratio=0.5)
    >>> (res,) = test.from_distributions("gaussian", (p_new, p_old), (p_new, p_old), new, old, estimator=est,
    ...                                  generator=torch.Generator().manual_seed(0))
    >>> res.horizon, res.num_new, res.ess_new >= 0.5 * res.num_new, res.reject
    (10, 200, True, False)
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from ..._validation import check_positive_int, check_probability
from ..bootstrap import bootstrap_mean_test
from ..policy_support import check_same_bijection
from .nsd_rl import ChangeTestResult, evaluate_pair, target_log_prob

__all__ = ["DEFAULT_HORIZONS", "ShortHorizonResult", "ShortHorizonTest"]

DEFAULT_HORIZONS = (5, 10, 20, 50, 100, 200)
"""The grid of horizons H a :class:`ShortHorizonTest` chooses from (clipped to the rows' length)."""


@dataclass
class ShortHorizonResult(ChangeTestResult):
    """A :class:`~torchrl_nsd.detection.ChangeTestResult` of the H-step test, with its H and row counts.

    ``estimate_*`` are Ĵ_H of each batch, ``ess_*`` the Kish ESS of their H-step weights.
    """

    horizon: int = 0
    num_new: int = 0  # rows of D_i that count at this H
    num_old: int = 0


def _squeezed(td: TensorDictBase, key) -> torch.Tensor:
    value = td.get(key)
    while value.ndim > td.batch_dims:
        value = value.squeeze(-1)
    return value


class ShortHorizonTest:
    """NSD-RL's test on the H-step return ``J_H(π_μ)``, H chosen per test from the data.

    Args:
        horizons: the grid of H (positive ints); an H longer than the longest row is clipped
            to that length.
        min_ess_ratio: the ESS floor of the choice of H, as a share of each batch's counted
            rows (see the module docstring).

    An instance has :func:`~torchrl_nsd.detection.change_test`'s signature, so it is a
    ``test=`` of :class:`~torchrl_nsd.NonStationarityDetector` (``test="short_horizon"`` is
    ``ShortHorizonTest()``); :meth:`from_distributions` is the same test on distributions the
    caller evaluated (the seed engine's path,
    :meth:`~torchrl_nsd.engines.SeedBatchedRunner.change_tests` with ``test=``).
    """

    def __init__(self, horizons: Sequence[int] = DEFAULT_HORIZONS, min_ess_ratio: float = 0.5):
        horizons = [check_positive_int("horizons", h) for h in horizons]
        if not horizons:
            raise ValueError("horizons must hold at least one horizon")
        self.horizons = tuple(sorted(set(horizons)))
        self.min_ess_ratio = check_probability("min_ess_ratio", min_ess_ratio)

    def __repr__(self) -> str:
        return f"ShortHorizonTest(horizons={self.horizons}, min_ess_ratio={self.min_ess_ratio})"

    def __call__(self, policy, batch_new, params_new, batch_old, params_old, *, estimator, alpha: float = 0.05,
                 num_resamples: int = 1000, generator=None, action_key="action") -> ShortHorizonResult:
        """The test between two ``[N, T]`` batches and their policies' parameters (as :func:`change_test`)."""
        kind, on_new, on_old = evaluate_pair(policy, params_new, params_old, batch_new, batch_old)
        (res,) = self.from_distributions(kind, on_new, on_old, batch_new, batch_old, estimator=estimator,
                                         alpha=alpha, num_resamples=num_resamples, generator=generator,
                                         action_key=action_key)
        return res

    def from_distributions(self, kind: str, on_new, on_old, batch_new: TensorDictBase, batch_old: TensorDictBase, *,
                           estimator, alpha: float = 0.05, num_resamples: int = 1000, generator=None,
                           action_key="action") -> list[ShortHorizonResult]:
        """The test of each leading element of ``[..., N, T]`` batches, from the policies' distributions.

        The arguments are those of :func:`~torchrl_nsd.detection.change_tests.nsd_rl.change_test_from_distributions`.
        Returns one :class:`ShortHorizonResult` per leading element (flat order); each element
        chooses its own H, and draws its bootstrap from its generator (one per element, or one
        shared).
        """
        if kind == "squashed_gaussian":  # the Jacobians cancel only for one shared bijection
            check_same_bijection(*(params[2] for pair in (on_new, on_old) for params in pair))
        sides = []
        for td, (p_new, p_old) in ((batch_new, on_new), (batch_old, on_old)):
            td = td.copy()
            td.set(estimator.target_log_prob_key, target_log_prob(kind, p_new, p_old, td, estimator, action_key))
            sides.append(td.reshape(-1, *td.batch_size[-2:]))
        if sides[0].shape[0] != sides[1].shape[0]:
            raise ValueError("batch_new and batch_old must have the same leading dimensions")
        count = sides[0].shape[0]
        if generator is None or isinstance(generator, torch.Generator):
            generator = [generator] * count
        if len(generator) != count:
            raise ValueError(f"expected {count} generators (one per test), got {len(generator)}")
        return [self._one(sides[0][e], sides[1][e], estimator, alpha, num_resamples, generator[e])
                for e in range(count)]

    def _window(self, td: TensorDictBase, estimator) -> torch.Tensor:
        """Each row's observed steps: those its ``mask_key`` allows (all ``T`` without one)."""
        if td.get(estimator.mask_key, None) is None:
            return torch.full(td.batch_size[:1], td.shape[-1], device=td.device)
        return _squeezed(td, estimator.mask_key).to(torch.bool).sum(-1)

    def _at(self, td: TensorDictBase, window: torch.Tensor, horizon: int, estimator):
        """The counted rows at ``horizon``: their PDIS_H values, their ESS and their number."""
        keep = window >= horizon
        n = int(keep.sum())
        if n == 0:
            return None, 0.0, 0
        out = estimator(td[keep][:, :horizon])
        ess = float(estimator.effective_sample_size(out.get(estimator.log_weight_key)))
        return out.get(estimator.out_key), ess, n

    def _one(self, new: TensorDictBase, old: TensorDictBase, estimator, alpha, num_resamples, generator):
        longest = max(new.shape[-1], old.shape[-1])
        grid = sorted({min(h, longest) for h in self.horizons})
        rows = (self._window(new, estimator), self._window(old, estimator))
        chosen = None  # (horizon, (pdis, ess, n) of each side)
        for horizon in grid:
            at = (self._at(new, rows[0], horizon, estimator), self._at(old, rows[1], horizon, estimator))
            if min(at[0][2], at[1][2]) < 2:  # a side with fewer than 2 rows: no test at this H
                continue
            ok = min(at[0][1] / at[0][2], at[1][1] / at[1][2]) >= self.min_ess_ratio
            if chosen is None or ok:  # the smallest testable H, then the largest that keeps the floor
                chosen = (horizon, at)
            if not ok:
                break
        if chosen is None:  # fewer than 2 counted rows at every H: a degenerate test (ESS 0)
            return ShortHorizonResult(reject=False, statistic=0.0, pvalue=1.0, estimate_new=math.nan,
                                      estimate_old=math.nan, ess_new=0.0, ess_old=0.0)
        horizon, ((pdis_new, ess_new, n_new), (pdis_old, ess_old, n_old)) = chosen
        if not bool(torch.isfinite(pdis_new).all() and torch.isfinite(pdis_old).all()):
            raise ValueError("short-horizon test: the PDIS estimates overflow (inf importance weights)")
        res = bootstrap_mean_test(pdis_new, pdis_old, alpha=alpha, num_resamples=num_resamples, generator=generator)
        return ShortHorizonResult(
            reject=bool(res.reject), statistic=float(res.statistic), pvalue=float(res.pvalue),
            estimate_new=float(pdis_new.mean()), estimate_old=float(pdis_old.mean()),
            ess_new=ess_new, ess_old=ess_old, horizon=horizon, num_new=n_new, num_old=n_old,
        )
