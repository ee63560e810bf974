"""NonStationarityDetector on every batch layout a TorchRL collector yields; the EpisodeAssembler."""
from __future__ import annotations

import math
import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import GymEnv, StepCounter, TransformedEnv
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from torchrl_nsd import NonStationarityDetector, VectorPendulumEnv, make_mlp_policy
from torchrl_nsd.envs import Constant, DriftTransform, Step
from torchrl_nsd.estimators import EpisodeAssembler


# -- a hand-built stream with known episode boundaries ---------------------------------
def _stream(lengths_per_env, steps, seed=0):
    """Per env, ``steps`` steps of consecutive episodes of the given lengths (cycled)."""
    g = torch.Generator().manual_seed(seed)
    envs = []
    tid = 0
    for e, lengths in enumerate(lengths_per_env):
        obs, lp, done, count, ids, k, t = [], [], [], [], [], 0, 0
        while len(obs) < steps:
            length = lengths[k % len(lengths)]
            for s in range(length):
                obs.append(1000.0 * e + t)
                lp.append(float(torch.randn((), generator=g)))
                done.append(s == length - 1)
                count.append(s)
                ids.append(tid)
                t += 1
            k += 1
            tid += 1
        envs.append({"obs": obs[:steps], "lp": lp[:steps], "done": done[:steps], "count": count[:steps], "ids": ids[:steps]})
    return envs


def _batches(envs, frames, *, ids=True, counts=True):
    steps = len(envs[0]["obs"])
    out = []
    for t0 in range(0, steps, frames):
        sl = slice(t0, t0 + frames)
        n = len(envs[0]["obs"][sl])
        td = TensorDict(
            {
                "observation": torch.tensor([e["obs"][sl] for e in envs]).unsqueeze(-1),
                "action_log_prob": torch.tensor([e["lp"][sl] for e in envs]),
                ("next", "done"): torch.tensor([e["done"][sl] for e in envs]).unsqueeze(-1),
                ("next", "reward"): torch.ones(len(envs), n, 1),
            },
            [len(envs), n],
        )
        if ids:
            td["collector", "traj_ids"] = torch.tensor([e["ids"][sl] for e in envs])
        if counts:
            td["step_count"] = torch.tensor([e["count"][sl] for e in envs]).unsqueeze(-1)
        out.append(td)
    return out


