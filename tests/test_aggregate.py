"""Aggregation (experiments/aggregate.py) and its outputs (reproduce.py, plotting.py, the CLI):
Table 4's definitions and markdown, the summary CSV, Figure 1, ``reproduce`` end to end."""
from __future__ import annotations

import math

import numpy as np
import pytest

from torchrl_nsd.cli import main
from torchrl_nsd.experiments import sweep
from torchrl_nsd.experiments.aggregate import figure1_panels, format_table4, table4_rows, write_summary_csv
from torchrl_nsd.experiments.reproduce import reproduce
from torchrl_nsd.experiments.single_run import RunResult, classify_detection
from torchrl_nsd.experiments.sweep import SweepSpec

A = "pendulum-e0.2-c20-i300"  # the tiny_spec fixture's scenario
MC = "mountain_car-e0.09-c15-i100"


def _result(det, onset=300, iterations=500, returns=(0.0,)):
    outcome, delay = classify_detection(det, onset, iterations)
    cfg = {"drift_onset": onset, "drift_duration": 20, "iterations": iterations}
    return RunResult(cfg, list(returns), [] if det is None else [det], det, outcome, delay, 0.0)


class TestTable4:
    def test_definitions(self):
        runs = SweepSpec(scenarios=[A, MC], seeds=5, algorithms=["nsd_rl"]).runs()
        pend = [_result(d) for d in (299, 303, 305, None, 308)]  # FP (î < i*), TP 3, TP 5, FN, TP 8
        mc = [_result(d, 100, 300) for d in (104, 104, 104, 100, None)]
        rows = table4_rows(runs, pend + mc)
        assert [r.scenario for r in rows] == [A, MC]
        assert (rows[0].runs, rows[0].fpr, rows[0].fnr) == (5, 0.2, 0.2)
        assert rows[0].dd == pytest.approx(16 / 3) and rows[0].dd_std == pytest.approx(np.std([3, 5, 8], ddof=1))
        assert (rows[1].fpr, rows[1].fnr, rows[1].dd) == (0.0, 0.2, 3.0) and rows[1].onset == 100

    def test_baseline_runs_and_missing_results_are_left_out(self):
        runs = SweepSpec(scenarios=[A], seeds=2).runs()  # nsd_rl 0, 1, gpomdp 0, 1
        rows = table4_rows(runs, [_result(304), None, _result(None), _result(None)])
        assert (rows[0].runs, rows[0].fnr, rows[0].dd) == (1, 0.0, 4.0) and math.isnan(rows[0].dd_std)

    def test_last_iteration_is_a_correct_detection(self):
        assert classify_detection(499, 300, 500) == ("true_positive", 199)
        assert classify_detection(None, 300, 500)[0] == "false_negative"

    def test_markdown_has_ours_and_the_papers(self):
        runs = SweepSpec(scenarios=["pendulum-e0.2-c10-i300", A], seeds=1, algorithms=["nsd_rl"]).runs()
        text = format_table4(table4_rows(runs, [_result(None), _result(302)]), title="T")
        lines = text.strip().splitlines()
        assert lines[0] == "**T**" and "paper DD std" in lines[2]
        assert lines[-2].endswith("| n/r | n/r | n/r | n/r |")
        assert "| e = 0.2, c = 20 | 300 | Pendulum-v0 | 1 | 0 | 0 | 2 | — | 0 | 0 | 4.26 | 0.955 |" in text

    def test_summary_csv(self, tmp_path):
        runs = SweepSpec(scenarios=[A], seeds=1).runs()
        path = write_summary_csv(runs, [_result(302, returns=[1.0] * 400), None], tmp_path / "s.csv")
        lines = path.read_text().splitlines()
        assert len(lines) == 3 and "true_positive" in lines[1] and "missing" in lines[2]


class TestOutputs:
    def test_figure1_png_written(self, tmp_path):
        pytest.importorskip("matplotlib")
        from torchrl_nsd.experiments.plotting import plot_figure1

        runs = SweepSpec(scenarios=[A, MC], seeds=3).runs()
        rng = np.random.default_rng(0)
        results = [_result(None, returns=rng.normal(size=12)) for _ in runs]
        panels = figure1_panels(runs, results)
        assert [p.panel for p in panels] == ["a", "e"] and set(panels[0].curves) == {"nsd_rl", "gpomdp"}
        assert panels[0].curves["gpomdp"]["runs"] == 3 and len(panels[0].curves["gpomdp"]["mean"]) == 12
        paths = plot_figure1(panels, tmp_path)
        assert [p.name for p in paths] == [f"figure1_a_{A}.png", f"figure1_e_{MC}.png", "figure1.png"]
        assert all(p.stat().st_size > 5000 for p in paths)

    def test_reproduce_end_to_end(self, tiny_spec, pool_sweep):
        out, _ = pool_sweep  # the runs are already there: reproduce only aggregates and plots
        pytest.importorskip("matplotlib")
        rep = reproduce(tiny_spec(), out, workers=2, progress=False)
        assert (rep.outcome.executed, rep.outcome.skipped) == (0, 4)
        assert rep.files["table4"].read_text() == rep.table4_markdown and "Pendulum-v0" in rep.table4_markdown
        assert len(rep.files["summary"].read_text().splitlines()) == 5
        assert [p.name for p in rep.files["figure1"]] == [f"figure1_a_{A}.png", "figure1.png"]

    def test_cli_reproduce(self, tiny_spec, tmp_path, capsys):
        sets = [f"{k}={v}" for k, v in tiny_spec().overrides.items()]
        rc = main(["reproduce", "--configs", "e", "--seeds", "1", "--workers", "0", "--out", str(tmp_path),
                   "--no-progress", "--no-plots", "--set", *sets])
        assert rc == 0
        text = capsys.readouterr().out
        assert "Mountain Car" in text and "2 computed" in text and "elapsed:" in text and "table4.md" in text
        assert len(list((tmp_path / "runs").glob("*.json"))) == 2

    def test_cli_engine_flag_selects_the_engine(self, tiny_spec, tmp_path, monkeypatch):
        seen = []
        real = sweep.execute_runs
        monkeypatch.setattr(sweep, "execute_runs", lambda task: seen.append(task[0]) or real(task))
        sets = [f"{k}={v}" for k, v in tiny_spec().overrides.items()]
        for engine in ("trainer", "batched"):
            assert main(["reproduce", "--configs", "a", "--seeds", "1", "--workers", "0", "--out",
                         str(tmp_path / engine), "--no-progress", "--no-plots", "--engine", engine, "--set", *sets]) == 0
        # trainer: one task per run; batched: NSD-RL and the baseline of one seed group share a
        # prefix (until ī), one task trains both
        assert seen == ["trainer", "trainer", "batched"]
