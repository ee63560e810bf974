"""NSDSchedule(reference="fixed"): one reference batch per arming, in the schedule, the TorchRL hook,
the seed-batched engine and the benchmark's FixedReferenceObserver."""
from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from torchrl.envs import TransformedEnv

import torchrl_nsd
from torchrl_nsd import NonStationarityDetector, NSDConfig, VectorPendulumEnv, make_mlp_policy
from torchrl_nsd.collectors import TensorRolloutCollector
from torchrl_nsd.detection import NSDSchedule
from torchrl_nsd.engines import SeedBatchedRunner
from torchrl_nsd.engines.trainer import schedule_kwargs
from torchrl_nsd.envs import DriftClockHook, DriftTransform, Step
from torchrl_nsd.experiments.benchmark.observers import NoAdaptation
from torchrl_nsd.experiments.benchmark.reference import FIXED_REFERENCE_SEED_OFFSET, FixedReferenceObserver
from torchrl_nsd.experiments.sweep import config_fingerprint, config_hash

REJECT = SimpleNamespace(reject=True, ess_new=50.0, ess_old=50.0)
ACCEPT = SimpleNamespace(reject=False, ess_new=50.0, ess_old=50.0)


def drive(sched: NSDSchedule, iterations: int, reject=lambda i: True, store=lambda i: True, returns=lambda i: -100.0):
    """Run ``sched`` like an engine; per iteration ``(role, reference payload or None)``."""
    out = []
    for i in range(iterations):
        rec = sched.begin_iteration(returns(i))
        ref = None
        if rec.role == "store" and store(i):
            sched.store(f"D_{i}")
        elif rec.role == "test":
            ref = sched.reference()
        sched.end_iteration(rec, (REJECT if reject(i) else ACCEPT) if rec.role == "test" else None)
        out.append((rec.role, ref))
    return out


# ----------------------------------------------------------------------------- the schedule, by hand
class TestRoles:
    def test_lag_one_stores_the_batch_before_arming_and_tests_every_test_iteration_against_it(self):
        s = NSDSchedule(window=2, threshold=2, activation=3, rearm_after=4, reference="fixed")
        out = drive(s, 14)
        assert [r for r, _ in out] == ["idle", "idle", "store", "idle", "idle", "test", "test",
                                       # alarm at 6, re-armed at 10: the first store-half batch
                                       "idle", "idle", "idle", "store", "idle", "test", "test"]
        assert [ref for _, ref in out][5:7] == ["D_2", "D_2"] and [ref for _, ref in out][12:] == ["D_10", "D_10"]
        assert s.detections == [6, 13] and s.num_stored == 0  # an alarm drops the reference
        assert s.history[2].half == "idle" and s.history[3].half == "store" and s.history[3].role == "idle"
        assert s.history[2].iteration == 2 and s.phase == "adapting"

    def test_the_pre_arming_store_runs_no_arming_callback(self):
        armed = []
        s = NSDSchedule(window=2, activation=3, reference="fixed", on_arm=[armed.append])
        s.end_iteration(s.begin_iteration(-1.0))
        rec = s.begin_iteration(-1.0)
        assert rec.role == "idle"
        s.end_iteration(rec)
        rec = s.begin_iteration(-1.0)
        assert rec.role == "store" and s.phase == "warmup" and armed == []
        s.store("D_2")
        s.end_iteration(rec)
        assert s.begin_iteration(-1.0).role == "idle" and armed == [3] and s.stored_iterations == [2]

    def test_lag_zero_takes_the_batch_of_activation(self):
        s = NSDSchedule(window=2, threshold=2, activation=2, reference="fixed", reference_lag=0)
        out = drive(s, 6)
        assert [r for r, _ in out] == ["idle", "idle", "store", "idle", "test", "test"]
        assert out[4][1] == out[5][1] == "D_2"

    @pytest.mark.parametrize("lag", [1, 3])
    def test_activation_before_the_lag_falls_back_to_the_first_store_batch(self, lag):
        s = NSDSchedule(window=2, threshold=3, activation=lag - 1, reference="fixed", reference_lag=lag)
        out = drive(s, lag + 4, reject=lambda i: False)
        assert [r for r, _ in out][lag - 1 :] == ["store", "idle", "test", "test", "idle"]
        assert s.stored_iterations == [lag - 1]  # no alarm: the reference is kept across windows

    def test_the_reference_is_kept_across_windows(self):
        s = NSDSchedule(window=2, threshold=3, activation=0, reference="fixed")
        out = drive(s, 9, reject=lambda i: False)
        assert [r for r, _ in out] == ["store", "idle", "test", "test", "idle", "idle", "test", "test", "idle"]
        assert {ref for r, ref in out if r == "test"} == {"D_0"}

    def test_auto_activation_takes_the_first_store_batch_of_each_arming(self):
        s = NSDSchedule(window=2, threshold=2, activation="auto", rearm_after=4, convergence_window=2,
                        convergence_rtol=0.5, reference="fixed")
        out = drive(s, 10)
        # converged once two returns are seen: armed at 1, alarm at 4, re-armed rearm_after // 2 = 2 later
        roles = [r for r, _ in out]
        assert roles[:5] == ["idle", "store", "idle", "test", "test"] and s.detections[0] == 4
        assert roles[6:] == ["store", "idle", "test", "test"] and out[8][1] == "D_6"

    def test_a_test_iteration_without_a_reference_is_idle_and_stays_out_of_the_cusum(self):
        s = NSDSchedule(window=2, threshold=1, activation=2, reference="fixed")
        out = drive(s, 6, store=lambda i: False)  # the engine never stores
        # asked at ī − 1 and at every store-half iteration while none is held; the tests are idle
        assert [r for r, _ in out] == ["idle", "store", "store", "store", "idle", "idle"]
        assert s.detections == [] and [h.half for h in s.history[2:]] == ["store", "store", "test", "test"]
        with pytest.raises(RuntimeError):
            s.reference()

    def test_previous_is_unchanged(self):
        s = NSDSchedule(window=2, threshold=2, activation=1)
        out = drive(s, 8)
        assert [r for r, _ in out] == ["idle", "store", "store", "test", "test", "idle", "idle", "idle"]
        assert [ref for _, ref in out][3:5] == ["D_1", "D_2"] and all(h.half is None for h in s.history)
        assert "reference" not in s.state_dict()

    def test_store_and_reference_refuse_the_wrong_iterations(self):
        s = NSDSchedule(window=2, activation=2, reference="fixed")
        rec = s.begin_iteration(-1.0)
        with pytest.raises(RuntimeError, match="not a store"):
            s.store("D_0")
        with pytest.raises(RuntimeError, match="not a test"):
            s.reference()
        s.end_iteration(rec)
        s.begin_iteration(-1.0)
        s.store("D_1")
        with pytest.raises(RuntimeError, match="not a store"):
            s.store("again")