def _expected(envs, frames, *, skip_first=False):
    """Per batch: the (obs, lp) of the episodes whose last step falls in it, in (env, time) order."""
    steps = len(envs[0]["obs"])
    per_batch = [[] for _ in range(math.ceil(steps / frames))]
    for e in envs:
        start = 0
        for t, d in enumerate(e["done"]):
            if d:
                if not (skip_first and start == 0):
                    per_batch[t // frames].append((e["obs"][start : t + 1], e["lp"][start : t + 1]))
                start = t + 1
    return per_batch


def _emitted(td):
    mask = td["collector", "mask"]
    return [(td["observation"][j, mask[j], 0].tolist(), td["action_log_prob"][j, mask[j]].tolist()) for j in range(td.shape[0])]


def _close(got, want):
    assert len(got) == len(want)
    for (o1, l1), (o2, l2) in zip(got, want):
        assert o1 == o2
        assert torch.allclose(torch.tensor(l1), torch.tensor(l2))


class TestEpisodeAssembler:
    @pytest.mark.parametrize("ids,counts", [(True, True), (True, False), (False, True), (False, False)])
    def test_spanning_episodes_equal_the_hand_concatenated_ones(self, ids, counts):
        # episodes of 7, 11, 5 / 9, 4 steps, batches of 4 steps: each spans up to 3 batches
        envs = _stream([[7, 11, 5], [9, 4]], steps=60)
        asm = EpisodeAssembler()
        want = _expected(envs, 4)
        for batch, expected in zip(_batches(envs, 4, ids=ids, counts=counts), want):
            _close(_emitted(asm(batch)), expected)
        assert asm.num_dropped == 0 and asm.num_pending == 2

    def test_flat_single_env_stream(self):
        envs = _stream([[13, 6, 21]], steps=90)
        asm = EpisodeAssembler()
        for batch, expected in zip(_batches(envs, 10), _expected(envs, 10)):
            _close(_emitted(asm(batch[0])), expected)  # batch_size [10]: no env dimension

    def test_trajs_per_batch_padded_rows(self):
        envs = _stream([[5], [3], [4]], steps=5)
        td = _batches(envs, 5)[0]
        mask = torch.tensor([[True] * 5, [True] * 3 + [False] * 2, [True] * 4 + [False]])
        td["collector", "mask"] = mask
        td["next", "done"] = torch.zeros(3, 5, 1, dtype=torch.bool)
        td["next", "done"][[0, 1, 2], [4, 2, 3]] = True
        asm = EpisodeAssembler()
        got = _emitted(asm(td))
        assert [o for o, _ in got] == [td["observation"][j, mask[j], 0].tolist() for j in range(3)]
        assert asm.rows_are_episodes and asm.num_pending == 0

    def test_partial_first_episode_is_dropped(self):
        envs = _stream([[8]], steps=40)
        batches = _batches(envs, 5)[1:]  # the assembler joins mid-episode: step_count 5 at the top
        asm = EpisodeAssembler()
        want = _expected(envs, 5, skip_first=True)[1:]
        for batch, expected in zip(batches, want):
            _close(_emitted(asm(batch)), expected)
        assert asm.num_dropped == 3
        # without a step count, first_batch_starts_episodes=False drops the first fragments too
        asm = EpisodeAssembler(first_batch_starts_episodes=False)
        for batch, expected in zip(_batches(envs, 5, counts=False)[1:], want):
            _close(_emitted(asm(batch)), expected)

    def test_reset_between_batches_never_joins_two_episodes(self):
        # reset_at_each_iter=True: rows restart with new trajectory ids; unfinished rows are lost
        envs = _stream([[6, 2], [3]], steps=4)
        b1, b2 = _batches(envs, 4, counts=False)[0], _batches(envs, 4, counts=False)[0].clone()
        b2["collector", "traj_ids"] += 100
        asm = EpisodeAssembler()
        asm(b1)
        assert [o for o, _ in _emitted(asm(b2))] == [[1000.0, 1001.0, 1002.0]]

    def test_state_dict_round_trip_keeps_pending_fragments(self):
        envs = _stream([[7, 11, 5], [9, 4]], steps=60)
        batches = _batches(envs, 4)
        ref = EpisodeAssembler()
        outs = [_emitted(ref(b)) for b in batches]
        asm = EpisodeAssembler()
        for b in batches[:5]:
            asm(b)
        state = asm.state_dict()
        state["pool"] = state["pool"].to_dict()  # as a Checkpoint round-trip gives it back
        fresh = EpisodeAssembler()
        fresh.load_state_dict(state)
        assert fresh.num_pending == 2
        for b, want in zip(batches[5:], outs[5:]):
            _close(_emitted(fresh(b)), want)


# -- the detector on collector batches ---------------------------------------------------
def _det(policy, **kw):
    kw.setdefault("num_resamples", 200)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    return NonStationarityDetector(policy, optimizer=opt, **kw)


def _run(det, collector, clock=None):
    for batch in collector:
        det.step(batch)
        if clock is not None:
            clock.step_clock()
    collector.shutdown()
    return [r for r in det.history if r.role == "test"]


class TestDetectorLayouts:
    def test_reset_at_each_iter_is_the_batch_itself(self):
        def run(layout):
            torch.manual_seed(0)
            env = VectorPendulumEnv(num_envs=12, max_steps=10, seed=0)
            policy = make_mlp_policy(env)
            col = Collector(env, policy, frames_per_batch=120, total_frames=120 * 8, reset_at_each_iter=True,
                            auto_register_policy_transforms=False)
            return _run(_det(policy, window=2, activation=1, layout=layout), col)

        auto, rows = run("auto"), run("rows")
        assert len(auto) == 3 and [r.pvalue for r in auto] == [r.pvalue for r in rows]

    def test_flat_single_env_batches(self):
        torch.manual_seed(0)
        env = TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=20))
        env.set_seed(0)
        policy = make_mlp_policy(env)
        col = Collector(env, policy, frames_per_batch=100, total_frames=100 * 8, auto_register_policy_transforms=False)
        with pytest.warns(UserWarning, match="complete episodes"):
            tests = _run(_det(policy, window=2, activation=1), col)
        assert len(tests) == 3
        for r in tests:  # five whole 20-step episodes a batch
            assert r.episodes == r.episodes_old == 5 and 0.0 <= r.pvalue <= 1.0 and r.ess > 1

    def test_trajs_per_batch_collector(self):
        torch.manual_seed(0)
        env = VectorPendulumEnv(num_envs=4, max_steps=10, seed=0)
        policy = make_mlp_policy(env)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            col = Collector(env, policy, frames_per_batch=40, trajs_per_batch=12, total_frames=12 * 10 * 6,
                            auto_register_policy_transforms=False)
        tests = _run(_det(policy, window=2, activation=1), col)
        assert len(tests) >= 2 and all(r.episodes == 12 and 0.0 <= r.pvalue <= 1.0 for r in tests)

    def test_too_few_episodes_warn_and_stay_out_of_the_cusum(self):
        # 2 envs, 30-step episodes, 16-step batches: 0 or 2 episodes complete per batch
        torch.manual_seed(0)
        env = VectorPendulumEnv(num_envs=2, max_steps=30, seed=0)
        policy = make_mlp_policy(env)
        col = Collector(env, policy, frames_per_batch=32, total_frames=32 * 14, auto_register_policy_transforms=False)
        det = _det(policy, window=2, activation=0, threshold=1, min_episodes=3)
        with pytest.warns(UserWarning, match="skipped"):
            tests = _run(det, col)
        assert tests and all(r.insufficient and r.degenerate and r.pvalue is None for r in tests)
        assert det.cusum.statistic == 0 and det.detections == []

    def test_checkpoint_keeps_pending_fragments(self):
        def batches():
            torch.manual_seed(0)
            env = VectorPendulumEnv(num_envs=16, max_steps=12, seed=0)
            policy = make_mlp_policy(env)
            col = Collector(env, policy, frames_per_batch=16 * 5, total_frames=16 * 5 * 12,
                            auto_register_policy_transforms=False)
            return policy, list(col)

        policy, data = batches()
        ref = _det(policy, window=2, activation=1)
        logs = [ref.step(b) for b in data]
        det = _det(policy, window=2, activation=1)
        for b in data[:7]:
            det.step(b)
        resumed = _det(policy, window=2, activation=1)
        resumed.load_state_dict(det.state_dict())
        assert [resumed.step(b) for b in data[7:]] == logs[7:]
        assert any("nsd_pvalue" in log for log in logs[7:])


