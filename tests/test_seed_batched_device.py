"""SeedBatchedRunner(device=...): every tensor of an iteration is made on the runner's device.

Without a GPU, torch's default-device context checks it: inside ``with torch.device("meta")``
a factory call that forgets ``device=`` makes a meta tensor, and a meta tensor mixed with the
runner's CPU tensors raises (or, as an index, reads garbage), so a run stepped inside it
equals the same run stepped outside, bitwise, only if every tensor names its device. Where
CUDA is available, the same run on it is compared with the CPU's.
"""
from __future__ import annotations

import dataclasses

import pytest
import torch

from torchrl_nsd import NSDConfig
from torchrl_nsd.engines.branching import run_branched
from torchrl_nsd.engines.seed_batched import SeedBatchedRunner

# armed at 1, window 2: storing and testing iterations, an alarm-free CUSUM, Adam steps
CFG = NSDConfig(iterations=7, num_envs=5, horizon=12, activation=1, window=2, num_resamples=60,
                drift_onset=3, progress_bar=False)


def _trace(runner):
    out = {"returns": [list(r) for r in runner.returns],
           "params": [{k: v.detach().cpu().clone() for k, v in p.named_parameters()} for p in runner.policies]}
    out["history"] = [
        [{k: v for k, v in rec.to_dict().items() if isinstance(v, (int, float, str, bool, type(None)))} for rec in s.history]
        if s is not None else None for s in runner.schedules
    ]
    return out


def _assert_same(a, b):
    assert a["returns"] == b["returns"]
    assert a["history"] == b["history"]
    for pa, pb in zip(a["params"], b["params"]):
        for k in pa:
            assert torch.equal(pa[k], pb[k]), k


@pytest.mark.parametrize("cfg", [CFG, dataclasses.replace(CFG, env="mountain_car", horizon=20, activation=2),
                                 dataclasses.replace(CFG, detector=False, baseline_regime_lr=True)],
                         ids=["pendulum", "mountain_car", "baseline"])
def test_an_iteration_makes_every_tensor_on_the_runners_device(cfg):
    ref = SeedBatchedRunner(cfg, seeds=[0, 4], device="cpu")
    ref.run()
    runner = SeedBatchedRunner(cfg, seeds=[0, 4], device="cpu")
    with torch.device("meta"):  # a tensor made without its device would be a meta tensor
        runner.run()
    _assert_same(_trace(ref), _trace(runner))
    tested = [r for s in ref.schedules if s is not None for r in s.history if r.role == "test"]
    assert not cfg.detector or tested  # the change tests ran


def test_device_default_is_the_cpu_and_bad_devices_are_refused():
    assert SeedBatchedRunner(CFG, seeds=[0]).device == torch.device("cpu")
    with pytest.raises(ValueError, match="device"):
        SeedBatchedRunner(CFG, seeds=[0], device="no-such-device")


def test_run_branched_passes_the_device(monkeypatch):
    from torchrl_nsd.engines import branching

    made = []

    class Recording(SeedBatchedRunner):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self.device)

    monkeypatch.setattr(branching, "SeedBatchedRunner", Recording)
    configs = [CFG, dataclasses.replace(CFG, detector=False)]
    got = run_branched(configs, seeds=[1, 2], device=torch.device("cpu"))
    assert made == [torch.device("cpu")]  # one family: one runner, then forks
    want = [SeedBatchedRunner(c, seeds=[1, 2]).run() for c in configs]
    assert [[r.returns for r in rs] for rs in got] == [[r.returns for r in rs] for rs in want]
    with pytest.raises(ValueError, match="device"):
        run_branched(configs, seeds=[1], device="no-such-device")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_run_is_the_cpu_run_up_to_roundings():
    cfg = dataclasses.replace(CFG, drift=False, detector=False, iterations=3)
    cpu = SeedBatchedRunner(cfg, seeds=[0, 1]).run()
    gpu = SeedBatchedRunner(cfg, seeds=[0, 1], device="cuda")
    assert gpu.policies[0].module[0].module[0].weight.is_cuda
    got = gpu.run()
    for a, b in zip(cpu, got):  # the same draws; only the first iterations, before roundings compound
        assert a.returns == pytest.approx(b.returns, rel=1e-3)


def test_sweep_refuses_a_device_for_the_trainer_engine_and_an_unknown_device(tmp_path):
    from torchrl_nsd.experiments.sweep import SweepSpec, run_sweep

    spec = SweepSpec(scenarios=["pendulum-e0.2-c20-i300"], seeds=1, algorithms=["gpomdp"], engine="trainer",
                     overrides=dict(iterations=2, num_envs=4, horizon=5))
    with pytest.raises(ValueError, match="batched engine"):
        run_sweep(spec, tmp_path, workers=0, progress=False, device="meta")
    with pytest.raises(ValueError, match="device"):
        run_sweep(spec, tmp_path, workers=0, progress=False, device="no-such-device")
    assert not list((tmp_path / "runs").glob("*.json"))  # refused before anything ran


def test_reproduce_records_the_device(tmp_path):
    import json

    from torchrl_nsd.experiments.reproduce import reproduce
    from torchrl_nsd.experiments.sweep import SweepSpec

    spec = SweepSpec(scenarios=["pendulum-e0.2-c20-i300"], seeds=1, algorithms=["gpomdp"],
                     overrides=dict(iterations=2, num_envs=4, horizon=5))
    rep = reproduce(spec, tmp_path, workers=0, progress=False, plots=False, device="cpu")
    assert json.loads(rep.files["timing"].read_text())["device"] == "cpu"
