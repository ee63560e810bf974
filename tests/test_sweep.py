"""The Table 4 / Figure 1 sweep (experiments/sweep.py): configurations, hashing, resumable execution,
the batched engine. Aggregation and plots: tests/test_aggregate.py; statistics: tests/test_stats.py."""
from __future__ import annotations

import dataclasses
import json
import os

import pytest

from torchrl_nsd.experiments import _executors, sweep
from torchrl_nsd.experiments.single_run import RunResult, classify_detection
from torchrl_nsd.experiments.sweep import (
    NON_RESULT_FIELDS,
    PAPER_SCENARIOS,
    SweepSpec,
    config_hash,
    load_run,
    run_sweep,
)
from torchrl_nsd.engines.trainer import NSDConfig

MC = "mountain_car-e0.09-c15-i100"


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
    if name == "reference":
        return "fixed"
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
        base = NSDConfig(reference="fixed") if name == "reference_lag" else NSDConfig()  # a lag needs "fixed"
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


class TestExecution:
    def test_pool_sweep_writes_one_file_per_run(self, tiny_spec, pool_sweep):
        out, outcome = pool_sweep
        assert (outcome.executed, outcome.skipped, outcome.errors) == (4, 0, {})
        files = sorted(p.name for p in (out / "runs").iterdir())
        assert files == sorted(f"{r.key}.json" for r in outcome.runs)
        record = json.loads((out / "runs" / files[0]).read_text())
        assert record["fingerprint"]["config"]["iterations"] == tiny_spec().overrides["iterations"]
        for run, res in zip(outcome.runs, outcome.results):
            assert len(res.returns) == tiny_spec().overrides["iterations"] and res.config["seed"] == run.seed
            assert res.outcome == classify_detection(res.first_detection, 3, 6)[0]

    def test_rerun_does_no_work(self, tiny_spec, pool_sweep, monkeypatch):
        out, first = pool_sweep
        calls = []
        monkeypatch.setattr(sweep, "execute_run", lambda cfg: calls.append(cfg))
        again = run_sweep(tiny_spec(), out, workers=0, progress=False)
        assert calls == [] and (again.executed, again.skipped) == (0, 4)
        assert [_strip(a) for a in again.results] == [_strip(b) for b in first.results]

    def test_resume_recomputes_only_missing_runs_identically(self, tiny_spec, pool_sweep, tmp_path):
        out, first = pool_sweep
        (tmp_path / "runs").mkdir()
        for run in first.runs[1:]:
            (tmp_path / "runs" / f"{run.key}.json").write_bytes((out / "runs" / f"{run.key}.json").read_bytes())
        resumed = run_sweep(tiny_spec(), tmp_path, workers=0, progress=False)  # in-process this time
        assert (resumed.executed, resumed.skipped) == (1, 3)
        assert [_strip(a) for a in resumed.results] == [_strip(b) for b in first.results]

    def test_changed_parameter_is_not_reused(self, tiny_spec, pool_sweep, monkeypatch):
        out, _ = pool_sweep
        calls = []
        monkeypatch.setattr(sweep, "execute_run", lambda cfg: calls.append(cfg) or _real_execute_run(cfg))
        spec = tiny_spec(seeds=[0], algorithms=["gpomdp"], overrides={**tiny_spec().overrides, "lr": 0.004})
        res = run_sweep(spec, out, workers=0, progress=False)
        assert res.executed == 1 and [c.lr for c in calls] == [0.004]

    def test_interruption_and_failures_lose_only_the_runs_in_flight(self, tiny_spec, tmp_path, monkeypatch):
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

    def test_failed_run_is_reported_not_written(self, tiny_spec, tmp_path, monkeypatch):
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


class TestBatchedEngine:
    """The default engine: seeds of one configuration trained together, one file per run."""

    def test_one_file_per_run_resume_and_independence_from_grouping(self, tiny_spec, tmp_path):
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

    def test_engine_is_part_of_the_key(self, tiny_spec):
        b, t = tiny_spec(engine="batched").runs(), tiny_spec(engine="trainer").runs()
        assert all(x.key != y.key for x, y in zip(b, t))
        assert [x.config for x in b] == [y.config for y in t]

    def test_a_failed_task_reports_each_of_its_runs(self, tiny_spec, tmp_path, monkeypatch):
        from torchrl_nsd.engines import seed_batched as vectorized

        def boom(self):
            raise RuntimeError("diverged")

        monkeypatch.setattr(vectorized.SeedBatchedRunner, "run", boom)
        res = run_sweep(tiny_spec(engine="batched", algorithms=["gpomdp"]), tmp_path, workers=0, progress=False)
        assert res.executed == 0 and len(res.errors) == 2 and not list((tmp_path / "runs").glob("*.json"))

    def test_bad_engine_and_task_size(self, tiny_spec):
        with pytest.raises(ValueError, match="engine"):
            tiny_spec(engine="gpu")
        with pytest.raises(ValueError, match="seeds_per_task"):
            tiny_spec(seeds_per_task=0)


def test_gpomdp_revision_enters_the_hash_of_tasks_that_terminate_early():
    mc = SweepSpec(scenarios=[MC], seeds=1).runs()[0].config
    pend = SweepSpec(scenarios=["pendulum-e0.2-c20-i300"], seeds=1).runs()[0].config
    assert sweep.config_fingerprint(mc, "batched")["gpomdp_revision"] == sweep.GPOMDP_REVISION == 2
    assert "gpomdp_revision" not in sweep.config_fingerprint(pend, "batched")  # Pendulum: bitwise unchanged


def test_env_revision_enters_the_hash(monkeypatch):
    from torchrl_nsd.envs import VectorMountainCarEnv

    cfg = SweepSpec(scenarios=[MC], seeds=1).runs()[0]
    before = cfg.key
    assert sweep.config_fingerprint(cfg.config, "batched")["env_revision"] == VectorMountainCarEnv.revision
    monkeypatch.setattr(VectorMountainCarEnv, "revision", VectorMountainCarEnv.revision + 1)
    assert cfg.key != before
