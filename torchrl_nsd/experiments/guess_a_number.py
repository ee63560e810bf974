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
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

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
    "SIZE_VS_N_SAMPLES",
    "SizePoint",
    "default_num_tests",
    "size_versus_n",
    "format_size_versus_n",
    "plot_size_versus_n",
    "write_size_versus_n",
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

    def expected_reward(self, policy: Gaussian) -> float:
        """E_{a∼N(mean, std²)}[r(a)], in closed form: r is a Gaussian density in ``a`` times ``σ^{-1/2}``.

        This is the common expectation of both IS estimates under H0 (a policy's J).

        Examples:
            >>> task = GuessANumber()
            >>> round(task.expected_reward((2.0, 3.0)), 5)
            0.01122
            >>> a = 2.0 + 3.0 * torch.randn(10**6, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
            >>> round(float(task.reward(a).mean()), 4)  # Monte Carlo
            0.0112
        """
        var = policy[1] ** 2 + self.width
        return math.exp(-((policy[0] - self.target) ** 2) / (2 * var)) / math.sqrt(2 * math.pi * var * self.width)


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
    # IS estimate (batch mean of Eq. 7) of every test, columns (π_{θ_{i−k}}, π_{θ_i})
    batch_means: torch.Tensor | None = field(default=None, repr=False)
    rejected: torch.Tensor | None = field(default=None, repr=False)  # bool, one per test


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
    progress: Callable[[int], object] | None = None,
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
        progress: called with the number of tests just done after each chunk (e.g. a tqdm
            bar's ``update``).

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
    rejects, means = [], []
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
        means.append(torch.stack([x.mean(-1) for x in samples], -1))
        if progress is not None:
            progress(size)
    rejected = torch.cat(rejects)
    per_rep = rejected.to(torch.float64).reshape(num_repetitions, num_tests).mean(-1)
    std = float(per_rep.std()) if num_repetitions > 1 else 0.0
    return TypeIErrorResult(
        target=target,
        behaviour_old=tuple(behaviour_old),
        behaviour_new=tuple(behaviour_new),
        objective=objective,
        mean=float(per_rep.mean()),
        std=std,
        per_repetition=per_rep,
        batch_means=torch.cat(means),
        rejected=rejected,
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


# --- Size of the test against the batch size N (the paper does not state its N) -----------------

SIZE_VS_N_SAMPLES: tuple[int, ...] = (10, 30, 100, 300, 1000, 3000, 10000)
_SIZE_VS_N_MARKER = "<!-- generated by `torchrl-nsd tables --size-vs-n`; text above this line is kept -->"


def default_num_tests(num_samples: int) -> int:
    """Tests per estimate in :func:`size_versus_n`: 2 000 up to N = 500, then 10⁶ / N, at least 100.

    A test costs about B · 2N resampled values, so this keeps every N at a similar cost from
    N = 1 000 on (≈ 20 s per Table 2 row at B = 1 000 on one core).

    Examples:
        >>> [default_num_tests(n) for n in (10, 300, 1000, 3000, 10000, 10**6)]
        [2000, 2000, 1000, 333, 100, 100]
    """
    num_samples = check_positive_int("num_samples", num_samples)
    return int(min(2000, max(100, 10**6 // num_samples)))


@dataclass(frozen=True)
class SizePoint:
    """Type I error of one Table 2 row at one batch size N, pooled over ``num_tests`` tests.

    ``old_median_ratio`` and ``new_median_ratio`` are the medians over the tests of each batch's
    IS estimate divided by its expectation J(π_μ) (1 for a well-behaved estimator);
    ``old_below_new`` is the fraction of the rejections in which the batch of π_{θ_{i−k}} had the
    smaller estimate.
    """

    behaviour_old: Gaussian
    behaviour_new: Gaussian
    target: Gaussian
    objective: float
    num_samples: int
    num_tests: int
    rejections: int
    alpha: float
    paper: float | None
    old_median_ratio: float
    new_median_ratio: float
    old_below_new: float

    @property
    def size(self) -> float:
        """The type I error, the fraction of the tests that reject H0 (which holds)."""
        return self.rejections / self.num_tests

    @property
    def standard_error(self) -> float:
        """Binomial standard error sqrt(p̂ (1 − p̂) / tests) (0 when no or every test rejects)."""
        p = self.size
        return math.sqrt(p * (1.0 - p) / self.num_tests)

    @property
    def z_versus_paper(self) -> float | None:
        """The z-score of our count if the true size were the paper's value, (p̂ − paper) / sqrt(paper (1 − paper) / tests)
        (``None`` without a paper value; ±inf for a paper value of 0 or 1)."""
        if self.paper is None:
            return None
        se = math.sqrt(self.paper * (1.0 - self.paper) / self.num_tests)
        diff = self.size - self.paper
        return diff / se if se > 0 else (0.0 if diff == 0 else math.copysign(math.inf, diff))

    @property
    def matches_paper(self) -> bool | None:
        """Whether ``|z_versus_paper| ≤ 2``, i.e. our estimate is within binomial error of the paper's value."""
        z = self.z_versus_paper
        return None if z is None else abs(z) <= 2.0


def _point_seed(seed: int, behaviour_old: Gaussian, num_samples: int) -> int:
    # one stream per (row, N): an estimate does not depend on which other rows or N are measured
    return zlib.crc32(repr((int(seed), tuple(map(float, behaviour_old)), int(num_samples))).encode())


def size_versus_n(
    num_samples: Sequence[int] = SIZE_VS_N_SAMPLES,
    behaviours: Sequence[Gaussian] | None = None,
    *,
    num_tests: int | Callable[[int], int] = default_num_tests,
    behaviour_new: Gaussian = TABLE1_BEHAVIOUR[1],
    alpha: float = 0.05,
    num_resamples: int = 1000,
    seed: int = 0,
    progress: bool = False,
) -> list[SizePoint]:
    """Type I error of the Table 2 set-up (optimal π_μ) for each π_{θ_{i−k}} and each batch size N.

    Every (row, N) pair runs :func:`estimate_type_i_error` with its own seeded generator and
    pools its tests (one repetition), so its binomial standard error is
    :attr:`SizePoint.standard_error`.

    Args:
        num_samples: batch sizes N (episodes per batch) to measure.
        behaviours: π_{θ_{i−k}} as ``(mean, std)``; default the five rows of Table 2.
        num_tests: tests per estimate, an int or a function of N (default :func:`default_num_tests`).
        behaviour_new: π_{θ_i} (Table 2: N(−1, 4)).
        alpha: level of each test.
        num_resamples: bootstrap resamples B per test.
        seed: base seed; each (row, N) derives its own generator from it.
        progress: show a tqdm bar counting tests.

    Returns:
        One :class:`SizePoint` per (row, N), rows outer, N inner.

    Examples:
        >>> pts = size_versus_n([10, 30], [(1.0, 13.0)], num_tests=20, num_resamples=50)
        >>> [(p.num_samples, p.num_tests) for p in pts], all(0 <= p.size <= 1 for p in pts)
        ([(10, 20), (30, 20)], True)
    """
    from tqdm.auto import tqdm

    sizes = [check_positive_int("num_samples", n, minimum=2) for n in num_samples]
    rows = [tuple(map(float, b)) for b in (behaviours if behaviours is not None else [r[0] for r in PAPER_TABLE2])]
    tests_of = num_tests if callable(num_tests) else (lambda _n: num_tests)
    counts = {n: check_positive_int("num_tests", tests_of(n)) for n in sizes}
    paper = {tuple(map(float, r[0])): r[1] for r in PAPER_TABLE2}
    task = GuessANumber()
    points = []
    with tqdm(total=len(rows) * sum(counts.values()), unit="test", desc="size vs N", disable=not progress) as bar:
        for old in rows:
            for n in sizes:
                res = estimate_type_i_error(
                    old, behaviour_new, None, task=task, num_samples=n, num_tests=counts[n], num_repetitions=1,
                    alpha=alpha, num_resamples=num_resamples,
                    generator=torch.Generator().manual_seed(_point_seed(seed, old, n)),
                    chunk_size=max(1, min(250, 200_000 // n)), progress=bar.update,
                )
                ratio = res.batch_means / task.expected_reward(res.target)
                low = (res.batch_means[:, 0] < res.batch_means[:, 1])[res.rejected]
                points.append(SizePoint(
                    behaviour_old=old, behaviour_new=tuple(behaviour_new), target=res.target,
                    objective=res.objective, num_samples=n, num_tests=counts[n],
                    rejections=int(res.rejected.sum()), alpha=alpha, paper=paper.get(old),
                    old_median_ratio=float(ratio[:, 0].median()), new_median_ratio=float(ratio[:, 1].median()),
                    old_below_new=float(low.double().mean()) if low.numel() else math.nan,
                ))
    return points


def _by_row(points: Sequence[SizePoint]) -> dict[Gaussian, list[SizePoint]]:
    rows: dict[Gaussian, list[SizePoint]] = {}
    for p in points:
        rows.setdefault(p.behaviour_old, []).append(p)
    return rows


def format_size_versus_n(points: Sequence[SizePoint]) -> str:
    """Markdown: the size ``p̂ ± SE`` per Table 2 row (lines) and N (columns), ✓ where it is within
    2 binomial SE of the paper's value; then the median relative IS estimate of each batch.

    Examples:
        >>> pts = size_versus_n([10], [(1.0, 13.0)], num_tests=20, num_resamples=50)
        >>> print(format_size_versus_n(pts).splitlines()[2])
        | π_{θ_{i−k}} | Eq. 9 | paper | N = 10 |
    """
    rows = _by_row(points)
    sizes = sorted({p.num_samples for p in points})
    head = ["π_{θ_{i−k}}", "Eq. 9", "paper"] + [f"N = {n}" for n in sizes]

    def table(cell) -> str:
        lines = []
        for old, pts in rows.items():
            at = {p.num_samples: p for p in pts}
            paper = "—" if pts[0].paper is None else f"{pts[0].paper:g}"
            lines.append([_fmt_gauss(old), f"{pts[0].objective:.4g}", paper]
                         + [cell(at[n]) if n in at else "" for n in sizes])
        return _markdown(head, lines)

    def size_cell(p: SizePoint) -> str:
        return f"{p.size:.3f} ± {p.standard_error:.3f}" + (" ✓" if p.matches_paper else "")

    tests = {n: sorted({p.num_tests for p in points if p.num_samples == n}) for n in sizes}
    counts = ", ".join(f"N = {n}: {'/'.join(map(str, t))}" for n, t in tests.items())
    ratios = table(lambda p: f"{p.old_median_ratio:.3g} / {p.new_median_ratio:.3g}")
    low = table(lambda p: "—" if math.isnan(p.old_below_new) else f"{p.old_below_new:.2f}")
    return (
        f"Type I error at α = {points[0].alpha:g} (rejections / tests ± binomial SE; ✓: within 2 SE of the "
        f"paper's value, SE taken at the paper's value)\n\n{table(size_cell)}\n\n"
        f"Tests per estimate: {counts}.\n\n"
        "Median over the tests of each batch's IS estimate divided by its expectation J(π_μ) "
        "(π_{θ_{i−k}} batch / π_{θ_i} batch; 1 = a typical batch estimates J right)\n\n"
        f"{ratios}\n\nShare of the rejections in which the π_{{θ_{{i−k}}}} batch had the smaller estimate\n\n{low}"
    )


def plot_size_versus_n(points: Sequence[SizePoint], path: str | Path) -> Path:
    """Size against N (log axis), one line per Table 2 row with ±1 SE bars, the paper's value as a
    star at the right (its N is not stated) and α as a horizontal line; right panel: zoom on 0–0.15."""
    from .plotting import _plt

    plt = _plt()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = _by_row(points)
    n_max = max(p.num_samples for p in points)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, top in zip(axes, (1.0, 0.15)):
        for j, (old, pts) in enumerate(rows.items()):
            colour = f"C{j}"
            ax.errorbar([p.num_samples for p in pts], [p.size for p in pts], [p.standard_error for p in pts],
                        marker="o", ms=4, capsize=2, color=colour,
                        label=f"π_θ(i−k) = {_fmt_gauss(old)} (Eq. 9 = {pts[0].objective:.3g})")
            if pts[0].paper is not None:
                ax.plot([2.2 * n_max], [pts[0].paper], marker="*", ms=12, color=colour, ls="none",
                        label="paper (N not stated)" if j == 0 else None)
        ax.axhline(points[0].alpha, color="k", ls="--", lw=1, label=f"α = {points[0].alpha:g}")
        ax.set_xscale("log")
        ax.set_ylim(-0.02 * top, top)
        ax.set_xlabel("N (episodes per batch)")
        ax.set_ylabel("type I error")
        ax.grid(alpha=0.3)
    axes[0].set_title("Table 2 rows: size of the IS bootstrap test against N")
    axes[1].set_title("zoom (stars at the right: the paper's values)")
    axes[0].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_size_versus_n(points: Sequence[SizePoint], out: str | Path, *, note: str = "") -> dict[str, Path]:
    """Write ``size_vs_n.csv``, ``size_vs_n.md`` and ``size_vs_n.png`` into ``out``.

    The markdown file's text above its generated-part marker (a hand-written summary) is kept
    when the file is rewritten; ``note`` (e.g. the command and its wall time) heads the generated part.

    Examples:
        >>> import tempfile
        >>> pts = size_versus_n([10], [(1.0, 13.0)], num_tests=5, num_resamples=20)
        >>> with tempfile.TemporaryDirectory() as d:
        ...     sorted(write_size_versus_n(pts, d, note="demo"))
        ['csv', 'md', 'png']
    """
    import csv

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out / "size_vs_n.csv", out / "size_vs_n.md"
    fields = ["behaviour_old", "behaviour_new", "target", "objective", "num_samples", "num_tests", "rejections",
              "size", "standard_error", "paper", "z_versus_paper", "matches_paper", "old_median_ratio",
              "new_median_ratio", "old_below_new"]
    with csv_path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(fields)
        for p in points:
            row = []
            for k in fields:
                v = getattr(p, k)
                row.append(_fmt_gauss(v) if k in ("behaviour_old", "behaviour_new", "target")
                           else "" if v is None else f"{v:.6g}" if isinstance(v, float) else v)
            w.writerow(row)
    kept = ""
    if md_path.exists() and _SIZE_VS_N_MARKER in (text := md_path.read_text()):
        kept = text.split(_SIZE_VS_N_MARKER)[0]
    body = (note + "\n\n" if note else "") + format_size_versus_n(points) + "\n\n![size against N](size_vs_n.png)\n"
    md_path.write_text(f"{kept}{_SIZE_VS_N_MARKER}\n\n{body}")
    return {"csv": csv_path, "md": md_path, "png": plot_size_versus_n(points, out / "size_vs_n.png")}
