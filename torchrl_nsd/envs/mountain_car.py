"""Batched continuous Mountain Car with the paper's reward, as a stateless TorchRL env.

The paper's Mountain Car (Section 6, Table 3: batch ``N = 100``, horizon 500) is rllab's
Box2D ``VectorMountainCarEnv``: reward ``-1 + height`` per step, episode over when
``x >= 0.6`` or ``|x| >= 2``, positions and velocities in Box2D units (m, m/s). We keep
that reward and an absorbing goal, but on the classic continuous mountain-car dynamics of
gymnasium's ``MountainCarContinuous-v0`` (no Box2D dependency, exactly reproducible):

.. math::

    v_{t+1} = \\mathrm{clip}(v_t + 0.0015\\,\\mathrm{clip}(a_t, \\pm 1)
              - 0.0025\\cos(3 x_t), \\pm 0.07), \\quad
    x_{t+1} = \\mathrm{clip}(x_t + v_{t+1}, [-1.2, 0.6]),

with ``v_{t+1} = 0`` when the car hits the left wall (``x = -1.2``) moving left.
Choices (documented deviations from gymnasium, towards rllab):

* **Reward** ``r_t = -1 + h(x_{t+1})`` with gymnasium's ``_height``
  ``h(x) = 0.45 sin(3x) + 0.55``, taken after the step as rllab does. ``h`` lies in
  ``[0.1, 1]`` (valley floor 0.1, goal ~0.99), so ``r`` lies in ``[-0.9, 0]``. rllab's
  height is the cart's Box2D ``y`` (track ``1 - cos(pi x / 2)`` plus the cart's
  half-height: ~0.1 at the valley floor, ~0.5 at its goal), so the two rewards agree at
  the floor (~-0.9) and ours is up to ~0.5 higher near the goal: the same shape
  (higher is better, every step costs), a different scale near the top.
* **Termination** at gymnasium's goal ``x >= 0.45`` (the positions are gymnasium's; its
  extra ``v >= 0`` condition is implied, since the car starts left of the goal).
  rllab's ``|x| >= 2`` exit cannot happen here (``x`` is clipped to ``[-1.2, 0.6]``).
  ``truncated`` after ``max_steps`` steps (paper: 500).
* **Reset** is rllab's: the valley floor ``x = -pi/6`` (the minimum of ``h``) with a velocity
  drawn as ``x_dot ~ U(-1, 1)`` m/s in the paper's units (below).
* **Observation** ``[x, x_dot]`` with ``x_dot`` in the paper's (rllab's) m/s, i.e. the
  state's velocity divided by :data:`PAPER_VELOCITY_SCALE` (within about ±3.5). In the
  state's units (at most ±0.07 per step) a 32-32 tanh policy cannot use the velocity: with
  the raw velocity observed, G(PO)MDP with Table 3's settings never reached the goal in 300
  iterations (mean return ≈ -350 to -370, 2 seeds), while with paper-unit velocities every
  trajectory reaches it after ~2 iterations (return ≈ -51; study with
  ``TensorRolloutCollector`` + ``GPOMDPLoss``, N = 100, T = 500).

**Velocity units.** The paper's anomaly adds a clamped ramp ``nu`` (Eq. 29, ``e = 0.09``,
``c = 15``, so up to ``e c = 1.35``) to ``x_dot`` in rllab's m/s. rllab's track is
``y = 1 - cos(pi x / 2)`` (``sine_chain`` of width 4, height 1, gravity 10), so climbing
from the valley floor to its goal ``x = 0.6`` needs ``sqrt(2 g (1 - cos(0.3 pi)))`` ~ 2.87
m/s, while here reaching ``x = 0.45`` from the floor needs
``sqrt(2 (0.0025 / 3)(1 + sin 1.35))`` ~ 0.0574 per step. :data:`PAPER_VELOCITY_SCALE`
~ 0.020 is this ratio of escape speeds: one paper m/s is the same fraction of "the speed
that solves the task" in both worlds. Observing the velocity in paper units makes the
paper's drift apply as it is (``e = 0.09`` on the observation; ``nu`` plateaus at 1.35, about
40% of the largest observable speed). The cruder "rllab velocities are about ±1 and map
to ±0.07" would make ``e c`` larger than the largest speed itself.
"""
from __future__ import annotations

import math

import torch

from torchrl_nsd._validation import check_positive_real
from torchrl_nsd.envs.pendulum import VectorControlEnv

__all__ = [
    "GYM_ESCAPE_SPEED",
    "VectorMountainCarEnv",
    "PAPER_VELOCITY_SCALE",
    "RLLAB_ESCAPE_SPEED",
    "VALLEY_FLOOR",
]

