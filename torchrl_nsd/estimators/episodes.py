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

import logging
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase, pad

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


class EpisodeAssembler:
    """Accumulates per-env fragments across collector batches; emits the completed episodes.

    Args:
        keys: the entries to keep (nested keys); ``None`` keeps all of them. The entries this
            assembler reads (done, mask, trajectory ids, step count) need not be listed.
        done_key: the end-of-episode flag.
        traj_key: trajectory ids (written by torchrl's collectors); optional in the batch.
        mask_key: validity mask of padded batches (``trajs_per_batch``), optional in the batch;
            the emitted batch carries its own mask there.
        step_count_key: the per-step counter (0 at an episode's first step), optional.
        first_batch_starts_episodes: whether a fragment seen first, at the top of a row, with no
            step count to tell, starts an episode (see the module docstring).

    Calling the assembler on a batch returns the episodes completed in it, a ``[n_episodes,
    T_max]`` TensorDict (``[0, 0]`` when none), and sets :attr:`rows_are_episodes`: True when
    the batch is ``[n, T]`` and each row holds exactly one complete episode, starting at ``t = 0``
    (so that the batch itself, read through :func:`~torchrl_nsd._trajectories.valid_step_mask`,
    holds exactly the emitted episodes: the layout of ``reset_at_each_iter=True``).

    State (the pending fragments, the orphans, the number of batches seen) round-trips through
    :meth:`state_dict` / :meth:`load_state_dict`.
    """

    def __init__(
        self,
        *,
        keys: Sequence | None = None,
        done_key=("next", "done"),
        traj_key=("collector", "traj_ids"),
        mask_key=("collector", "mask"),
        step_count_key="step_count",
        first_batch_starts_episodes: bool = True,
    ) -> None:
        self.keys = None if keys is None else [check_key("keys", k) for k in keys]
        self.done_key = check_key("done_key", done_key)
        self.traj_key = check_key("traj_key", traj_key)
        self.mask_key = check_key("mask_key", mask_key)
        self.step_count_key = check_key("step_count_key", step_count_key)
        self.first_batch_starts_episodes = check_bool("first_batch_starts_episodes", first_batch_starts_episodes)
        self.batches_seen = 0
        self.num_dropped = 0  # steps dropped: fragments of episodes whose start was not seen
        self.rows_are_episodes = False
        self._pending: dict = {}  # key -> (fragment [L], next expected step count or None)
        self._orphans: set = set()

    @property
    def num_pending(self) -> int:
        """How many incomplete episodes wait for their next fragment."""
        return len(self._pending)

    # -- one batch -------------------------------------------------------------------
    def _kind(self, key, top: bool, sc: torch.Tensor | None) -> str:
        if sc is not None:
            count = int(sc)
            if count == 0:
                return _START
            pending = self._pending.get(key)
            if top and pending is not None and pending[1] in (None, count):
                return _CONTINUED
            return _ORPHAN
        if not top:
            return _START
        if key in self._pending:
            return _CONTINUED
        if key in self._orphans:
            return _ORPHAN
        return _START if (self.batches_seen > 0 or self.first_batch_starts_episodes) else _ORPHAN

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        """The episodes that complete in ``batch``, padded to ``[n_episodes, T_max]``."""
        if not isinstance(batch, TensorDictBase) or batch.batch_dims < 1:
            raise ValueError("expected a TensorDict with a time dimension (batch_size [..., T])")
        length = batch.batch_size[-1]
        rows = batch.batch_size.numel() // max(length, 1) if length else 0
        done = _flat(batch, self.done_key, rows, length)
        if done is None:
            raise KeyError(f"done_key {self.done_key!r} not found in the batch")
        done = done.to(torch.bool).cpu()
        mask = _flat(batch, self.mask_key, rows, length)
        mask = torch.ones_like(done) if mask is None else mask.to(torch.bool).cpu()
        tids, counts = (_flat(batch, k, rows, length) for k in (self.traj_key, self.step_count_key))
        tids = None if tids is None else tids.cpu()
        counts = None if counts is None else counts.cpu()
        data = batch if self.keys is None else batch.select(*self.keys, strict=False)
        data = data.reshape(rows, length)

        emitted, pending, orphans = [], {}, set()
        simple = batch.batch_dims == 2  # each row one whole episode from t = 0 (the legacy layout)
        for r in range(rows):
            idx = mask[r].nonzero().squeeze(-1)
            if idx.numel() == 0:
                simple = False
                continue
            d = done[r, idx]
            new = torch.zeros(idx.numel(), dtype=torch.bool)
            new[0] = True
            new[1:] = d[:-1]
            if tids is not None:
                new[1:] |= tids[r, idx[1:]] != tids[r, idx[:-1]]
            starts = new.nonzero().squeeze(-1).tolist()
            for n_seg, (s, e) in enumerate(zip(starts, starts[1:] + [idx.numel()])):
                steps = idx[s:e]
                key = int(tids[r, steps[0]]) if tids is not None else ("row", r)
                sc = None if counts is None else counts[r, steps[0]]
                kind = self._kind(key, n_seg == 0, sc)
                complete = bool(d[e - 1])
                if n_seg == 0:
                    simple = simple and kind == _START and int(steps[0]) == 0 and complete
                elif complete and kind != _ORPHAN:
                    simple = False  # a second episode completes in the row
                if kind == _ORPHAN:
                    self.num_dropped += steps.numel()
                    if not complete:
                        orphans.add(key)
                    continue
                fragment = data[r][steps]
                if kind == _CONTINUED:
                    fragment = torch.cat([self._pending.pop(key)[0], fragment], 0)
                if complete:
                    emitted.append(fragment)
                else:
                    nxt = None if counts is None else int(counts[r, steps[-1]]) + 1
                    pending[key] = (fragment, nxt)
        # every pending episode that its env did not continue is lost
        for fragment, _ in self._pending.values():
            self.num_dropped += fragment.numel()
        self._pending, self._orphans = pending, orphans
        self.batches_seen += 1
        self.rows_are_episodes = bool(simple and rows > 0)
        return self._pad(emitted, data)

    def _pad(self, episodes: list, data: TensorDictBase) -> TensorDictBase:
        if not episodes:
            return data[:0, :0].clone()
        longest = max(ep.numel() for ep in episodes)
        out = torch.stack([pad(ep, [0, longest - ep.numel()]) for ep in episodes], 0)
        lengths = torch.tensor([ep.numel() for ep in episodes])
        out.set(self.mask_key, (torch.arange(longest) < lengths.unsqueeze(-1)).to(out.device))
        return out

    # -- checkpointing ---------------------------------------------------------------
    def state_dict(self) -> dict:
        """Pending fragments (TensorDicts with their batch size), orphans and counters."""
        return {
            "batches_seen": self.batches_seen,
            "num_dropped": self.num_dropped,
            "pending": [
                {"key": _encode_key(k), "fragment": f, "batch_size": list(f.batch_size), "next_count": n}
                for k, (f, n) in self._pending.items()
            ],
            "orphans": [_encode_key(k) for k in self._orphans],
        }

    def load_state_dict(self, state_dict: dict) -> None:
        """Restore :meth:`state_dict` (fragments may come back as plain nested dicts)."""
        self.batches_seen = int(state_dict["batches_seen"])
        self.num_dropped = int(state_dict["num_dropped"])
        self._pending = {}
        for item in state_dict["pending"]:
            frag = item["fragment"]
            if not isinstance(frag, TensorDictBase):
                frag = TensorDict(frag, batch_size=[int(s) for s in item["batch_size"]])
            nxt = item["next_count"]
            self._pending[_decode_key(item["key"])] = (frag, None if nxt is None else int(nxt))
        self._orphans = {_decode_key(k) for k in state_dict["orphans"]}
