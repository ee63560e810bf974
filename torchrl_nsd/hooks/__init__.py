"""TorchRL trainer hooks: NSD-RL's detector (Algorithm 1), Page–Hinkley/ADWIN's, betting on a probe's, the per-iteration recorder, the RNG checkpoint."""
from __future__ import annotations

from .conformal import ConformalChangeDetector
from .detector import NonStationarityDetector
from .progress import IterationProgressBar
from .recorder import IterationRecorder
from .rng import RNGStateHook
from .streaming import StreamingChangeDetector

__all__ = ["ConformalChangeDetector", "IterationProgressBar", "IterationRecorder", "NonStationarityDetector", "RNGStateHook", "StreamingChangeDetector"]
