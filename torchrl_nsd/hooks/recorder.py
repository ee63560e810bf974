"""A hook that records one row per learning iteration (return, drift, detector state)."""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.trainers import TrainerHookBase

from .._keys import KeyedMixin
from .._trajectories import batch_mean_return

__all__ = ["IterationRecorder"]


class IterationRecorder(KeyedMixin, TrainerHookBase):
    """Record the mean undiscounted return (and the ground-truth drift) of every batch.

    Registered at ``"pre_steps_log"``: the row of iteration i describes the batch
    collected by π_{θ_i}. The return is Σ_t r_t over the first episode of each row of the
    ``[N, T]`` batch, averaged over the N trajectories. The entries it reads are renamed with
    :meth:`set_keys`, as in TorchRL's losses (see :class:`_AcceptedKeys`).

    Args:
        reward_key, done_key, drift_key: full nested keys, kept for compatibility:
            ``reward_key=("next", "r")`` is ``set_keys(reward="r")``. ``None`` (the default)
            keeps :class:`_AcceptedKeys`'s.
        detector: an optional :class:`NonStationarityDetector` whose per-iteration record
            (m_i, p-value, alarm) is merged into each row.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys, set with ``set_keys(name=key)``.

        Attributes:
            reward (NestedKey): leaf name of the reward, read under ``"next"``. Defaults to ``"reward"``.
            done (NestedKey): leaf name of the done flags (the end of each row's first episode),
                read under ``"next"``. Defaults to ``"done"``.
            mask (NestedKey): optional validity mask. Defaults to ``("collector", "mask")``.
            drift (NestedKey): ground-truth drift written by :class:`~torchrl_nsd.envs.DriftTransform`
                (recorded when present). Defaults to ``"drift"``.
        """

        reward: NestedKey = "reward"
        done: NestedKey = "done"
        mask: NestedKey = ("collector", "mask")
        drift: NestedKey = "drift"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    _next_keys = frozenset({"reward", "done"})

    def __init__(self, reward_key=None, done_key=None, drift_key=None, detector=None):
        self._set_full_keys(reward=reward_key, done=done_key, drift=drift_key)
        self.detector = detector
        self.rows: list[dict] = []

    def __call__(self, batch: TensorDictBase) -> dict:
        rec = self.detector.history[-1] if self.detector is not None and self.detector.history else None
        if rec is not None and rec.iteration == len(self.rows):
            ret = rec.mean_return  # over the detector's complete episodes, in any batch layout (nan: none)
        else:
            ret = batch_mean_return(batch, self.key("reward"), self.key("done"), self.key("mask"))
        row = {"iteration": len(self.rows), "mean_return": ret}
        drift = batch.get(self.key("drift"), None)
        if drift is not None:
            row["drift"] = float(drift.reshape(-1)[0])
        if rec is not None:
            for key in ("role", "m", "pvalue", "statistic", "reject", "ess", "alarm", "lr"):
                if getattr(rec, key) is not None:  # the fields that apply (a ScheduleRecord has them all)
                    row[key] = getattr(rec, key)
        self.rows.append(row)
        return {"mean_return": ret, "log_pbar": True}

    def register(self, trainer, name: str = "iteration_recorder") -> None:
        trainer.register_op("pre_steps_log", self)
        trainer.register_module(name, self)

    def to_csv(self, path) -> Path:
        """Write the rows to ``path`` (CSV with a header)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fields: list[str] = []
        for row in self.rows:
            fields += [k for k in row if k not in fields]
        with path.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=fields)
            writer.writeheader()
            writer.writerows(self.rows)
        return path

    def state_dict(self) -> dict:
        return {"rows": [dict(r) for r in self.rows]}

    def load_state_dict(self, state_dict: dict) -> None:
        self.rows = [dict(r) for r in state_dict["rows"]]
