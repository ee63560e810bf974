"""The Table 4 / Figure 1 sweep: configurations, hashing, resumable execution, aggregation, plots."""
from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np
import pytest

from torchrl_nsd.cli import main
from torchrl_nsd.experiments import _executors, sweep
from torchrl_nsd.experiments.aggregate import figure1_panels, format_table4, table4_rows, write_summary_csv
from torchrl_nsd.experiments.single_run import RunResult, classify_detection
from torchrl_nsd.experiments.reproduce import reproduce
from torchrl_nsd.experiments.stats import (
    mean_confidence_band,
    regularized_incomplete_beta,
    student_t_cdf,
    student_t_ppf,
)
from torchrl_nsd.experiments.sweep import (
    NON_RESULT_FIELDS,
    PAPER_SCENARIOS,
    SweepSpec,
    config_hash,
    load_run,
    run_sweep,
)
from torchrl_nsd.engines.trainer import NSDConfig

A = "pendulum-e0.2-c20-i300"
MC = "mountain_car-e0.09-c15-i100"
# a few seconds for the whole file: 4 trajectories of 10 steps, 6 iterations, detector armed at 0
TINY = dict(iterations=6, num_envs=4, horizon=10, drift_onset=3, activation=0, num_resamples=20)


def tiny_spec(**kw) -> SweepSpec:
    return SweepSpec(**{"scenarios": [A], "seeds": 2, "overrides": dict(TINY), "engine": "trainer", **kw})


def _strip(result: RunResult) -> dict:
    d = dataclasses.asdict(result)
    d.pop("seconds")
    return d


class TestSpec:
    def test_paper_configurations(self):
        runs = SweepSpec(seeds=50).runs()
        assert len(runs) == 5 * 2 * 50
        assert [(s.env, s.drift_slope, s.drift_duration, s.drift_onset, s.iterations) for s in PAPER_SCENARIOS.values()] == [
            ("pendulum", 0.2, 20, 300, 500), ("pendulum", 0.2, 10, 300, 500), ("pendulum", 0.15, 30, 300, 500),
            ("pendulum", 0.2, 20, 200, 500), ("mountain_car", 0.09, 15, 100, 300),
        ]
        for r in runs:
            c, s = r.config, PAPER_SCENARIOS[r.scenario]
            assert (c.threshold, c.alpha, c.window, c.activation) == (3, 0.05, 10, s.drift_onset - 50)
            assert (c.num_envs, c.horizon, c.gamma, c.lr, tuple(c.betas), tuple(c.hidden)) == (
                100, 200 if s.env == "pendulum" else 500, 0.99, 0.005, (0.9, 0.999), (32, 32))
            assert c.detector == (r.algorithm == "nsd_rl") and c.regime_lr == 1e-5 and not c.baseline_regime_lr
        assert len({r.key for r in runs}) == len(runs)

    def test_quick_mode_is_smaller(self):
        for full, quick in zip(SweepSpec(seeds=1).runs(), SweepSpec(seeds=1, quick=True).runs()):
            q, f = quick.config, full.config
            assert q.iterations < f.iterations and q.drift_onset < f.drift_onset < f.iterations
            assert q.num_envs * q.horizon < f.num_envs * f.horizon and 0 <= q.activation < q.drift_onset

    def test_baseline_schedule_flag_and_overrides(self):
        runs = SweepSpec(scenarios=[MC], seeds=[3, 7], baseline_regime_lr=True, overrides={"num_resamples": 9}).runs()
        assert [r.seed for r in runs] == [3, 7, 3, 7]
        assert all(r.config.baseline_regime_lr and r.config.num_resamples == 9 for r in runs)

    @pytest.mark.parametrize("kw", [
        dict(scenarios=["nope"]), dict(algorithms=["ppo"]), dict(overrides={"seed": 1}),
        dict(overrides={"not_a_field": 1}), dict(seeds=0), dict(seeds=[1, 1]), dict(scenarios=[]),
    ])
    def test_bad_arguments(self, kw):
        with pytest.raises(ValueError):
            SweepSpec(**kw)


def _changed(name, value):
    if name == "env":
        return "mountain_car"
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return value * 1.5 + 0.01
    if isinstance(value, tuple):
        return tuple(v + 1 for v in value)
    raise AssertionError(f"add a case for field {name}={value!r}")


