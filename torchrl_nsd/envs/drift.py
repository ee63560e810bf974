"""Additive drift of observations or rewards driven by a schedule (Section 6, Eq. 28).

:class:`DriftTransform` turns a stationary TorchRL env into the paper's non-stationary
task: it adds ``scale * nu(clock)`` (a :mod:`~torchrl_nsd.envs.schedules` schedule) to
chosen components of chosen entries, e.g. ``theta_dot`` of Pendulum's observation
``[cos theta, sin theta, theta_dot]`` (Eq. 28), and writes the added value as a
ground-truth entry (``"drift"``) for detection metrics.

The perturbation is on what the agent *observes* (a sensor fault): the dynamics of the
wrapped env are untouched. Perturbing ``"reward"`` instead models a change of the
reward function.

:class:`DriftClockHook` advances an ``"iteration"`` clock once per collected batch
(the paper's learning iteration ``i``) from a :class:`~torchrl.trainers.Trainer`.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
import warnings
from numbers import Integral
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform
from torchrl.trainers import TrainerHookBase

from torchrl_nsd._validation import check_choice, check_key, check_positive_int
from torchrl_nsd.envs.schedules import _check_finite_real

__all__ = ["DriftTransform", "DriftClockHook", "CLOCKS", "drift_transforms", "unticked_iteration_clocks"]

#: Clock types of :class:`DriftTransform`.
CLOCKS = ("iteration", "steps", "episodes")

_DRIFT_DTYPE = torch.float32


def _strip_next(key: NestedKey, name: str) -> NestedKey:
    """``("next", k)`` -> ``k``: transforms address entries of the ``"next"`` tensordict."""
    key = check_key(name, key)
    if isinstance(key, tuple) and key[0] == "next":
        key = unravel_key(key[1:]) if len(key) > 1 else "next"
    if key == "next":
        raise ValueError(f"{name} must name an entry, not the 'next' sub-tensordict")
    return key


def _normalize_keys(in_keys) -> list[NestedKey]:
    # TorchRL convention: a str or a tuple is ONE (nested) key, a list holds several
    if isinstance(in_keys, (str, tuple)):
        in_keys = [in_keys]
    try:
        keys = [_strip_next(key, "in_keys") for key in in_keys]
    except (TypeError, ValueError) as err:
        raise ValueError(f"in_keys must be a key or a list of (nested) keys, got {in_keys!r}") from err
    if not keys:
        raise ValueError("in_keys must hold at least one key")
    if len(set(keys)) != len(keys):
        raise ValueError(f"in_keys contains duplicates: {keys}")
    return keys


def _normalize_index(index) -> tuple[int, ...] | None:
    if index is None:
        return None
    items = [index] if isinstance(index, Integral) else list(index) if isinstance(index, Sequence) else []
    if not items or any(isinstance(i, bool) or not isinstance(i, Integral) for i in items):
        raise ValueError(f"index must be None, an int or a non-empty list of ints, got {index!r}")
    items = [int(i) for i in items]
    if len(set(items)) != len(items):
        raise ValueError(f"index contains duplicates: {items}")
    return tuple(items)


def _widen(spec: TensorSpec) -> TensorSpec:
    """A drifted entry can leave any box: Bounded (or other) specs become Unbounded."""
    if type(spec) is Unbounded:
        return spec
    return Unbounded(shape=spec.shape, dtype=spec.dtype, device=spec.device)


def _attached_env(transform: Transform) -> EnvBase | None:
    """The env a transform is attached to (through Compose chains), or None if detached."""
    try:
        return transform.container  # torchrl walks the Compose chain
    except (AttributeError, ValueError):  # never attached, or inside a detached Compose
        return None


class DriftTransform(Transform):
    """Adds a scheduled drift ``scale * nu(clock)`` to entries of the tensordict (Eq. 28).

    At every ``reset`` and ``step`` the transform computes ``d = scale * schedule(clock)``
    (one value for the whole batch) and adds it to the selected components of each key
    in ``in_keys``; it also writes ``d`` as a ground-truth entry ``drift_key`` of shape
    ``[*batch_size, 1]`` (registered as an Unbounded observation). With the paper's
    :class:`~torchrl_nsd.envs.ClampedRamp` on ``theta_dot`` this is Eq. 28:
    ``s = [cos theta, sin theta, theta_dot + nu]``.

    Clock types:

    * ``"iteration"`` (default): the learning iteration ``i``, advanced from outside with
      :meth:`step_clock` / :meth:`set_clock`, e.g. by :class:`DriftClockHook` once per
      collected batch; the drift is constant within an iteration.
    * ``"steps"``: one tick per ``env.step`` call (a whole batch steps together); the
      reset observation gets the current value, the observation after the ``k``-th step
      gets ``nu(k)``. Resets do not rewind it.
    * ``"episodes"``: the index of the current reset: the first ``env.reset`` uses
      ``nu(0)``, each later reset call advances the clock by one (a partial reset of a
      batched env counts once, and the not-reset sub-envs see the new value from
      their next step on).

    Keys: each entry of ``in_keys`` must be a floating observation or reward leaf;
    ``("next", k)`` is accepted for ``k``. Reward keys are absent at reset and are only
    perturbed at step (a change of the reward function). ``index`` selects components
    of the last dimension (``None``: the whole entry). Keys and indices are checked when
    the transform is attached to an env (or when the env's specs are built), with a
    :class:`ValueError`. Specs of drifted entries become :class:`~torchrl.data.Unbounded`
    with the same shape and dtype.

    State (``clock``, ``scale`` and the schedule's parameters) lives in buffers: it
    survives ``state_dict`` / ``load_state_dict``, ``.to()`` and checkpoints. Put the
    transform on the *outer* env of a batched env,
    ``TransformedEnv(SerialEnv(n, make_env), DriftTransform(...))``, so that one clock
    drives all sub-envs (an ``"iteration"`` clock inside a batched-env worker is refused).

    Keys follow TorchRL's convention for transforms: the drifted entries are the transform's
    ``in_keys`` (its ``out_keys`` are the same entries and ``drift_key``), as for
    :class:`~torchrl.envs.transforms.ObservationNorm`; losses and estimators use
    ``_AcceptedKeys`` + ``set_keys`` instead.

    Offline use: ``transform(td)`` (``forward``, e.g. as a replay-buffer transform)
    adds the drift at the current clock, without advancing it, to every ``in_keys``
    entry found at the root or under ``"next"``, and writes ``drift_key`` next to them.
    Data already collected through a drifted env would be drifted twice.

    Args:
        schedule: a :class:`~torchrl_nsd.envs.Schedule` (or any callable mapping an int64
            clock tensor to a scalar drift).
        in_keys: the entry (a str or a tuple nested key) or list of entries to drift.
            Default: ``"observation"``.
        index: component(s) of the last dimension to drift; ``None`` drifts all.
        clock: ``"iteration"``, ``"steps"`` or ``"episodes"``. Default: ``"iteration"``.
        drift_key: key of the ground-truth drift entry. Default: ``"drift"``.
        scale: multiplier of the schedule (finite real). Default: ``1.0``.
        stale_after: with an ``"iteration"`` clock, warn once (``UserWarning``) after this
            many env steps during which nothing advanced the clock (a forgotten
            :class:`DriftClockHook`); ``None``: never. Default: ``10_000``.
        stale_after_episodes: with an ``"iteration"`` clock that was never advanced nor set,
            warn once (``UserWarning``) when the envs have begun this many episodes per env
            after their first (``env.reset`` calls, each sub-env of a partial reset counted
            once, the first reset included): with one episode per env and batch, a forgotten
            clock is reported within 3 iterations, before a drift's onset matters. A driven
            clock trips it only if its first batch begins that many episodes of every env
            after the first; ``None``: never. Default: ``3``.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl_nsd.envs import ClampedRamp, DriftTransform
        >>> drift = DriftTransform(ClampedRamp(onset=200, slope=0.2, duration=20), index=2)
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), drift)
        >>> drift.set_clock(210)
        >>> td = env.reset()
        >>> td["drift"]
        tensor([2.])
        >>> drift.step_clock(100)
        >>> env.rand_step(td)["next", "drift"]
        tensor([4.])
    """

    def __init__(
        self,
        schedule: Callable[[torch.Tensor], torch.Tensor],
        in_keys: NestedKey | Sequence[NestedKey] = ("observation",),
        index: int | Sequence[int] | None = None,
        *,
        clock: str = "iteration",
        drift_key: NestedKey = "drift",
        scale: float = 1.0,
        stale_after: int | None = 10_000,
        stale_after_episodes: int | None = 3,
    ):
        if not callable(schedule):
            raise ValueError(f"schedule must be callable, got {type(schedule).__name__}")
        keys = _normalize_keys(in_keys)
        drift_key = _strip_next(drift_key, "drift_key")
        if drift_key in keys:
            raise ValueError(f"drift_key {drift_key!r} must differ from the drifted in_keys")
        scale = _check_finite_real("scale", scale)
        super().__init__(in_keys=keys, out_keys=[*keys, drift_key])
        self.schedule = schedule
        self.index = _normalize_index(index)
        self.clock_type = check_choice("clock", clock, CLOCKS)
        self.drift_key = drift_key
        self.register_buffer("scale", torch.tensor(scale, dtype=torch.float64))
        self.register_buffer("_clock", torch.zeros((), dtype=torch.int64))
        # "episodes" clock: whether an episode has started at the current clock value
        self.register_buffer("_episode_started", torch.zeros((), dtype=torch.bool))
        if stale_after is not None:
            stale_after = check_positive_int("stale_after", stale_after)
        self.stale_after = stale_after
        self._steps_at_clock = 0  # env steps since the "iteration" clock last moved
        self._stale_warned = False
        if stale_after_episodes is not None:
            stale_after_episodes = check_positive_int("stale_after_episodes", stale_after_episodes)
        self.stale_after_episodes = stale_after_episodes
        self._clock_driven = False  # step_clock / set_clock was ever called
        self._resets_undriven = 0  # sub-env resets while the clock was never driven
        self._steps_seen = 0  # env steps noted, and their number at the last counted reset
        self._steps_at_reset = 0

    @property
    def clock(self) -> int:
        """The current clock value."""
        return int(self._clock)

    def set_clock(self, value: int) -> None:
        """Sets the clock (with ``"episodes"``, the next reset uses ``value``).

        Args:
            value: the new clock value (integer ``>= 0``).
        """
        self._clock.fill_(check_positive_int("value", value, minimum=0))
        self._episode_started.fill_(False)
        self._steps_at_clock = 0
        self._clock_driven = True

    def step_clock(self, n: int = 1) -> None:
        """Advances the clock by ``n`` ticks (the learning iteration, for ``"iteration"``).

        Args:
            n: number of ticks (integer ``>= 0``). Default: ``1``.
        """
        if check_positive_int("n", n, minimum=0):
            self._clock.add_(n)
            self._steps_at_clock = 0
            self._clock_driven = True

    def note_steps(self, n: int = 1) -> None:
        """Counts ``n`` env steps; warns once when an ``"iteration"`` clock sits still for ``stale_after``.

        A clock that nobody advances is a drift that never happens: nothing else would say so.
        ``env.step`` calls it; so do the library's fast rollouts.
        """
        self._steps_seen += n
        if self.clock_type != "iteration" or self.stale_after is None or self._stale_warned:
            return
        self._steps_at_clock += n
        if self._steps_at_clock >= self.stale_after:
            self._warn_stale(f"stepped the env {self._steps_at_clock} times", "stale_after")

    def note_resets(self, n: int, num_envs: int) -> None:
        """Counts ``n`` sub-env resets of ``num_envs``; warns once when an ``"iteration"`` clock
        that nothing ever drove has seen ``stale_after_episodes`` episodes per env after the first.

        ``env.reset`` calls it (the collector's first reset included), and so does the library's
        fast collector. A clock restored non-zero (a checkpoint) counts as driven.
        """
        if (self.clock_type != "iteration" or self.stale_after_episodes is None or self._clock_driven
                or self._stale_warned):
            return
        if n >= num_envs and self._resets_undriven and self._steps_seen == self._steps_at_reset:
            return  # every env reset again before any step (reset_at_each_iter): no episode begun
        self._steps_at_reset = self._steps_seen
        self._resets_undriven += n
        if self._resets_undriven >= (self.stale_after_episodes + 1) * num_envs and self.clock == 0:
            self._warn_stale(
                f"started {self._resets_undriven} episodes of {num_envs} envs", "stale_after_episodes"
            )

    def _warn_stale(self, what: str, knob: str) -> None:
        self._stale_warned = True
        warnings.warn(
            f"DriftTransform(clock='iteration') {what} at clock {self.clock} and nothing advanced its "
            "clock, so its schedule never moves (the drift never happens). Register "
            "DriftClockHook(transform).register(trainer) (attach_nsd does), or call transform.step_clock() "
            f"once per collected batch in a plain loop; {knob}=None silences this.",
            UserWarning,
            stacklevel=3,
        )

    def current_drift(self) -> torch.Tensor:
        """``scale * schedule(clock)`` as a 0-d float32 tensor."""
        nu = torch.as_tensor(self.schedule(self._clock.clone()), device=self._clock.device)
        if nu.numel() != 1:
            raise ValueError(f"schedule must return a scalar for a scalar clock, got shape {tuple(nu.shape)}")
        return (self.scale * nu.reshape(()).to(torch.float64)).to(_DRIFT_DTYPE)

    def _add(self, value: torch.Tensor, drift: torch.Tensor) -> torch.Tensor:
        drift = drift.to(device=value.device, dtype=value.dtype)
        if self.index is None:
            return value + drift
        out = value.clone()  # never write into the env's (possibly shared) buffers
        index = list(self.index)
        out[..., index] = out[..., index] + drift
        return out

    def _perturb(self, td: TensorDictBase, drift: torch.Tensor, *, missing_ok: bool) -> TensorDictBase:
        for key in self.in_keys:
            value = td.get(key, None)
            if value is None:
                if missing_ok or self.missing_tolerance:
                    continue
                raise KeyError(f"{type(self).__name__}: {key!r} not found in tensordict {td}")
            td.set(key, self._add(value, drift))
        td.set(self.drift_key, drift.expand(*td.batch_size, 1).clone())
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._perturb(next_tensordict, self.current_drift(), missing_ok=False)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.clock_type == "steps":
            self._clock.add_(1)
        self.note_steps(1)
        return self._call(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        num_envs = tensordict_reset.batch_size.numel()
        mask = None if tensordict is None else tensordict.get("_reset", None)
        self.note_resets(num_envs if mask is None else int(mask.sum()), num_envs)
        if self.clock_type == "episodes":
            # first reset at a clock value starts episode `clock`; later resets advance it
            self._clock.add_(self._episode_started.long())
            self._episode_started.fill_(True)
        # every sub-env's reset data is perturbed; after a partial reset ("_reset" mask)
        # EnvBase.reset keeps only the reset sub-envs' rows. Rewards are absent here.
        return self._perturb(tensordict_reset, self.current_drift(), missing_ok=True)

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        if self.clock_type == "episodes":
            raise NotImplementedError(
                "DriftTransform(clock='episodes') does not support native auto-reset envs; "
                "use clock='iteration' or 'steps'."
            )
        # the auto-reset observation came out of `step`, where it was already drifted
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Drifts stored data at the current clock (offline use; the clock does not move)."""
        drift = self.current_drift()
        leaves = set(tensordict.keys(True, True))
        has_next = "next" in tensordict.keys()
        for key in self.in_keys:
            found = False
            for full_key in (key, unravel_key(("next", key))):
                if full_key in leaves:
                    tensordict.set(full_key, self._add(tensordict.get(full_key), drift))
                    found = True
            if not found and not self.missing_tolerance:
                raise KeyError(f"{type(self).__name__}: {key!r} not found in tensordict {tensordict}")
        tensordict.set(self.drift_key, drift.expand(*tensordict.batch_size, 1).clone())
        if has_next:
            nxt = tensordict.get("next")
            nxt.set(self.drift_key, drift.expand(*nxt.batch_size, 1).clone())
        return tensordict

    def _check_output_spec(self, output_spec: Composite) -> None:
        """Raises ValueError if a key, its dtype or ``index`` does not fit the env."""
        obs_spec = output_spec["full_observation_spec"]
        reward_spec = output_spec.get("full_reward_spec", None)
        obs_keys = set(obs_spec.keys(True, True))
        reward_keys = set(reward_spec.keys(True, True)) if reward_spec is not None else set()
        batch_ndim = len(output_spec.shape)
        for key in self.in_keys:
            if key in obs_keys:
                spec = obs_spec[key]
            elif key in reward_keys:
                spec = reward_spec[key]
            else:
                raise ValueError(
                    f"DriftTransform: key {key!r} is neither an observation nor a reward leaf "
                    f"of the env (observations: {sorted(map(str, obs_keys))}, "
                    f"rewards: {sorted(map(str, reward_keys))})"
                )
            if not spec.dtype.is_floating_point:
                raise ValueError(f"DriftTransform: entry {key!r} has dtype {spec.dtype}; a drift needs a floating entry")
            if self.index is not None:
                if len(spec.shape) <= batch_ndim:
                    raise ValueError(
                        f"DriftTransform: index={self.index} given but entry {key!r} has no "
                        f"feature dimension (shape {tuple(spec.shape)}, batch size {tuple(output_spec.shape)})"
                    )
                size = spec.shape[-1]
                bad = [i for i in self.index if not -size <= i < size]
                if bad:
                    raise ValueError(
                        f"DriftTransform: index {bad} out of range for entry {key!r} whose last "
                        f"dimension has size {size}"
                    )
        if self.drift_key in set(obs_spec.keys(True)):
            raise ValueError(
                f"DriftTransform: the env already has an entry {self.drift_key!r}; give this "
                "transform another drift_key"
            )

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        self._check_output_spec(output_spec)
        return super().transform_output_spec(output_spec)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        keys = set(observation_spec.keys(True, True))
        for key in self.in_keys:
            if key in keys:
                observation_spec[key] = _widen(observation_spec[key])
        observation_spec[self.drift_key] = Unbounded(
            shape=(*observation_spec.shape, 1), dtype=_DRIFT_DTYPE, device=observation_spec.device
        )
        return observation_spec

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        keys = set(reward_spec.keys(True, True))
        for key in self.in_keys:
            if key in keys:
                reward_spec[key] = _widen(reward_spec[key])
        return reward_spec

    def set_container(self, container: Transform | EnvBase) -> None:
        super().set_container(container)
        # Fail at attachment (TransformedEnv(env, drift), env.append_transform(drift)) when the
        # env is known; a transform inside a detached Compose is checked when specs are built.
        if _attached_env(self) is None:
            return
        parent = self.parent
        if parent is None:
            return
        try:
            output_spec = parent.output_spec
        except Exception:  # noqa: BLE001 - e.g. an uninitialised lazy transform upstream
            output_spec = None
        finally:
            self.empty_cache()
        if output_spec is not None:
            self._check_output_spec(output_spec)

    def _check_batched_worker_compat(self) -> None:
        if self.clock_type == "iteration":
            raise RuntimeError(
                "DriftTransform(clock='iteration') cannot live inside a SerialEnv/ParallelEnv "
                "worker: step_clock/set_clock would not reach the workers' copies. Put it on the "
                "outer env: TransformedEnv(SerialEnv(n, make_env), DriftTransform(...))."
            )

    def __repr__(self) -> str:
        keys = [k if isinstance(k, str) else tuple(k) for k in self.in_keys]
        return (
            f"{type(self).__name__}(schedule={self.schedule!r}, in_keys={keys}, index="
            f"{None if self.index is None else list(self.index)}, clock={self.clock_type!r}, "
            f"clock_value={self.clock}, drift_key={self.drift_key!r}, scale={float(self.scale):g})"
        )


class DriftClockHook(TrainerHookBase):
    """Trainer hook that advances a :class:`DriftTransform` clock once per collected batch.

    Registered at the ``"post_steps"`` stage (after the optimisation steps of a batch), so
    batch ``i`` is collected at clock ``i``: the paper's learning iteration. Its state
    (the clock) goes into ``trainer.state_dict()`` and checkpoints. The transform must live
    in the trainer's process (a synchronous collector on an env built in the main process).

    Args:
        transform: the ``DriftTransform`` to drive (use ``clock="iteration"``).
        n: ticks per batch (integer ``>= 1``). Default: ``1``.

    Examples:
        >>> from torchrl_nsd.envs import DriftClockHook, DriftTransform, Step
        >>> drift = DriftTransform(Step(onset=2, magnitude=1.0))
        >>> hook = DriftClockHook(drift)
        >>> hook(); hook()
        >>> drift.clock, float(drift.current_drift())
        (2, 1.0)
        >>> hook.state_dict()
        {'clock': 2}
    """

    def __init__(self, transform: DriftTransform, n: int = 1):
        if not isinstance(transform, DriftTransform):
            raise ValueError(f"transform must be a DriftTransform, got {type(transform).__name__}")
        self.transform = transform
        self.n = check_positive_int("n", n)

    def __call__(self, *args: Any, **kwargs: Any) -> None:
        self.transform.step_clock(self.n)

    def state_dict(self) -> dict[str, Any]:
        return {"clock": self.transform.clock}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.transform.set_clock(int(state_dict["clock"]))

    def register(self, trainer, name: str = "drift_clock") -> None:
        """Registers the hook at ``"post_steps"`` and its state under ``name``."""
        trainer.register_op("post_steps", self)
        trainer.register_module(name, self)


def drift_transforms(env) -> list[DriftTransform]:
    """Every :class:`DriftTransform` on ``env``'s outer transforms, outermost first.

    Walks ``TransformedEnv`` (nested ones too, through ``base_env``) and ``Compose`` chains; it does
    not look inside a ``SerialEnv``/``ParallelEnv``'s workers, where an ``"iteration"`` clock is
    refused anyway. ``None`` or an env without transforms: ``[]``.

    Examples:
        >>> from torchrl.envs import Compose, StepCounter, TransformedEnv
        >>> from torchrl_nsd.envs import Step, VectorPendulumEnv
        >>> drift = DriftTransform(Step(onset=3, magnitude=1.0), index=2)
        >>> env = TransformedEnv(VectorPendulumEnv(num_envs=2, seed=0), Compose(StepCounter(), drift))
        >>> drift_transforms(env) == [drift]
        True
    """
    found: list[DriftTransform] = []

    def walk(transform) -> None:
        if isinstance(transform, DriftTransform):
            found.append(transform)
        for sub in getattr(transform, "transforms", None) or []:  # Compose
            walk(sub)

    seen = set()
    while env is not None and id(env) not in seen:
        seen.add(id(env))
        transform = getattr(env, "transform", None)
        if transform is None:
            break
        walk(transform)
        env = getattr(env, "base_env", None)
    return found


def _trainer_drift_clock_hooks(trainer) -> list[DriftClockHook]:
    """The :class:`DriftClockHook` objects registered at any of ``trainer``'s stages."""
    hooks = []
    for name, ops in vars(trainer).items():
        if not (name.endswith("_ops") and isinstance(ops, list)):
            continue
        for entry in ops:
            op = entry[0] if isinstance(entry, tuple) else entry
            while hasattr(op, "__wrapped__"):  # the Trainer's timing wrapper
                op = op.__wrapped__
            op = getattr(op, "__self__", op)  # a bound ``hook.__call__``
            if isinstance(op, DriftClockHook):
                hooks.append(op)
    return hooks


def unticked_iteration_clocks(trainer, envs: Sequence = ()) -> list[tuple[str, DriftTransform]]:
    """The ``"iteration"``-clock :class:`DriftTransform` objects that no :class:`DriftClockHook` of
    ``trainer`` ticks, as ``(where, transform)`` pairs.

    Looks at the env of ``trainer.collector`` (``where="the collector's env"``) and at ``envs``
    (``(where, env)`` pairs, e.g. a :class:`~torchrl_nsd.collectors.SentinelProbe`'s env), through
    :func:`drift_transforms`; the hooks are the ones registered at any stage so far (call it once all
    hooks are registered, e.g. at the trainer's first step). A clock nothing ticks never moves: its
    drift never happens, and nothing else would say so.
    """
    ticked = {id(hook.transform) for hook in _trainer_drift_clock_hooks(trainer)}
    collector_env = getattr(getattr(trainer, "collector", None), "env", None)
    found, seen = [], set()
    for where, env in [("the collector's env", collector_env), *envs]:
        for transform in drift_transforms(env):
            if transform.clock_type == "iteration" and id(transform) not in ticked and id(transform) not in seen:
                seen.add(id(transform))
                found.append((where, transform))
    return found
