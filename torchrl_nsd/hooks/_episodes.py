"""What the change-detection hooks share: whole episodes of any collector batch, their mean
return, one-time warnings and the binding of the adaptation to the trainer's optimizer.

:class:`~torchrl_nsd.hooks.NonStationarityDetector` (NSD-RL) and
:class:`~torchrl_nsd.hooks.StreamingChangeDetector` (Page–Hinkley, ADWIN) both derive from
:class:`_EpisodeHook`.
"""
from __future__ import annotations

import dataclasses
import warnings
import weakref
from dataclasses import dataclass

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.trainers import TrainerHookBase

from .._keys import KeyedMixin, key_property
from .._trajectories import episode_returns
from .._validation import check_bool, check_choice, check_positive_int
from ..estimators import EpisodeAssembler

__all__ = ["LAYOUTS"]

LAYOUTS = ("auto", "rows")
"""``"auto"``: any collector batch, whole episodes only; ``"rows"``: every row is one trajectory
from ``t = 0`` (steps after its first done are ignored, a row without a done is a trajectory of
horizon ``T``), the layout of :mod:`torchrl_nsd._trajectories`."""


CUT_ROWS_FIX = (
    "Pass set_truncated=True to the collector (each cut row then ends truncated: a complete episode of the "
    "batch's length), or layout='rows' to the hook (every row one trajectory of horizon T from t = 0, the "
    "paper's finite-horizon setting)"
)
"""The two fixes for rows that a ``reset_at_each_iter=True`` collector cuts and resets."""


