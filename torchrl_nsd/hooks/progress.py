"""A progress bar that counts learning iterations (TorchRL's Trainer bar counts frames)."""
from __future__ import annotations

from torchrl.trainers import TrainerHookBase

__all__ = ["IterationProgressBar"]


class IterationProgressBar(TrainerHookBase):
    """tqdm over learning iterations, showing the mean return and NSD-RL's m_i and alarms.

    Registered at ``"post_steps_log"`` (one tick per collected batch); it reads the last row of
    an :class:`~torchrl_nsd.hooks.IterationRecorder` and closes at the trainer's ``"shutdown"``.

    Examples:
        >>> from torchrl_nsd import make_nsd_trainer
        >>> trainer, hooks = make_nsd_trainer(iterations=2, num_envs=4, horizon=10, progress_bar=False)
        >>> bar = IterationProgressBar(total=2, recorder=hooks["recorder"], disable=True)
        >>> bar.register(trainer)
        >>> trainer.train()
        >>> bar.n
        2
    """

    def __init__(self, total: int, recorder=None, *, desc: str = "NSD-RL", disable: bool = False) -> None:
        from tqdm.auto import tqdm

        self.recorder = recorder
        self.bar = tqdm(total=int(total), desc=desc, unit="it", disable=disable)
        self.n = 0

    def __call__(self, *args, **kwargs) -> None:
        self.n += 1
        self.bar.update(1)
        row = self.recorder.rows[-1] if self.recorder is not None and self.recorder.rows else None
        if row is not None:
            post = {"return": f"{row['mean_return']:.1f}"}
            if "m" in row:
                post["m"] = row["m"]
            self.bar.set_postfix(post, refresh=False)

    def close(self, *args, **kwargs) -> None:
        self.bar.close()

    def register(self, trainer, name: str = "iteration_progress") -> None:
        trainer.register_op("post_steps_log", self)
        trainer.register_op("shutdown", self.close)

    def state_dict(self) -> dict:
        return {"n": self.n}

    def load_state_dict(self, state_dict: dict) -> None:
        self.n = int(state_dict["n"])
        self.bar.n = self.n
