"""The change-detection benchmark: observers on the seed-batched engine, metrics, CLI."""
from __future__ import annotations

import csv
import math

import pytest
import torch
from river.drift import PageHinkley

from torchrl_nsd import NSDConfig
from torchrl_nsd.cli import main
from torchrl_nsd.detection import ADWINDetector, PageHinkleyDetector, WindowedCUSUM, returns_change_test
from torchrl_nsd.engines import SeedBatchedRunner
from torchrl_nsd.experiments.benchmark import (
    COLUMNS, NoAdaptation, OracleReset, ReturnsTestObserver, StreamingObserver, benchmark_scenarios,
    score_alarms, simulate_cusum_false_alarms,
)
from torchrl_nsd.experiments.benchmark.observers import BOOTSTRAP_SEED_OFFSET, batch_noise_scale, batch_rows

SEEDS = [0, 1, 2]


def _cfg(**kw):
    base = dict(iterations=40, num_envs=12, horizon=20, drift_onset=20, drift_slope=1.0, drift_duration=5,
                activation=6, window=3, threshold=2, alpha=0.2, rearm_after=6, num_resamples=100, progress_bar=False)
    base.update(kw)
    return NSDConfig(**base)


class _Recorder:
    """Keeps every seed's batch rows and the batch noise scale (what the by-hand checks replay)."""

    def bind(self, runner):
        self.rows, self.scales = [], []

    def on_iteration(self, runner, batch):
        self.rows.append([batch_rows(batch, j).clone() for j in range(runner.num_seeds)])
        self.scales.append(batch_noise_scale(batch)[: runner.num_seeds])


def _ph_params():
    return dict(threshold=2.0, delta=0.005, min_instances=3, alpha=1 - 1e-4, mode="both")


def _run(observers=(), **kw):
    runner = SeedBatchedRunner(_cfg(**kw), SEEDS, observers=list(observers))
    return runner, runner.run()


def test_observers_leave_training_bitwise_unchanged():
    _, bare = _run()
    obs = [_Recorder(), ReturnsTestObserver(), StreamingObserver(PageHinkleyDetector, _ph_params(), name="ph"),
           StreamingObserver(ADWINDetector, {"delta": 0.5}, name="adwin")]
    _, watched = _run(obs)
    assert [r.returns for r in bare] == [r.returns for r in watched]
    assert [r.detections for r in bare] == [r.detections for r in watched]
    assert any(r.detections for r in bare)  # NSD-RL alarms and adapts in this run: a real check


def test_plain_observer_equals_returns_test_and_cusum_by_hand():
    rec, plain = _Recorder(), ReturnsTestObserver()
    runner, _ = _run([rec, plain])
    cfg = runner.cfg
    for j, seed in enumerate(SEEDS):
        gen = torch.Generator().manual_seed(seed + BOOTSTRAP_SEED_OFFSET)
        cusum, alarms, rejects = WindowedCUSUM(cfg.window, cfg.threshold), [], []
        cusum.activate(cfg.activation)
        for i in range(cfg.iterations):
            if not cusum.active and alarms and i - alarms[-1] >= cfg.rearm_after:
                cusum.activate(i)
            if cusum.role(i) == "test":
                res = returns_change_test(rec.rows[i][j], rec.rows[i - cfg.window][j], alpha=cfg.alpha,
                                          num_resamples=cfg.num_resamples, generator=gen)
                rejects.append((i, res.reject))
                if cusum.update(i, res.reject):
                    alarms.append(i)
        assert plain.alarms()[j] == alarms
        assert [(r.iteration, r.reject) for r in plain.schedules[j].history if r.role == "test"] == rejects
    assert any(plain.alarms())


def test_page_hinkley_observer_equals_river_on_the_same_stream():
    rec, ph = _Recorder(), StreamingObserver(PageHinkleyDetector, _ph_params(), name="ph")
    runner, results = _run([rec, ph])
    cfg = runner.cfg
    for j, res in enumerate(results):
        scale = float(rec.scales[cfg.activation - 1][j])
        det, alarms, resume = None, [], cfg.activation
        for i in range(cfg.activation, cfg.iterations):
            if i < resume:
                continue
            det = det or PageHinkley(**_ph_params())
            det.update(res.returns[i] / scale)
            if det.drift_detected:
                alarms.append(i)
                det, resume = None, i + cfg.rearm_after
        assert ph.alarms()[j] == alarms
    assert any(ph.alarms())