class TestConfigHash:
    def test_stable(self):
        assert config_hash(NSDConfig(seed=3)) == config_hash(NSDConfig(seed=3))
        assert config_hash(NSDConfig(drift_duration=20)) == config_hash(NSDConfig(drift_duration=20.0))
        assert config_hash(NSDConfig(betas=[0.9, 0.999])) == config_hash(NSDConfig())
        assert len(config_hash(NSDConfig())) == 20

    @pytest.mark.parametrize("name", [f.name for f in dataclasses.fields(NSDConfig) if f.name not in NON_RESULT_FIELDS])
    def test_changes_with_every_result_field(self, name):
        base = NSDConfig()
        other = dataclasses.replace(base, **{name: _changed(name, getattr(base, name))})
        assert config_hash(other) != config_hash(base)

    def test_ignores_presentation_fields(self):
        assert config_hash(NSDConfig(progress_bar=False, num_threads=None, checkpoint_every=3)) == config_hash(NSDConfig())

    def test_changes_with_format_version(self, monkeypatch):
        before = config_hash(NSDConfig())
        monkeypatch.setattr(sweep, "RESULT_FORMAT_VERSION", sweep.RESULT_FORMAT_VERSION + 1)
        assert config_hash(NSDConfig()) != before


class TestAtomicWrite:
    def test_write_replaces_and_leaves_no_temp(self, tmp_path):
        path = tmp_path / "r.json"
        sweep._write_atomic(path, "old")
        sweep._write_atomic(path, "new")
        assert path.read_text() == "new" and os.listdir(tmp_path) == ["r.json"]

    def test_failed_write_keeps_the_old_file(self, tmp_path, monkeypatch):
        path = tmp_path / "r.json"
        sweep._write_atomic(path, "old")

        def boom(src, dst):
            raise OSError("disk full")

        monkeypatch.setattr(sweep.os, "replace", boom)
        with pytest.raises(OSError):
            sweep._write_atomic(path, "new")
        assert path.read_text() == "old" and os.listdir(tmp_path) == ["r.json"]

    def test_unreadable_or_foreign_file_is_recomputed(self, tmp_path):
        (tmp_path / "x.json").write_text("{truncated")
        assert load_run(tmp_path / "x.json") is None and load_run(tmp_path / "missing.json") is None


@pytest.fixture(scope="module")
def pool_sweep(tmp_path_factory):
    """The tiny sweep, run once on 2 spawned worker processes."""
    out = tmp_path_factory.mktemp("pool_sweep")
    outcome = run_sweep(tiny_spec(), out, workers=2, progress=False)
    return out, outcome


class TestExecution:
    def test_pool_sweep_writes_one_file_per_run(self, pool_sweep):
        out, outcome = pool_sweep
        assert (outcome.executed, outcome.skipped, outcome.errors) == (4, 0, {})
        files = sorted(p.name for p in (out / "runs").iterdir())
        assert files == sorted(f"{r.key}.json" for r in outcome.runs)
        record = json.loads((out / "runs" / files[0]).read_text())
        assert record["fingerprint"]["config"]["iterations"] == TINY["iterations"]
        for run, res in zip(outcome.runs, outcome.results):
            assert len(res.returns) == TINY["iterations"] and res.config["seed"] == run.seed
            assert res.outcome == classify_detection(res.first_detection, 3, 6)[0]

    def test_rerun_does_no_work(self, pool_sweep, monkeypatch):
        out, first = pool_sweep
        calls = []
        monkeypatch.setattr(sweep, "execute_run", lambda cfg: calls.append(cfg))
        again = run_sweep(tiny_spec(), out, workers=0, progress=False)
        assert calls == [] and (again.executed, again.skipped) == (0, 4)
        assert [_strip(a) for a in again.results] == [_strip(b) for b in first.results]

    def test_resume_recomputes_only_missing_runs_identically(self, pool_sweep, tmp_path):
        out, first = pool_sweep
        (tmp_path / "runs").mkdir()
        for run in first.runs[1:]:
            (tmp_path / "runs" / f"{run.key}.json").write_bytes((out / "runs" / f"{run.key}.json").read_bytes())
        resumed = run_sweep(tiny_spec(), tmp_path, workers=0, progress=False)  # in-process this time
        assert (resumed.executed, resumed.skipped) == (1, 3)
        assert [_strip(a) for a in resumed.results] == [_strip(b) for b in first.results]

    def test_changed_parameter_is_not_reused(self, pool_sweep, monkeypatch):
        out, _ = pool_sweep
        calls = []
        monkeypatch.setattr(sweep, "execute_run", lambda cfg: calls.append(cfg) or _real_execute_run(cfg))
        spec = tiny_spec(seeds=[0], algorithms=["gpomdp"], overrides={**TINY, "lr": 0.004})
        res = run_sweep(spec, out, workers=0, progress=False)
        assert res.executed == 1 and [c.lr for c in calls] == [0.004]

    def test_interruption_and_failures_lose_only_the_runs_in_flight(self, tmp_path, monkeypatch):
        seen = []

        def flaky(cfg):
            seen.append(cfg.seed)
            if len(seen) == 2:
                raise RuntimeError("boom")
            if len(seen) == 3:
                raise KeyboardInterrupt
            return _real_execute_run(cfg)

        monkeypatch.setattr(sweep, "execute_run", flaky)
        with pytest.raises(KeyboardInterrupt):
            run_sweep(tiny_spec(algorithms=["gpomdp"], seeds=4), tmp_path, workers=0, progress=False)
        assert len(list((tmp_path / "runs").glob("*.json"))) == 1  # only the run that finished
        assert not list((tmp_path / "runs").glob(".*.tmp"))
        monkeypatch.setattr(sweep, "execute_run", _real_execute_run)
        res = run_sweep(tiny_spec(algorithms=["gpomdp"], seeds=4), tmp_path, workers=0, progress=False)
        assert (res.executed, res.skipped, res.errors) == (3, 1, {})

    def test_failed_run_is_reported_not_written(self, tmp_path, monkeypatch):
        def fail_seed_1(cfg):
            if cfg.seed == 1:
                raise RuntimeError("diverged")
            return _real_execute_run(cfg)

        monkeypatch.setattr(sweep, "execute_run", fail_seed_1)
        res = run_sweep(tiny_spec(algorithms=["gpomdp"]), tmp_path, workers=0, progress=False)
        assert res.executed == 1 and len(res.errors) == 1 and "diverged" in next(iter(res.errors.values()))
        assert res.results[1] is None and len(list((tmp_path / "runs").glob("*.json"))) == 1

    def test_ray_backend_without_ray_is_a_clear_error(self, monkeypatch):
        monkeypatch.setitem(__import__("sys").modules, "ray", None)
        with pytest.raises(ImportError, match="torchrl_nsd\\[ray\\]"):
            list(_executors.ray_map(len, [[1]]))


