"""One key convention: ``set_keys`` with TorchRL's leaf-name semantics on real TorchRL batches.

Every class that reads a TensorDict (the loss, the estimator, the episode assembler, the recorder,
the detection hooks)
renames its entries with ``set_keys(name=key)``, next-step entries by their leaf name
(``set_keys(reward="my_r")`` reads ``("next", "my_r")``, as ``torchrl.objectives.ReinforceLoss``).
Oracle: the same class with its default keys on the batch as the collector wrote it; renaming
the entries and the keys together must give the same numbers, bit for bit.
"""
from __future__ import annotations

import dataclasses
import warnings

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import GymEnv, StepCounter, TransformedEnv

from torchrl_nsd import (
    GPOMDPLoss, IterationRecorder, NonStationarityDetector, PerDecisionISEstimator, StreamingChangeDetector,
)
from torchrl_nsd.engines.trainer import make_mlp_policy
from torchrl_nsd.envs import VectorPendulumEnv
from torchrl_nsd.estimators import EpisodeAssembler

RENAMES = {  # default entry -> renamed entry
    ("next", "reward"): ("next", "my_r"),
    ("next", "done"): ("next", "ends", "d"),
    "action": "my_a",
    "action_log_prob": ("lp", "behaviour"),
    ("collector", "mask"): ("my", "mask"),
    ("collector", "traj_ids"): ("my", "traj"),
    "step_count": "t",
}


def _renamed(td: TensorDictBase) -> TensorDictBase:
    td = td.clone()
    for old, new in RENAMES.items():
        if td.get(old, None) is not None:
            td.set(new, td.get(old))
            del td[old]
    return td


def _equal(a: TensorDictBase, b: TensorDictBase, keys) -> None:
    for key in keys:
        assert torch.equal(a.get(key), b.get(key)), key


def _collect(env, policy, **kwargs) -> list[TensorDictBase]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        collector = Collector(env, policy, auto_register_policy_transforms=False, **kwargs)
    batches = [b.clone() for b in collector]
    collector.shutdown()
    return batches


@pytest.fixture(scope="module")
def row_batches():
    """``[n_envs, T]`` batches, one episode per row (``reset_at_each_iter=True``), and ``[n, T_max]``
    padded ones with ``("collector", "mask")`` (``trajs_per_batch``)."""
    torch.manual_seed(0)
    env = VectorPendulumEnv(num_envs=6, max_steps=8, seed=0)
    policy = make_mlp_policy(env)
    rows = _collect(env, policy, frames_per_batch=48, total_frames=96, reset_at_each_iter=True)
    env = TransformedEnv(GymEnv("CartPole-v1"), StepCounter(max_steps=30))  # episodes of varied lengths
    env.set_seed(0)
    padded_policy = make_mlp_policy(env)
    padded = _collect(env, padded_policy, frames_per_batch=60, trajs_per_batch=6, total_frames=120)
    for b in (*rows, *padded):  # a target log-prob for the estimator: π_b shifted per step
        b["target_log_prob"] = b["action_log_prob"] + 0.1 * torch.randn(b.batch_size)
    return (policy, padded_policy), rows, padded


def test_gpomdp_loss(row_batches):
    policies, rows, padded = row_batches
    for policy, batches in zip(policies, (rows, padded)):
        default, renamed = GPOMDPLoss(policy), GPOMDPLoss(policy)
        renamed.set_keys(reward="my_r", done=("ends", "d"), action="my_a", step_count="t")
        renamed.loss_mask_key = ("my", "mask")
        assert {("next", "my_r"), ("next", "ends", "d"), "my_a"} <= set(renamed.in_keys)
        for batch in batches:
            out, want = renamed(_renamed(batch)), default(batch)
            _equal(out, want, want.keys())


def test_pdis_estimator(row_batches):
    _, rows, padded = row_batches
    default, renamed = PerDecisionISEstimator(), PerDecisionISEstimator()
    renamed.set_keys(reward="my_r", done=("ends", "d"), sample_log_prob=("lp", "behaviour"), mask=("my", "mask"),
                     target_log_prob=("lp", "target"), pdis_return=("out", "pdis"), log_weight=("out", "lw"))
    assert renamed.behaviour_log_prob_key == ("lp", "behaviour") and renamed.reward_key == ("next", "my_r")
    for batch in (*rows, *padded):
        td = _renamed(batch)
        td["lp", "target"] = td.pop("target_log_prob")
        out, want = renamed(td), default(batch)
        assert torch.equal(out["out", "pdis"], want["pdis_return"])
        assert torch.equal(out["out", "lw"], want["log_weight"])


def test_episode_assembler_and_recorder():
    # a flat single-env collector: episodes span batches, the assembler joins their fragments
    torch.manual_seed(0)
    env = TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=9))
    env.set_seed(0)
    batches = _collect(env, make_mlp_policy(env), frames_per_batch=12, total_frames=12 * 5)
    default, renamed = EpisodeAssembler(), EpisodeAssembler()
    renamed.set_keys(done=("ends", "d"), traj_ids=("my", "traj"), mask=("my", "mask"), step_count="t")
    emitted = 0
    for batch in batches:
        out, want = renamed(_renamed(batch)), default(batch)
        assert out.batch_size == want.batch_size
        emitted += want.batch_size[0]
        _equal(out, _renamed(want), [("next", "my_r"), ("next", "ends", "d"), ("my", "mask"), "observation"])
        rec, rec_renamed = IterationRecorder(), IterationRecorder()
        rec_renamed.set_keys(reward="my_r", done=("ends", "d"), mask=("my", "mask"))
        if want.batch_size[0]:
            assert rec_renamed(_renamed(want)) == rec(want)
    assert emitted >= 4  # episodes of 9 steps over 60 frames


