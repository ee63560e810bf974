"""From per-run results to the paper's Table 4, Figure 1's curves and a CSV summary.

Table 4 (Section 6), over the PG-NSD-RL runs of one configuration, with î the first detection:
a false positive when î < i*, a false negative when there is none by iteration I − 1, and the
detection delay î − i* of the correct detections (:func:`~torchrl_nsd.experiments.single_run.classify_detection`).
FPR and FNR are the fractions of runs with that outcome; DD and DD std are the mean and the
sample standard deviation (ddof = 1) of the delays of the correct detections.
"""
from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .single_run import RunResult
from .stats import mean_confidence_band
from .sweep import PAPER_SCENARIOS, SweepRun

__all__ = ["Table4Row", "Figure1Panel", "table4_rows", "format_table4", "figure1_panels", "write_summary_csv"]


@dataclass
class Table4Row:
    """One row of Table 4: detection quality of PG-NSD-RL on one configuration."""

    scenario: str
    label: str
    onset: int
    task: str
    runs: int
    fpr: float
    fnr: float
    dd: float
    dd_std: float
    paper: dict | None


def _groups(runs: Sequence[SweepRun], results: Sequence[RunResult | None], algorithm: str | None = None):
    if len(runs) != len(results):
        raise ValueError(f"runs and results must align, got {len(runs)} and {len(results)}")
    groups: dict[str, list[RunResult]] = {}
    for run, res in zip(runs, results):
        if algorithm is None or run.algorithm == algorithm:
            groups.setdefault(run.scenario, [])
            if res is not None:
                groups[run.scenario].append(res)
    return groups


def _row(scenario: str, results: list[RunResult]) -> Table4Row:
    s = PAPER_SCENARIOS[scenario]
    n = len(results)
    outcomes = [r.outcome for r in results]
    delays = np.array([r.delay for r in results if r.outcome == "true_positive"], dtype=np.float64)
    onset = int(results[0].config["drift_onset"]) if results else s.drift_onset
    return Table4Row(
        scenario=scenario, label=s.label, onset=onset, task=s.task, runs=n,
        fpr=outcomes.count("false_positive") / n if n else math.nan,
        fnr=outcomes.count("false_negative") / n if n else math.nan,
        dd=float(delays.mean()) if delays.size else math.nan,
        dd_std=float(delays.std(ddof=1)) if delays.size > 1 else math.nan,
        paper=s.paper,
    )


def table4_rows(runs: Sequence[SweepRun], results: Sequence[RunResult | None]) -> list[Table4Row]:
    """Table 4 from the PG-NSD-RL (``"nsd_rl"``) runs, one row per configuration, in run order.

    Args:
        runs: the sweep's runs (:attr:`~torchrl_nsd.experiments.sweep.SweepOutcome.runs`).
        results: their results, aligned with ``runs`` (``None`` entries are left out).

    Examples:
        >>> from torchrl_nsd.experiments.sweep import SweepSpec
        >>> from torchrl_nsd.experiments.single_run import RunResult
        >>> runs = SweepSpec(scenarios=["pendulum-e0.2-c20-i300"], seeds=3, algorithms=["nsd_rl"]).runs()
        >>> mk = lambda det: RunResult({"drift_onset": 300}, [], [det], det, *({304: ("true_positive", 4),
        ...     306: ("true_positive", 6), 120: ("false_positive", None)}[det]), 0.0)
        >>> row = table4_rows(runs, [mk(304), mk(306), mk(120)])[0]
        >>> round(row.fpr, 3), row.fnr, row.dd, round(row.dd_std, 3)
        (0.333, 0.0, 5.0, 1.414)
    """
    return [_row(name, res) for name, res in _groups(runs, results, "nsd_rl").items()]


