"""A hook that records one row per learning iteration (return, drift, detector state)."""
from __future__ import annotations

import csv
from pathlib import Path

from tensordict import TensorDictBase
from torchrl.trainers import TrainerHookBase

from .._trajectories import batch_mean_return

__all__ = ["IterationRecorder"]


class IterationRecorder(TrainerHookBase):
    """Record the mean undiscounted return (and the ground-truth drift) of every batch.

    Registered at ``"pre_steps_log"``: the row of iteration i describes the batch
    collected by π_{θ_i}. The return is Σ_t r_t over the first episode of each row of the
    ``[N, T]`` batch, averaged over the N trajectories.

    Args:
        reward_key: reward entry of the batch.
        done_key: done entry (marks the end of each row's first episode).
        drift_key: ground-truth drift written by :class:`~torchrl_nsd.envs.DriftTransform`
            (recorded when present).
        detector: an optional :class:`NonStationarityDetector` whose per-iteration record
            (m_i, p-value, alarm) is merged into each row.
    """

    def __init__(self, reward_key=("next", "reward"), done_key=("next", "done"), drift_key="drift", detector=None):
        self.reward_key = reward_key
        self.done_key = done_key
        self.drift_key = drift_key
        self.detector = detector
        self.rows: list[dict] = []

    def __call__(self, batch: TensorDictBase) -> dict:
        rec = self.detector.history[-1] if self.detector is not None and self.detector.history else None
        if rec is not None and rec.iteration == len(self.rows):
            ret = rec.mean_return  # over the detector's complete episodes, in any batch layout (nan: none)
        else:
            ret = batch_mean_return(batch, self.reward_key, self.done_key)
        row = {"iteration": len(self.rows), "mean_return": ret}
        drift = batch.get(self.drift_key, None)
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