def test_the_padded_batches_hold_padding(row_batches):
    # the mask rename above is only a check if some steps are padding
    _, _, padded = row_batches
    assert all(not bool(b["collector", "mask"].all()) for b in padded)


# -- the detection hooks: their keys, and the estimator and assembler they own -----------------
HOOK_KEYS = dict(reward="my_r", done=("ends", "d"), mask=("my", "mask"), traj_ids=("my", "traj"), step_count="t")


@pytest.fixture(scope="module", params=["rows", "flat"])
def hook_batches(request):
    """Eight batches: one episode per row (``reset_at_each_iter=True``), or (``"flat"``) from a
    collector that does not reset at each iteration: episodes span batches, the hooks' assemblers
    join the fragments by trajectory id and step count."""
    torch.manual_seed(0)
    env = TransformedEnv(VectorPendulumEnv(num_envs=6, max_steps=10, seed=0), StepCounter())
    policy = make_mlp_policy(env)
    if request.param == "rows":
        batches = _collect(env, policy, frames_per_batch=60, total_frames=60 * 8, reset_at_each_iter=True)
    else:
        batches = _collect(env, policy, frames_per_batch=6 * 7, total_frames=6 * 7 * 8)
    assert "step_count" in batches[0].keys() and ("collector", "traj_ids") in batches[0].keys(True)
    return policy, batches


def _records(detector) -> list[str]:
    # repr of every field: exact for floats (shortest round-trip repr), and nan equals nan
    return [repr(dataclasses.asdict(r)) for r in detector.history]


def _run_nsd(policy, batches, rename: bool) -> list[str]:
    base = [p.detach().clone() for p in policy.parameters()]
    noise = torch.Generator().manual_seed(1)
    det = NonStationarityDetector(policy, window=2, activation=1, num_resamples=100, regime_lr=None)
    if rename:
        det.set_keys(action="my_a", sample_log_prob=("lp", "behaviour"), **HOOK_KEYS)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # few episodes per batch
        for batch in batches:
            with torch.no_grad():  # new parameters every iteration, the same in both runs
                for p, b in zip(policy.parameters(), base):
                    p.copy_(b + 0.05 * torch.randn(b.shape, generator=noise))
            det.step(_renamed(batch) if rename else batch)
    with torch.no_grad():
        for p, b in zip(policy.parameters(), base):
            p.copy_(b)
    return _records(det)


def test_nsd_detector_set_keys(hook_batches):
    policy, batches = hook_batches
    want = _run_nsd(policy, batches, rename=False)
    assert _run_nsd(policy, batches, rename=True) == want
    assert sum("'pvalue': None" not in r for r in want) >= 2  # tests ran: the oracle is not vacuous


def test_nsd_detector_keys_reach_what_it_owns(hook_batches):
    policy, _ = hook_batches
    det = NonStationarityDetector(policy, action_key="my_a")  # the old constructor argument
    assert det.action_key == "my_a" and det.tensor_keys.sample_log_prob == "action_log_prob"
    det.set_keys(**HOOK_KEYS)
    assert det.estimator.reward_key == ("next", "my_r") and det.estimator.mask_key == ("my", "mask")
    assert det.assembler.done_key == ("next", "ends", "d") and det.assembler.traj_key == ("my", "traj")
    assert {"my_a", ("next", "my_r"), ("my", "mask")} <= set(det.assembler.keys)
    det.set_keys(reward=None)
    assert det.estimator.reward_key == ("next", "reward")
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        det.set_keys(rewards="r")
    with pytest.raises(ValueError, match="reward: 'r'.*set_keys"):
        NonStationarityDetector(policy, estimator=PerDecisionISEstimator(reward_key=("next", "r")))
    with pytest.raises(ValueError, match="sample_log_prob"):
        NonStationarityDetector(policy, estimator=PerDecisionISEstimator(behaviour_log_prob_key="lp"))


def test_streaming_detector_set_keys(hook_batches):
    _, batches = hook_batches
    runs = []
    for rename in (False, True):
        det = StreamingChangeDetector("page_hinkley", params={"threshold": 2.0, "min_instances": 2}, regime_lr=None,
                                      rearm_after=1)
        if rename:
            det.set_keys(**HOOK_KEYS)
            assert det.assembler.keys == [("next", "my_r"), ("next", "ends", "d"), ("my", "mask")]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            for batch in batches:
                det.step(_renamed(batch) if rename else batch)
        runs.append(_records(det))
    assert runs[0] == runs[1]
    assert sum("'value': None" not in r for r in runs[0]) >= 3
    old = StreamingChangeDetector(reward_key=("next", "my_r"))  # the old constructor arguments
    assert old.tensor_keys.reward == "my_r" and old.assembler.keys[0] == ("next", "my_r")
