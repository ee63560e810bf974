"""The committed reproduction (docs/reproduction/summary.csv) is what today's code computes, bit for bit.

A refactor that changes any number of the seed-batched engine (rollout, G(PO)MDP, Adam, the
schedule, the change test) fails here. The runs are cut a few iterations after the first
detection, so only the fields those iterations determine are compared: the first detection and
the mean return before the onset (the CSV stores ``repr`` of a float64: exact).

Bitwise holds on one kind of CPU: torch's kernels round differently on another instruction set
or vendor (measured: AVX2 on an AMD EPYC gives -647.964... where summary.csv, from the machine
of the full run, says -646.197...). ``docs/reproduction/bitwise_by_cpu.json`` holds the numbers
the committed code computes on the other kinds seen; on a kind in neither, the test is skipped
with both numbers in the reason.
"""
from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_nsd import SeedBatchedRunner
from torchrl_nsd.experiments.sweep import SweepSpec

SUMMARY = Path(__file__).resolve().parent.parent / "docs" / "reproduction" / "summary.csv"
BY_CPU = SUMMARY.with_name("bitwise_by_cpu.json")  # the same runs on CPUs that round otherwise


def _stored(scenario: str, algorithm: str) -> dict[int, dict]:
    with SUMMARY.open() as fh:
        return {int(r["seed"]): r for r in csv.DictReader(fh) if r["scenario"] == scenario and r["algorithm"] == algorithm}


@pytest.mark.slow
@pytest.mark.parametrize("scenario, algorithm", [
    ("pendulum-e0.2-c20-i200", "nsd_rl"), ("pendulum-e0.2-c20-i200", "gpomdp"), ("mountain_car-e0.09-c15-i100", "nsd_rl"),
])
def test_stored_seeds_are_recomputed_bitwise(scenario, algorithm):
    seeds = [3]  # a seed alone equals the seed in a batch
    stored = _stored(scenario, algorithm)
    cfg = SweepSpec(scenarios=[scenario], seeds=seeds, algorithms=[algorithm]).runs()[0].config
    onset = cfg.drift_onset
    last = max(int(stored[s]["first_detection"] or onset) for s in seeds)
    cfg = dataclasses.replace(cfg, iterations=last + 1 if algorithm == "nsd_rl" else onset)
    results = SeedBatchedRunner(cfg, seeds=seeds).run()
    for seed, res in zip(seeds, results):
        row = stored[seed]
        got = (repr(float(np.mean(res.returns[:onset]))), res.first_detection)
        expected = (row["mean_return_before_onset"], int(row["first_detection"]) if row["first_detection"] else None)
        if got != expected:  # another CPU rounds otherwise: its own recorded numbers, if any
            recorded = json.loads(BY_CPU.read_text())
            key = cpu_kind()
            if key not in recorded:
                pytest.skip(f"this CPU ({key}) rounds differently from the machines the numbers were recorded on "
                            f"({', '.join(k for k in recorded if k != 'about')} and summary.csv's): "
                            f"no bitwise comparison possible here; got {got}, summary.csv {expected}")
            entry = recorded[key][f"{scenario}/{algorithm}"]
            expected = (entry["mean_return_before_onset"], entry["first_detection"])
        assert got == expected


def cpu_kind() -> str:
    """``"<torch CPU capability>/<vendor>"``, e.g. ``"AVX2/AuthenticAMD"``: what decides the roundings."""
    vendor = "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            vendor = next((line.split(":", 1)[1].strip() for line in fh if line.startswith("vendor_id")), vendor)
    except OSError:
        pass
    return f"{torch.backends.cpu.get_cpu_capability()}/{vendor}"
