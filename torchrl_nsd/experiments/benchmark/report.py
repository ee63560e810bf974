"""The benchmark's tables and figure: ``results.csv``, ``results.md``, ``delay.png``."""
from __future__ import annotations

import csv
import math
from pathlib import Path

from ...detection.cusum import arl0
from .metrics import regret, score_alarms, simulate_cusum_false_alarms, simulate_stream_false_alarms
from .run import _STREAMING, DETECTORS, BenchmarkSpec

__all__ = ["COLUMNS", "merge_rows", "read_csv", "result_rows", "write_csv", "write_markdown", "plot_delays"]

COLUMNS = ("scenario", "detector", "adaptation", "change", "onset", "runs", "fpr", "fnr", "delay_mean", "delay_sd",
           "false_alarms_per_1000", "false_alarms_per_1000_theory", "regret", "test_agreement")


def _agreement(records: list[dict]) -> float:
    """Fraction of the iterations both NSD-RL and the plain test tested where they decided alike."""
    same = total = 0
    for rec in records:
        nsd = dict((i, r) for i, r in rec["tests"]["nsd_rl"])
        for i, r in rec["tests"]["returns_test"]:
            if i in nsd:
                total += 1
                same += nsd[i] == r
    return same / total if total else math.nan


def _theory(detector: str, scenario, task, length: int) -> float:
    if length <= 0:
        return math.nan
    cfg = task.config()
    if detector in ("nsd_rl", "returns_test"):  # nsd_fixed_ref: dependent tests, no theory (nan)
        return simulate_cusum_false_alarms(length, window=cfg.window, threshold=cfg.threshold, alpha=cfg.alpha,
                                           rearm_after=cfg.rearm_after, reps=1000)[0]
    cal = task.calibration.get(detector)
    if cal is None:
        return math.nan
    return simulate_stream_false_alarms(_STREAMING[detector][0], cal["params"], length, rearm_after=cfg.rearm_after, reps=300)[0]


def result_rows(spec: BenchmarkSpec, tasks: list, results: list) -> list[dict]:
    """One row per scenario × detector × adaptation × change (:mod:`.metrics` definitions)."""
    by = {}
    for task, res in zip(tasks, results):
        if res is not None:
            entry = by.setdefault((task.scenario.name, task.arm), {"task": task, "records": []})
            entry["records"].extend(res["records"])
    rows, theory_cache = [], {}
    for name, scenario in spec.scenario_map().items():
        oracle = by.get((name, "oracle_reset"))
        for arm in scenario.arms:
            entry = by.get((name, arm))
            if entry is None:
                continue
            task, records = entry["task"], sorted(entry["records"], key=lambda r: r["seed"])
            iterations = task.config().iterations
            gaps = [math.nan] * max(1, len(scenario.changes))
            if oracle is not None and scenario.changes:
                ref = {r["seed"]: r["returns"] for r in oracle["records"]}
                paired = [r for r in records if r["seed"] in ref]
                gaps = regret([r["returns"] for r in paired], [ref[r["seed"]] for r in paired],
                              changes=scenario.changes, iterations=iterations, horizon=spec.horizon)
            detectors = DETECTORS if arm == "none" else ("nsd_rl",)
            if arm == "oracle_reset":
                detectors = ("oracle",)
            for det in detectors:
                if det != "oracle" and any(det not in r["alarms"] for r in records):
                    continue  # a detector this task did not run
                alarms = [list(scenario.changes) if det == "oracle" else r["alarms"][det] for r in records]
                scored = score_alarms(alarms, changes=scenario.changes, activation=scenario.activation,
                                      iterations=iterations, horizon=spec.horizon)
                length = (scenario.changes[0] if scenario.changes else iterations) - scenario.activation
                key = (det, name, length)
                if det != "oracle" and key not in theory_cache:
                    theory_cache[key] = _theory(det, scenario, task, length)
                for row, gap in zip(scored, gaps):
                    rows.append({
                        "scenario": name, "detector": det, "adaptation": arm, "runs": len(records), **row,
                        "false_alarms_per_1000_theory": theory_cache.get(key, math.nan),
                        "regret": gap, "test_agreement": _agreement(records) if det == "returns_test" else math.nan,
                    })
    return rows


def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.4g}"
    return str(value)


def write_csv(rows: list[dict], path: str | Path) -> Path:
    path = Path(path)
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({c: _fmt(row.get(c)) for c in COLUMNS})
    return path