#: Speed (m/s) rllab's cart needs at the valley floor to reach its goal x = 0.6 (g = 10).
RLLAB_ESCAPE_SPEED = math.sqrt(2 * 10.0 * (1 - math.cos(0.3 * math.pi)))
#: Speed (per step) the gymnasium car needs at the valley floor to reach x = 0.45.
GYM_ESCAPE_SPEED = math.sqrt(2 * 0.0025 / 3 * (1 + math.sin(3 * 0.45)))
#: Paper (rllab m/s) -> env velocity units; ~0.020.
PAPER_VELOCITY_SCALE = GYM_ESCAPE_SPEED / RLLAB_ESCAPE_SPEED
#: Position of the valley floor (the minimum of the height ``0.45 sin(3x) + 0.55``).
VALLEY_FLOOR = -math.pi / 6


class VectorMountainCarEnv(VectorControlEnv):
    """``N`` continuous mountain cars: gymnasium dynamics, the paper's ``-1 + height`` reward.

    Observation ``[x, x_dot]`` with ``x_dot`` in the paper's m/s (key ``"observation"``; the
    dynamics read the state ``[x, v]`` in ``"state"``, ``x_dot = v / PAPER_VELOCITY_SCALE``), action ``[N, 1]`` force in ``[-1, 1]`` (clipped inside the dynamics),
    reward ``-1 + h(x_{t+1})``, terminated at ``x >= 0.45``, truncated after
    ``max_steps``. See the module docstring for the equations and the choices made.

    Arguments as :class:`VectorControlEnv` (``num_envs``, ``max_steps``, ``device``, ``dtype``,
    ``seed``); the paper's batch is ``num_envs=100`` and its horizon ``max_steps=500``.

    Examples:
        >>> env = VectorMountainCarEnv(num_envs=3, seed=0)
        >>> td = env.rollout(500, break_when_any_done=False)
        >>> td["next", "observation"].shape
        torch.Size([3, 500, 2])
        >>> bool((td["next", "reward"] <= 0).all())
        True
    """

    revision = 2  # 2: rllab reset at the valley floor, velocity observed in the paper's units
    min_position = -1.2
    max_position = 0.6
    max_speed = 0.07
    goal_position = 0.45
    power = 0.0015

    obs_low = (min_position, -max_speed / PAPER_VELOCITY_SCALE)
    obs_high = (max_position, max_speed / PAPER_VELOCITY_SCALE)
    action_low = -1.0
    action_high = 1.0
    state_dim = 2

    def __init__(
        self,
        num_envs: int = 100,
        max_steps: int = 500,
        *,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        seed: int | None = None,
    ) -> None:
        super().__init__(num_envs, max_steps, device=device, dtype=dtype, seed=seed)

    @staticmethod
    def height(x: torch.Tensor) -> torch.Tensor:
        """gymnasium's ``_height``: ``0.45 sin(3x) + 0.55``."""
        return torch.sin(3 * x).mul_(0.45).add_(0.55)

    @staticmethod
    def velocity_scale() -> float:
        """Paper (rllab m/s) to env velocity ratio, :data:`PAPER_VELOCITY_SCALE`."""
        return PAPER_VELOCITY_SCALE

    def initial_state(self, n: int) -> torch.Tensor:
        # rllab: the valley floor, x_dot ~ U(-1, 1) m/s (paper units)
        v = self._uniform(-1.0, 1.0, n).mul_(PAPER_VELOCITY_SCALE)
        return torch.stack((torch.full_like(v, VALLEY_FLOOR), v), dim=-1)

    def observation(self, state: torch.Tensor) -> torch.Tensor:
        return torch.cat((state[..., :1], state[..., 1:] / PAPER_VELOCITY_SCALE), dim=-1)

    def dynamics(
        self, state: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        # [N, 1] views; few, fused ops (gymnasium's order of operations)
        x, v = state[..., :1], state[..., 1:]
        force = action.clamp(self.action_low, self.action_high)
        # v += force * power - 0.0025 cos(3x), then clipped to +-max_speed
        v = torch.cos(3 * x).mul_(-0.0025).add_(force, alpha=self.power).add_(v)
        v = v.clamp_(-self.max_speed, self.max_speed)
        x = (x + v).clamp_(self.min_position, self.max_position)
        v = v.masked_fill_((x <= self.min_position) & (v < 0), 0.0)  # inelastic left wall
        # r = -1 + height(x_{t+1}); the episode ends at the goal
        return torch.cat((x, v), dim=-1), self.height(x).sub_(1.0), x >= self.goal_position
