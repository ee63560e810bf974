"""SeedBatchedRunner against independent oracles: gymnasium's Pendulum, GPOMDPLoss's gradient,
the one-test change_test, make_nsd_trainer's initial parameters, and per-seed independence."""
from __future__ import annotations

import copy
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_nsd.detection import change_test
from torchrl_nsd.objectives import GPOMDPLoss
from torchrl_nsd import NSDConfig, make_nsd_trainer
from torchrl_nsd.engines.seed_batched import SeedBatchedRunner

SMALL = dict(num_envs=6, horizon=12, progress_bar=False, num_resamples=200)


def _policy_with(runner, j, params):
    """A copy of seed j's actor holding the stacked parameters ``params[k][j]``."""
    policy = copy.deepcopy(runner.policies[j])
    policy.module[0].module.load_state_dict({k: v[j].detach().clone() for k, v in params.items()})
    return policy


def _seed_td(batch, j):
    return batch[j].select("observation", "action", "action_log_prob", ("next", "reward"), ("next", "done")).detach()


def test_initial_parameters_are_make_trainers():
    cfg = NSDConfig(**SMALL, iterations=1)
    runner = SeedBatchedRunner(cfg, seeds=[3, 7])
    for j, seed in enumerate([3, 7]):
        _, hooks = make_nsd_trainer(NSDConfig(**SMALL, iterations=1, seed=seed))
        ref = dict(hooks["policy"].named_parameters())
        got = dict(runner.policies[j].named_parameters())
        assert ref.keys() == got.keys()
        for k in ref:
            assert torch.equal(ref[k], got[k]), k


def test_rollout_matches_gymnasium_pendulum():
    cfg = NSDConfig(**{**SMALL, "horizon": 30}, iterations=1, drift=False)
    runner = SeedBatchedRunner(cfg, seeds=[0, 1])
    batch = runner.collect()
    env = gym.make("Pendulum-v1").unwrapped
    env.reset(seed=0)
    for j in range(2):
        for i in range(cfg.num_envs):
            obs0 = batch["observation"][j, i, 0].double().numpy()
            env.state = np.array([math.atan2(obs0[1], obs0[0]), obs0[2]])
            for t in range(cfg.horizon):
                np.testing.assert_allclose(batch["observation"][j, i, t].numpy(), env._get_obs(), atol=1e-4)
                _, reward, *_ = env.step(batch["action"][j, i, t].double().numpy())
                assert float(batch["next", "reward"][j, i, t]) == pytest.approx(reward, abs=1e-3, rel=1e-4)
    assert bool(batch["collector", "mask"].all())  # Pendulum never terminates


@pytest.mark.parametrize("iteration, nu", [(0, 0.0), (1, 0.5), (3, 1.5), (9, 2.0)])
def test_drift_is_eq29_on_theta_dot(iteration, nu):
    # Eq. 29 by hand with e = 0.5, c = 4, i* = 0: ν_i = e·min(i, c)
    kw = dict(**SMALL, iterations=1, drift_onset=0, drift_slope=0.5, drift_duration=4)
    drifting = SeedBatchedRunner(NSDConfig(**kw), seeds=[0])
    still = SeedBatchedRunner(NSDConfig(**kw, drift=False), seeds=[0])
    drifting.iteration = still.iteration = iteration
    a, b = drifting.collect()["observation"][0, :, 0], still.collect()["observation"][0, :, 0]
    # the same initial states (the seed's env generator); only θ̇ (index 2) is shifted by ν
    torch.testing.assert_close(a[:, :2], b[:, :2])
    torch.testing.assert_close(a[:, 2] - b[:, 2], torch.full((a.shape[0],), nu), atol=1e-6, rtol=0)


def test_gradient_equals_gpomdp_loss_per_seed():
    cfg = NSDConfig(**SMALL, iterations=1)
    runner = SeedBatchedRunner(cfg, seeds=[0, 5, 9])
    batch = runner.collect()
    runner.backward(batch)
    for j in range(3):
        policy = copy.deepcopy(runner.policies[j])
        loss = GPOMDPLoss(policy, gamma=cfg.gamma)
        for p in loss.parameters():
            p.grad = None
        loss(_seed_td(batch, j))["loss_objective"].backward()
        ref = dict(loss.named_parameters())
        for name, p in runner.policies[j].named_parameters():
            g_ref = next(v.grad for k, v in ref.items() if k.endswith(name.split(".", 1)[-1]) and v.shape == p.shape)
            torch.testing.assert_close(p.grad, g_ref, rtol=1e-4, atol=1e-6)


class _Recording(SeedBatchedRunner):
    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.batches = []

    def collect(self):
        batch = super().collect()
        self.batches.append({"batch": batch.detach().clone(), "params": dict(self.params.clone().items())})
        return batch