# -- PPO, episodes spanning batches --------------------------------------------------------
class _DesyncedPendulum(VectorPendulumEnv):
    """Pendulum whose episodes end at step 40 + Geometric(0.2) (at most ``max_steps``): the same
    task for every env, whose envs drift out of lockstep, so that episodes complete in every batch."""

    def truncation(self, step_count):
        u = torch.rand(step_count.shape, generator=self.rng, device=step_count.device)
        return (step_count >= self.max_steps) | ((u < 0.2) & (step_count >= 40))


def _ppo(iterations, *, drift=None, in_keys=("reward",), layout="auto", seed=0, window=10, activation=20):
    """A plain PPO loop: collect 64 envs x 12 frames (episodes of ~45 steps span batches), detect, update."""
    torch.manual_seed(seed)
    base = _DesyncedPendulum(num_envs=64, max_steps=100, seed=seed)
    clock = DriftTransform(Constant(0.0) if drift is None else drift, in_keys=list(in_keys))
    env = TransformedEnv(base, clock)
    actor = make_mlp_policy(base)
    critic = ValueOperator(MLP(in_features=3, out_features=1, num_cells=[32], activation_class=nn.Tanh),
                           in_keys=["observation"])
    gae = GAE(gamma=0.99, lmbda=0.95, value_network=critic)
    loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.0)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=3e-3)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=3e-3)
    det = NonStationarityDetector(actor, window=window, activation=activation, num_resamples=300, optimizer=actor_opt,
                                  threshold=3, layout=layout, seed=seed)
    col = Collector(env, actor, frames_per_batch=64 * 12, total_frames=64 * 12 * iterations,
                    auto_register_policy_transforms=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for batch in col:
            det.step(batch)
            with torch.no_grad():
                gae(batch)
            flat = batch.reshape(-1)
            for _ in range(2):
                out = loss(flat)
                total = out["loss_objective"] + out["loss_critic"]
                actor_opt.zero_grad()
                critic_opt.zero_grad()
                total.backward()
                actor_opt.step()
                critic_opt.step()
            clock.step_clock()
    col.shutdown()
    return det


def _rejection_rate(det):
    tests = [r for r in det.history if r.role == "test" and not r.degenerate]
    return tests, sum(r.reject for r in tests) / max(len(tests), 1)


@pytest.mark.slow
def test_ppo_without_drift_rejects_at_level_alpha_and_never_alarms():
    det = _ppo(440)
    tests, rate = _rejection_rate(det)
    assert len(tests) >= 200
    sd = math.sqrt(0.05 * 0.95 / len(tests))
    assert abs(rate - 0.05) <= 3 * sd, rate
    assert det.detections == []  # ARL0 of K=3 at alpha=0.05: 8040 tests
    assert min(r.episodes for r in tests) >= 5 and sum(r.episodes for r in tests) >= 15 * len(tests)


@pytest.mark.slow
def test_ppo_with_a_reward_drift_detects():
    det = _ppo(100, drift=Step(onset=88, magnitude=-2.0))
    assert det.detections and 90 <= det.detections[0] < 100