_real_execute_run = sweep.execute_run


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


class TestStudentT:
    @pytest.mark.parametrize("df", [0.5, 1, 2, 3, 4.5, 9, 49, 200, 1e5])
    @pytest.mark.parametrize("p", [1e-9, 0.001, 0.05, 0.3, 0.5, 0.7, 0.9, 0.95, 0.975, 0.999, 1 - 1e-9])
    def test_quantile_and_cdf_match_scipy(self, df, p):
        stats = pytest.importorskip("scipy.stats")
        expected = stats.t.ppf(p, df)
        assert student_t_ppf(p, df) == pytest.approx(expected, rel=1e-10, abs=1e-12)
        assert student_t_cdf(expected, df) == pytest.approx(p, rel=1e-9)

    @pytest.mark.parametrize("p, df, textbook", [
        (0.95, 9, 1.833113), (0.975, 9, 2.262157), (0.975, 1, 12.706205), (0.995, 30, 2.749996),
        (0.9, 4, 1.533206),
    ])
    def test_textbook_quantiles(self, p, df, textbook):
        assert student_t_ppf(p, df) == pytest.approx(textbook, abs=5e-7)
        assert student_t_ppf(1 - p, df) == pytest.approx(-textbook, abs=5e-7)

    @pytest.mark.parametrize("a, b, x", [(2.0, 3.0, 0.4), (0.5, 0.5, 0.3), (300.0, 40.0, 0.9), (4.5, 0.5, 1.0)])
    def test_incomplete_beta_matches_scipy(self, a, b, x):
        special = pytest.importorskip("scipy.special")
        assert regularized_incomplete_beta(a, b, x) == pytest.approx(special.betainc(a, b, x), rel=1e-12)
        with pytest.raises(ValueError):
            regularized_incomplete_beta(a, b, 1.5)

    def test_band_matches_scipy_interval(self):
        stats = pytest.importorskip("scipy.stats")
        x = np.random.default_rng(0).normal(size=(7, 5))
        mean, lo, hi = mean_confidence_band(x, 0.9)
        ref_lo, ref_hi = stats.t.interval(0.9, 6, loc=x.mean(0), scale=stats.sem(x, axis=0))
        np.testing.assert_allclose(lo, ref_lo, rtol=1e-10)
        np.testing.assert_allclose(hi, ref_hi, rtol=1e-10)
        single = mean_confidence_band(x[:1])
        assert all(np.array_equal(v, x[0]) for v in single)

    @pytest.mark.parametrize("bad", [dict(p=0.0, df=3), dict(p=1.0, df=3), dict(p=0.5, df=0)])
    def test_bad_arguments(self, bad):
        with pytest.raises(ValueError):
            student_t_ppf(**bad)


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

    def test_reproduce_end_to_end(self, pool_sweep):
        out, _ = pool_sweep  # the runs are already there: reproduce only aggregates and plots
        pytest.importorskip("matplotlib")
        rep = reproduce(tiny_spec(), out, workers=2, progress=False)
        assert (rep.outcome.executed, rep.outcome.skipped) == (0, 4)
        assert rep.files["table4"].read_text() == rep.table4_markdown and "Pendulum-v0" in rep.table4_markdown
        assert len(rep.files["summary"].read_text().splitlines()) == 5
        assert [p.name for p in rep.files["figure1"]] == [f"figure1_a_{A}.png", "figure1.png"]

    def test_cli_reproduce(self, tmp_path, capsys):
        sets = [f"{k}={v}" for k, v in TINY.items()]
        rc = main(["reproduce", "--configs", "e", "--seeds", "1", "--workers", "0", "--out", str(tmp_path),
                   "--no-progress", "--no-plots", "--set", *sets])
        assert rc == 0
        text = capsys.readouterr().out
        assert "Mountain Car" in text and "2 computed" in text and "elapsed:" in text and "table4.md" in text
        assert len(list((tmp_path / "runs").glob("*.json"))) == 2

    def test_cli_engine_flag_selects_the_engine(self, tmp_path, monkeypatch):
        seen = []
        real = sweep.execute_runs
        monkeypatch.setattr(sweep, "execute_runs", lambda task: seen.append(task[0]) or real(task))
        sets = [f"{k}={v}" for k, v in TINY.items()]
        for engine in ("trainer", "batched"):
            assert main(["reproduce", "--configs", "a", "--seeds", "1", "--workers", "0", "--out",
                         str(tmp_path / engine), "--no-progress", "--no-plots", "--engine", engine, "--set", *sets]) == 0
        assert seen == ["trainer", "trainer", "batched", "batched"]