def test_change_tests_equal_one_test_change_test():
    cfg = NSDConfig(**SMALL, iterations=6, activation=0, window=2, drift_onset=2, drift_slope=0.3)
    seeds = [2, 4, 5, 7, 8, 9]  # more than one chunk of testing seeds
    runner = _Recording(cfg, seeds=seeds)
    runner.run()
    k = cfg.window
    for j, seed in enumerate(seeds):
        det = runner.schedules[j]
        gen = torch.Generator().manual_seed(seed)
        tests = [r for r in det.history if r.role == "test"]
        assert tests, "the schedule must contain tests"
        for rec in tests:
            i = rec.iteration
            new, old = runner.batches[i], runner.batches[i - k]
            ref = change_test(
                runner.policies[j], _seed_td(new["batch"], j),
                TensorDict.from_module(_policy_with(runner, j, new["params"])).data,
                _seed_td(old["batch"], j), TensorDict.from_module(_policy_with(runner, j, old["params"])).data,
                estimator=runner.estimator, alpha=cfg.alpha, num_resamples=cfg.num_resamples, generator=gen,
            )
            assert rec.pvalue == pytest.approx(ref.pvalue, abs=1e-12)
            assert rec.statistic == pytest.approx(ref.statistic, rel=1e-4, abs=1e-6)
            assert rec.estimate_new == pytest.approx(ref.estimate_new, rel=1e-4, abs=1e-6)


def test_a_seed_does_not_depend_on_its_batch_mates():
    # the paper's N = 100 (a batch of one seed once took another GEMM path: rounding differences
    # that learning amplifies into different returns after ~10 iterations)
    cfg = NSDConfig(num_envs=100, horizon=40, progress_bar=False, num_resamples=200, iterations=14,
                        activation=0, window=2, drift_onset=4, drift_slope=1.0)
    three = SeedBatchedRunner(cfg, seeds=[0, 1, 2]).run()
    alone = SeedBatchedRunner(cfg, seeds=[1]).run()
    assert three[1].returns == alone[0].returns  # bitwise
    assert three[1].detections == alone[0].detections
    assert three[0].returns != three[1].returns


@pytest.mark.slow
def test_a_seed_alone_equals_the_seed_in_a_batch_at_paper_size():
    # at N = 100, T = 200 a lone seed used to drift from the batched one at iteration 13
    cfg = NSDConfig(num_envs=100, horizon=200, progress_bar=False, iterations=16, drift_onset=300)
    alone = SeedBatchedRunner(cfg, seeds=[3]).run()
    pair = SeedBatchedRunner(cfg, seeds=[0, 3]).run()
    assert len(alone) == 1 and alone[0].config["seed"] == 3
    assert alone[0].returns == pair[1].returns  # bitwise


def test_an_alarm_resets_only_that_seeds_adam():
    cfg = NSDConfig(**SMALL, iterations=12, activation=0, window=2, threshold=1, alpha=0.5, drift_onset=1,
                        drift_slope=2.0)
    runner = SeedBatchedRunner(cfg, seeds=[0, 1, 2, 3])
    results = runner.run()
    assert any(r.detections for r in results)
    for r, opt, det in zip(results, runner.optimizers, runner.schedules):
        step = int(next(iter(opt.state.values()))["step"])
        last = r.detections[-1] if r.detections else None
        assert step == (cfg.iterations if last is None else cfg.iterations - last)
        lr = opt.param_groups[0]["lr"]
        assert lr == (cfg.regime_lr if det.cusum.active else cfg.lr)


def test_no_seed_keeps_stored_batches_after_an_alarm():
    # the engine keeps no buffer of its own: the per-seed schedule holds (D_i, θ_i) and drops
    # them on an alarm (before the shared core, 39 of 42 alarming seeds kept 4-9 stale batches)
    cfg = NSDConfig(**SMALL, iterations=16, activation=0, window=3, threshold=1, alpha=0.5, drift_onset=2,
                    drift_slope=2.0, rearm_after=6)
    runner = SeedBatchedRunner(cfg, seeds=[0, 1, 2, 3])
    assert not hasattr(runner, "_stored")
    alarms_seen = 0
    for i in range(cfg.iterations):
        before = [len(s.detections) for s in runner.schedules]
        runner.step()
        for j, sched in enumerate(runner.schedules):
            if len(sched.detections) > before[j]:  # an alarm at this iteration
                alarms_seen += 1
                assert sched.num_stored == 0
            if not sched.armed:
                assert sched.num_stored == 0
            assert sched.num_stored <= cfg.window
    assert alarms_seen >= 2


