"""The committed reproduction (docs/reproduction/summary.csv) is what today's code computes, bit for bit.

A refactor that changes any number of the seed-batched engine (rollout, G(PO)MDP, Adam, the
schedule, the change test) fails here. The runs are cut a few iterations after the first
detection, so only the fields those iterations determine are compared: the first detection and
the mean return before the onset (the CSV stores ``repr`` of a float64: exact).
"""
from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from torchrl_nsd import SeedBatchedRunner
from torchrl_nsd.experiments.sweep import SweepSpec

SUMMARY = Path(__file__).resolve().parent.parent / "docs" / "reproduction" / "summary.csv"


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
        assert repr(float(np.mean(res.returns[:onset]))) == row["mean_return_before_onset"]
        expected_first = int(row["first_detection"]) if row["first_detection"] else None
        assert res.first_detection == expected_first
