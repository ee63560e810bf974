"""The "Guess a Number" task of Section 3 and the reproduction of Tables 1 and 2.

A single-state task with a one-dimensional continuous action ``a`` and reward
``r(a) = exp(-(a - μ)² / (2σ)) / (σ √(2π))`` (the paper's formula, with μ = −4, σ = 10 in its
example, i.e. ``exp(-(a + 4)² / 20) / (10 √(2π))``). Every episode is one step, so the
per-decision IS estimate of Eq. 7 is the importance weight times the reward.

Under H0 (the task does not change) the two batches sampled by π_{θ_{i−k}} and π_{θ_i} are
re-weighted towards the same target π_μ, so their IS estimates share an expectation; the
fraction of bootstrap tests that reject is the type I error. Table 1 varies π_μ, Table 2
moves π_{θ_{i−k}} away while π_μ is always the optimum of Eq. 9.

Each repetition estimates the type I error from ``num_tests`` tests; the tables report the
mean and the standard deviation over ``num_repetitions`` repetitions (with 100 tests per
repetition the binomial standard deviation at α = 0.05 is 0.022, the size of the paper's
0.0206, which suggests the paper used 100 tests per repetition as well).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from .._validation import check_positive_int, check_positive_real, check_probability
from ..detection import (
    bootstrap_mean_test,
    log_d2_gaussian,
    optimal_target_gaussian,
)

__all__ = [
    "GuessANumber",
    "TypeIErrorResult",
    "estimate_type_i_error",
    "reproduce_table1",
    "reproduce_table2",
    "PAPER_TABLE1",
    "PAPER_TABLE2",
    "format_table1",
    "format_table2",
]

Gaussian = tuple[float, float]  # (mean, standard deviation)

# (π_μ, mean type I error, std, objective of Eq. 9); π_{θ_{i−k}} = N(10, 13), π_{θ_i} = N(−1, 4).
PAPER_TABLE1: list[tuple[Gaussian | None, float, float, float]] = [
    (None, 0.0462, 0.0206, 3.95),  # optimal π_μ = N(−0.3487, 4.846)
    ((4.0, 4.5), 0.0578, 0.0206, 9.21),
    ((8.0, 2.0), 0.109, 0.0315, 31.96),
    ((8.0, 5.0), 0.1687, 0.0333, 128237.5),
]
# (π_{θ_{i−k}}, mean type I error, std, objective of Eq. 9); π_{θ_i} = N(−1, 4), optimal π_μ.
PAPER_TABLE2: list[tuple[Gaussian, float, float, float]] = [
    ((1.0, 13.0), 0.0478, 0.0231, 3.12),
    ((10.0, 13.0), 0.0462, 0.0206, 3.95),
    ((35.0, 13.0), 0.0334, 0.017, 47.23),
    ((50.0, 13.0), 0.0087, 0.009, 586.86),
    ((100.0, 13.0), 0.0, 0.0, 7931313070349.74),
]
TABLE1_BEHAVIOUR: tuple[Gaussian, Gaussian] = ((10.0, 13.0), (-1.0, 4.0))


@dataclass(frozen=True)
class GuessANumber:
    """The single-state "Guess a Number" task of Section 3.

    Args:
        target: the number μ to guess (the reward peaks at ``a = target``).
        width: the paper's σ in ``r(a) = exp(-(a - μ)² / (2σ)) / (σ √(2π))``.

    Examples:
        >>> task = GuessANumber()
        >>> round(float(task.reward(torch.tensor(-4.0))), 6)  # 1 / (10 √(2π))
        0.039894
    """

    target: float = -4.0
    width: float = 10.0

    def __post_init__(self):
        check_positive_real("width", self.width)

    def reward(self, action: torch.Tensor) -> torch.Tensor:
        """Reward of each action (any shape)."""
        action = torch.as_tensor(action, dtype=torch.float64)
        return torch.exp(-((action - self.target) ** 2) / (2 * self.width)) / (
            self.width * math.sqrt(2 * math.pi)
        )


@dataclass
class TypeIErrorResult:
    """Type I error of the bootstrap test under H0 for one pair of behaviour policies."""

    target: Gaussian
    behaviour_old: Gaussian
    behaviour_new: Gaussian
    objective: float  # d2(π_μ‖π_{θ_{i−k}}) + d2(π_μ‖π_{θ_i}), Eq. 9
    mean: float
    std: float
    per_repetition: torch.Tensor = field(repr=False)


def _normal_log_prob(x: torch.Tensor, loc: float, scale: float) -> torch.Tensor:
    return torch.distributions.Normal(loc, scale).log_prob(x)


def estimate_type_i_error(
    behaviour_old: Gaussian = TABLE1_BEHAVIOUR[0],
    behaviour_new: Gaussian = TABLE1_BEHAVIOUR[1],
    target: Gaussian | None = None,
    *,
    task: GuessANumber | None = None,
    num_samples: int = 100,
    num_tests: int = 100,
    num_repetitions: int = 20,
    alpha: float = 0.05,
    num_resamples: int = 1000,
    generator: torch.Generator | None = None,
    chunk_size: int = 250,
) -> TypeIErrorResult:
    """Estimate the type I error of the IS-weighted bootstrap test on Guess a Number.

    Args:
        behaviour_old: ``(mean, std)`` of π_{θ_{i−k}}.
        behaviour_new: ``(mean, std)`` of π_{θ_i}.
        target: ``(mean, std)`` of π_μ; ``None`` takes the optimum of Eq. 9.
        task: the task (default :class:`GuessANumber` with μ = −4, σ = 10).
        num_samples: episodes per batch (N).
        num_tests: bootstrap tests per repetition.
        num_repetitions: repetitions over which mean and std are reported.
        alpha: level of each test.
        num_resamples: bootstrap resamples B per test.
        generator: a seeded :class:`torch.Generator` for reproducibility.
        chunk_size: tests evaluated in one batched call (bounds memory).

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> res = estimate_type_i_error(num_tests=20, num_repetitions=2, num_resamples=200, generator=g)
        >>> 0.0 <= res.mean <= 1.0
        True
    """
    task = task or GuessANumber()
    num_samples = check_positive_int("num_samples", num_samples, minimum=2)
    num_tests = check_positive_int("num_tests", num_tests)
    num_repetitions = check_positive_int("num_repetitions", num_repetitions)
    alpha = check_probability("alpha", alpha)
    chunk_size = check_positive_int("chunk_size", chunk_size)
    for name, (_, s) in (("behaviour_old", behaviour_old), ("behaviour_new", behaviour_new)):
        check_positive_real(f"{name} standard deviation", s)
    if target is None:  # Eq. 14: the single state makes Eq. 9 a per-state problem
        loc, scale = optimal_target_gaussian(
            torch.tensor([[behaviour_old[0]]], dtype=torch.float64),
            torch.tensor([[behaviour_old[1]]], dtype=torch.float64),
            torch.tensor([[behaviour_new[0]]], dtype=torch.float64),
            torch.tensor([[behaviour_new[1]]], dtype=torch.float64),
        )
        target = (float(loc), float(scale))
    check_positive_real("target standard deviation", target[1])
    t_loc = torch.tensor([target[0]], dtype=torch.float64)
    t_scale = torch.tensor([target[1]], dtype=torch.float64)
    objective = sum(
        float(torch.exp(log_d2_gaussian(t_loc, t_scale, torch.tensor([m]).double(), torch.tensor([s]).double())))
        for m, s in (behaviour_old, behaviour_new)
    )

    total = num_tests * num_repetitions
    rejects = []
    for start in range(0, total, chunk_size):
        size = min(chunk_size, total - start)
        samples = []
        for m, s in (behaviour_old, behaviour_new):
            a = m + s * torch.randn(size, num_samples, generator=generator, dtype=torch.float64)
            log_w = _normal_log_prob(a, *target) - _normal_log_prob(a, m, s)  # Eq. 4
            samples.append(torch.exp(log_w) * task.reward(a))  # Eq. 7 with H = 1
        res = bootstrap_mean_test(
            samples[1], samples[0], alpha=alpha, num_resamples=num_resamples, generator=generator
        )
        rejects.append(torch.as_tensor(res.reject).reshape(-1))
    per_rep = torch.cat(rejects).to(torch.float64).reshape(num_repetitions, num_tests).mean(-1)
    std = float(per_rep.std()) if num_repetitions > 1 else 0.0
    return TypeIErrorResult(
        target=target,
        behaviour_old=tuple(behaviour_old),
        behaviour_new=tuple(behaviour_new),
        objective=objective,
        mean=float(per_rep.mean()),
        std=std,
        per_repetition=per_rep,
    )


def reproduce_table1(*, generator: torch.Generator | None = None, **kwargs) -> list[TypeIErrorResult]:
    """Table 1: type I error for the paper's four choices of π_μ (first row: the optimum)."""
    old, new = TABLE1_BEHAVIOUR
    return [
        estimate_type_i_error(old, new, target, generator=generator, **kwargs)
        for target, *_ in PAPER_TABLE1
    ]


