"""Complete episodes out of any batch a TorchRL collector yields.

NSD-RL estimates the return of π_μ from whole trajectories (Eq. 5–7): a fragment of an episode
is not a sample of the return, and two fragments of different lengths estimate different
things. A TorchRL :class:`~torchrl.collectors.Collector` yields

* ``[n_envs, frames]`` batches in which episodes span batches (``reset_at_each_iter=False``);
* flat ``[frames]`` batches from a single env without batch dimensions;
* ``[n_traj, T_max]`` padded batches of complete trajectories with ``("collector", "mask")``
  (``trajs_per_batch=...``);
* ``[n_envs, T]`` batches with one episode per row starting at ``t = 0``
  (``reset_at_each_iter=True``), the layout of :mod:`torchrl_nsd._trajectories`.

:class:`EpisodeAssembler` accumulates the fragments of every env across batches and emits the
episodes that *complete* in the current batch as one padded ``[n_episodes, T_max]`` TensorDict
(``("collector", "mask")`` marks the padding; the layout :func:`~torchrl_nsd._trajectories.valid_step_mask`
reads). Every step keeps the entries it was collected with, the behaviour log-probability
included, so an episode whose steps were collected by several policies is still importance
weighted exactly (per-step behaviour log-probs, Eq. 7).

How fragments are told apart, per row of the batch (an env; leading batch dimensions are
flattened into rows, a flat batch is one row):

* a new fragment begins at the row's first valid step, after a ``("next", "done")`` and where
  ``("collector", "traj_ids")`` changes (torchrl's collectors write it);
* a fragment *starts an episode* when its first ``step_count`` is 0 (the key is written by
  :class:`~torchrl.envs.transforms.StepCounter` and the library's envs); without a step count,
  a fragment that follows a done or a new trajectory id starts one, and a fragment at the top of
  a row continues that env's pending fragment (same trajectory id, or the same row when there
  are no ids);
* the first fragment of each env the assembler ever sees, when no step count says otherwise, is
  taken as an episode start if ``first_batch_starts_episodes`` (a ``Collector`` resets its env when
  it is built, so a detector built together with its collector sees whole episodes); pass
  ``False`` when joining a running collector: those first fragments are then dropped;
* fragments of an episode whose start was never seen (an *orphan*: the first partial episode, a
  step count that jumps, a pending fragment lost to a restart) are dropped up to their next
  done, and so is a pending fragment that its env does not continue in the next batch (e.g.
  ``reset_at_each_iter=True`` cut the episode short).

Without trajectory ids *and* step counts, a row's first fragment is assumed to continue that
row's pending fragment: a collector that resets between batches must write either key (torchrl's
``Collector`` writes trajectory ids).

Examples:
    Two envs, episodes of 3 steps, batches of 2 steps: the episodes complete in the second and
    third batches, each the concatenation of its fragments.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> def batch(t0):
    ...     t = torch.arange(t0, t0 + 2).expand(2, 2)
    ...     return TensorDict({"step_count": t % 3, "obs": t.float(),
    ...                        ("next", "done"): (t % 3 == 2).unsqueeze(-1)}, [2, 2])
    >>> asm = EpisodeAssembler()
    >>> out = [asm(batch(t0)) for t0 in (0, 2, 4, 6)]
    >>> [tuple(o.batch_size) for o in out], asm.num_pending
    ([(0, 0), (2, 3), (2, 3), (0, 0)], 2)
    >>> out[2]["obs"][0], out[2]["collector", "mask"][0]
    (tensor([3., 4., 5.]), tensor([True, True, True]))
"""
from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from .._keys import KeyedMixin, key_property
from .._validation import check_bool, check_key

__all__ = ["EpisodeAssembler"]

logger = logging.getLogger(__name__)

_START, _CONTINUED, _ORPHAN = "start", "continued", "orphan"


def _flat(td: TensorDictBase, key, rows: int, length: int) -> torch.Tensor | None:
    """``td[key]`` as a ``[rows, length]`` tensor (trailing singleton dims squeezed), or None."""
    value = td.get(key, None)
    if value is None:
        return None
    value = value.reshape(rows, length, -1)
    if value.shape[-1] != 1:
        raise ValueError(f"entry {key!r} must have one value per step, got shape {tuple(td.get(key).shape)}")
    return value.squeeze(-1)


