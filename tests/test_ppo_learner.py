"""PPOLearner (the PPO of tutorial 4 and of the detection benchmarks) and NoAdaptation as a hook's adaptation."""
from __future__ import annotations

import copy

import pytest
import torch
from torchrl.collectors import Collector

from torchrl_nsd import NonStationarityDetector, VectorPendulumEnv
from torchrl_nsd.experiments.benchmark import NoAdaptation
from torchrl_nsd.experiments.ppo import PPOLearner


def _loop(seed=0):
    torch.manual_seed(seed)
    env = VectorPendulumEnv(num_envs=4, max_steps=20, seed=seed)
    ppo = PPOLearner(env, epochs=2, minibatch=16)  # 64 frames: 4 minibatches
    collector = Collector(env, ppo.actor, frames_per_batch=64, total_frames=-1, auto_register_policy_transforms=False)
    return {"ppo": ppo, "collector": collector}


def _step(state):
    batch = state["collector"].next()
    state["ppo"].update(batch)
    return batch


def _params(module):
    return torch.cat([p.detach().flatten() for p in module.parameters()])


def test_update_takes_epochs_times_minibatches_adam_steps_at_a_fixed_lr():
    state = _loop()
    before = _params(state["ppo"].actor).clone()
    for _ in range(3):
        _step(state)
    ppo = state["ppo"]
    assert ppo.steps == 3 * 2 * 4
    for opt in ppo.optimizers:
        assert next(iter(opt.state.values()))["step"] == 24  # both Adams counted the same steps
        assert all(g["lr"] == 3e-4 for g in opt.param_groups)
    assert not torch.equal(before, _params(ppo.actor))


def test_a_deepcopy_forks_the_loop_and_the_copy_learns_its_own_actor():
    state = _loop()
    for _ in range(2):
        _step(state)
    state["collector"]._iterator = None  # a generator: next() makes a new one
    rng = torch.get_rng_state()
    fork = copy.deepcopy(state)
    ppo, twin = state["ppo"], fork["ppo"]
    # the copy's loss and Adam act on the copy's actor, not the original's
    actor_ptrs = {p.data_ptr() for p in twin.actor.parameters()}
    assert actor_ptrs <= {p.data_ptr() for p in twin.loss.parameters()}
    assert actor_ptrs == {p.data_ptr() for g in twin.actor_opt.param_groups for p in g["params"]}
    assert not actor_ptrs & {p.data_ptr() for p in ppo.actor.parameters()}
    assert fork["collector"].policy is twin.actor
    outs = []
    for s in (state, fork):  # the same RNG stream: the fork continues exactly as the original
        torch.set_rng_state(rng)
        outs.append([_step(s)["action"].clone() for _ in range(3)])
    for a, b in zip(*outs):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(_params(ppo.actor), _params(twin.actor), rtol=0, atol=0)
    assert not torch.equal(_params(twin.actor), _params(copy.deepcopy(twin).actor) + 1)
    # and they are two learners: updating one leaves the other
    before = _params(ppo.actor).clone()
    _step(fork)
    torch.testing.assert_close(_params(ppo.actor), before, rtol=0, atol=0)
    assert not torch.equal(_params(twin.actor), before)


def test_a_discrete_action_spec_gets_a_categorical_actor():
    gym = pytest.importorskip("gymnasium")  # noqa: F841
    from torchrl.envs import GymEnv

    env = GymEnv("CartPole-v1")
    ppo = PPOLearner(env, epochs=2, minibatch=8)
    td = ppo.actor(env.reset())
    assert td["action"].sum() == 1 and td["action"].shape == (2,)  # one-hot
    dist = ppo.actor.get_dist(td)
    torch.testing.assert_close(td["action_log_prob"], dist.log_prob(td["action"]))
    with torch.no_grad():
        rollout = env.rollout(30, ppo.actor)
    ppo.update(rollout)  # the rollout stops at the episode's end: 2 epochs of ceil(steps / 8) minibatches
    assert ppo.steps == 2 * -(-rollout.numel() // 8) > 0


@pytest.mark.parametrize("kwargs, match", [
    (dict(lr=0.0), "lr"), (dict(lr=True), "lr"), (dict(epochs=0), "epochs"), (dict(minibatch=-1), "minibatch"),
])
def test_bad_arguments_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PPOLearner(VectorPendulumEnv(num_envs=2, max_steps=5, seed=0), **kwargs)


def test_an_unbounded_action_spec_is_refused():
    from torchrl.data import Unbounded

    env = VectorPendulumEnv(num_envs=2, max_steps=5, seed=0)
    env.action_spec = Unbounded(shape=(2, 1))
    with pytest.raises(ValueError, match="bounded continuous or a discrete"):
        PPOLearner(env)


def test_no_adaptation_leaves_the_learning_rate_and_adam_alone_where_the_default_sets_the_regime_lr():
    torch.manual_seed(0)
    env = VectorPendulumEnv(num_envs=8, max_steps=10, seed=0)
    runs = {}
    for name in ("default", "none"):
        ppo = PPOLearner(env)
        kw = {"adaptation": NoAdaptation()} if name == "none" else {"optimizer": ppo.optimizers}
        det = NonStationarityDetector(ppo.actor, window=2, activation=1, threshold=1, alpha=0.99, num_resamples=50,
                                      rearm_after=1, **kw)
        collector = Collector(env, ppo.actor, frames_per_batch=80, total_frames=80 * 8, reset_at_each_iter=True,
                              auto_register_policy_transforms=False)
        for batch in collector:
            det.step(batch)
            ppo.update(batch)
        runs[name] = (det, ppo)
    det, ppo = runs["none"]
    assert det.detections  # alpha = 0.99, K = 1: alarms; they changed nothing
    assert {g["lr"] for g in ppo.actor_opt.param_groups} == {3e-4}
    assert next(iter(ppo.actor_opt.state.values()))["step"] == 8 * 10  # never reset (10 epochs of one minibatch)
    d_det, d_ppo = runs["default"]
    assert d_det.detections and next(iter(d_ppo.actor_opt.state.values()))["step"] < 8 * 10  # reset on an alarm
