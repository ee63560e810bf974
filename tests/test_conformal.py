"""The conformal Shiryaev–Roberts detector (betting) and its hook on a SentinelProbe.

Oracles: the uniform distribution of smoothed conformal p-values under exchangeability
(Kolmogorov–Smirnov, scipy; the same p-values of a trending stream are not uniform: the check can
fail), the optional-stopping bound ``E[τ] ≥ target_arl0`` by Monte Carlo on skewed i.i.d. returns
(one lane, and two staggered lanes with restarts; with the lanes' threshold halved the bound fails,
so the check can fail), hand-listed restart iterations, the copies' own outputs on their rows, the
size while the learner swings between two far policies (a copy re-taken at every iteration alarms
far more), and a reward step seen by the probe.
"""
from __future__ import annotations

import copy

import pytest
import torch
from scipy import stats
from torchrl.envs import TransformedEnv

from torchrl_nsd import ConformalChangeDetector, DriftTransform, NonStationarityDetector, Step, VectorPendulumEnv
from torchrl_nsd.collectors import SentinelProbe
from torchrl_nsd.detection import ConformalRule, ConformalSchedule, ConformalShiryaevRoberts, conformal_pvalue

from test_sentinel_probe import _actor, _swing_states  # the same learner and far-apart policies as the windowed probe's tests


def _pvalues(stream, seed=0):
    g = torch.Generator().manual_seed(seed)
    bag, out = [], []
    for x in stream:
        out.append(conformal_pvalue(bag, x, float(torch.rand(1, generator=g))))
        bag = sorted(bag + [x])
    return out


def test_conformal_pvalues_are_uniform_under_exchangeability_only():
    g = torch.Generator().manual_seed(1)
    iid = torch.distributions.Exponential(1.0).sample((600,)).tolist()  # skewed
    ties = torch.randint(0, 3, (600,), generator=g).double().tolist()  # ties broken by θ
    trend = (torch.arange(600.0) / 100 + torch.randn(600, generator=g)).tolist()
    assert stats.kstest(_pvalues(iid), "uniform").pvalue > 0.01
    assert stats.kstest(_pvalues(ties), "uniform").pvalue > 0.01
    assert stats.kstest(_pvalues(trend), "uniform").pvalue < 1e-6


