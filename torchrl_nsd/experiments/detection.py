"""One PG-NSD-RL run on a drifting task: train, detect, write the log and the return curve."""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from ..trainers.factory import TrainerConfig, make_trainer

__all__ = ["RunResult", "run", "classify_detection"]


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
    def of(cls, cfg: TrainerConfig, returns: list[float], detections: list[int], seconds: float) -> "RunResult":
        """The result of a finished run of ``cfg``, classified with :func:`classify_detection`."""
        first = detections[0] if detections else None
        outcome, delay = classify_detection(first, cfg.drift_onset, cfg.iterations, cfg.drift)
        return cls(
            config={k: v for k, v in asdict(cfg).items() if k != "extra_hooks"},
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


def run(cfg: TrainerConfig, out_dir: str | Path | None = None) -> RunResult:
    """Train one run of ``cfg``; with ``out_dir``, write ``log.csv``, ``result.json`` and ``returns.png``."""
    start = time.perf_counter()
    trainer, hooks = make_trainer(cfg)
    trainer.train()
    rec = hooks["recorder"]
    det = hooks.get("detector")
    detections = list(det.detections) if det is not None else []
    result = RunResult.of(cfg, [r["mean_return"] for r in rec.rows], detections, time.perf_counter() - start)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        rec.to_csv(out / "log.csv")
        (out / "result.json").write_text(result.to_json())
        from .plotting import plot_run

        plot_run(result, out / "returns.png")
    return result
