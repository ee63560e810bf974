"""Batched Pendulum swing-up (gymnasium ``Pendulum-v1``) as a stateless TorchRL env.

The paper's first task (Section 6, Table 3: batch ``N = 100``, horizon 200) is
OpenAI Gym's ``Pendulum-v0``; its dynamics and reward are those of gymnasium's
``Pendulum-v1``, reproduced here step for step on a batch of ``N`` pendulums:

.. math::

    r_t = -(\\mathrm{norm}(\\theta_t)^2 + 0.1\\,\\dot\\theta_t^2 + 0.001\\,u_t^2), \\quad
    \\dot\\theta_{t+1} = \\mathrm{clip}(\\dot\\theta_t + (\\tfrac{3g}{2l}\\sin\\theta_t
    + \\tfrac{3}{ml^2}u_t)\\,dt, \\pm 8), \\quad
    \\theta_{t+1} = \\theta_t + \\dot\\theta_{t+1}\\,dt,

with ``u`` the action clipped to ``[-2, 2]``, ``g = 10``, ``m = l = 1``,
``dt = 0.05``. ``theta`` is not wrapped (as in gymnasium).

The physical state travels in the tensordict (TorchRL's stateless-env idiom), so
partial resets, :class:`~torchrl.envs.SerialEnv` and the collectors just work:

* ``"state"``: ``[N, 2]`` = ``(theta, theta_dot)``; the dynamics read it. A transform
  that rewrites ``("next", "state")`` therefore perturbs the transition itself, while
  one that rewrites ``("next", "observation")`` only perturbs what the agent sees.
* ``"step_count"``: ``[N, 1]`` int64; ``truncated`` is set when it reaches ``max_steps``.
  (Same key as :class:`~torchrl.envs.StepCounter`, which is therefore not needed.)

:class:`VectorControlEnv` holds what this env shares with
:class:`~torchrl_nsd.envs.mountain_car.VectorMountainCarEnv` (specs, seeding, resets).
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_nsd._validation import check_device, check_positive_int, check_seed

__all__ = ["VectorControlEnv", "VectorPendulumEnv", "angle_normalize"]

_FLOAT_DTYPES = (torch.float32, torch.float64)


def angle_normalize(x: torch.Tensor) -> torch.Tensor:
    """Wraps angles into ``[-pi, pi)`` exactly as gymnasium's ``angle_normalize``.

    Args:
        x: angles in radians.

    Examples:
        >>> round(float(angle_normalize(torch.tensor(3 * math.pi / 2))), 4)
        -1.5708
    """
    return (x + math.pi) % (2 * math.pi) - math.pi


class VectorControlEnv(EnvBase):
    """Base for the batched classic-control envs: specs, seeding, (partial) resets.

    Subclasses set the class attributes ``obs_low``/``obs_high`` (observation bounds),
    ``action_low``/``action_high``, ``state_dim``, and implement three pure-tensor
    functions: :meth:`initial_state`, :meth:`observation` and :meth:`dynamics`.
    ``_reset`` and ``_step`` wrap them in tensordicts; a whole-horizon rollout on plain
    tensors (:class:`~torchrl_nsd.collectors.TensorRolloutCollector`) calls the same
    three functions, so the physics is written once.

    Args:
        num_envs: number of independent environments ``N`` (the batch size ``[N]``).
        max_steps: horizon; ``truncated`` is set when the per-env step count reaches it.

    Keyword Args:
        device: torch device of every tensor.
        dtype: floating dtype of observations, state, actions and rewards
            (``torch.float32`` or ``torch.float64``).
        seed: seed of the env-owned :class:`torch.Generator`; ``None`` draws one
            from torch's global generator (so ``torch.manual_seed`` makes it reproducible).

    Examples:
        >>> env = VectorPendulumEnv(num_envs=2, seed=0)  # a concrete subclass
        >>> td = env.reset()
        >>> sorted(td.keys())
        ['done', 'observation', 'state', 'step_count', 'terminated', 'truncated']
        >>> td = env.reset(td.set("state", torch.zeros(2, 2)), set_state=True)  # a chosen state
        >>> td["observation"]
        tensor([[1., 0., 0.],
                [1., 0., 0.]])
    """

    obs_low: tuple[float, ...] = ()
    obs_high: tuple[float, ...] = ()
    action_low: float = -1.0
    action_high: float = 1.0
    state_dim: int = 0
    _supports_set_state = True
    #: Bumped whenever a change of the task (dynamics, reward, reset, observation) changes
    #: results; stored results of a sweep are keyed by it (``config_fingerprint``).
    revision: int = 1

    def __init__(
        self,
        num_envs: int = 100,
        max_steps: int = 200,
        *,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        seed: int | None = None,
    ) -> None:
        num_envs = check_positive_int("num_envs", num_envs)
        max_steps = check_positive_int("max_steps", max_steps)
        if dtype not in _FLOAT_DTYPES:
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype!r}")
        if max_steps > 2**62:
            raise ValueError(f"max_steps must be at most 2**62 (an int64 step count), got {max_steps!r}")
        if seed is not None:
            seed = check_seed("seed", seed)
        device = check_device(device)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.dtype = dtype
        self.num_envs = num_envs
        self.max_steps = max_steps
        self._make_specs()
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_())
        self.set_seed(seed)

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        n, dev, dt = self.num_envs, self.device, self.dtype
        obs = Bounded(
            low=torch.tensor(self.obs_low, dtype=dt).expand(n, len(self.obs_low)),
            high=torch.tensor(self.obs_high, dtype=dt).expand(n, len(self.obs_high)),
            shape=(n, len(self.obs_low)),
            dtype=dt,
            device=dev,
        )
        state = Composite(
            state=Unbounded(shape=(n, self.state_dim), dtype=dt, device=dev),
            step_count=Bounded(
                low=0, high=self.max_steps, shape=(n, 1), dtype=torch.int64, device=dev
            ),
            shape=(n,),
            device=dev,
        )
        self.observation_spec = Composite(
            observation=obs,
            state=state["state"].clone(),
            step_count=state["step_count"].clone(),
            shape=(n,),
            device=dev,
        )
        self.state_spec = state
        self.action_spec = Bounded(
            low=self.action_low, high=self.action_high, shape=(n, 1), dtype=dt, device=dev
        )
        self.reward_spec = Unbounded(shape=(n, 1), dtype=dt, device=dev)
        flag = Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=(n,), device=dev
        )

    # --------------------------------------------------------------- seeding
    def _set_seed(self, seed: int | None) -> None:
        rng = torch.Generator(device=self.device)
        if seed is None:
            rng.seed()
        else:
            rng.manual_seed(int(seed))
        self.rng = rng

    def _uniform(self, low: float, high: float, n: int) -> torch.Tensor:
        """``n`` draws of ``U(low, high)`` from the env's generator."""
        u = torch.rand(n, generator=self.rng, device=self.device, dtype=self.dtype)
        return u * (high - low) + low

    # ------------------------------------------------------------ subclasses
    def initial_state(self, n: int) -> torch.Tensor:
        """Samples ``n`` initial states, shape ``[n, state_dim]``."""
        raise NotImplementedError

    def observation(self, state: torch.Tensor) -> torch.Tensor:
        """Maps states ``[N, state_dim]`` to observations (a fresh tensor)."""
        raise NotImplementedError

    def dynamics(
        self, state: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One transition of every env on plain tensors (no tensordict, no side effects).

        Args:
            state: ``[N, state_dim]`` states ``s_t``.
            action: ``[N, action_dim]`` actions ``a_t`` as the policy emitted them
                (clipping to the action bounds, if any, is part of the dynamics).

        Returns:
            ``(next_state, reward, terminated)``: ``[N, state_dim]``, ``[N, 1]`` and a
            ``[N, 1]`` bool tensor.
        """
        raise NotImplementedError

    # ----------------------------------------------------------------- reset
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        # Fresh data for the whole batch: with a partial "_reset" mask EnvBase.reset
        # keeps the entries of the envs that are not reset (``_update_during_reset``).
        n = self.num_envs
        state = None
        step_count = None
        if kwargs.get("set_state") and tensordict is not None:
            state = tensordict.get("state", None)
            step_count = tensordict.get("step_count", None)
        if state is None:
            state = self.initial_state(n)
        elif state.shape != (n, self.state_dim):
            raise ValueError(f"state must have shape {(n, self.state_dim)}, got {tuple(state.shape)}")
        else:
            state = state.to(device=self.device, dtype=self.dtype).clone()
        if step_count is None:
            step_count = torch.zeros((n, 1), dtype=torch.int64, device=self.device)
        else:
            step_count = step_count.to(device=self.device, dtype=torch.int64).clone()
        false = torch.zeros((n, 1), dtype=torch.bool, device=self.device)
        return TensorDict._new_unsafe(
            {
                "observation": self.observation(state),
                "state": state,
                "step_count": step_count,
                "done": false,
                "terminated": false.clone(),
                "truncated": false.clone(),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    # ------------------------------------------------------------------ step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        state, reward, terminated = self.dynamics(tensordict.get("state"), tensordict.get("action"))
        return self._make_step_output(state, tensordict.get("step_count") + 1, reward, terminated)

    def truncation(self, step_count: torch.Tensor) -> torch.Tensor:
        """``truncated`` flags of the post-step counts ``step_count`` (the horizon is reached)."""
        return step_count >= self.max_steps

    def _make_step_output(
        self,
        state: torch.Tensor,
        step_count: torch.Tensor,
        reward: torch.Tensor,
        terminated: torch.Tensor,
    ) -> TensorDictBase:
        """Packs one transition (``step_count`` already incremented) into the "next" TD."""
        truncated = self.truncation(step_count)
        return TensorDict._new_unsafe(
            {
                "observation": self.observation(state),
                "state": state,
                "step_count": step_count,
                "reward": reward,
                "done": terminated | truncated,
                "terminated": terminated,
                "truncated": truncated,
            },
            batch_size=self.batch_size,
            device=self.device,
        )


class VectorPendulumEnv(VectorControlEnv):
    """``N`` gymnasium ``Pendulum-v1`` pendulums stepped as one batched tensor program.

    Observation ``[cos theta, sin theta, theta_dot]`` (key ``"observation"``), action
    ``[N, 1]`` torque in ``[-2, 2]`` (clipped inside the dynamics as gymnasium does),
    reward from the pre-step state and the clipped action, never terminated,
    truncated after ``max_steps`` steps. Reset: ``theta ~ U(-pi, pi)``,
    ``theta_dot ~ U(-1, 1)``. Dynamics and reward are in the module docstring.

    Arguments as :class:`VectorControlEnv` (``num_envs``, ``max_steps``, ``device``, ``dtype``,
    ``seed``); the paper's batch is ``num_envs=100`` and its horizon ``max_steps=200``.

    Examples:
        >>> env = VectorPendulumEnv(num_envs=4, seed=0)
        >>> td = env.rollout(200, break_when_any_done=False)
        >>> td["next", "reward"].shape
        torch.Size([4, 200, 1])
        >>> bool(td["next", "truncated"][:, -1].all()), bool(td["next", "truncated"][:, :-1].any())
        (True, False)
    """

    g = 10.0
    m = 1.0
    l = 1.0  # noqa: E741  (gymnasium's name)
    dt = 0.05
    max_speed = 8.0
    max_torque = 2.0

    obs_low = (-1.0, -1.0, -max_speed)
    obs_high = (1.0, 1.0, max_speed)
    action_low = -max_torque
    action_high = max_torque
    state_dim = 2

    def initial_state(self, n: int) -> torch.Tensor:
        th = self._uniform(-math.pi, math.pi, n)
        thdot = self._uniform(-1.0, 1.0, n)
        return torch.stack((th, thdot), dim=-1)

    def observation(self, state: torch.Tensor) -> torch.Tensor:
        th = state[..., :1]
        return torch.cat((th.cos(), th.sin(), state[..., 1:]), dim=-1)

    def dynamics(
        self, state: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        # [N, 1] views; few, fused ops: this runs once per env step (gymnasium order of ops)
        th, thdot = state[..., :1], state[..., 1:]
        u = action.clamp(-self.max_torque, self.max_torque)
        # reward from the pre-step state and the clipped action
        cost = angle_normalize(th).square_()
        cost = torch.addcmul(cost, thdot, thdot, value=0.1)
        reward = torch.addcmul(cost, u, u, value=0.001).neg_()
        # 3g/(2l) sin(th) + 3/(ml^2) u, integrated with step dt, speed clipped
        acc = th.sin().mul_(3 * self.g / (2 * self.l)).add_(u, alpha=3.0 / (self.m * self.l**2))
        newthdot = acc.mul_(self.dt).add_(thdot).clamp_(-self.max_speed, self.max_speed)
        newth = torch.add(th, newthdot, alpha=self.dt)
        terminated = torch.zeros(reward.shape, dtype=torch.bool, device=reward.device)
        return torch.cat((newth, newthdot), dim=-1), reward, terminated
