"""An honest benchmark of change detection in RL: NSD-RL against a plain test, Page–Hinkley, ADWIN.

Which detector catches which change, how fast, at what false-alarm rate, and what adapting buys:
every detector watches the same training batches (observers of
:class:`~torchrl_nsd.engines.SeedBatchedRunner`, :mod:`.observers`), on the scenarios of
:mod:`.scenarios`, scored by :mod:`.metrics`; :func:`run_benchmark` runs it resumably and writes
``results.csv``, ``results.md`` and ``delay.png`` (``torchrl-nsd benchmark``).

Examples:
    >>> import tempfile
    >>> spec = BenchmarkSpec(scenarios=["pendulum-stationary"], seeds=2, quick=True,
    ...                      overrides=dict(num_envs=4, horizon=5, num_resamples=20, iterations=60))
    >>> with tempfile.TemporaryDirectory() as d:
    ...     rep = run_benchmark(spec, d, workers=0, progress=False, plots=False)
    ...     again = run_benchmark(spec, d, workers=0, progress=False, plots=False)
    >>> rep.executed, again.executed, sorted({r["detector"] for r in rep.rows})
    (1, 0, ['adwin', 'nsd_fixed_ref', 'nsd_rl', 'page_hinkley', 'returns_test'])
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

from .metrics import score_alarms, simulate_cusum_false_alarms
from .observers import NoAdaptation, OracleReset, ReturnsTestObserver, StreamingObserver
from .report import COLUMNS, calibration_note, markdown_table, plot_delays, result_rows, write_csv, write_markdown
from .run import DETECTORS, BenchmarkSpec, BenchmarkTask, calibrate_streaming, execute_task, run_tasks
from .scenarios import ARMS, BenchmarkScenario, benchmark_scenarios
from .sentinel import ConformalObserver, SentinelObserver

__all__ = [
    "ARMS", "COLUMNS", "DETECTORS", "BenchmarkReport", "BenchmarkScenario", "BenchmarkSpec", "BenchmarkTask",
    "ConformalObserver", "NoAdaptation", "OracleReset", "ReturnsTestObserver", "SentinelObserver", "StreamingObserver", "benchmark_scenarios",
    "calibrate_streaming", "compare_to_plain_test", "execute_task", "markdown_table", "run_benchmark",
    "score_alarms", "simulate_cusum_false_alarms",
]


@dataclass
class BenchmarkReport:
    """What :func:`run_benchmark` did: the rows of ``results.csv``, the files, the counts."""

    rows: list[dict]
    files: dict
    executed: int
    skipped: int
    errors: dict
    seconds: float


def _better(a: dict, b: dict) -> str:
    """``"better"``, ``"worse"`` or ``"same"`` for row ``a`` against ``b``: fewer misses first, then the delay."""
    fa, fb = a["fnr"], b["fnr"]
    if abs(fa - fb) > 1e-12:
        return "better" if fa < fb else "worse"
    da, db = a["delay_mean"], b["delay_mean"]
    if math.isnan(da) or math.isnan(db) or abs(da - db) < 0.5:
        return "same"
    return "better" if da < db else "worse"


def compare_to_plain_test(rows: list[dict]) -> list[str]:
    """One line per scenario and change (arm ``none``): NSD-RL against the plain returns test."""
    lines = []
    for r in rows:
        if r["detector"] != "nsd_rl" or r["adaptation"] != "none":
            continue
        p = next(x for x in rows if x["detector"] == "returns_test" and x["adaptation"] == "none"
                 and x["scenario"] == r["scenario"] and x["change"] == r["change"])
        if not r["change"]:
            lines.append(f"- {r['scenario']}: false alarms per 1000 iterations {r['false_alarms_per_1000']:.3g} (NSD-RL) "
                         f"vs {p['false_alarms_per_1000']:.3g} (plain), theory {r['false_alarms_per_1000_theory']:.3g}")
            continue
        verdict = _better(r, p)
        lines.append(
            f"- {r['scenario']} change {r['change']}: NSD-RL {verdict} {'as' if verdict == 'same' else 'than'} the plain test "
            f"(missed {r['fnr']:.0%} vs {p['fnr']:.0%}, delay {r['delay_mean']:.3g} vs {p['delay_mean']:.3g}; "
            f"same decision on {p['test_agreement']:.1%} of common tests)")
    return lines


def run_benchmark(spec: BenchmarkSpec, out_dir: str | Path, *, workers: int | None = None, progress: bool = True,
                  plots: bool = True) -> BenchmarkReport:
    """Run every unfinished task of ``spec`` and write ``results.csv``, ``results.md`` (and ``delay.png``).

    Args:
        spec: the :class:`BenchmarkSpec`.
        out_dir: output folder; per-task results go to ``<out_dir>/runs/<hash>.json``.
        workers: local worker processes (default: every core; ``0``: in this process).
        progress: a tqdm bar over runs (seeds).
        plots: write the delay figure.
    """
    start = time.perf_counter()
    out = Path(out_dir)
    tasks, results, errors, executed = run_tasks(spec, out, workers=workers, progress=progress)
    rows = result_rows(spec, tasks, results)
    files = {"runs": out / "runs", "csv": write_csv(rows, out / "results.csv"), "calibration": out / "calibration.json"}
    seeds = spec.seed_list()
    header = (
        f"# Change-detection benchmark\n\n{len(seeds)} seeds per scenario and arm"
        f"{' (quick scale)' if spec.quick else ''}; detection horizon H = {spec.horizon} iterations after a change. "
        f"Calibration of Page–Hinkley and ADWIN (target ARL0 = 2 × arl0(K, α) iterations on unit Gaussian noise, "
        f"streams standardised by each seed's measured noise scale):\n{calibration_note(spec)}"
    )
    reading = "## NSD-RL against the plain returns test (arm `none`, identical batches)\n\n" + "\n".join(compare_to_plain_test(rows))
    files["md"] = write_markdown(rows, out / "results.md", header=header, reading=reading)
    if plots:
        files["figure"] = plot_delays(rows, out / "delay.png")
    return BenchmarkReport(rows=rows, files=files, executed=executed, skipped=len(tasks) - executed - len(errors),
                           errors=errors, seconds=time.perf_counter() - start)
