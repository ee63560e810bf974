"""PPO on gymnasium's ``Pendulum-v1`` through TorchRL: the learner of tutorial 4 and of its cost benchmark.

One place for the PPO that ``tutorials/04_ppo_with_nsd.py`` teaches with and that
``benchmarks/bench_detector_cost.py`` times, so both run the same learner:

* :func:`gym_pendulum`: ``N`` gymnasium ``Pendulum-v1`` envs in a ``SerialEnv`` (PPO's usual
  vectorised env: fixed 200-step episodes, envs in lockstep), with a ``StepCounter`` and any
  further transforms on the *outer* env (where a :class:`~torchrl_nsd.envs.DriftTransform` with an
  iteration clock must sit);
* :class:`PPOLearner`: a ``TanhNormal`` actor squashed into the action box (a categorical one on a
  discrete action spec) and storing the log-probability of each action it takes (PPO's ratio needs
  it, and so does NSD-RL's importance weighting), a value network, generalised advantage estimation (``GAE``, Schulman et al.,
  "High-Dimensional Continuous Control Using Generalized Advantage Estimation", ICLR 2016) and the
  clipped surrogate objective (``ClipPPOLoss``, Schulman et al., "Proximal Policy Optimization
  Algorithms", arXiv:1707.06347, 2017, Eq. 7), one Adam for the actor and one for the critic;
  :meth:`PPOLearner.update` runs ``epochs`` passes of shuffled minibatches over a collected batch.

The change detector sits between the collection and :meth:`PPOLearner.update` (Algorithm 1 of the
NSD-RL paper, lines 5–20 before line 21), with ``optimizer=learner.optimizers``. The detection
benchmark on PPO's layout (``docs/benchmark/ppo_probe.py``) runs the same learner; ``copy.deepcopy``
of a learner (alone, or with the collector and detectors that hold its actor, in one call) forks
it: the copy's loss and both Adams act on the copy's actor and critic, with Adam's state carried
over, so a run can branch at an iteration.

Examples:
    >>> import torch
    >>> from torchrl.collectors import Collector
    >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
    <torch._C.Generator object at ...>
    >>> env = gym_pendulum(2)
    >>> learner = PPOLearner(env, epochs=1, minibatch=16)
    >>> collector = Collector(env, learner.actor, frames_per_batch=2 * 8, total_frames=2 * 8,
    ...                       auto_register_policy_transforms=False)
    >>> batch = next(iter(collector))
    >>> batch.batch_size, "action_log_prob" in batch.keys()
    (torch.Size([2, 8]), True)
    >>> learner.update(batch)
    1
    >>> collector.shutdown()
"""
from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torch.distributions import Categorical as CategoricalDist
from torchrl.data import Bounded, Categorical, OneHot
from torchrl.envs import Compose, EnvBase, SerialEnv, StepCounter, Transform, TransformedEnv
from torchrl.modules import MLP, OneHotCategorical, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from .._validation import check_positive_int, check_probability

__all__ = ["PPOLearner", "gym_pendulum"]


def _make_gym_pendulum():
    import gymnasium as gym
    from torchrl.envs import GymWrapper

    return GymWrapper(gym.make("Pendulum-v1"))


def gym_pendulum(num_envs: int, *transforms: Transform) -> TransformedEnv:
    """``num_envs`` gymnasium ``Pendulum-v1`` envs as one ``SerialEnv``, with ``StepCounter()`` and
    ``transforms`` on the outer env (one iteration clock of a ``DriftTransform`` drives them all).

    Args:
        num_envs: how many envs step side by side (at least 1).
        *transforms: further transforms, appended after the ``StepCounter``.
    """
    num_envs = check_positive_int("num_envs", num_envs)
    for t in transforms:
        if not isinstance(t, Transform):
            raise ValueError(f"transforms must be torchrl Transforms, got {type(t).__name__}")
    return TransformedEnv(SerialEnv(num_envs, _make_gym_pendulum), Compose(StepCounter(), *transforms))