class TestBatchedEngine:
    """The default engine: seeds of one configuration trained together, one file per run."""

    def test_one_file_per_run_resume_and_independence_from_grouping(self, tmp_path):
        spec = tiny_spec(engine="batched", seeds=3)
        first = run_sweep(spec, tmp_path / "a", workers=0, progress=False)
        assert (first.executed, first.skipped, first.errors) == (6, 0, {})
        assert len(list((tmp_path / "a" / "runs").glob("*.json"))) == 6
        again = run_sweep(spec, tmp_path / "a", workers=0, progress=False)
        assert (again.executed, again.skipped) == (0, 6)
        # one seed per task gives every run the same numbers (per-seed random streams)
        single = run_sweep(spec, tmp_path / "b", workers=0, progress=False, seeds_per_task=1)
        assert [_strip(a) for a in single.results] == [_strip(b) for b in first.results]
        # the same numbers as the runner itself
        from torchrl_nsd.engines.seed_batched import SeedBatchedRunner

        direct = SeedBatchedRunner(first.runs[0].config, seeds=[0, 1, 2]).run()
        assert [r.returns for r in direct] == [r.returns for r in first.results[:3]]

    def test_engine_is_part_of_the_key(self):
        b, t = tiny_spec(engine="batched").runs(), tiny_spec(engine="trainer").runs()
        assert all(x.key != y.key for x, y in zip(b, t))
        assert [x.config for x in b] == [y.config for y in t]

    def test_a_failed_task_reports_each_of_its_runs(self, tmp_path, monkeypatch):
        from torchrl_nsd.engines import seed_batched as vectorized

        def boom(self):
            raise RuntimeError("diverged")

        monkeypatch.setattr(vectorized.SeedBatchedRunner, "run", boom)
        res = run_sweep(tiny_spec(engine="batched", algorithms=["gpomdp"]), tmp_path, workers=0, progress=False)
        assert res.executed == 0 and len(res.errors) == 2 and not list((tmp_path / "runs").glob("*.json"))

    def test_bad_engine_and_task_size(self):
        with pytest.raises(ValueError, match="engine"):
            tiny_spec(engine="gpu")
        with pytest.raises(ValueError, match="seeds_per_task"):
            tiny_spec(seeds_per_task=0)


def test_env_revision_enters_the_hash(monkeypatch):
    from torchrl_nsd.envs import VectorMountainCarEnv

    cfg = SweepSpec(scenarios=[MC], seeds=1).runs()[0]
    before = cfg.key
    assert sweep.config_fingerprint(cfg.config, "batched")["env_revision"] == VectorMountainCarEnv.revision
    monkeypatch.setattr(VectorMountainCarEnv, "revision", VectorMountainCarEnv.revision + 1)
    assert cfg.key != before