def _fmt(value: float | None, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    return f"{value:.{digits}g}" if value != 0 else "0"


def format_table4(rows: Sequence[Table4Row], title: str | None = None) -> str:
    """Markdown: our FPR, FNR, DD and DD std next to the paper's (Table 4).

    The paper omits the (e = 0.2, c = 10) row ("equivalent" to c = 20); its columns show "n/r".
    """
    head = ("| ν | i* | Task | runs | FPR | FNR | DD | DD std | paper FPR | paper FNR | paper DD | paper DD std |\n"
            "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    lines = [f"**{title}**\n"] if title else []
    lines.append(head)
    for r in rows:
        p = r.paper
        paper = [_fmt(p[k], 4) for k in ("fpr", "fnr", "dd", "dd_std")] if p else ["n/r"] * 4
        ours = [_fmt(r.fpr), _fmt(r.fnr), _fmt(r.dd), _fmt(r.dd_std)]
        lines.append("| " + " | ".join([r.label, str(r.onset), r.task, str(r.runs), *ours, *paper]) + " |")
    return "\n".join(lines) + "\n"


@dataclass
class Figure1Panel:
    """The curves of one panel of Figure 1: per algorithm, the mean return and its t-band."""

    scenario: str
    panel: str
    title: str
    onset: int
    duration: float
    curves: dict  # algorithm → {"mean", "lower", "upper": np.ndarray, "runs": int}


def figure1_panels(runs: Sequence[SweepRun], results: Sequence[RunResult | None], level: float = 0.9) -> list[Figure1Panel]:
    """Mean undiscounted return per iteration over seeds with ``level`` Student-t bands.

    Examples:
        >>> from torchrl_nsd.experiments.sweep import SweepSpec
        >>> from torchrl_nsd.experiments.single_run import RunResult
        >>> runs = SweepSpec(scenarios=["pendulum-e0.2-c20-i300"], seeds=2, algorithms=["gpomdp"]).runs()
        >>> res = [RunResult({"drift_onset": 300, "drift_duration": 20}, [0.0, 1.0], [], None,
        ...                  "false_negative", None, 0.0) for _ in runs]
        >>> figure1_panels(runs, res)[0].curves["gpomdp"]["mean"].tolist()
        [0.0, 1.0]
    """
    panels = []
    by_alg = {}
    for run, res in zip(runs, results):
        if res is not None:
            by_alg.setdefault(run.scenario, {}).setdefault(run.algorithm, []).append(res)
    for name, algs in by_alg.items():
        s = PAPER_SCENARIOS[name]
        curves = {}
        for alg, group in algs.items():
            length = min(len(r.returns) for r in group)
            mean, lower, upper = mean_confidence_band([r.returns[:length] for r in group], level)
            curves[alg] = {"mean": mean, "lower": lower, "upper": upper, "runs": len(group)}
        cfg = next(iter(algs.values()))[0].config
        panels.append(Figure1Panel(
            scenario=name, panel=s.panel, title=f"({s.panel}) {s.task}: {s.label}, i* = {cfg['drift_onset']}",
            onset=int(cfg["drift_onset"]), duration=float(cfg["drift_duration"]), curves=curves,
        ))
    return panels


def write_summary_csv(runs: Sequence[SweepRun], results: Sequence[RunResult | None], path: str | Path) -> Path:
    """One line per run: scenario, algorithm, seed, hash, outcome, detections and return summary."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fields = ["scenario", "algorithm", "seed", "key", "status", "outcome", "first_detection", "delay",
              "detections", "mean_return_before_onset", "mean_return_after_onset", "final_return", "seconds"]
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        for run, res in zip(runs, results):
            row = {"scenario": run.scenario, "algorithm": run.algorithm, "seed": run.seed, "key": run.key}
            if res is None:
                writer.writerow({**row, "status": "missing"})
                continue
            onset = int(res.config.get("drift_onset", len(res.returns)))
            before, after = res.returns[:onset], res.returns[onset:]
            writer.writerow({
                **row, "status": "done", "outcome": res.outcome, "first_detection": res.first_detection,
                "delay": res.delay, "detections": " ".join(map(str, res.detections)),
                "mean_return_before_onset": float(np.mean(before)) if before else "",
                "mean_return_after_onset": float(np.mean(after)) if after else "",
                "final_return": res.returns[-1] if res.returns else "", "seconds": round(res.seconds, 3),
            })
    return path