def _encode_key(key) -> list:
    return ["row", key[1]] if isinstance(key, tuple) else ["traj", int(key)]


def _decode_key(value):
    kind, ident = value
    return ("row", int(ident)) if kind == "row" else int(ident)


class EpisodeAssembler(KeyedMixin):
    """Accumulates per-env fragments across collector batches; emits the completed episodes.

    The entries it reads are renamed with :meth:`set_keys`, as in TorchRL's losses (see
    :class:`_AcceptedKeys`; ``done`` is a leaf name read under ``"next"``).

    Args:
        keys: the entries to keep (nested keys); ``None`` keeps all of them. The entries this
            assembler reads (done, mask, trajectory ids, step count) need not be listed.
        first_batch_starts_episodes: whether a fragment seen first, at the top of a row, with no
            step count to tell, starts an episode (see the module docstring).
        done_key, traj_key, mask_key, step_count_key: full nested keys, kept for compatibility:
            ``done_key=("next", "d")`` is ``set_keys(done="d")``. ``None`` (the default) keeps
            :class:`_AcceptedKeys`'s.

    Calling the assembler on a batch returns the episodes completed in it, a ``[n_episodes,
    T_max]`` TensorDict (``[0, 0]`` when none), and sets :attr:`rows_are_episodes`: True when
    the batch is ``[n, T]`` and each row holds exactly one complete episode, starting at ``t = 0``
    (so that the batch itself, read through :func:`~torchrl_nsd._trajectories.valid_step_mask`,
    holds exactly the emitted episodes: the layout of ``reset_at_each_iter=True``).

    State (the pending fragments, the orphans, the number of batches seen) round-trips through
    :meth:`state_dict` / :meth:`load_state_dict`.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys, set with ``set_keys(name=key)``.

        Attributes:
            done (NestedKey): leaf name of the end-of-episode flag, read under ``"next"``.
                Defaults to ``"done"``.
            traj_ids (NestedKey): trajectory ids (written by torchrl's collectors); optional in
                the batch. Defaults to ``("collector", "traj_ids")``.
            mask (NestedKey): validity mask of padded batches (``trajs_per_batch``), optional in
                the batch; the emitted batch carries its own mask there. Defaults to
                ``("collector", "mask")``.
            step_count (NestedKey): the per-step counter (0 at an episode's first step),
                optional. Defaults to ``"step_count"``.
        """

        done: NestedKey = "done"
        traj_ids: NestedKey = ("collector", "traj_ids")
        mask: NestedKey = ("collector", "mask")
        step_count: NestedKey = "step_count"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    _next_keys = frozenset({"done"})

    def __init__(
        self,
        *,
        keys: Sequence | None = None,
        done_key=None,
        traj_key=None,
        mask_key=None,
        step_count_key=None,
        first_batch_starts_episodes: bool = True,
    ) -> None:
        self.keys = None if keys is None else [check_key("keys", k) for k in keys]
        self._set_full_keys(done=done_key, traj_ids=traj_key, mask=mask_key, step_count=step_count_key)
        self.first_batch_starts_episodes = check_bool("first_batch_starts_episodes", first_batch_starts_episodes)
        self.batches_seen = 0
        self.num_dropped = 0  # steps dropped: fragments of episodes whose start was not seen
        self.num_cut = 0  # episodes pending before the last batch that it did not continue (a reset cut them)
        self.rows_are_episodes = False
        self.gather_starts: Callable[[], TensorDictBase] | None = None  # see advance
        # the steps of the pending fragments, one after the other, and key -> (offset, length,
        # next expected step count or None) into it
        self._pool: TensorDictBase | None = None
        self._pending: dict = {}
        self._orphans: set = set()

    done_key = key_property("done", 'Full key of the end-of-episode flag, ``("next", tensor_keys.done)``.')
    traj_key = key_property("traj_ids", "Full key of the trajectory ids.")
    mask_key = key_property("mask", "Full key of the validity mask read, and written into the emitted batch.")
    step_count_key = key_property("step_count", "Full key of the per-step counter.")

    @property
    def num_pending(self) -> int:
        """How many incomplete episodes wait for their next fragment."""
        return len(self._pending)

    # -- one batch -------------------------------------------------------------------
    def _kind(self, key, top: bool, count: int | None) -> str:
        if count is not None:
            if count == 0:
                return _START
            pending = self._pending.get(key)
            if top and pending is not None and pending[2] in (None, count):
                return _CONTINUED
            return _ORPHAN
        if not top:
            return _START
        if key in self._pending:
            return _CONTINUED
        if key in self._orphans:
            return _ORPHAN
        return _START if (self.batches_seen > 0 or self.first_batch_starts_episodes) else _ORPHAN

    def _read(self, batch: TensorDictBase):
        length = batch.batch_size[-1]
        rows = batch.batch_size.numel() // length if length else 0
        done = _flat(batch, self.done_key, rows, length)
        if done is None:
            raise KeyError(f"done_key {self.done_key!r} not found in the batch")
        done = done.to(torch.bool).cpu()
        mask = _flat(batch, self.mask_key, rows, length)
        mask = torch.ones_like(done) if mask is None else mask.to(torch.bool).cpu()
        tids, counts = (_flat(batch, k, rows, length) for k in (self.traj_key, self.step_count_key))
        # a new fragment at the top of each row, after a done, where the id or the mask changes
        new = torch.ones_like(done)
        new[:, 1:] = done[:, :-1] | (mask[:, 1:] != mask[:, :-1])
        if tids is not None:
            tids = tids.cpu()
            new[:, 1:] |= tids[:, 1:] != tids[:, :-1]
        first = new.reshape(-1).nonzero().squeeze(-1)
        last = torch.cat([first[1:] - 1, first.new_full((1,), rows * length - 1)]) if first.numel() else first
        segments = {
            "first": first.tolist(), "last": last.tolist(),
            "valid": mask.reshape(-1)[first].tolist(), "complete": done.reshape(-1)[last].tolist(),
            "key": None if tids is None else tids.reshape(-1)[first].tolist(),
            "count": None if counts is None else counts.cpu().reshape(-1)[first].tolist(),
            "last_count": None if counts is None else counts.cpu().reshape(-1)[last].tolist(),
        }
        return rows, length, segments

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        """The episodes that complete in ``batch``, padded to ``[n_episodes, T_max]``."""
        return self.advance(batch)()

    def advance(self, batch: TensorDictBase) -> Callable[[], TensorDictBase]:
        """Take in ``batch`` (the pending fragments, orphans and :attr:`rows_are_episodes` advance).

        Returns a function of no argument that gathers the episodes completed in ``batch``
        (what :meth:`__call__` returns). The gather copies every step of them: a caller that
        uses ``batch`` itself when :attr:`rows_are_episodes` is True (the detection hooks)
        skips that copy of the whole batch by not calling it.

        It also sets :attr:`gather_starts`, a function of no argument that gathers the episodes
        that *start* in ``batch``, complete or not, each from its first step to the end of its
        row (``[n_starts, T_max]``, ``("collector", "mask")`` True on those steps; the steps after
        an episode's done are the next episode's, which the first-episode mask of
        :func:`~torchrl_nsd._trajectories.valid_step_mask` leaves out): every step of such a row
        was collected in this batch, and its observed window does not depend on how the episode
        goes (the sample of :class:`~torchrl_nsd.detection.ShortHorizonTest`).
        """
        if not isinstance(batch, TensorDictBase) or batch.batch_dims < 1:
            raise ValueError("expected a TensorDict with a time dimension (batch_size [..., T])")
        rows, length, seg = self._read(batch)
        # the indices below go where the steps are (a TensorDict's own device may be None)
        device = batch.get(self.done_key).device
        data = batch if self.keys is None else batch.select(*self.keys, strict=False)
        data = data.reshape(-1)
        pool_size = 0 if self._pool is None else self._pool.numel()
        offset = pool_size  # current steps come after the pool in the gather source
        emitted, pending, orphans = [], {}, set()
        started = []  # the episodes that start in this batch, each to the end of its row
        row_ok = [False] * rows  # the row is one whole episode from t = 0 (the legacy layout)
        row_top = [True] * rows
        for j, (f, l_) in enumerate(zip(seg["first"], seg["last"])):
            if not seg["valid"][j]:
                continue
            r = f // length if length else 0
            top, row_top[r] = row_top[r], False
            key = ("row", r) if seg["key"] is None else int(seg["key"][j])
            kind = self._kind(key, top, None if seg["count"] is None else int(seg["count"][j]))
            complete = bool(seg["complete"][j])
            if top:
                row_ok[r] = kind == _START and f == r * length and complete
            elif complete and kind != _ORPHAN:
                row_ok[r] = False  # a second episode completes in the row
            if kind == _ORPHAN:
                self.num_dropped += l_ - f + 1
                if not complete:
                    orphans.add(key)
                continue
            index = list(range(offset + f, offset + l_ + 1))
            if kind == _START:
                started.append(list(range(offset + f, offset + (r + 1) * length)))
            if kind == _CONTINUED:
                start, size, _ = self._pending.pop(key)
                index = list(range(start, start + size)) + index
            if complete:
                emitted.append(index)
            else:
                pending[key] = (index, None if seg["last_count"] is None else int(seg["last_count"][j]) + 1)
        # every pending episode that its env did not continue is lost
        self.num_cut = len(self._pending)
        self.num_dropped += sum(size for _, size, _ in self._pending.values())
        source = data if self._pool is None else torch.cat([self._pool, data], 0)
        self._pool, self._pending, pos = None, {}, 0
        if pending:
            self._pool = source[torch.tensor([i for index, _ in pending.values() for i in index], device=device)]
            for key, (index, nxt) in pending.items():
                self._pending[key] = (pos, len(index), nxt)
                pos += len(index)
        self._orphans = orphans
        self.batches_seen += 1
        self.rows_are_episodes = batch.batch_dims == 2 and rows > 0 and all(row_ok)
        self.gather_starts = functools.partial(self._gather, source, started, device)
        return functools.partial(self._gather, source, emitted, device)

    def _gather(self, source: TensorDictBase, episodes: list[list[int]], device: torch.device) -> TensorDictBase:
        """The episodes (lists of indices into ``source``, whose steps are on ``device``) as one
        zero-padded ``[n, T_max]`` batch."""
        if not episodes:
            out = source[:0].unsqueeze(-1)[:, :0].clone()
            out.set(self.mask_key, torch.zeros(0, 0, dtype=torch.bool, device=device))
            return out
        longest = max(len(ep) for ep in episodes)
        zero = source.numel()  # one zero step appended at the end: the padding
        index = torch.tensor([ep + [zero] * (longest - len(ep)) for ep in episodes], device=device)
        source = torch.cat([source, source[:1].clone().zero_()], 0)
        out = source[index]
        lengths = torch.tensor([len(ep) for ep in episodes], device=device)
        out.set(self.mask_key, torch.arange(longest, device=device) < lengths.unsqueeze(-1))
        return out

    # -- checkpointing ---------------------------------------------------------------
    def state_dict(self) -> dict:
        """Pending fragments (a TensorDict of their steps, with its batch size), orphans and counters."""
        return {
            "batches_seen": self.batches_seen,
            "num_dropped": self.num_dropped,
            "pool": self._pool,
            "pool_size": None if self._pool is None else list(self._pool.batch_size),
            "pending": [[_encode_key(k), start, size, nxt] for k, (start, size, nxt) in self._pending.items()],
            "orphans": [_encode_key(k) for k in self._orphans],
        }

    def load_state_dict(self, state_dict: dict) -> None:
        """Restore :meth:`state_dict` (the pool may come back as a plain nested dict)."""
        self.batches_seen = int(state_dict["batches_seen"])
        self.num_dropped = int(state_dict["num_dropped"])
        pool = state_dict["pool"]
        if pool is not None and not isinstance(pool, TensorDictBase):
            pool = TensorDict(pool, batch_size=[int(s) for s in state_dict["pool_size"]])
        self._pool = pool
        self._pending = {
            _decode_key(k): (int(start), int(size), None if nxt is None else int(nxt))
            for k, start, size, nxt in state_dict["pending"]
        }
        self._orphans = {_decode_key(k) for k in state_dict["orphans"]}