def _run_length(target, lanes, lifetime, seed, *, threshold_scale=1.0, m=8, cap=3000):
    torch.manual_seed(seed)
    s = ConformalSchedule(target, lanes=lanes, lifetime=lifetime, seed=seed)
    s.rule.target_arl0 = target * threshold_scale
    for t in range(cap):
        rec = s.begin_iteration(0.0)
        values = [torch.distributions.Exponential(1.0).sample((m // lanes,)) for _ in range(lanes)]
        if s.end_iteration(rec, values).alarm:
            return t + 1
    return cap


@pytest.mark.slow
def test_arl0_is_at_least_the_target_by_monte_carlo():
    """The bound is close to tight for one lane: at half the threshold its run length falls below the target."""
    mean = lambda xs: sum(xs) / len(xs)
    one = mean([_run_length(30, 1, 10**6, s) for s in range(150)])
    two = mean([_run_length(30, 2, 20, s) for s in range(150)])
    halved = mean([_run_length(30, 1, 10**6, s, threshold_scale=0.5) for s in range(150)])
    assert one >= 30 and two >= 30, (one, two)
    assert halved < 30, halved  # a bettor that gains under H0, or a threshold too low, shows


def test_restart_iterations_are_staggered():
    s = ConformalSchedule(100, lanes=2, lifetime=10, activation=3)
    rule = s.rule
    restarts = {}
    for i in range(30):
        record = s.begin_iteration(0.0)
        restarts[i] = rule.restarting(i)
        s.end_iteration(record, [torch.zeros(1), torch.zeros(1)] if record.role == "feed" else None)
    assert isinstance(rule, ConformalRule) and rule.threshold == 200
    assert {i: r for i, r in restarts.items() if r} == {3: [0, 1], 8: [1], 13: [0], 18: [1], 23: [0], 28: [1]}


def test_a_shift_is_detected_and_h0_is_quiet():
    g = torch.Generator().manual_seed(0)
    sr = ConformalShiryaevRoberts(seed=0)
    before = [sr.update(-200 + 30 * torch.randn(16, generator=g)) for _ in range(30)]
    after = [sr.update(-215 + 30 * torch.randn(16, generator=g)) for _ in range(20)]  # half a standard deviation
    assert max(before) < 1000 and max(after) >= 16080


def test_each_copy_acts_on_its_own_rows():
    actor = _actor()
    probe = SentinelProbe(VectorPendulumEnv(num_envs=3, max_steps=50, seed=1), actor, horizon=4, copies=2)
    assert probe._tensor_rollouts is not None  # the fast path, one tensor rollout per copy
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.5)
    probe.refresh(lane=1)
    td = probe.rollout()
    lane0, lane1 = copy.deepcopy(probe.lanes[0]), copy.deepcopy(actor)
    obs = td.select("observation").clone()
    assert td.batch_size == torch.Size([6, 4]) and probe.lane_rows(1) == slice(3, 6)
    assert torch.allclose(td["loc"][:3], lane0(obs[:3].clone())["loc"])
    assert torch.allclose(td["loc"][3:], lane1(obs[3:].clone())["loc"])
    assert not torch.allclose(td["loc"][:3], lane1(obs[:3].clone())["loc"])


def _run(seed, *, broken=False, iterations=60, drift=None, target=20.0, lifetime=10):
    actor = _actor(seed)
    states = _swing_states()
    actor.load_state_dict(states[0])
    probe_env = VectorPendulumEnv(num_envs=8, max_steps=50, seed=100 + seed)
    if drift is not None:
        probe_env = TransformedEnv(probe_env, drift)
    probe = SentinelProbe(probe_env, actor, horizon=30, copies=2)
    det = ConformalChangeDetector(actor, probe, target_arl0=target, lifetime=lifetime, rearm_after=1, seed=seed)
    if broken:  # the copies re-taken at every rollout: a lane's returns come from two policies
        rollout = probe.rollout
        probe.rollout = lambda: (probe.refresh(), rollout())[1]
    learner_batch = VectorPendulumEnv(num_envs=2, max_steps=50, seed=2).rollout(3, actor)
    for i in range(iterations):
        det.step(learner_batch)
        actor.load_state_dict(states[((i + 1) // 10) % 2])  # a far policy every 10 iterations
        if drift is not None:
            drift.step_clock()
    return det


@pytest.mark.slow
def test_false_alarms_while_the_policy_swings():
    """Target ARL0 20 iterations: at most 1 alarm per 20 armed iterations expected; re-taking the copy at every rollout alarms far more."""
    held = [len(_run(s, lifetime=40).detections) for s in range(2)]
    broken = [len(_run(0, broken=True, lifetime=40).detections)]
    assert sum(held) <= 2 * 60 / 20, held  # E[alarms] <= iterations / ARL0
    assert broken[0] >= sum(held) / 2 + 2, (held, broken)  # measured: held [2, 1], broken [4]


def test_a_reward_step_in_the_probes_env_is_detected():
    drift = DriftTransform(Step(onset=25, magnitude=-2.0), in_keys=[("next", "reward")])
    det = _run(0, iterations=32, drift=drift, target=16080.0, lifetime=40)  # lane 0 holds 25 iterations before
    assert det.detections and 25 <= det.detections[0] <= 30, det.detections
    cov = det.coverage()
    assert cov["tested"] == cov["test_iterations"] >= 30 and cov["share"] == 1.0, cov


def test_checkpoint_round_trip_and_refusals():
    actor = _actor()
    probe = SentinelProbe(VectorPendulumEnv(num_envs=4, max_steps=50, seed=1), actor, horizon=5, copies=2)
    det = ConformalChangeDetector(actor, probe, lifetime=4)
    batch = VectorPendulumEnv(num_envs=2, max_steps=50, seed=2).rollout(3, actor)
    for _ in range(3):
        det.step(batch)
    state = copy.deepcopy(det.state_dict())
    stat = det.statistic
    for _ in range(2):
        det.step(batch)
    det.load_state_dict(state)
    assert det.statistic == stat and det.iteration == 3 and len(det.rule.statistics[0].bag) == 12
    with pytest.raises(ValueError, match="copies=1"):
        NonStationarityDetector(actor, probe=probe)
    with pytest.raises(ValueError, match="SentinelProbe"):
        ConformalChangeDetector(actor, object())
    with pytest.raises(ValueError, match="another module"):
        ConformalChangeDetector(_actor(1), probe)
    with pytest.raises(ValueError, match="copies"):
        SentinelProbe(VectorPendulumEnv(num_envs=2, max_steps=50, seed=1), actor, horizon=5, copies=0)
    with pytest.raises(ValueError, match="bets"):
        ConformalShiryaevRoberts(bets=(1.5,))
    single = SentinelProbe(VectorPendulumEnv(num_envs=4, max_steps=50, seed=1), actor, horizon=5)
    with pytest.raises(ValueError, match="lanes"):
        ConformalChangeDetector(actor, single).load_state_dict(state)


def test_seed_engine_observer_takes_each_lanes_copy_at_its_restarts():
    """Lane 0 re-starts at 1, 5, 9 and lane 1 at 1, 3, 7, 11 (lifetime 4, armed at 1): at the end each
    lane acts with the learner's parameters of its last restart (recorded by an observer of the learner)."""
    from torchrl_nsd import NSDConfig
    from torchrl_nsd.engines import SeedBatchedRunner
    from torchrl_nsd.experiments.benchmark import ConformalObserver, NoAdaptation

    class Snapshots:
        def __init__(self):
            self.params = {}

        def bind(self, runner):
            pass

        def on_iteration(self, runner, batch):
            self.params[runner.iteration] = [copy.deepcopy(p.state_dict()) for p in runner.policies]

    cfg = NSDConfig(iterations=13, num_envs=6, horizon=8, activation=1, window=2, threshold=10**6,
                    num_resamples=20, progress_bar=False)
    snaps, obs = Snapshots(), ConformalObserver(1000, num_sentinels=3, lanes=2, lifetime=4)
    SeedBatchedRunner(cfg, seeds=[0, 1], observers=[NoAdaptation(), snaps, obs]).run()
    for lane, last in ((0, 9), (1, 11)):
        for j in range(2):
            mine = obs.runners[lane].policies[j].state_dict()
            assert all(torch.equal(mine[k], snaps.params[last][j][k]) for k in mine), (lane, j)
            assert not all(torch.equal(mine[k], snaps.params[last - 1][j][k]) for k in mine)
    assert [r.role for r in obs.schedules[0].history] == ["idle"] + ["feed"] * 12
    assert len(obs.schedules[0].rule.statistics[1].bag) == 2 * 3  # iterations 11 and 12, 3 episodes each