def test_checkpoint_round_trip_of_the_schedule():
    kw = dict(window=2, threshold=2, activation=3, rearm_after=4, reference="fixed", reference_lag=1)
    reject = lambda i: i % 3 != 0  # noqa: E731
    full = NSDSchedule(**kw)
    expected = drive(full, 16, reject)
    first = NSDSchedule(**kw)
    head = drive(first, 5, reject)  # the reference D_2 is held
    state = first.state_dict(lambda p: {"payload": p})
    assert state["rule"]["reference"] == {"mode": "fixed", "lag": 1} and list(state["rule"]["stored"]) == [2]
    resumed = NSDSchedule(**kw)
    resumed.load_state_dict(state, lambda v: v["payload"])
    assert head + drive(resumed, 11, reject=lambda i: reject(i + 5)) == expected
    assert resumed.detections == full.detections
    for other in (dict(kw, reference="previous", reference_lag=1), dict(kw, reference_lag=0)):
        with pytest.raises(ValueError, match="reference"):
            NSDSchedule(**other).load_state_dict(state)


@pytest.mark.parametrize("kw, match", [
    (dict(reference="fixd"), "reference"),
    (dict(reference=None), "reference"),
    (dict(reference="fixed", reference_lag=-1), "reference_lag"),
    (dict(reference="fixed", reference_lag=True), "reference_lag"),
    (dict(reference="fixed", reference_lag=1.0), "reference_lag"),
    (dict(reference_lag=0), "only applies"),
])
def test_bad_inputs(kw, match, make_policy_small):
    with pytest.raises(ValueError, match=match):
        NSDSchedule(**kw)
    with pytest.raises(ValueError, match=match):
        NSDConfig(**kw)
    with pytest.raises(ValueError, match=match):
        NonStationarityDetector(make_policy_small(), **kw)


def test_default_configs_keep_their_stored_hash(monkeypatch):
    # hashes computed before the reference fields existed (torchrl_nsd version pinned)
    monkeypatch.setattr(torchrl_nsd, "__version__", "0.1.0")
    assert config_hash(NSDConfig()) == "2b977235a6f3a5bff973"
    assert config_hash(NSDConfig(seed=3, env="mountain_car"), "batched") == "b19ff4211424d26a5aab"
    assert config_hash(NSDConfig(activation="auto", window=5)) == "874dc0a1164a40beea13"
    assert "reference" not in config_fingerprint(NSDConfig())["config"]
    fixed, lag0 = NSDConfig(reference="fixed"), NSDConfig(reference="fixed", reference_lag=0)
    assert len({config_hash(NSDConfig()), config_hash(fixed), config_hash(lag0)}) == 3
    assert schedule_kwargs(lag0)["reference"] == "fixed" and schedule_kwargs(lag0)["reference_lag"] == 0


