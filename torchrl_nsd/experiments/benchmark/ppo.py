"""A TorchRL PPO learner (ClipPPOLoss + GAE) for the detection benchmarks on PPO's usual layout.

:class:`PPOLearner` is the PPO of ``tutorials/04_ppo_with_nsd.py`` as one object: a ``TanhNormal``
actor on a bounded action box (a 64 × 64 tanh MLP for the mean, a state-independent scale,
``return_log_prob=True``; on a discrete action spec, a categorical actor on the MLP's logits), a value
network of the same shape, :class:`~torchrl.objectives.value.GAE` (Schulman et al., "High-Dimensional
Continuous Control Using Generalized Advantage Estimation", ICLR 2016) and
:class:`~torchrl.objectives.ClipPPOLoss` (Schulman et al., "Proximal Policy Optimization Algorithms",
2017, Eq. 7), one Adam over the actor's and the critic's parameters at a fixed learning rate (no
regime learning rate), ``epochs`` passes of ``minibatches`` shuffled minibatches per batch.
:meth:`PPOLearner.update` is the policy update of Algorithm 1's line 21 for this learner: call it
after ``detector.step(batch)``. ``copy.deepcopy`` of a learner (alone, or with the collector and the
detectors that hold its actor, in one call) forks it: the copy's loss and Adam act on the copy's
actor and critic, with Adam's state carried over, so a run can branch at an iteration (a drift run
and its no-drift control from one trunk).

Examples:
    >>> import torch
    >>> from torchrl.collectors import Collector
    >>> from torchrl_nsd import VectorPendulumEnv
    >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
    <torch._C.Generator object at ...>
    >>> env = VectorPendulumEnv(num_envs=4, max_steps=200, seed=0)
    >>> ppo = PPOLearner(env)
    >>> collector = Collector(env, ppo.actor, frames_per_batch=256, total_frames=512,
    ...                       auto_register_policy_transforms=False)
    >>> before = [p.clone() for p in ppo.actor.parameters()]
    >>> for batch in collector:
    ...     _ = ppo.update(batch)
    >>> ppo.steps, any(not torch.equal(a, b) for a, b in zip(before, ppo.actor.parameters()))
    (16, True)
"""
from __future__ import annotations

import copy

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.data import Bounded, Categorical, OneHot
from torchrl.modules import MLP, OneHotCategorical, ProbabilisticActor, TanhNormal, ValueOperator
from torch.distributions import Categorical as CategoricalDist
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from ..._validation import check_positive_int

__all__ = ["PPOLearner"]


class PPOLearner:
    """PPO's actor, critic, GAE, clipped loss and Adam, for a batched env with a bounded action box.

    Args:
        env: the learner's TorchRL env (its ``action_spec`` bounds the ``TanhNormal``; the
            observation is the ``"observation"`` entry, a vector).
        lr: Adam's learning rate, for the actor and the critic, kept throughout.
        epochs: passes over each batch.
        minibatches: shuffled minibatches per pass (the batch's steps split evenly).
        gamma, lmbda: GAE's discount and λ (``tutorials/04_ppo_with_nsd.py``: 0.9, 0.95 on Pendulum).
        clip_epsilon: PPO's ratio clip ε.
        num_cells: the hidden layers of both networks.

    Attributes:
        actor: the ``ProbabilisticActor`` (give it to the collector and to the detector).
        critic, gae, loss, optimizer: the rest of PPO.
        steps: Adam steps taken so far.
    """

    def __init__(self, env, *, lr: float = 3e-4, epochs: int = 2, minibatches: int = 4, gamma: float = 0.9,
                 lmbda: float = 0.95, clip_epsilon: float = 0.2, num_cells=(64, 64)) -> None:
        if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not lr > 0:
            raise ValueError(f"lr must be a positive number, got {lr!r}")
        self.epochs = check_positive_int("epochs", epochs)
        self.minibatches = check_positive_int("minibatches", minibatches)
        self._hyper = dict(lr=float(lr), gamma=gamma, lmbda=lmbda, clip_epsilon=clip_epsilon)
        spec = env.action_spec_unbatched
        obs_dim = int(env.observation_spec["observation"].shape[-1])
        cells = list(num_cells)
        if isinstance(spec, (OneHot, Categorical)):
            n = int(spec.space.n)
            dist = OneHotCategorical if isinstance(spec, OneHot) else CategoricalDist
            module = TensorDictModule(MLP(in_features=obs_dim, out_features=n, num_cells=cells, activation_class=nn.Tanh),
                                      in_keys=["observation"], out_keys=["logits"])
            self.actor = ProbabilisticActor(module, in_keys=["logits"], distribution_class=dist,
                                            return_log_prob=True, spec=env.action_spec)
        elif isinstance(spec, Bounded) and spec.domain == "continuous":
            act_dim = int(spec.shape[-1])
            actor_net = nn.Sequential(
                MLP(in_features=obs_dim, out_features=act_dim, num_cells=cells, activation_class=nn.Tanh),
                AddStateIndependentNormalScale(act_dim),
            )
            self.actor = ProbabilisticActor(
                TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
                in_keys=["loc", "scale"], distribution_class=TanhNormal,
                distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
                return_log_prob=True, spec=env.action_spec,
            )
        else:
            raise ValueError(f"PPOLearner needs a bounded continuous or a discrete action spec, got {type(spec).__name__}")
        self.critic = ValueOperator(
            MLP(in_features=obs_dim, out_features=1, num_cells=cells, activation_class=nn.Tanh),
            in_keys=["observation"],
        )
        self._build()
        self.steps = 0

    def _build(self) -> None:
        """GAE, the clipped loss and Adam on ``self.actor`` and ``self.critic``."""
        h = self._hyper
        self.gae = GAE(gamma=h["gamma"], lmbda=h["lmbda"], value_network=self.critic)
        self.loss = ClipPPOLoss(self.actor, self.critic, clip_epsilon=h["clip_epsilon"], entropy_bonus=False,
                                normalize_advantage=True, loss_critic_type="l2")
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=h["lr"])

    def __deepcopy__(self, memo):
        # ClipPPOLoss keeps the actor's parameters as its own functional copies: a plain deepcopy
        # would leave the copied loss and Adam training tensors the copied actor never reads
        new = object.__new__(type(self))
        memo[id(self)] = new
        new.epochs, new.minibatches, new.steps, new._hyper = self.epochs, self.minibatches, self.steps, dict(self._hyper)
        new.actor = copy.deepcopy(self.actor, memo)
        new.critic = copy.deepcopy(self.critic, memo)
        new._build()
        new.optimizer.load_state_dict(copy.deepcopy(self.optimizer.state_dict(), memo))
        return new

    def update(self, batch) -> float:
        """GAE on ``batch`` (its env and time dimensions as collected), then the PPO epochs; the last loss."""
        with torch.no_grad():
            self.gae(batch)
        flat = batch.reshape(-1)
        size = -(-flat.numel() // self.minibatches)
        total = float("nan")
        for _ in range(self.epochs):
            for idx in torch.randperm(flat.numel()).split(size):
                out = self.loss(flat[idx])
                total = out["loss_objective"] + out["loss_critic"]
                self.optimizer.zero_grad()
                total.backward()
                self.optimizer.step()
                self.steps += 1
        return float(total.detach())
