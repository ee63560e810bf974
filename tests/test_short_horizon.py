"""ShortHorizonTest: NSD-RL's Te on the H-step return J_H(π_μ) (Guo, Thomas & Brunskill, NIPS 2017).

Oracles: hand-computed PDIS_H values, ESS and the H the rule must choose on weights set by hand;
a Monte Carlo of a linear-Gaussian control task where the policy moved between the two batches
(learning) but the environment did not: the rejection rate must stay within α + 2 SE, while the
plain returns test on the same batches rejects most of the time; and with a changed environment
the test must reject.
"""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_nsd import NonStationarityDetector, VectorPendulumEnv, make_policy
from torchrl_nsd.detection import CHANGE_TESTS, ShortHorizonTest, resolve_change_test, returns_change_test
from torchrl_nsd.estimators import PerDecisionISEstimator

EST = PerDecisionISEstimator(behaviour_log_prob_key="action_log_prob")


def _batch(action, loc, scale, reward, log_ratio=None, done=None, mask=None):
    """A ``[..., N, T]`` batch whose behaviour log-prob is log N(a; loc, scale) − log_ratio (so that
    log π_μ/π_b = log_ratio when π_μ = N(loc, scale))."""
    lp = torch.distributions.Normal(loc, scale).log_prob(action).sum(-1).double()
    if log_ratio is not None:
        lp = lp - log_ratio
    shape = reward.shape
    td = TensorDict({"action": action, "action_log_prob": lp,
                     "next": {"reward": reward.unsqueeze(-1),
                              "done": (torch.zeros(shape, dtype=torch.bool) if done is None else done).unsqueeze(-1)}},
                    batch_size=shape)
    if mask is not None:
        td.set(("collector", "mask"), mask)
    return td


def _hand_case(**kw):
    n, t = 4, 6
    action = torch.linspace(-1, 1, n * t).reshape(n, t, 1)
    loc, scale = torch.zeros(n, t, 1), torch.ones(n, t, 1)
    log_ratio = torch.zeros(n, t, dtype=torch.float64)
    log_ratio[0, 3] = math.log(3.0)  # row 0: weight 1 at t < 3, 3 from t = 3 on
    new = _batch(action, loc, scale, torch.ones(n, t), log_ratio, **kw)
    old = _batch(action, loc, scale, torch.ones(n, t))
    # both policies the same N(0, 1): π_μ is that policy (Eq. 14 with π1 = π2)
    return new, old, ((loc, scale), (loc, scale))


@pytest.mark.parametrize("floor, horizon, estimate", [(0.8, 2, 2.0), (0.7, 6, (12.0 + 3 * 6.0) / 4)])
def test_hand_computed_choice_and_estimate(floor, horizon, estimate):
    # ESS of the weights (1, 1, 1, 1) at H = 2 is 4 (ratio 1); from H = 4 on they are (3, 1, 1, 1):
    # ESS = 6² / 12 = 3, ratio 0.75. Row 0's PDIS at H = 6 is 3·1 + 3·3·1 = 12, the others 6.
    new, old, p = _hand_case()
    (res,) = ShortHorizonTest(horizons=(2, 4, 6), min_ess_ratio=floor).from_distributions(
        "gaussian", p, p, new, old, estimator=EST, num_resamples=50, generator=torch.Generator().manual_seed(0))
    assert res.horizon == horizon
    assert res.num_new == res.num_old == 4
    assert res.estimate_new == pytest.approx(estimate, rel=1e-6)
    assert res.estimate_old == pytest.approx(float(horizon), rel=1e-6)
    assert res.ess_new == pytest.approx(4.0 if horizon == 2 else 3.0, rel=1e-6)


