"""A trainer hook that checkpoints the random streams of a run (exact resume).

A TorchRL :class:`~torchrl.trainers.Trainer` checkpoint holds the policy, the optimizer,
the collector's counters and every registered hook, but not the random number generators
that drive the rest of a PG-NSD-RL run:

* torch's global generator, from which the policy samples its actions (with NumPy's and
  Python's, through torchrl's :class:`~torchrl.checkpoint.GlobalRNGState`);
* the :class:`torch.Generator` of each env (``VectorPendulumEnv.rng`` draws the initial states).

(The detector's bootstrap generator is in its own ``state_dict`` and the drift clock is in
:class:`~torchrl_nsd.envs.DriftClockHook`'s.) Without them a resumed run starts the second
half of training from the seed, not from where the first half stopped, and the detection
iteration and the final policy differ from those of the uninterrupted run.
:class:`RNGStateHook` saves and restores them.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torchrl.checkpoint import GlobalRNGState
from torchrl.trainers import TrainerHookBase

__all__ = ["RNGStateHook", "find_generators"]


def find_generators(env) -> dict[str, torch.Generator]:
    """The :class:`torch.Generator` attributes of ``env`` and of the envs it wraps.

    Walks ``env``, a :class:`~torchrl.envs.TransformedEnv`'s ``base_env`` and the sub-envs
    of a :class:`~torchrl.envs.SerialEnv` (``_envs``), and returns every attribute holding a
    ``torch.Generator``, named by its path (``"base_env.rng"``). Generators living in other
    processes (:class:`~torchrl.envs.ParallelEnv` workers) are out of reach.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_nsd.envs import DriftTransform, VectorPendulumEnv, Step
        >>> env = TransformedEnv(VectorPendulumEnv(num_envs=2, seed=0), DriftTransform(Step(1, 1.0), index=2))
        >>> sorted(find_generators(env))
        ['base_env.rng']
    """
    found: dict[str, torch.Generator] = {}
    seen: set[int] = set()
    stack = [("", env)]
    while stack:
        prefix, node = stack.pop()
        if node is None or id(node) in seen:
            continue
        seen.add(id(node))
        for attr, value in sorted(vars(node).items()):
            if isinstance(value, torch.Generator) and id(value) not in seen:
                seen.add(id(value))
                found[prefix + attr] = value
        base = vars(node).get("base_env", None)
        if base is None and "_modules" in vars(node):  # TransformedEnv keeps base_env as a module
            base = vars(node)["_modules"].get("base_env", None)
        stack.append((prefix + "base_env.", base))
        subs = vars(node).get("_envs", None)
        if isinstance(subs, (list, tuple)):
            stack.extend((f"{prefix}_envs.{j}.", sub) for j, sub in enumerate(subs))
    return found


class RNGStateHook(TrainerHookBase):
    """Save and restore torch's global RNG and the env generators with the trainer.

    Registered as a trainer module only (it runs at no stage): its :meth:`state_dict` is
    taken when the trainer saves a checkpoint, and :meth:`load_state_dict` runs in
    ``trainer.load_from_file(path)``, so the resumed run draws the same actions and the
    same initial states as the run that was interrupted. :func:`~torchrl_nsd.attach_nsd`
    (and therefore :func:`~torchrl_nsd.make_nsd_trainer`) registers one.

    Args:
        env: the collector's env; its generators are found by :func:`find_generators`.
        generators: further generators to checkpoint, by name.
        global_rng: also checkpoint the process-global generators with torchrl's
            :class:`~torchrl.checkpoint.GlobalRNGState` (torch's CPU one, the accelerators'
            when initialised, NumPy's and Python's). Default: ``True``.

    Examples:
        >>> import torch
        >>> from torchrl_nsd.envs import VectorPendulumEnv
        >>> hook = RNGStateHook(VectorPendulumEnv(num_envs=2, seed=0))
        >>> sd = hook.state_dict()
        >>> a = torch.rand(2)
        >>> hook.load_state_dict(sd)
        >>> bool((torch.rand(2) == a).all())
        True
    """

    def __init__(
        self,
        env=None,
        *,
        generators: Mapping[str, torch.Generator] | None = None,
        global_rng: bool = True,
    ) -> None:
        if not isinstance(global_rng, bool):
            raise ValueError(f"global_rng must be a bool, got {global_rng!r}")
        extra = dict(generators or {})
        for name, gen in extra.items():
            if not isinstance(name, str) or not isinstance(gen, torch.Generator):
                raise ValueError(f"generators must map names to torch.Generator objects, got {name!r}: {gen!r}")
        self.env = env
        self.extra_generators = extra
        self.global_rng = global_rng
        self.generators  # noqa: B018 - fail now on a name clash

    @property
    def generators(self) -> dict[str, torch.Generator]:
        """The generators checkpointed now (the env's are looked up at each call:
        ``env.set_seed`` replaces ``VectorPendulumEnv.rng`` by a new generator)."""
        found = find_generators(self.env) if self.env is not None else {}
        for name, gen in self.extra_generators.items():
            if name in found:
                raise ValueError(f"generator name {name!r} is already used by the env")
            found[name] = gen
        return found

    def __call__(self, *args: Any, **kwargs: Any) -> None:  # registered at no stage
        return None

    def state_dict(self) -> dict[str, Any]:
        state: dict[str, Any] = {"generators": {k: g.get_state() for k, g in self.generators.items()}}
        if self.global_rng:  # torch (CPU and initialised accelerators), NumPy and Python
            state["global"] = GlobalRNGState().state_dict()
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        saved = dict(state_dict.get("generators", {}))
        generators = self.generators
        if set(saved) != set(generators):
            raise ValueError(
                f"the checkpoint holds the generators {sorted(saved)} but this run has "
                f"{sorted(generators)}: build the env the same way before loading"
            )
        for name, gen in generators.items():
            gen.set_state(_byte_state(saved[name]))
        if self.global_rng and "global" in state_dict:
            GlobalRNGState().load_state_dict(state_dict["global"])

    def register(self, trainer, name: str = "rng_state") -> None:
        """Register the hook's state under ``name`` (it runs at no training stage)."""
        trainer.register_module(name, self)


def _byte_state(value) -> torch.Tensor:
    # a checkpoint may hand back a memory-mapped or non-contiguous tensor
    return torch.as_tensor(value).to(device="cpu", dtype=torch.uint8).contiguous().clone()
