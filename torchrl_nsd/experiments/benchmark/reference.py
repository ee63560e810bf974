"""NSD-RL against a fixed reference batch: the blind spot of the step at ī + 0.

NSD-RL compares ``D_i`` with ``D_{i−k}``: a step that happens before its first stored batch
(the onset at ī + 0) makes every compared pair post-change, and it is never seen
(``docs/benchmark``: missed in every run). :class:`FixedReferenceObserver` keeps **one**
reference batch and its parameters θ_ref per arming and tests each test-iteration batch ``D_i``
against it with NSD-RL's own test (π_μ between θ_i and θ_ref, PDIS, bootstrap:
:meth:`~torchrl_nsd.engines.SeedBatchedRunner.change_tests`), under NSD-RL's schedule (same k,
K, α, ī, re-arming, windowed CUSUM over the test iterations).

Which batch is the reference: at the first arming, the batch of ī − 1 (the last one collected
*before* ī, so a change at ī + 0 is post-reference); after an alarm, the first store batch after
re-arming (the schedule's ī + 50 + 0: a change in the 0–k iterations before it is invisible
again). With ī = 0 the batch of ī.

What it can see: any change after its reference, at the next test half-window, as long as the
reference stays comparable (π_μ's importance weights over the whole distance θ_ref → θ_i; at the
regime learning rate 1e-5 they stay near 1). What it cannot: a change before the reference; and
its tests are **not independent** (every test of an arming reuses the same reference batch: one
unlucky reference makes a run of rejections), so the ARL0 of Eq. 27 does not hold: the benchmark
measures its false alarms on the stationary scenario instead.

Examples:
    The first reference of a run armed at ī = 2 is the batch of iteration 1 (``lag=0``: of 2).

    >>> from torchrl_nsd.engines import SeedBatchedRunner
    >>> from torchrl_nsd import NSDConfig
    >>> fixed, at = FixedReferenceObserver(), FixedReferenceObserver(lag=0)
    >>> runner = SeedBatchedRunner(NSDConfig(iterations=8, num_envs=8, horizon=10, activation=2, window=2,
    ...                                      num_resamples=50, progress_bar=False), seeds=[0, 1], observers=[fixed, at])
    >>> _ = runner.run()
    >>> fixed.reference_iterations, at.reference_iterations
    ([[1], [1]], [[2], [2]])
"""
from __future__ import annotations

import torch
from tensordict import TensorDict

from ..._validation import check_positive_int
from ...detection.protocol import ScheduleDriver
from ...detection.schedule import NSDSchedule
from .observers import observer_schedules

__all__ = ["FIXED_REFERENCE_SEED_OFFSET", "FixedReferenceObserver"]

FIXED_REFERENCE_SEED_OFFSET = 2 << 32
"""Seed ``s``'s bootstrap generator of the fixed-reference test is seeded with ``s + FIXED_REFERENCE_SEED_OFFSET``."""


class FixedReferenceObserver:
    """NSD-RL's test of each test-iteration batch against one fixed reference per arming.

    The schedule (which batch is the reference, when it is tested, CUSUM, alarms, re-arming) is
    :class:`~torchrl_nsd.detection.NSDSchedule` with ``reference="fixed"``: this observer only
    runs its test beside NSD-RL, with generators of its own.

    Args:
        name: the detector's name in the results.
        lag: the first reference is the batch of ī − ``lag`` (default 1: the last batch before
            arming); ``0``: the batch of ī (collected by the policy the regime learning rate then
            barely moves: no importance-weight collapse, but blind to a change at ī + 0).

    Attributes:
        schedules: one :class:`~torchrl_nsd.detection.NSDSchedule` (``reference="fixed"``) per
            seed (roles, the reference, CUSUM, alarms; no callbacks: it never adapts).
        reference_iterations: per seed, the iterations whose batch became the reference.
    """

    def __init__(self, *, name: str = "nsd_fixed_ref", lag: int = 1):
        self.name = name
        self.lag = check_positive_int("lag", lag, minimum=0)
        self.schedules: list[NSDSchedule] = []

    def bind(self, runner) -> None:
        cfg = runner.cfg
        if not isinstance(cfg.activation, int):
            raise ValueError("FixedReferenceObserver needs a fixed activation iteration, not 'auto'")
        if not cfg.detector:
            raise ValueError("FixedReferenceObserver needs NSDConfig(detector=True)")
        n = runner.num_seeds
        self.schedules = observer_schedules(runner, reference="fixed", reference_lag=self.lag)
        self.generators = [torch.Generator().manual_seed(s + FIXED_REFERENCE_SEED_OFFSET) for s in runner.seeds[:n]]
        self.reference_iterations: list[list[int]] = [[] for _ in range(n)]

    def on_iteration(self, runner, batch: TensorDict) -> None:
        def take(j: int):  # a batch that becomes the reference
            self.reference_iterations[j].append(runner.iteration)
            return runner.payload(batch, j)

        def test(testing, refs, _records):  # NSD-RL's test against the reference, with this observer's streams
            return runner.change_tests(batch, testing, refs, [self.generators[j] for j in testing])

        ScheduleDriver(self.schedules).step(runner.last_returns, payload=take, test=test)

    def alarms(self) -> list[list[int]]:
        """Per seed, the alarm iterations."""
        return [list(s.detections) for s in self.schedules]
