"""Work-arounds for the pinned torchrl (0.14.1) that a user of this package would otherwise meet.

Applied once, when ``torchrl_nsd`` is imported.

**A script that never exits** (issue 18, item 10). torchrl's multi-process collectors give any
``nn.Module`` policy a ``SharedMemWeightSyncScheme``; ``collector.shutdown()`` stops the workers
but leaves the scheme alive. When the collector is a module global (the usual
``if __name__ == "__main__":`` script), the scheme is garbage-collected while the interpreter
finalises, and ``WeightSyncScheme.__del__`` -> ``SharedMemWeightSyncScheme.shutdown`` puts a
"stop" on each worker's ``multiprocessing.Queue``. A queue that was never written to starts its
feeder thread on that first ``put``; a thread started during finalisation never runs, and
``Thread.start`` waits for it forever on Python 3.11 (CPython issue #87950; 3.12 raises instead).
Whether a script hangs depends only on whether the scheme is still collectable then (a
``GymEnv`` alive in the main process happens to keep it from ever being finalised), not on the
env or the policy: a plain ``TensorDictModule(nn.Linear(3, 1), ...)`` on ``GymEnv("Pendulum-v1")``
hangs the same way.

The guard below skips that ``__del__`` while the interpreter finalises. Nothing is lost: the
workers have exited by then (``collector.shutdown()``, or multiprocessing's own exit handler),
so no one reads the "stop", and the operating system reclaims the queues' pipes with the process.
Outside finalisation ``__del__`` runs unchanged.
"""
from __future__ import annotations

import functools
import sys

__all__: list[str] = []


def _skip_while_finalizing(finalizer):
    """``finalizer`` (a ``__del__``) that does nothing once ``sys.is_finalizing()``."""

    @functools.wraps(finalizer)
    def __del__(self):
        if sys.is_finalizing():  # a thread started now never runs: Thread.start would wait forever
            return
        finalizer(self)

    return __del__


def guard_weight_sync_finalizer() -> bool:
    """Guards torchrl's ``WeightSyncScheme.__del__`` against interpreter finalisation (once).

    Returns whether ``WeightSyncScheme.__del__`` is guarded (``False`` where this torchrl has no
    such finalizer).

    Examples:
        >>> from torchrl.weight_update.weight_sync_schemes import WeightSyncScheme
        >>> guard_weight_sync_finalizer()  # done at import already; calling again changes nothing
        True
        >>> WeightSyncScheme.__del__.__wrapped__.__qualname__
        'WeightSyncScheme.__del__'
    """
    try:
        from torchrl.weight_update.weight_sync_schemes import WeightSyncScheme
    except ImportError:  # a torchrl without weight-sync schemes
        return False
    finalizer = WeightSyncScheme.__dict__.get("__del__")
    if finalizer is None:
        return False
    if not hasattr(finalizer, "__wrapped__"):
        WeightSyncScheme.__del__ = _skip_while_finalizing(finalizer)
    return True
