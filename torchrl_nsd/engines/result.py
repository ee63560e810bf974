"""The outcome of one run with the paper's Section 6 definitions (false positive/negative, delay)."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass

__all__ = ["RunResult", "classify_detection"]


@dataclass
class RunResult:
    """Outcome of one run, with the paper's Section 6 definitions."""

    config: dict
    returns: list[float]
    detections: list[int]
    first_detection: int | None
    outcome: str  # "true_positive", "false_positive", "false_negative" or "no_drift"
    delay: int | None  # first detection − i*
    seconds: float

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def of(cls, cfg, returns: list[float], detections: list[int], seconds: float) -> "RunResult":
        """The result of a finished run of ``cfg``, classified with :func:`classify_detection`."""
        first = detections[0] if detections else None
        outcome, delay = classify_detection(first, cfg.drift_onset, cfg.iterations, cfg.drift)
        return cls(
            config=asdict(cfg),
            returns=list(returns), detections=list(detections), first_detection=first,
            outcome=outcome, delay=delay, seconds=seconds,
        )


def classify_detection(first_detection: int | None, onset: int, iterations: int, drift: bool = True):
    """Section 6: false positive when î < i*, false negative when none by I − 1, delay = î − i*.

    Examples:
        >>> classify_detection(304, 300, 500)
        ('true_positive', 4)
        >>> classify_detection(120, 300, 500)
        ('false_positive', None)
        >>> classify_detection(None, 300, 500)
        ('false_negative', None)
    """
    if first_detection is not None and first_detection < onset:
        return "false_positive", None
    if not drift:
        return ("no_drift", None) if first_detection is None else ("false_positive", None)
    if first_detection is None or first_detection > iterations - 1:
        return "false_negative", None
    return "true_positive", int(first_detection - onset)