def test_outcomes_follow_the_papers_definitions():
    cfg = NSDConfig(**SMALL, iterations=4, activation=0, window=2, drift_onset=2)
    for r in SeedBatchedRunner(cfg, seeds=[0, 1]).run():
        first = r.detections[0] if r.detections else None
        assert r.first_detection == first
        if first is None:
            assert r.outcome == "false_negative"
        elif first < 2:
            assert r.outcome == "false_positive"
        else:
            assert r.delay == first - 2


@pytest.mark.parametrize("bad", [dict(seeds=[]), dict(seeds=[1, 1]), dict(seeds=[-1])])
def test_bad_seeds(bad):
    with pytest.raises(ValueError):
        SeedBatchedRunner(NSDConfig(**SMALL), **bad)


def test_rejects_checkpoints():
    with pytest.raises(ValueError, match="checkpoint"):
        SeedBatchedRunner(NSDConfig(**SMALL, checkpoint_path="/tmp/x.pt"), seeds=[0])


def test_mountain_car_terminations_are_masked():
    cfg = NSDConfig(env="mountain_car", num_envs=4, horizon=300, iterations=1, progress_bar=False)
    runner = SeedBatchedRunner(cfg, seeds=[0])
    batch = runner.collect()
    mask, done = batch["collector", "mask"], batch["next", "done"].squeeze(-1)
    # the mask is True up to and including the first done of each row, False after it
    first = done.int().argmax(-1)
    t = torch.arange(cfg.horizon)
    assert torch.equal(mask, t <= first.unsqueeze(-1))
    assert bool(done[..., -1].all())


def test_construction_leaves_the_global_rng_alone():
    torch.manual_seed(123)
    before = torch.get_rng_state()
    SeedBatchedRunner(NSDConfig(**SMALL), seeds=[0, 1])
    assert torch.equal(torch.get_rng_state(), before)


def test_a_rollout_that_stops_once_every_trajectory_ended_learns_and_tests_as_stepping_on():
    """Mountain Car: once every trajectory of the batch has ended, the rollout stops and pads.
    The oracle is the same runner stepping every env to the horizon (its padding steps real but
    masked): returns, parameters and change-test records are equal, bitwise."""
    cfg = NSDConfig(env="mountain_car", num_envs=12, horizon=500, iterations=14, activation=4, window=2,
                    num_resamples=100, drift_onset=8, progress_bar=False)
    runs, stepped = {}, {}
    for early in (True, False):
        runner = SeedBatchedRunner(cfg, seeds=[0, 2])
        runner._terminates_early = early  # False: step on to the horizon, as before the early stop
        counts = []
        dynamics = runner.base.dynamics

        def counting(state, action, counts=counts, dynamics=dynamics):
            counts[-1] += 1
            return dynamics(state, action)

        runner.base.dynamics = counting
        for _ in range(cfg.iterations):
            counts.append(0)
            runner.step()
        runs[early], stepped[early] = runner, counts
    assert set(stepped[False]) == {cfg.horizon}
    assert sum(n < cfg.horizon for n in stepped[True]) >= 3, stepped[True]  # it did stop early
    a, b = runs[True], runs[False]
    assert a.returns == b.returns
    for pa, pb in zip(a.policies, b.policies):
        for (name, x), (_, y) in zip(pa.named_parameters(), pb.named_parameters()):
            assert torch.equal(x, y), name
    tests = [r for s in a.schedules for r in s.history if r.role == "test"]
    assert tests and [s.history for s in a.schedules] == [s.history for s in b.schedules]


def test_the_batch_is_a_tensordict_in_torchrls_layout_and_observers_see_it_detached():
    cfg = NSDConfig(env="mountain_car", num_envs=4, horizon=300, iterations=2, progress_bar=False)
    seen = []

    class _Watch:
        def on_iteration(self, runner, batch):
            seen.append((batch, list(runner.last_returns)))

    runner = SeedBatchedRunner(cfg, seeds=[0, 3], observers=[_Watch()])
    batch = runner.collect()
    assert batch.batch_size == (2, 4, 300) and batch["action_log_prob"].requires_grad  # backward's graph
    # each seed's mean return by hand: the rewards of each row up to its first done, averaged over rows
    reward, done = batch["next", "reward"][..., 0].double().numpy(), batch["next", "done"][..., 0].numpy()
    for j in range(2):
        by_hand = np.mean([reward[j, i, : int(np.argmax(done[j, i])) + 1].sum() for i in range(4)])
        assert runner.states[j].returns == [pytest.approx(by_hand, rel=1e-5)]
    runner.step()
    (observed, returns), = seen
    assert not any(v.requires_grad for v in observed.values(include_nested=True, leaves_only=True))
    assert returns == [s.returns[-1] for s in runner.states] and len(runner.states[0].returns) == 2
