"""The detection hooks make every tensor on their batch's device.

Without a GPU, torch's default-device context checks it (as ``tests/test_seed_batched_device.py``
does for the seed engine): a plain training loop whose ``detector.step(batch)`` runs inside
``with torch.device("meta")`` must equal, bitwise, the same loop without it. A tensor made
without its device would be a meta tensor there, and mixing it with the CPU batch raises (or,
as an index, reads garbage).
"""
from __future__ import annotations

import contextlib

import pytest
import torch
from torchrl.collectors import Collector

from torchrl_nsd import GPOMDPLoss, NonStationarityDetector, StreamingChangeDetector, VectorPendulumEnv, make_mlp_policy

DETECTORS = {
    "nsd_rl": lambda policy, opt: NonStationarityDetector(policy, window=2, activation=1, num_resamples=100,
                                                          optimizer=opt),
    "returns": lambda policy, opt: NonStationarityDetector(policy, window=2, activation=1, num_resamples=100,
                                                           optimizer=opt, test="returns"),
    "fixed": lambda policy, opt: NonStationarityDetector(policy, window=2, activation=1, num_resamples=100,
                                                         optimizer=opt, reference="fixed"),
    "page_hinkley": lambda policy, opt: StreamingChangeDetector("page_hinkley", target_arl0=300, activation=1,
                                                                optimizer=opt, params={"min_instances": 2}),
}


def _loop(make_detector, context):
    torch.manual_seed(0)
    env = VectorPendulumEnv(num_envs=12, max_steps=20, seed=0)
    policy = make_mlp_policy(env)
    loss = GPOMDPLoss(policy)
    opt = torch.optim.Adam(loss.parameters(), lr=5e-3)
    detector = make_detector(policy, opt)
    collector = Collector(env, policy, frames_per_batch=12 * 20, total_frames=12 * 20 * 7,
                          reset_at_each_iter=True, auto_register_policy_transforms=False)
    logs = []
    for batch in collector:
        with context():
            logs.append(detector.step(batch))
        opt.zero_grad()
        loss(batch)["loss_objective"].backward()
        opt.step()
    collector.shutdown()
    return logs, detector.history, [p.detach().clone() for p in policy.parameters()]


def _plain(log):
    """A log or history record without tensors (their devices differ by construction)."""
    if isinstance(log, dict):
        return {k: _plain(v) for k, v in log.items()}
    if isinstance(log, (list, tuple)):
        return [_plain(v) for v in log]
    if isinstance(log, torch.Tensor):
        return log.tolist()
    return log


@pytest.mark.parametrize("name", sorted(DETECTORS))
def test_a_detection_step_makes_every_tensor_on_the_batchs_device(name):
    ref = _loop(DETECTORS[name], contextlib.nullcontext)
    got = _loop(DETECTORS[name], lambda: torch.device("meta"))
    assert _plain(ref[0]) == _plain(got[0])
    assert _plain(ref[1]) == _plain(got[1])
    assert all(torch.equal(a, b) for a, b in zip(ref[2], got[2]))
    assert any(r.role == "test" or r.value is not None for r in ref[1])  # it tested