def read_csv(path: str | Path) -> list[dict]:
    """The rows of a ``results.csv`` (values as the strings written)."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def merge_rows(base: list[dict], new: list[dict]) -> tuple[list[dict], list[tuple]]:
    """``base``'s rows, then ``new``'s rows that ``base`` lacks, each after its scenario's last row.

    A row is keyed by ``(scenario, detector, adaptation, change)``; where both have a row, ``base``'s
    is kept and, if any value differs, the key is listed in the second item (a cross-check of two
    runs: the same seeds must give the same numbers).

    >>> a = [{"scenario": "s", "detector": "d", "adaptation": "none", "change": "1", "fnr": "0"}]
    >>> b = [dict(a[0]), {"scenario": "s", "detector": "e", "adaptation": "none", "change": "1", "fnr": "1"}]
    >>> rows, differ = merge_rows(a, b)
    >>> [r["detector"] for r in rows], differ
    (['d', 'e'], [])
    """
    def key(r):
        return tuple(str(r[c]) for c in ("scenario", "detector", "adaptation", "change"))

    rows, index = [dict(r) for r in base], {key(r): r for r in base}
    differ = []
    for r in new:
        old = index.get(key(r))
        if old is not None:
            if any(_fmt(old.get(c)) != _fmt(r.get(c)) for c in COLUMNS if c in old and c in r):
                differ.append(key(r))
            continue
        last = max((q for q, x in enumerate(rows) if x["scenario"] == r["scenario"]), default=len(rows) - 1)
        rows.insert(last + 1, dict(r))
        index[key(r)] = r
    return rows, differ


def markdown_table(rows: list[dict]) -> str:
    head = ("scenario", "detector", "adaptation", "change", "runs", "fpr", "fnr", "delay_mean", "delay_sd",
            "false_alarms_per_1000", "false_alarms_per_1000_theory", "regret", "test_agreement")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(_fmt(r.get(c)) for c in head) + " |" for r in rows]
    return "\n".join(lines)


def write_markdown(rows: list[dict], path: str | Path, *, header: str = "", reading: str = "") -> Path:
    path = Path(path)
    path.write_text(f"{header}\n\n{markdown_table(rows)}\n\n{reading}\n".lstrip())
    return path


def _number(row: dict | None, key: str) -> float:
    """``row[key]`` as a float for a bar (a row as computed or as read back from the CSV); 0 when absent."""
    value = row.get(key, "") if row else ""
    value = math.nan if value in ("", None) else float(value)
    return 0.0 if math.isnan(value) else value


def plot_delays(rows: list[dict], path: str | Path, per_row: int = 12) -> Path | None:
    """Per scenario and change (arm ``none``), one bar per detector: the mean detection delay (± sd)
    and, below it, the fraction of runs that missed the change; ``per_row`` changes per row of panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sel = [r for r in rows if r["adaptation"] == "none" and _number(r, "change")]  # change 0: stationary
    if not sel:
        return None
    groups = list(dict.fromkeys((r["scenario"], r["change"]) for r in sel))
    chunks = [groups[i : i + per_row] for i in range(0, len(groups), per_row)]
    fig, axes = plt.subplots(2 * len(chunks), 1, figsize=(max(6, 1.1 * min(len(groups), per_row)), 5 * len(chunks)),
                             squeeze=False, gridspec_kw={"height_ratios": [3, 1] * len(chunks)})
    width = 0.8 / len(DETECTORS)
    for c, chunk in enumerate(chunks):
        delay_ax, miss_ax = axes[2 * c, 0], axes[2 * c + 1, 0]
        for d, det in enumerate(DETECTORS):
            found = [next((r for r in sel if (r["scenario"], r["change"]) == g and r["detector"] == det), None) for g in chunk]
            means, sds, miss = ([_number(r, key) for r in found] for key in ("delay_mean", "delay_sd", "fnr"))
            xs = [i + (d - (len(DETECTORS) - 1) / 2) * width for i in range(len(chunk))]
            delay_ax.bar(xs, means, width, yerr=sds, label=det, capsize=2, color=f"C{d}")
            miss_ax.bar(xs, miss, width, color=f"C{d}")
        labels = [f"{s.replace('pendulum-', 'p-').replace('mountain_car-', 'mc-')}\n#{n}" for s, n in chunk]
        delay_ax.set_xticks(range(len(chunk)), [""] * len(chunk))
        miss_ax.set_xticks(range(len(chunk)), labels, fontsize=7)
        for ax in (delay_ax, miss_ax):  # every row of panels on the same scale of groups
            ax.set_xlim(-0.5, min(len(groups), per_row) - 0.5)
        delay_ax.set_ylabel("delay (iterations)")
        miss_ax.set_ylabel("missed")
        miss_ax.set_ylim(0, 1)
    axes[0, 0].set_title("Detection delay (mean ± sd over detecting runs) and fraction of runs missed, arm 'none'")
    axes[0, 0].legend(fontsize=7, ncol=len(DETECTORS))
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return Path(path)


def calibration_note(spec: BenchmarkSpec) -> str:
    """One line per (K, α): ARL0 in tests and the streaming detectors' target in iterations."""
    return "\n".join(
        f"- K = {k}, α = {a}: ARL0 = {arl0(k, a):g} tests (Eq. 27) → target {2 * arl0(k, a):g} iterations"
        for k, a, _ in sorted(spec.calibration_keys())
    )
