"""Many configurations of the same seeds, each shared prefix of training computed once.

Runs that differ only in what acts *later* are bitwise identical until it acts: NSD-RL and the
G(PO)MDP baseline until the activation ī (nothing of the detector acts before it), ramps of the
same onset until they part (e = 0.2 with c = 10 and c = 20 until i* + 10), every configuration of
one task until its drift's onset. :func:`branch_point` says where two configurations part;
:func:`run_branched` trains a tree: the prefix every configuration of a group shares once, then
a :meth:`~torchrl_nsd.engines.SeedBatchedRunner.fork` per group that parts there, recursively.
Each result equals the run trained alone from iteration 0, bitwise (``tests/test_fork.py``).

Examples:
    >>> import dataclasses
    >>> from torchrl_nsd import NSDConfig
    >>> nsd = NSDConfig(iterations=8, num_envs=4, horizon=10, drift_onset=5, activation=3, window=2,
    ...                 num_resamples=50, progress_bar=False)
    >>> baseline = dataclasses.replace(nsd, detector=False)
    >>> later = dataclasses.replace(nsd, drift_onset=6)
    >>> branch_point(nsd, baseline), branch_point(nsd, later), branch_point(nsd, dataclasses.replace(nsd, lr=0.01))
    (3, 6, 0)
    >>> results = run_branched([nsd, baseline, later], seeds=[0, 1])
    >>> [len(r) for r in results], results[0][1].returns == SeedBatchedRunner(nsd, [0, 1]).run()[1].returns
    ([2, 2, 2], True)
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch

from .result import RunResult
from .seed_batched import FORK_DETECTION_FIELDS, FORK_DRIFT_FIELDS, SeedBatchedRunner
from .trainer import NSDConfig, drift_schedule

__all__ = ["branch_point", "run_branched"]


def branch_point(a: NSDConfig, b: NSDConfig) -> int:
    """The length of the training prefix ``a`` and ``b`` share: the first iteration that may differ.

    0 when they differ in anything but the drift and the detection
    (:data:`~torchrl_nsd.engines.seed_batched.FORK_DRIFT_FIELDS`,
    :data:`~torchrl_nsd.engines.seed_batched.FORK_DETECTION_FIELDS`); otherwise the first
    iteration at which their drifts differ, at most the smaller ī when their detection differs,
    and at most the shorter run's length.
    """
    changed = {f.name for f in dataclasses.fields(a) if f.name != "seed" and getattr(a, f.name) != getattr(b, f.name)}
    if changed - FORK_DRIFT_FIELDS - FORK_DETECTION_FIELDS:
        return 0
    point = min(a.iterations, b.iterations)
    if changed & FORK_DETECTION_FIELDS:
        point = min(point, a.earliest_activation, b.earliest_activation)
    t = torch.arange(point, device="cpu")  # the drift schedules live on the CPU
    differs = (drift_schedule(a)(t) != drift_schedule(b)(t)).nonzero()
    return int(differs[0, 0]) if len(differs) else point


def _groups(configs: Sequence[NSDConfig], idx: list[int], point: int) -> list[list[int]]:
    """``idx`` split where it parts at ``point``: every pair of a group shares more (complete linkage)."""
    groups: list[list[int]] = []
    for i in idx:
        home = next((g for g in groups if all(branch_point(configs[i], configs[j]) > point for j in g)), None)
        if home is None:
            groups.append([i])
        else:
            home.append(i)
    return groups


def run_branched(configs: Sequence[NSDConfig], seeds: Sequence[int], *, progress: bool = False,
                 device: torch.device | str | None = None) -> list[list[RunResult]]:
    """Train every configuration of ``configs`` on ``seeds`` with each shared prefix trained once.

    Args:
        configs: the configurations (each one's ``seed`` is ignored, as
            :class:`~torchrl_nsd.engines.SeedBatchedRunner` ignores it).
        seeds: the seeds every configuration trains.
        progress: a tqdm bar over the seed-batched iterations trained.
        device: where the runners train (:class:`~torchrl_nsd.engines.SeedBatchedRunner`'s ``device``).

    Returns:
        Per configuration, one :class:`~torchrl_nsd.engines.result.RunResult` per seed, as
        ``SeedBatchedRunner(cfg, seeds).run()`` returns them (``seconds``: the run's own
        branch, without the prefixes it shares).
    """
    from tqdm.auto import tqdm

    configs = list(configs)
    if not configs:
        raise ValueError("run_branched needs at least one configuration")
    if not all(isinstance(c, NSDConfig) for c in configs):
        raise ValueError("configs must be NSDConfig instances")
    results: list = [None] * len(configs)
    bar = tqdm(disable=not progress, desc=f"{len(configs)} configs x {len(seeds)} seeds", unit="it")

    def grow(runner: SeedBatchedRunner, idx: list[int]) -> None:
        if len(idx) == 1:
            (i,) = idx
            branch = runner.fork(configs[i])
            start = branch.iteration
            results[i] = branch.run()
            bar.update(configs[i].iterations - start)
            return
        point = min(branch_point(configs[i], configs[j]) for i in idx for j in idx if i < j)
        while runner.iteration < point:  # the prefix every configuration of idx shares
            runner.step()
            bar.update(1)
        for group in _groups(configs, idx, point):
            grow(runner.fork(configs[group[0]]), group)

    for family in _groups(configs, list(range(len(configs))), 0):  # those that share nothing apart
        grow(SeedBatchedRunner(configs[family[0]], seeds, device=device), family)
    bar.close()
    return results