class PPOLearner:
    """PPO's actor, critic, GAE, clipped loss and two Adams for a continuous-action TorchRL env.

    Args:
        env: the (batched) training env; its ``"observation"`` is a flat vector and its action
            spec a box (``Bounded``: a ``TanhNormal`` actor), e.g. :func:`gym_pendulum`, or
            discrete (``OneHot`` / ``Categorical``: a categorical actor on the MLP's logits).
        lr: Adam's learning rate for actor and critic (kept for the whole run; 3e-4 is PPO's
            usual value).
        gamma, lmbda: GAE's discount and λ (γ = 0.9 is the usual choice for Pendulum).
        clip_epsilon: PPO's clipping range ε.
        epochs: passes over each batch.
        minibatch: steps per minibatch (one Adam step of each optimizer per minibatch).
        hidden: the hidden layers of both MLPs (tanh).

    ``TanhNormal`` has no closed-form entropy, so the entropy bonus is off; advantages are
    normalised per minibatch.
    """

    def __init__(self, env: EnvBase, *, lr: float = 3e-4, gamma: float = 0.9, lmbda: float = 0.95,
                 clip_epsilon: float = 0.2, epochs: int = 10, minibatch: int = 256,
                 hidden: Sequence[int] = (64, 64)) -> None:
        if not isinstance(env, EnvBase):
            raise ValueError(f"env must be a TorchRL env, got {type(env).__name__}")
        if not (isinstance(lr, float) and lr > 0):
            raise ValueError(f"lr must be a positive float, got {lr!r}")
        self.epochs = check_positive_int("epochs", epochs)
        self.minibatch = check_positive_int("minibatch", minibatch)
        gamma, lmbda = check_probability("gamma", gamma), check_probability("lmbda", lmbda)
        clip_epsilon = check_probability("clip_epsilon", clip_epsilon)
        cells = [check_positive_int("hidden", h) for h in hidden]
        self._hyper = dict(lr=lr, gamma=gamma, lmbda=lmbda, clip_epsilon=clip_epsilon)
        spec = env.action_spec_unbatched
        n_obs = int(env.observation_spec["observation"].shape[-1])
        if isinstance(spec, (OneHot, Categorical)):  # discrete actions: a categorical head on the logits
            n = int(spec.space.n)
            self.actor = ProbabilisticActor(
                TensorDictModule(MLP(in_features=n_obs, out_features=n, num_cells=cells, activation_class=nn.Tanh),
                                 in_keys=["observation"], out_keys=["logits"]),
                in_keys=["logits"], distribution_class=OneHotCategorical if isinstance(spec, OneHot) else CategoricalDist,
                return_log_prob=True, spec=env.action_spec,
            )
        elif isinstance(spec, Bounded) and spec.domain == "continuous":
            n_act = int(spec.shape[-1])
            actor_net = nn.Sequential(
                MLP(in_features=n_obs, out_features=n_act, num_cells=cells, activation_class=nn.Tanh),
                AddStateIndependentNormalScale(n_act),
            )
            self.actor = ProbabilisticActor(
                TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
                in_keys=["loc", "scale"],
                distribution_class=TanhNormal,
                distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
                return_log_prob=True,
                spec=env.action_spec,
            )
        else:
            raise ValueError(f"PPOLearner needs a bounded continuous or a discrete action spec, got {type(spec).__name__}")
        self.critic = ValueOperator(
            MLP(in_features=n_obs, out_features=1, num_cells=cells, activation_class=nn.Tanh), in_keys=["observation"])
        self._build()
        self.steps = 0  # Adam steps taken so far (of each optimizer)

    def _build(self) -> None:
        """GAE, the clipped loss and the two Adams on ``self.actor`` and ``self.critic``."""
        h = self._hyper
        self.gae = GAE(gamma=h["gamma"], lmbda=h["lmbda"], value_network=self.critic)
        self.loss = ClipPPOLoss(self.actor, self.critic, clip_epsilon=h["clip_epsilon"], entropy_bonus=False,
                                normalize_advantage=True, loss_critic_type="l2")
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=h["lr"])
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=h["lr"])

    def __deepcopy__(self, memo):
        # ClipPPOLoss keeps the actor's parameters as its own functional copies: a plain deepcopy would
        # leave the copied loss training tensors that the copied actor never reads
        new = object.__new__(type(self))
        memo[id(self)] = new
        new.epochs, new.minibatch, new.steps, new._hyper = self.epochs, self.minibatch, self.steps, dict(self._hyper)
        new.actor = copy.deepcopy(self.actor, memo)
        new.critic = copy.deepcopy(self.critic, memo)
        new._build()
        new.actor_opt.load_state_dict(copy.deepcopy(self.actor_opt.state_dict(), memo))
        new.critic_opt.load_state_dict(copy.deepcopy(self.critic_opt.state_dict(), memo))
        return new

    @property
    def optimizers(self) -> list[torch.optim.Optimizer]:
        """``[actor_opt, critic_opt]``: what a detector's adaptation acts on."""
        return [self.actor_opt, self.critic_opt]

    def steps_per_batch(self, frames: int) -> int:
        """Adam steps (of each optimizer) that :meth:`update` takes on a batch of ``frames`` steps."""
        return self.epochs * -(-check_positive_int("frames", frames) // self.minibatch)

    def update(self, batch: TensorDictBase) -> int:
        """GAE over ``batch`` (``[N, T]``, episodes may span batches), then ``epochs`` passes of shuffled
        minibatches, one step of both Adams each. Returns the number of steps taken."""
        if not isinstance(batch, TensorDictBase) or batch.batch_dims < 1:
            raise ValueError(f"batch must be a collector's TensorDict, got {type(batch).__name__}")
        with torch.no_grad():
            self.gae(batch)  # advantages and value targets, bootstrapped through truncations
        flat = batch.reshape(-1)
        steps = 0
        for _ in range(self.epochs):
            for idx in torch.randperm(flat.numel()).split(self.minibatch):
                out = self.loss(flat[idx])
                self.actor_opt.zero_grad()
                self.critic_opt.zero_grad()
                (out["loss_objective"] + out["loss_critic"]).backward()
                self.actor_opt.step()
                self.critic_opt.step()
                steps += 1
        self.steps += steps
        return steps
