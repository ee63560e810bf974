"""The rollout kernel: a batched control env, its drift and a policy stepped on plain tensors.

Every fast path of the library steps an env through these functions: the
:class:`~torchrl_nsd.collectors.TensorRolloutCollector` (``[N, T]`` batches with torchrl
``Collector``'s layout, auto-resets, step counts) and the seed-batched engine
(:class:`~torchrl_nsd.engines.SeedBatchedRunner`, ``[S, N, T]`` batches of many seeds). The
env's pure-tensor functions (:meth:`~torchrl_nsd.envs.pendulum.VectorControlEnv.initial_state`,
``observation``, ``dynamics``, ``truncation``) work on any leading dimensions, and each
:class:`~torchrl_nsd.envs.DriftTransform` perturbs the entries it names at its current clock
(Eq. 28–29).
"""
from __future__ import annotations

from collections.abc import Callable, Iterator

import torch
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Compose

from torchrl_nsd.collectors._policy import UnsupportedRolloutError
from torchrl_nsd.envs.drift import DriftTransform
from torchrl_nsd.envs.pendulum import VectorControlEnv

__all__ = ["BatchDrift", "rollout_steps", "split_env"]

# entries a step of a VectorControlEnv produces (and a DriftTransform may perturb)
_STEP_KEYS = ("observation", "state", "reward")

def split_env(env: EnvBase) -> tuple[VectorControlEnv, list[DriftTransform]]:
    """The base env and its drift transforms (in order); raises if anything else is there."""
    transforms: list = []
    base = env
    if isinstance(env, TransformedEnv):
        base = env.base_env
        t = env.transform
        transforms = list(t.transforms) if isinstance(t, Compose) else [t]
    if not isinstance(base, VectorControlEnv) or len(base.batch_size) != 1:
        raise UnsupportedRolloutError(
            f"TensorRolloutCollector needs a VectorControlEnv (VectorPendulumEnv, VectorMountainCarEnv), "
            f"bare or in a TransformedEnv; got {type(base).__name__}. Use torchrl's Collector."
        )
    for t in transforms:
        if type(t) is not DriftTransform:
            raise UnsupportedRolloutError(
                f"TensorRolloutCollector only reproduces DriftTransform, got {type(t).__name__}. "
                "Use torchrl's Collector."
            )
        if t.clock_type != "iteration":
            raise UnsupportedRolloutError(
                f"TensorRolloutCollector needs DriftTransform(clock='iteration') (constant within "
                f"a batch), got clock={t.clock_type!r}. Use torchrl's Collector."
            )
        bad = [k for k in t.in_keys if k not in _STEP_KEYS]
        if bad:
            raise UnsupportedRolloutError(f"DriftTransform in_keys {bad} are not among {_STEP_KEYS}")
    return base, transforms


class BatchDrift:
    """The drift transforms at their clock for one batch, as additive offsets per entry.

    Each offset is the transform's own perturbation of a zero row (``DriftTransform._add``),
    so ``value + offset`` equals ``_add(value, drift)`` (which adds ``drift`` to the
    indexed components) without its per-step clone and index assignment.
    """

    def __init__(self, transforms: list[DriftTransform]):
        self.values = [(t, t.current_drift()) for t in transforms]
        self._offsets: dict[str, list[torch.Tensor]] = {}

    def note_resets(self, n: int, num_envs: int) -> None:
        """``n`` of ``num_envs`` envs reset, as ``env.reset`` tells each transform (a stale clock warns)."""
        for t, _ in self.values:
            t.note_resets(n, num_envs)

    def entries(self, n: int) -> dict:
        """The ``[n, 1]`` drift entries (``drift_key``) written next to the perturbed ones."""
        return {t.drift_key: nu.expand(n, 1) for t, nu in self.values}

    def perturb(self, values: dict) -> dict:
        """Perturbs, in transform order, the entries of ``values`` that the transforms name."""
        for key, value in values.items():
            offsets = self._offsets.get(key)
            if offsets is None:
                zero = torch.zeros_like(value[:1])
                offsets = self._offsets[key] = [t._add(zero, nu) for t, nu in self.values if key in t.in_keys]
            for offset in offsets:
                value = value + offset
            values[key] = value
        return values


def rollout_steps(
    base: VectorControlEnv,
    drift: BatchDrift,
    carrier: dict,
    act: Callable[[int, dict], None],
    steps: int,
    *,
    action_key="action",
    reset: Callable[[torch.Tensor, dict], None] | None = None,
) -> Iterator[tuple[dict, dict]]:
    """Step ``base`` ``steps`` times from ``carrier``; yield ``(values, out)`` for each step ``t``.

    Args:
        base: the env whose pure-tensor functions make the transition.
        drift: the drift of this batch (:class:`BatchDrift`); it perturbs the next
            observation, state and reward it names.
        carrier: the current ``observation`` and ``state`` (``[..., N, d]``) and, to track
            truncation, ``step_count``; updated in place after every step (and reset).
        act: ``act(t, values)`` writes the action (``values[action_key]``) and any other
            policy output into ``values`` (which holds the observation, state and step count).
        steps: how many transitions.
        action_key: where ``act`` writes the action.
        reset: ``reset(done, carrier)`` after a step where an env is done (auto-reset); with
            ``None`` a terminated env keeps stepping (the caller masks its steps).

    Yields:
        ``values`` (time t: the carrier's entries and the policy outputs) and ``out``
        (time t+1: ``observation``, ``state``, ``reward``, ``terminated`` and, with a step
        count, ``step_count``, ``truncated`` and ``done``).
    """
    for transform, _ in drift.values:  # a stale "iteration" clock warns (DriftTransform.note_steps)
        transform.note_steps(steps)
    for t in range(steps):
        values = dict(carrier)
        act(t, values)
        new_state, reward, terminated = base.dynamics(carrier["state"], values[action_key])
        out = drift.perturb({"observation": base.observation(new_state), "state": new_state, "reward": reward})
        out["terminated"] = terminated
        if "step_count" in carrier:
            new_step = carrier["step_count"] + 1
            truncated = base.truncation(new_step)
            out.update(step_count=new_step, truncated=truncated, done=terminated | truncated)
        yield values, out
        carrier.update([(k, out[k]) for k in carrier if k in out])
        if reset is not None and bool(out["done"].any()):
            reset(out["done"], carrier)
