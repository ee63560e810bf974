"""The record of one iteration of a schedule, whatever its decision rule, and a skipped test.

:class:`~torchrl_nsd.detection.protocol.Schedule` (NSD-RL's windowed CUSUM, Page–Hinkley, ADWIN)
returns one :class:`ScheduleRecord` per iteration; its ``history`` is the list of them.

Examples:
    >>> rec = ScheduleRecord(iteration=4, role="test", pvalue=0.01, reject=True, m=1)
    >>> rec.ess is None, rec.to_dict()["pvalue"], ScheduleRecord.from_dict(rec.to_dict()) == rec
    (True, 0.01, True)
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

__all__ = ["ScheduleRecord", "SkippedTest"]


@dataclass(eq=False)
class ScheduleRecord:
    """One iteration of a :class:`Schedule`, whatever its decision rule.

    A field that does not apply to the rule or the iteration is ``None`` (``m`` under a
    streaming rule, ``pvalue`` at a store iteration, ...).

    Attributes:
        iteration: the learning iteration i.
        role: what the engine did with the batch: ``"idle"``, ``"store"``, ``"test"`` (windowed
            CUSUM) or ``"feed"`` (streaming rule, a value was due).
        phase: the schedule's phase after the iteration (``"warmup"``, ``"armed"``, ``"adapting"``).
        mean_return: the batch's mean return; ``nan`` when the batch holds no complete episode.
        alarm: whether a change was detected at this iteration.
        m: the CUSUM statistic m_i after the iteration (Eq. 25).
        value: the standardised value fed to a streaming detector.
        half: with ``reference="fixed"``, the window half (``"idle"``, ``"store"``, ``"test"``).
        pvalue, statistic, reject, ess, estimate_new, estimate_old: the change test's outcome
            (``ess``: the smaller effective sample size of the two batches).
        degenerate: the test was left out of the CUSUM (ESS < 2, or skipped).
        skipped: why the engine could not test (or feed) at this iteration.
        insufficient: a hook's test skipped for too few complete episodes.
        episodes, episodes_old: complete episodes in ``D_i`` and in the reference batch.
        lr: the policy's learning rate after the iteration (hooks).

    Two records are equal when their fields are, a ``nan`` mean return equal to a ``nan`` one
    (both say "no complete episode"), so a history survives a checkpoint round trip equal.
    """

    iteration: int
    role: str
    phase: str | None = None
    mean_return: float = math.nan
    alarm: bool = False
    m: int | None = None
    value: float | None = None
    half: str | None = None
    pvalue: float | None = None
    statistic: float | None = None
    reject: bool | None = None
    ess: float | None = None
    estimate_new: float | None = None
    estimate_old: float | None = None
    degenerate: bool | None = None
    skipped: str | None = None
    insufficient: bool | None = None
    episodes: int | None = None
    episodes_old: int | None = None
    lr: float | None = None

    def __eq__(self, other) -> bool:
        if not isinstance(other, ScheduleRecord):
            return NotImplemented
        return all(a == b or (a != a and b != b)  # nan == nan here
                   for a, b in zip(dataclasses.astuple(self), dataclasses.astuple(other)))

    def to_dict(self) -> dict:
        """Every field as a plain dict (for logs, CSV rows and checkpoints)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ScheduleRecord:
        """The record of :meth:`to_dict` (a checkpoint's history)."""
        return cls(**d)


@dataclass(frozen=True)
class SkippedTest:
    """What a test function returns for a schedule it could not test (e.g. too few episodes)."""

    reason: str
