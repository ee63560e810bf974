"""Reproduce the paper's Table 4 and Figure 1: run the sweep, then write the table, the figure
and a CSV summary next to the per-run JSON files (``torchrl-nsd reproduce``)."""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from .aggregate import Table4Row, figure1_panels, format_table4, table4_rows, write_summary_csv
from .sweep import SweepOutcome, SweepSpec, run_sweep

__all__ = ["Reproduction", "reproduce"]


@dataclass
class Reproduction:
    """What :func:`reproduce` produced.

    Attributes:
        outcome: the sweep (runs, results, executed / skipped counts, errors).
        table4: Table 4's rows.
        table4_markdown: Table 4 as Markdown, with the paper's numbers alongside.
        files: ``"table4"``, ``"summary"``, ``"timing"`` (wall time, workers, cores, load
            average, in ``timing.json``) and ``"runs"`` paths, and ``"figure1"`` (a list of PNGs).
    """

    outcome: SweepOutcome
    table4: list[Table4Row]
    table4_markdown: str
    files: dict


def _load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (``None`` where the OS has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def _title(spec: SweepSpec) -> str:
    seeds = len(spec.seed_list())
    mode = "quick mode (scaled-down i*, I, N and T: not comparable with the paper)" if spec.quick else "paper settings"
    return f"Table 4 — NSD-RL detection quality, {seeds} seed(s) per configuration, {mode}"


def reproduce(
    spec: SweepSpec,
    out_dir: str | Path,
    *,
    workers: int | None = None,
    backend: str = "local",
    address: str | None = None,
    progress: bool = True,
    plots: bool = True,
    device: str | None = None,
) -> Reproduction:
    """Run (or resume) ``spec`` and write Table 4, Figure 1 and the summary under ``out_dir``.

    Files: ``runs/<hash>.json`` (one per run), ``summary.csv``, ``table4.md`` and, with
    ``plots``, ``figure1_<panel>_<configuration>.png`` plus the combined ``figure1.png``.
    Runs that failed are missing from the table and the figure (see ``outcome.errors``).

    Args:
        spec: the sweep.
        out_dir: output folder.
        workers, backend, address, progress, device: see :func:`~torchrl_nsd.experiments.sweep.run_sweep`.
        plots: write Figure 1 (needs matplotlib, the ``[plot]`` extra).

    Examples:
        >>> import tempfile
        >>> spec = SweepSpec(scenarios=["pendulum-e0.2-c20-i300"], seeds=1, overrides=dict(
        ...     iterations=3, num_envs=4, horizon=5, drift_onset=1, activation=0, num_resamples=10))
        >>> with tempfile.TemporaryDirectory() as d:
        ...     rep = reproduce(spec, d, workers=0, progress=False, plots=False)
        ...     timing = json.loads(rep.files["timing"].read_text())
        >>> rep.outcome.executed, rep.table4[0].runs, "paper DD" in rep.table4_markdown
        (2, 1, True)
        >>> timing["executed_runs"], timing["workers"], timing["cpu_count"] == os.cpu_count()
        (2, 0, True)
    """
    out = Path(out_dir)
    load_before, start = _load_average(), time.time()
    outcome = run_sweep(spec, out, workers=workers, backend=backend, address=address, progress=progress,
                        device=device)
    timing = {
        "wall_seconds": round(time.time() - start, 1),
        "executed_runs": outcome.executed,
        "skipped_runs": outcome.skipped,
        "workers": workers if workers is not None else os.cpu_count(),
        "backend": backend,
        "cpu_count": os.cpu_count(),
        "load_average_before": load_before,
        "load_average_after": _load_average(),
        "engine": spec.engine,
        "seeds_per_task": spec.seeds_per_task,
        "device": device or "cpu",
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    rows = table4_rows(outcome.runs, outcome.results)
    markdown = format_table4(rows, title=_title(spec))
    table_path = out / "table4.md"
    table_path.write_text(markdown)
    files = {
        "runs": outcome.run_dir,
        "summary": write_summary_csv(outcome.runs, outcome.results, out / "summary.csv"),
        "table4": table_path,
        "timing": out / "timing.json",
        "figure1": [],
    }
    if plots:
        from .plotting import plot_figure1

        files["figure1"] = plot_figure1(figure1_panels(outcome.runs, outcome.results), out)
    return Reproduction(outcome=outcome, table4=rows, table4_markdown=markdown, files=files)