def test_rows_counted_at_h_fragments_and_ended_episodes():
    # row 1: a fragment of 3 valid steps (mask), not ended: left out at H = 4, counted at H = 2;
    # row 2: an episode that ended at t = 1 (all 6 steps observed): counted at every H with its 2-step sum
    n, t = 4, 6
    mask = torch.ones(n, t, dtype=torch.bool)
    mask[1, 3:] = False
    done = torch.zeros(n, t, dtype=torch.bool)
    done[2, 1] = True
    new, old, p = _hand_case(done=done, mask=mask)
    (res,) = ShortHorizonTest(horizons=(4,)).from_distributions("gaussian", p, p, new, old, estimator=EST,
                                                              num_resamples=20)
    assert (res.horizon, res.num_new, res.num_old) == (4, 3, 4)
    # rows 0, 2, 3 at H = 4: 3 + 3·1 = 6 (weight 3 at t = 3), 2 (ended), 4
    assert res.estimate_new == pytest.approx((6.0 + 2.0 + 4.0) / 3, rel=1e-6)
    (res2,) = ShortHorizonTest(horizons=(2,)).from_distributions("gaussian", p, p, new, old, estimator=EST,
                                                               num_resamples=20)
    assert (res2.num_new, res2.estimate_new) == (4, pytest.approx(2.0))


def _linear_gaussian(gain, scale, n, t, generator, reward_shift=0.0):
    """One batch of ``n`` trajectories of a linear-Gaussian task: s' = 0.9 s + 0.5 a + 0.1 ε, r = −s² − 0.1 a²,
    a ~ N(gain · s, scale); its states, actions and rewards."""
    s = torch.randn(n, generator=generator)
    obs, act, rew = [], [], []
    for _ in range(t):
        a = gain * s + scale * torch.randn(n, generator=generator)
        obs.append(s)
        act.append(a)
        rew.append(-s.square() - 0.1 * a.square() + reward_shift)
        s = 0.9 * s + 0.5 * a + 0.1 * torch.randn(n, generator=generator)
    obs, act, rew = (torch.stack(x, -1) for x in (obs, act, rew))
    return obs, act.unsqueeze(-1), rew


def _policy_params(gain, scale, obs):
    return (gain * obs).unsqueeze(-1), torch.full((*obs.shape, 1), scale)


def _mc(reps, *, reward_shift=0.0, n=50, t=20):
    """Per replication: the short-horizon test and the plain returns test, new policy (−0.5, 0.8)
    against old (−0.1, 1.0); the new batch's rewards shifted by reward_shift (a changed environment)."""
    g = torch.Generator().manual_seed(1234)
    old_pol, new_pol = (-0.1, 1.0), (-0.5, 0.8)
    tds, ons = {"new": [], "old": []}, {"new": [], "old": []}
    for _ in range(reps):
        for side, pol, shift in (("new", new_pol, reward_shift), ("old", old_pol, 0.0)):
            obs, act, rew = _linear_gaussian(*pol, n, t, g, shift)
            loc, scale = _policy_params(*pol, obs)
            tds[side].append(_batch(act, loc, scale, rew))
            ons[side].append((_policy_params(*new_pol, obs), _policy_params(*old_pol, obs)))
    new, old = torch.stack(tds["new"]), torch.stack(tds["old"])

    def stack(side):
        return tuple(tuple(torch.stack([o[w][c] for o in ons[side]]) for c in range(2)) for w in range(2))

    gens = [torch.Generator().manual_seed(r) for r in range(reps)]
    res = ShortHorizonTest(horizons=(5, 10, 20)).from_distributions(
        "gaussian", stack("new"), stack("old"), new, old, estimator=EST, num_resamples=200, generator=gens)
    plain = returns_change_test(new, old, num_resamples=200,
                                generator=[torch.Generator().manual_seed(r) for r in range(reps)])
    return res, plain


@pytest.mark.slow
def test_size_under_h0_while_the_policy_moved():
    reps, alpha = 400, 0.05
    res, plain = _mc(reps)
    rate = sum(r.reject for r in res) / reps
    assert rate <= alpha + 2 * math.sqrt(alpha * (1 - alpha) / reps)
    assert min(min(r.ess_new / r.num_new, r.ess_old / r.num_old) for r in res) > 0.1
    # the same batches fool the plain test: the returns differ because the policy does
    assert float(plain.reject.double().mean()) > 0.5