# ----------------------------------------------------------------------------- the TorchRL hook
ACTIVATION = 3


@pytest.fixture(scope="module")
def velocity_step_batches():
    """7 batches [32, 100] of a fixed damping policy (loc = -5 tanh(tanh(θ̇_obs))) on Pendulum; the
    observed velocity steps by +8 at iteration ī = 3 (ī + 0): the policy then pushes constantly."""
    torch.manual_seed(0)
    drift = DriftTransform(Step(onset=ACTIVATION, magnitude=8.0), index=2)
    env = TransformedEnv(VectorPendulumEnv(num_envs=32, max_steps=100, seed=0), drift)
    policy = make_mlp_policy(env, init_scale=0.1)
    with torch.no_grad():
        lin = [m for m in policy.modules() if isinstance(m, torch.nn.Linear)]
        for m in lin:
            m.weight.zero_()
            m.bias.zero_()
        lin[0].weight[0, 2], lin[1].weight[0, 0], lin[2].weight[0, 0] = 1.0, 1.0, -5.0
    clock = DriftClockHook(drift)
    batches = []
    for batch in TensorRolloutCollector(env, policy, frames_per_batch=3200, total_frames=3200 * 7, reset_at_each_iter=True):
        batches.append(batch.clone())
        clock()  # batch i is collected at clock i
    return policy, batches


def _hook(policy, **kw):
    opt = torch.optim.Adam(policy.parameters(), lr=5e-3)  # never stepped: the policy stays fixed
    return NonStationarityDetector(policy, window=2, activation=ACTIVATION, threshold=2, num_resamples=200,
                                   optimizer=opt, **kw)


def test_the_hook_sees_a_step_at_activation_that_the_previous_batches_miss(velocity_step_batches):
    policy, batches = velocity_step_batches
    previous, fixed = _hook(policy), _hook(policy, reference="fixed")
    for batch in batches:
        previous.step(batch)
        fixed.step(batch)
    assert previous.detections == [] and fixed.detections == [6]
    assert [r.role for r in fixed.history] == ["idle", "idle", "store", "idle", "idle", "test", "test"]
    assert all(r.pvalue < 0.05 for r in fixed.history if r.role == "test")
    assert fixed.schedule.num_stored == 0  # the alarm dropped the reference


def test_the_hook_resumes_from_a_checkpoint_with_its_reference(velocity_step_batches):
    policy, batches = velocity_step_batches
    full = _hook(policy, reference="fixed")
    for batch in batches:
        full.step(batch)
    first = _hook(policy, reference="fixed")
    for batch in batches[:5]:
        first.step(batch)
    resumed = _hook(policy, reference="fixed")
    resumed.load_state_dict(first.state_dict())
    assert resumed.schedule.stored_iterations == [2]
    for batch in batches[5:]:
        resumed.step(batch)
    assert [r.pvalue for r in resumed.history] == [r.pvalue for r in full.history]
    assert resumed.detections == full.detections == [6]
    with pytest.raises(ValueError, match="reference"):
        _hook(policy).load_state_dict(first.state_dict())


# ----------------------------------------------------------------------------- the seed engine
def _cfg(**kw):
    base = dict(iterations=24, num_envs=16, horizon=10, drift=True, drift_slope=0.0, activation=2, window=2,
                threshold=1, num_resamples=100, rearm_after=5, alpha=0.3, progress_bar=False)
    base.update(kw)
    return NSDConfig(**base)


def test_the_seed_engine_with_a_fixed_reference_is_the_observer_with_the_engines_generators():
    cfg = _cfg(reference="fixed")
    observer = FixedReferenceObserver(lag=cfg.reference_lag)
    runner = SeedBatchedRunner(cfg, seeds=[0, 1, 2], observers=[observer])
    observer.generators = [torch.Generator().manual_seed(s) for s in (0, 1, 2)]  # the engine's bootstrap streams
    runner.drift = [DriftTransform(Step(onset=2, magnitude=-1.0), in_keys=["reward"])]
    results = runner.run()
    assert [r.detections for r in results] == observer.alarms()
    assert sum(map(len, observer.alarms())) >= 3  # alarms and re-armings happen
    for sched, obs in zip(runner.schedules, observer.schedules):
        assert [h.role for h in sched.history] == [h.role for h in obs.history]
        assert [h.pvalue for h in sched.history] == [h.pvalue for h in obs.history]
        assert sched.reference_mode == "fixed"