class _EpisodeHook(KeyedMixin, TrainerHookBase):
    """Episode assembly, mean return, warn-once and adaptation binding of a detection hook.

    A subclass calls :meth:`_init_episodes` in its constructor, sets ``adaptation`` and
    ``schedule`` (an :class:`~torchrl_nsd.detection.NSDSchedule` or
    :class:`~torchrl_nsd.detection.StreamingSchedule`, whose iteration, detections, history and
    activation it shows), and names itself in its messages with :attr:`_label`.

    The entries read are renamed with :meth:`set_keys`, as in TorchRL's losses (``reward`` and
    ``done`` are leaf names read under ``"next"``); the hook's
    :class:`~torchrl_nsd.estimators.EpisodeAssembler` follows (:meth:`_keys_changed`). A subclass
    extends :class:`_AcceptedKeys` with the entries it reads besides these, and lists in
    :meth:`_kept_keys` the entries the assembled episodes keep.
    """

    @dataclass
    class _AcceptedKeys(EpisodeAssembler._AcceptedKeys):
        """Configurable tensordict keys, set with ``set_keys(name=key)``.

        Attributes:
            done, traj_ids, mask, step_count (NestedKey): the entries the episode assembler reads,
                with its defaults (:class:`~torchrl_nsd.estimators.EpisodeAssembler`; ``done`` is a
                leaf name read under ``"next"``).
            reward (NestedKey): leaf name of the reward, read under ``"next"``. Defaults to ``"reward"``.
        """

        reward: NestedKey = "reward"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    _next_keys = frozenset({"reward", "done"})
    _label = "NSD-RL"

    reward_key = key_property("reward", 'Full key of the reward, ``("next", tensor_keys.reward)``.')
    done_key = key_property("done", 'Full key of the done flags, ``("next", tensor_keys.done)``.')
    mask_key = key_property("mask", "Full key of the optional validity mask.")

    # -- views of the schedule -------------------------------------------------------
    @property
    def iteration(self) -> int:
        return self.schedule.iteration

    @property
    def detections(self) -> list[int]:
        return self.schedule.detections

    @property
    def history(self) -> list:
        return self.schedule.history

    @property
    def activation(self):
        return self.schedule.activation

    def _init_episodes(self, *, layout, min_episodes, first_batch_starts_episodes) -> None:
        self.layout = check_choice("layout", layout, LAYOUTS)
        self.min_episodes = check_positive_int("min_episodes", min_episodes, minimum=2)
        self.assembler = EpisodeAssembler(
            first_batch_starts_episodes=check_bool("first_batch_starts_episodes", first_batch_starts_episodes),
        )
        self._keys_changed()
        self._warned: set[str] = set()
        self._cut_seen = False  # the assembler dropped episodes that a collector reset cut short

    def _kept_keys(self) -> list:
        """The entries the assembled episodes keep (the ones the hook reads)."""
        return [self.reward_key, self.done_key, self.mask_key]

    def _keys_changed(self) -> None:
        """The assembler reads the hook's keys and keeps the entries of :meth:`_kept_keys`."""
        assembler = self.__dict__.get("assembler")
        if assembler is not None:
            names = (f.name for f in dataclasses.fields(EpisodeAssembler._AcceptedKeys))
            assembler.set_keys(**{name: getattr(self.tensor_keys, name) for name in names})
            assembler.keys = self._kept_keys()

    def episodes(self, batch: TensorDictBase) -> TensorDictBase:
        """``D_i``: the complete episodes of ``batch`` as an ``[n_episodes, T]`` TensorDict.

        With ``layout="rows"``, or when each row of ``batch`` is one whole episode from ``t = 0``,
        this is ``batch`` itself; otherwise the episodes the assembler completes with it (its
        pending fragments advance: call it once per batch, as :meth:`step` does).
        """
        if self.layout == "rows":
            if batch.batch_dims < 2:
                raise ValueError(f"layout='rows' needs [n_traj, T] batches, got batch_size={list(batch.batch_size)}")
            return batch
        try:
            gather = self.assembler.advance(batch)
            # rows that are whole episodes: the batch is D_i, no need for the assembler's copy of it
            episodes = batch if self.assembler.rows_are_episodes else gather()
        except (KeyError, ValueError) as err:
            raise ValueError(f"{self._label} iteration {self.iteration}: {err}") from None
        self._warn_if_cut(int(episodes.batch_size[0]))
        return episodes

    def _warn_if_cut(self, n: int) -> None:
        """Warn once when episodes under way at the end of a batch were not continued in the next.

        The assembler drops such fragments: with ``reset_at_each_iter=True`` and episodes
        longer than a batch's rows, every row the collector cuts and resets is lost, and a policy
        that learns to survive longer leaves D_i with only the episodes that end early, then none.
        """
        cut = self.assembler.num_cut
        if not cut or getattr(self, "probe", None) is not None:  # a probe's tests do not read these episodes
            return
        self._cut_seen = True
        self._warn_once(
            "cut", f"{self._label} iteration {self.iteration}: {cut} episodes under way at the end of the "
            "previous batch were not continued in this one: the collector cut those rows and reset their envs "
            "(reset_at_each_iter=True with episodes longer than a batch's rows), so their fragments are dropped "
            f"and this batch holds {n} complete episodes. {CUT_ROWS_FIX}",
            stacklevel=5,  # the caller of the hook's step (step -> episodes -> here -> _warn_once)
        )

    def _more_episodes_advice(self) -> str:
        """What to do about a batch with few complete episodes (the cut's fix once rows were seen cut)."""
        if self._cut_seen:
            return f"the collector cuts rows and resets their envs, whose fragments are dropped: {CUT_ROWS_FIX}"
        return "collect more episodes per batch (more envs, longer batches)"

    def _episode_returns(self, episodes: TensorDictBase):
        """The returns of complete ``episodes`` (a 1-D tensor; ``None`` without any), NaN/inf refused."""
        if not int(episodes.batch_size[0]):
            return None
        try:
            return episode_returns(episodes, self.reward_key, self.done_key, self.mask_key)
        except ValueError as err:
            raise ValueError(f"{self._label} iteration {self.iteration}: {err}") from None

    def _mean_return(self, episodes: TensorDictBase) -> float | None:
        """The mean return of complete ``episodes`` (``None`` without any), NaN/inf refused."""
        returns = self._episode_returns(episodes)
        return None if returns is None else float(returns.mean(-1))

    def _warn_once(self, what: str, message: str, stacklevel: int = 3) -> None:
        if what not in self._warned:
            self._warned.add(what)
            warnings.warn(message, UserWarning, stacklevel=stacklevel)

    @property
    def optimizer(self):
        """The (first) optimizer the adaptation acts on, once bound."""
        opts = getattr(self.adaptation, "optimizers", None)
        return opts[0] if opts else None

    def _current_lr(self) -> float | None:
        current = getattr(self.adaptation, "current_lr", None)
        return current() if callable(current) else None

    # -- checkpointing: one shape for every schedule -----------------------------------
    def _state_dict(self, store_fn=lambda p: p) -> dict:
        """The schedule's state (``"schedule"``), the assembler's pending fragments and the adaptation's."""
        state = {"schedule": self.schedule.state_dict(store_fn), "assembler": self.assembler.state_dict()}
        if callable(getattr(self.adaptation, "state_dict", None)):
            state["adaptation"] = self.adaptation.state_dict()
        return state

    def _load_state_dict(self, state_dict: dict, load_fn=lambda p: p) -> None:
        self.schedule.load_state_dict(state_dict["schedule"], load_fn)
        self.assembler.load_state_dict(state_dict["assembler"])
        self._load_adaptation(state_dict)

    def _load_adaptation(self, state_dict: dict) -> None:
        """The adaptation's checkpointed state, then its learning rate set to the restored phase."""
        if "adaptation" in state_dict and callable(getattr(self.adaptation, "load_state_dict", None)):
            self.adaptation.load_state_dict(state_dict["adaptation"])
        restore = getattr(self.adaptation, "restore", None)
        if callable(restore):  # the learning rate follows the restored phase
            restore(self.schedule.phase)

    def _register(self, trainer, name: str, params) -> None:
        """Bind the adaptation to the trainer's optimizer if unbound; append at ``"pre_steps_log"``;
        have the first two steps look for a forgotten drift clock (:meth:`_check_clocks`)."""
        if getattr(self.adaptation, "bound", True) is False:
            if getattr(trainer, "optimizer", None) is None:
                raise ValueError(f"the trainer has no optimizer: pass optimizer= to {type(self).__name__}")
            self.adaptation.bind(trainer.optimizer, params)
        trainer.register_op("pre_steps_log", self)
        trainer.register_module(name, self)
        self._clock_trainer = weakref.ref(trainer)
        self._clock_suspects = None

    def _check_clocks(self) -> None:
        """Warn once, at the second step under a ``Trainer``, about an ``"iteration"``-clock
        :class:`~torchrl_nsd.envs.DriftTransform` that nothing ticks.

        At the first step every hook is registered (the trainer runs after its hooks are set up,
        whichever order they were registered in): the iteration clocks of the collector's env (and
        of a probe's env) that no :class:`~torchrl_nsd.envs.DriftClockHook` ticks
        (:func:`~torchrl_nsd.envs.unticked_iteration_clocks`) become suspects. At the second step,
        after the trainer's ``"post_steps"`` stage, a suspect whose clock has not moved (no other
        hook or code ticked it either) is reported, naming the transform and the fix: its drift
        would never happen. Nothing is checked in a plain loop (no trainer registered).
        """
        ref = self.__dict__.get("_clock_trainer")
        if ref is None:
            return
        if self._clock_suspects is None:  # first step
            trainer = ref()
            probe_env = getattr(getattr(self, "probe", None), "env", None)
            envs = [("the probe's env", probe_env)] if probe_env is not None else []
            from ..envs import unticked_iteration_clocks

            found = [] if trainer is None else unticked_iteration_clocks(trainer, envs)
            self._clock_suspects = [(where, t, t.clock) for where, t in found]
            return
        self._clock_trainer = None  # second step: decide once
        still = [(where, t) for where, t, clock in self._clock_suspects if t.clock == clock]
        self._clock_suspects = []
        for where, t in still:
            self._warn_once(
                f"clock-{id(t)}", f"{self._label} iteration {self.iteration}: {t!r} in {where} has an iteration "
                "clock that no hook of the trainer ticks (no DriftClockHook drives it, and it did not move during "
                "the first iteration), so its schedule never moves and the drift never happens. Register "
                "DriftClockHook(transform).register(trainer) for it (attach_nsd(trainer, policy, env) does that "
                "for the collector's env), or call transform.step_clock() once per collected batch from a hook of your own.",
                stacklevel=4,  # the trainer's call of the hook (step -> _check_clocks -> _warn_once)
            )
