"""Trainer hooks and the factory composing a PG-NSD-RL TorchRL Trainer."""
from .detector import NonStationarityDetector, reset_adam
from .factory import TrainerConfig, attach_nsd, make_env, make_policy, make_trainer
from .recorder import IterationRecorder
from .rng import RNGStateHook
from .vectorized import SeedBatchedRunner

__all__ = [
    "NonStationarityDetector",
    "reset_adam",
    "IterationRecorder",
    "RNGStateHook",
    "SeedBatchedRunner",
    "TrainerConfig",
    "attach_nsd",
    "make_env",
    "make_policy",
    "make_trainer",
]