def test_the_seed_engine_sees_a_reward_step_at_activation_only_with_a_fixed_reference():
    cfg = dict(iterations=12, activation=4, alpha=0.05, rearm_after=50)
    out = {}
    for reference in ("previous", "fixed"):
        runner = SeedBatchedRunner(_cfg(reference=reference, **cfg), seeds=[0, 1])
        runner.drift = [DriftTransform(Step(onset=4, magnitude=-5.0), in_keys=["reward"])]
        out[reference] = [r.detections for r in runner.run()]
    assert out["fixed"] == [[6], [6]]  # the batch of ī − 1 = 3 is pre-change
    assert all(6 not in d and 7 not in d for d in out["previous"])  # its first pairs (4, 6), (5, 7) are post-change


# ----------------------------------------------------------------------------- the observer, unchanged
class _OracleFixedReferenceObserver:
    """FixedReferenceObserver as it was before NSDSchedule had reference="fixed" (its own reference logic)."""

    def __init__(self, *, lag: int = 1):
        self.lag = lag

    def bind(self, runner) -> None:
        cfg = runner.cfg
        n = runner.num_seeds
        self.activation = cfg.activation
        self.schedules = [NSDSchedule(**schedule_kwargs(cfg)) for _ in range(n)]
        self.generators = [torch.Generator().manual_seed(s + FIXED_REFERENCE_SEED_OFFSET) for s in runner.seeds[:n]]
        self.refs: list = [None] * n
        self._alarms_seen = [0] * n
        self.reference_iterations: list[list[int]] = [[] for _ in range(n)]

    def _take(self, runner, batch: dict, j: int) -> None:
        self.refs[j] = runner.payload(batch, j)
        self.reference_iterations[j].append(runner.iteration)

    def on_iteration(self, runner, batch: dict) -> None:
        i = runner.iteration
        records, testing = [], []
        for j, sched in enumerate(self.schedules):
            if self.lag and i == self.activation - self.lag:
                self._take(runner, batch, j)
            rec = sched.begin_iteration(runner.states[j].returns[-1])
            if len(sched.detections) != self._alarms_seen[j]:
                self._alarms_seen[j], self.refs[j] = len(sched.detections), None
            if rec.role == "store" and self.refs[j] is None:
                self._take(runner, batch, j)
            elif rec.role == "test" and self.refs[j] is not None:
                testing.append(j)
            records.append(rec)
        results = {}
        if testing:
            res = runner.change_tests(batch, testing, refs=[self.refs[j] for j in testing],
                                      generators=[self.generators[j] for j in testing])
            results = dict(zip(testing, res))
        for j, (sched, rec) in enumerate(zip(self.schedules, records)):
            if rec.role == "test" and j not in results:
                sched.end_iteration(rec, skipped="no reference")
            else:
                sched.end_iteration(rec, results.get(j))

    def alarms(self) -> list[list[int]]:
        return [list(s.detections) for s in self.schedules]


# recorded with the implementation above on this test's run (seeds 0, 1, 2; reward step at ī = 2)
OBSERVED = {
    0: ([[], [4, 11, 19], [4, 16, 23]], [[2], [2, 9, 16], [2, 9, 21]]),
    1: ([[8], [4, 11, 19], [4, 16, 23]], [[1, 13], [1, 9, 16], [1, 9, 21]]),
    3: ([[], [4, 11, 19], [4, 16, 23]], [[2], [2, 9, 16], [2, 9, 21]]),  # ī − 3 < 0: the batch of ī
}


@pytest.mark.parametrize("lag", sorted(OBSERVED))
def test_the_observer_over_the_schedule_alarms_as_before(lag):
    new, old = FixedReferenceObserver(lag=lag), _OracleFixedReferenceObserver(lag=lag)
    runner = SeedBatchedRunner(_cfg(), seeds=[0, 1, 2], observers=[NoAdaptation(), new, old])
    runner.drift = [DriftTransform(Step(onset=2, magnitude=-1.0), in_keys=["reward"])]
    runner.run()
    assert (new.alarms(), new.reference_iterations) == (old.alarms(), old.reference_iterations) == OBSERVED[lag]
    for a, b in zip(new.schedules, old.schedules):
        assert [h.pvalue for h in a.history] == [h.pvalue for h in b.history]
        assert [h.m for h in a.history] == [h.m for h in b.history]