def reproduce_table2(*, generator: torch.Generator | None = None, **kwargs) -> list[TypeIErrorResult]:
    """Table 2: type I error as π_{θ_{i−k}} moves away from π_{θ_i} = N(−1, 4), optimal π_μ."""
    new = TABLE1_BEHAVIOUR[1]
    return [
        estimate_type_i_error(old, new, None, generator=generator, **kwargs)
        for old, *_ in PAPER_TABLE2
    ]


def _fmt_gauss(g: Gaussian) -> str:
    return f"N({g[0]:.4g}, {g[1]:.4g})"


def _markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


_OURS_VS_PAPER = ["type I error (ours)", "std (ours)", "Eq. 9 (ours)",
                  "type I error (paper)", "std (paper)", "Eq. 9 (paper)"]


def _cells(res: TypeIErrorResult, paper) -> list[str]:
    _, p_mean, p_std, p_obj = paper
    return [f"{res.mean:.4f}", f"{res.std:.4f}", f"{res.objective:.6g}", str(p_mean), str(p_std), str(p_obj)]


def format_table1(results: list[TypeIErrorResult]) -> str:
    """Markdown table of reproduced Table 1 next to the paper's values."""
    rows = [[_fmt_gauss(r.target)] + _cells(r, p) for r, p in zip(results, PAPER_TABLE1)]
    return _markdown(["π_μ"] + _OURS_VS_PAPER, rows)


def format_table2(results: list[TypeIErrorResult]) -> str:
    """Markdown table of reproduced Table 2 next to the paper's values."""
    rows = [[_fmt_gauss(r.behaviour_old), _fmt_gauss(r.target)] + _cells(r, p) for r, p in zip(results, PAPER_TABLE2)]
    return _markdown(["π_{θ_{i−k}}", "π_μ (ours)"] + _OURS_VS_PAPER, rows)