def test_power_when_the_environment_changed():
    res, _ = _mc(50, reward_shift=-0.5)  # every reward 0.5 lower: J_H drops by H/2 for every policy
    assert sum(r.reject for r in res) / 50 >= 0.8


def test_registry_and_hook_path():
    assert isinstance(resolve_change_test("short_horizon"), ShortHorizonTest)
    assert CHANGE_TESTS["short_horizon"].horizons == (5, 10, 20, 50, 100, 200)
    with pytest.raises(ValueError):
        ShortHorizonTest(horizons=())
    with pytest.raises(ValueError):
        ShortHorizonTest(min_ess_ratio=1.5)
    from torchrl.collectors import Collector

    torch.manual_seed(0)
    env = VectorPendulumEnv(num_envs=8, max_steps=20, seed=0)
    policy = make_policy(env)
    opt = torch.optim.Adam(policy.parameters(), lr=5e-3)
    test = ShortHorizonTest(horizons=(5, 20))
    detector = NonStationarityDetector(policy, window=2, activation=0, num_resamples=100, optimizer=opt, test=test)
    collector = Collector(env, policy, frames_per_batch=160, total_frames=160 * 4, reset_at_each_iter=True,
                          auto_register_policy_transforms=False)
    for batch in collector:
        detector.step(batch)
    tests = [r for r in detector.history if r.role == "test"]
    assert len(tests) == 2 and all(r.ess is not None and r.ess > 2 and not r.degenerate for r in tests)


def test_assembler_gathers_the_episodes_that_start_in_a_batch():
    from torchrl_nsd.estimators import EpisodeAssembler

    def batch(ids, done):
        return TensorDict({"x": torch.tensor(ids, dtype=torch.float32),
                           "next": {"done": torch.tensor(done).unsqueeze(-1)}}, batch_size=[2, 4])

    asm = EpisodeAssembler()
    # env 0 ends an episode at t = 1 and starts one at t = 2; env 1 runs on
    asm(batch([[0, 1, 2, 3], [10, 11, 12, 13]], [[False, True, False, False], [False] * 4]))
    starts = asm.gather_starts()
    assert starts["x"].tolist() == [[0, 1, 2, 3], [2, 3, 0, 0], [10, 11, 12, 13]]
    assert starts["collector", "mask"].tolist() == [[True] * 4, [True, True, False, False], [True] * 4]
    # next batch: both envs continue their episodes (not starts); env 0 starts a new one at t = 3
    asm(batch([[4, 5, 6, 7], [14, 15, 16, 17]], [[False, False, True, False], [False] * 4]))
    starts = asm.gather_starts()
    assert starts["x"].tolist() == [[7]] and starts["collector", "mask"].tolist() == [[True]]


def test_hook_starts_make_cut_rows_testable():
    # reset_at_each_iter=True rows that the collector cuts before the episode ends: no complete
    # episode, so the default sample skips every test; the episode starts are testable
    from torchrl.collectors import Collector

    def run(**kw):
        torch.manual_seed(0)
        env = VectorPendulumEnv(num_envs=8, max_steps=50, seed=0)
        policy = make_policy(env)
        det = NonStationarityDetector(policy, window=2, activation=0, num_resamples=50, regime_lr=None, **kw)
        collector = Collector(env, policy, frames_per_batch=8 * 20, total_frames=8 * 20 * 4, reset_at_each_iter=True,
                              auto_register_policy_transforms=False)
        for b in collector:
            det.step(b)
        return [r for r in det.history if r.role == "test"]

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert all(r.skipped is not None or r.degenerate for r in run())
        tests = run(test="short_horizon", sample="starts")
    assert len(tests) == 2 and all(not r.degenerate and r.episodes == 8 for r in tests)
    with pytest.raises(ValueError):
        NonStationarityDetector(make_policy(VectorPendulumEnv(num_envs=2, max_steps=5)), sample="fragments")
