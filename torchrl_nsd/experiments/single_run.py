"""One PG-NSD-RL run on a drifting task: train, detect, write the log and the return curve."""
from __future__ import annotations

import time
from pathlib import Path

from ..engines.result import RunResult, classify_detection
from ..engines.trainer import NSDConfig, make_nsd_trainer

__all__ = ["RunResult", "run", "classify_detection"]


def run(cfg: NSDConfig, out_dir: str | Path | None = None) -> RunResult:
    """Train one run of ``cfg``; with ``out_dir``, write ``log.csv``, ``result.json`` and ``returns.png``."""
    start = time.perf_counter()
    trainer, hooks = make_nsd_trainer(cfg)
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
