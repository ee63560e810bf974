"""The paper's tasks (Section 6) in one registry: env class, drifted component, horizon, label.

Every layer that needs task knowledge (the Trainer factory, the seed-batched engine, the sweep's
hashes, the scenarios, the CLI) reads :data:`TASKS`.

Examples:
    >>> TASKS["pendulum"].drift_index, TASKS["pendulum"].horizon, TASKS["mountain_car"].label
    (2, 200, 'Mountain Car')
    >>> sorted(TASKS)
    ['mountain_car', 'pendulum']
"""
from __future__ import annotations

from dataclasses import dataclass

from torchrl_nsd.envs.mountain_car import VectorMountainCarEnv
from torchrl_nsd.envs.pendulum import VectorControlEnv, VectorPendulumEnv

__all__ = ["Task", "TASKS"]


@dataclass(frozen=True)
class Task:
    """One task of Section 6.

    Attributes:
        name: the identifier used in configurations and on the command line.
        env_class: the batched TorchRL env.
        drift_index: the observation component the paper's drift perturbs (θ̇, ẋ).
        horizon: the default horizon T (Table 3).
        label: the paper's name of the task.
        terminates_early: whether an episode can end before the horizon (its G(PO)MDP
            estimate changed when early termination was made an absorbing state, so the
            sweep's hash of such a task carries ``gpomdp_revision``).
    """

    name: str
    env_class: type[VectorControlEnv]
    drift_index: int
    horizon: int
    label: str
    terminates_early: bool = False

    @property
    def revision(self) -> int:
        """The env's revision (part of a stored run's hash when it is not 1)."""
        return self.env_class.revision


TASKS: dict[str, Task] = {
    t.name: t
    for t in (
        Task("pendulum", VectorPendulumEnv, drift_index=2, horizon=200, label="Pendulum-v0"),
        Task("mountain_car", VectorMountainCarEnv, drift_index=1, horizon=500, label="Mountain Car", terminates_early=True),
    )
}