def test_oracle_resets_adam_at_the_onsets_only():
    runner = SeedBatchedRunner(_cfg(iterations=25), SEEDS[:2], observers=[OracleReset([20])])
    lrs = []

    class _Lr:
        def on_iteration(self, r, batch):
            lrs.append(r.optimizers[0].param_groups[0]["lr"])

    runner.observers.append(_Lr())
    runner.run()
    assert lrs[5] == runner.cfg.lr and lrs[6] == lrs[19] == runner.cfg.regime_lr and lrs[20] == lrs[24] == runner.cfg.lr


def test_no_adaptation_never_resets():
    runner = SeedBatchedRunner(_cfg(), SEEDS, observers=[NoAdaptation()])
    runner.run()
    assert any(s.detections for s in runner.schedules)
    assert all(opt.param_groups[0]["lr"] == runner.cfg.regime_lr for opt in runner.optimizers)


def test_score_alarms_definitions():
    rows = score_alarms([[5, 22, 45], [], [31]], changes=[20, 40], activation=0, iterations=60, horizon=15)
    assert [r["fnr"] for r in rows] == [pytest.approx(1 / 3), pytest.approx(2 / 3)]
    assert rows[0]["delay_mean"] == pytest.approx(6.5) and rows[1]["delay_mean"] == 5
    assert rows[0]["fpr"] == pytest.approx(1 / 3) and rows[0]["false_alarms_per_1000"] == pytest.approx(1000 / 60)


def test_scenario_phases_and_successive_changes():
    sc = benchmark_scenarios()
    assert [sc[f"pendulum-step-phase{o}"].changes[0] - sc[f"pendulum-step-phase{o}"].activation for o in (0, 5, 10, 15)] == [0, 5, 10, 15]
    succ = sc["pendulum-successive"]
    nu = succ.schedule()(torch.tensor([c - 1 for c in succ.changes] + list(succ.changes)))
    assert nu.tolist() == [0.0, 1.0, 0.0, 1.0, 0.0, 1.0]
    assert succ.arms == ("none", "adam_reset", "oracle_reset", "shrink_perturb")


def test_cli_quick_writes_the_csv(tmp_path):
    out = tmp_path / "bench"
    rc = main(["benchmark", "--quick", "--seeds", "2", "--workers", "0", "--out", str(out), "--no-progress",
               "--scenarios", "pendulum-stationary", "--set", "num_envs=4", "horizon=5", "num_resamples=20"])
    assert rc == 0
    with open(out / "results.csv") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
    assert set(COLUMNS) <= set(reader.fieldnames)
    assert {"scenario", "detector", "adaptation", "runs", "fpr", "fnr", "delay_mean", "delay_sd",
            "false_alarms_per_1000", "regret"} <= set(reader.fieldnames)
    assert {r["detector"] for r in rows} == {"nsd_rl", "returns_test", "page_hinkley", "adwin", "nsd_fixed_ref"}
    assert all(r["scenario"] == "pendulum-stationary" and r["runs"] == "2" for r in rows)
    assert (out / "results.md").exists() and len(list((out / "runs").glob("*.json"))) == 1


@pytest.mark.slow
def test_stationary_false_alarms_match_windowed_cusum_theory():
    """No drift, regime learning rate from iteration 0 (a frozen policy): both CUSUM detectors
    raise false alarms at the rate of independent size-α tests (K = 2, α = 0.2: ARL0 = 30 tests)."""
    cfg = NSDConfig(iterations=400, num_envs=40, horizon=30, drift=False, activation=0, window=10, threshold=2, alpha=0.2,
                    rearm_after=50, num_resamples=400, progress_bar=False)
    plain = ReturnsTestObserver()
    runner = SeedBatchedRunner(cfg, [0, 1, 2, 3], observers=[NoAdaptation(), plain])
    results = runner.run()
    theory, se = simulate_cusum_false_alarms(cfg.iterations, window=10, threshold=2, alpha=0.2, rearm_after=50, reps=4000)
    for alarms in ([r.detections for r in results], plain.alarms()):
        count = sum(map(len, alarms))
        expected = theory * len(alarms) * cfg.iterations / 1000
        # alarm counts per run are nearly Poisson (renewal, cycle ≈ 110 iterations): 3-sigma band
        assert abs(count - expected) <= 3 * math.sqrt(expected) + 1, (count, expected)


def test_delay_figure_from_the_committed_csv(tmp_path):
    """The figure is drawn from rows read back from results.csv (strings), and a stationary
    scenario (change 0) has no delay to draw."""
    from pathlib import Path

    from torchrl_nsd.experiments.benchmark.report import plot_delays, read_csv

    rows = read_csv(Path(__file__).resolve().parent.parent / "docs" / "benchmark" / "results.csv")
    path = plot_delays(rows, tmp_path / "delay.png")
    assert path is not None and path.stat().st_size > 10_000
    assert plot_delays([r for r in rows if r["scenario"] == "pendulum-stationary"], tmp_path / "none.png") is None
