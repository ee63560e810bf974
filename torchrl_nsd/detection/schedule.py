"""Algorithm 1's schedule (PG-NSD-RL, lines 5–20) as one torch-only object.

:class:`NSDSchedule` decides, iteration by iteration, what NSD-RL does with the batch ``D_i``:
nothing (not armed), store ``(D_i, θ_i)`` (line 6), or test ``D_i`` against the stored
``D_{i−k}`` (lines 9–10) and feed the outcome to the :class:`~torchrl_nsd.detection.WindowedCUSUM`
(Eq. 25–26); on an alarm it records the detection, drops every stored batch and asks its
adaptation to act (line 18), and it re-arms after ``rearm_after`` iterations (line 17) or,
with ``activation="auto"``, once the mean return has converged again.

It owns the stored payloads (whatever the engine passes to :meth:`store`: TensorDicts for the
TorchRL hook, per-seed tensors for the seed-batched engine), so no engine keeps a buffer of its
own. The change test itself is the engine's: the two-phase API is

.. code-block:: python

    record = schedule.begin_iteration(mean_return)       # arms if due; record["role"]
    if record["role"] == "store":
        schedule.store(payload)
    elif record["role"] == "test":
        result = my_test(payload, schedule.reference())  # a ChangeTestResult
    record = schedule.end_iteration(record, result)      # CUSUM, alarm, adaptation

Examples:
    >>> from types import SimpleNamespace
    >>> s = NSDSchedule(window=2, threshold=2, activation=1)
    >>> roles = []
    >>> for i in range(8):
    ...     rec = s.begin_iteration(mean_return=-100.0)
    ...     roles.append(rec["role"])
    ...     if rec["role"] == "store":
    ...         s.store(f"D_{i}")
    ...     result = SimpleNamespace(reject=True, ess_new=50.0, ess_old=50.0) if rec["role"] == "test" else None
    ...     if rec["role"] == "test":
    ...         assert s.reference() == f"D_{i - 2}"
    ...     rec = s.end_iteration(rec, result)
    >>> roles
    ['idle', 'store', 'store', 'test', 'test', 'idle', 'idle', 'idle']
    >>> s.detections, s.num_stored
    ([4], 0)

    The fixed-reference variant (``reference="fixed"``, ī = 2, lag 1): the batch of ī − 1 is the
    reference of every test until the alarm; the other store-half batches are not kept.

    >>> f = NSDSchedule(window=2, threshold=2, activation=2, reference="fixed")
    >>> roles = []
    >>> for i in range(8):
    ...     rec = f.begin_iteration(mean_return=-100.0)
    ...     roles.append(rec["role"])
    ...     if rec["role"] == "store":
    ...         f.store(f"D_{i}")
    ...     if rec["role"] == "test":
    ...         assert f.reference() == "D_1"
    ...     rec = f.end_iteration(rec, SimpleNamespace(reject=True, ess_new=50.0, ess_old=50.0) if rec["role"] == "test" else None)
    >>> roles
    ['idle', 'store', 'idle', 'idle', 'test', 'test', 'idle', 'idle']
    >>> f.detections, f.num_stored
    ([5], 0)
"""
from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

import torch

from .._validation import REFERENCES, check_positive_int, check_positive_real, check_reference
from .cusum import WindowedCUSUM, threshold_for_arl0

__all__ = ["NSDSchedule", "MIN_EFFECTIVE_SAMPLE_SIZE", "REFERENCES"]

logger = logging.getLogger(__name__)

MIN_EFFECTIVE_SAMPLE_SIZE = 2.0
"""A change test whose effective sample size is below this carries no information (see
:meth:`NSDSchedule.end_iteration`)."""


class NSDSchedule:
    """Algorithm 1's schedule: arming, windows, CUSUM, alarm, adaptation trigger, re-arming.

    Args:
        window: k, the distance between compared iterations (windows are 2k long).
        threshold: CUSUM threshold K (alarm when m_i ≥ K, Eq. 26); default 3 (the paper's).
        target_arl0: instead of ``threshold``, the smallest K whose ARL0 (Eq. 27, in tests)
            reaches this at level ``alpha``.
        alpha: the level of each test (only used with ``target_arl0``).
        activation: iteration ī at which detection starts, or ``"auto"``: once the mean
            return has converged (``convergence_window``, ``convergence_rtol``).
        rearm_after: iterations of adaptation after an alarm before re-arming (line 17).
        convergence_window: iterations compared by the ``"auto"`` rule.
        convergence_rtol: the mean return of the last ``convergence_window / 2`` iterations
            must be within this relative distance of the previous half.
        on_arm: callables ``f(iteration)`` run when the schedule arms (e.g. set the regime
            learning rate).
        on_alarm: callables ``f(iteration)`` run after an alarm (the adaptation, line 18).
        reference: ``"previous"`` (default: NSD-RL, ``D_i`` against ``D_{i−k}``) or ``"fixed"``:
            every test-half batch against **one** reference batch per arming (below).
        reference_lag: with ``reference="fixed"``, the first reference is the batch of
            ī − ``reference_lag`` (default 1: the last batch before arming, so a change at ī + 0
            is seen; 0: the batch of ī). Only for ``"fixed"``.

    The fixed reference. NSD-RL's pairs ``(D_{i−k}, D_i)`` are both post-change when a step
    happens at ī + 0 (the first store iteration): it is never seen. With ``reference="fixed"``
    the windows, CUSUM, alarm and re-arming are the same, but the roles mean:

    * ``"store"`` only at the batches that become the reference: at the first arming, when
      ``activation`` is an int and ī − lag ≥ 0, iteration ī − lag — *before* arming, while the
      phase is still ``"warmup"`` (no ``on_arm`` has run yet); otherwise (``activation="auto"``,
      ī − lag < 0, and after every alarm) the first store-half iteration of the arming;
    * ``"idle"`` at the other store-half iterations (nothing to snapshot; the record says
      ``half="store"``), and at a test-half iteration with no reference held (the engine did not
      store it): nothing enters the CUSUM (``half="test"``);
    * ``"test"`` at every test-half iteration while a reference is held: :meth:`reference`
      returns it without removing it; an alarm drops it.

    Its tests share one reference batch, so they are not independent and Eq. 27's ARL0 does not
    hold for them; the reference must also stay comparable (π_μ's importance weights over
    θ_ref → θ_i, fine at the regime learning rate).

    Degenerate tests: a test whose effective sample size (of either batch) is below
    :data:`MIN_EFFECTIVE_SAMPLE_SIZE` cannot tell a change from noise (the importance
    weights sit on one trajectory). It is logged with a warning and does **not** enter the
    CUSUM (counting it as "no change" would pull m down); the record says ``degenerate=True``.
    """

    def __init__(
        self,
        *,
        window: int = 10,
        threshold: int | None = None,
        target_arl0: float | None = None,
        alpha: float = 0.05,
        activation: int | str = 0,
        rearm_after: int = 50,
        convergence_window: int = 20,
        convergence_rtol: float = 0.05,
        on_arm: list[Callable[[int], Any]] | tuple = (),
        on_alarm: list[Callable[[int], Any]] | tuple = (),
        reference: str = "previous",
        reference_lag: int = 1,
    ) -> None:
        window = check_positive_int("window", window, minimum=2)
        self.reference_mode, self.reference_lag = check_reference(reference, reference_lag)
        if threshold is not None and target_arl0 is not None:
            raise ValueError("give either threshold or target_arl0, not both")
        if target_arl0 is not None:
            threshold = threshold_for_arl0(check_positive_real("target_arl0", target_arl0), alpha)
        threshold = check_positive_int("threshold", 3 if threshold is None else threshold)
        if activation != "auto":
            activation = check_positive_int("activation", activation, minimum=0)
        for name, cbs in (("on_arm", on_arm), ("on_alarm", on_alarm)):
            if isinstance(cbs, str) or not all(callable(cb) for cb in cbs):
                raise ValueError(f"{name} must be a list of callables, got {cbs!r}")
        self.activation = activation
        self.rearm_after = check_positive_int("rearm_after", rearm_after)
        self.convergence_window = check_positive_int("convergence_window", convergence_window, minimum=2)
        self.convergence_rtol = check_positive_real("convergence_rtol", convergence_rtol)
        self.on_arm, self.on_alarm = list(on_arm), list(on_alarm)
        self.cusum = WindowedCUSUM(window, threshold)
        self.iteration = 0
        self.detections: list[int] = []
        self.history: list[dict] = []
        self.returns: list[float] = []
        self.armed_once = False
        self._stored: dict[int, Any] = {}

    @property
    def window(self) -> int:
        return self.cusum.window

    @property
    def threshold(self) -> int:
        return self.cusum.threshold

    @property
    def armed(self) -> bool:
        return self.cusum.active

    @property
    def phase(self) -> str:
        """``"warmup"`` (never armed), ``"armed"`` or ``"adapting"`` (after an alarm)."""
        return "armed" if self.cusum.active else ("adapting" if self.armed_once else "warmup")

    @property
    def num_stored(self) -> int:
        """How many batches the schedule holds (at most k, 1 with ``reference="fixed"``; 0 after an alarm)."""
        return len(self._stored)

    @property
    def stored_iterations(self) -> list[int]:
        return sorted(self._stored)

    # -- arming ----------------------------------------------------------------------
    def _converged(self) -> bool:
        w = self.convergence_window
        if len(self.returns) < w:
            return False
        recent = torch.tensor(self.returns[-w:], dtype=torch.float64, device="cpu")
        first, second = recent[: w // 2].mean(), recent[w // 2 :].mean()
        return bool((second - first).abs() <= self.convergence_rtol * first.abs().clamp_min(1e-12))

    def _arm(self, i: int) -> None:
        self.cusum.activate(i)
        if self.reference_mode == "previous":  # a fixed reference may predate the arming
            self._stored.clear()
        self.armed_once = True
        logger.info("NSD-RL armed at iteration %d", i)
        for cb in self.on_arm:
            cb(i)

    def _maybe_arm(self, i: int) -> None:
        if self.cusum.active:
            return
        last = self.detections[-1] if self.detections else None
        if self.activation == "auto":
            if (last is None or i - last >= self.rearm_after // 2) and self._converged():
                self._arm(i)
        elif last is None:
            if i >= self.activation and not self.armed_once:
                self._arm(i)
        elif i - last >= self.rearm_after:
            self._arm(i)

    # -- the two phases --------------------------------------------------------------
    def begin_iteration(self, mean_return: float | None) -> dict:
        """Record the batch's mean return, arm if due, and say what to do with the batch.

        ``mean_return=None``: the batch has no complete episode, hence no mean return (the
        ``"auto"`` activation rule only sees real means).

        Returns:
            The iteration's record so far: ``iteration``, ``role`` (``"idle"``, ``"store"``
            or ``"test"``) and ``mean_return``.
        """
        if mean_return is not None and not math.isfinite(mean_return := float(mean_return)):
            raise ValueError(
                f"NSD-RL iteration {self.iteration}: the mean return is {mean_return} (NaN or inf "
                "rewards in valid steps?); the change test needs finite rewards"
            )
        i = self.iteration
        if mean_return is not None:
            self.returns.append(mean_return)
        self._maybe_arm(i)
        record = {"iteration": i, "role": self._role(i), "mean_return": math.nan if mean_return is None else mean_return}
        if self.reference_mode == "fixed":
            record["half"] = self.cusum.role(i)
        return record

    def _role(self, i: int) -> str:
        """What the engine does with batch ``i``: the CUSUM's half, or with ``"fixed"`` the rules above."""
        half = self.cusum.role(i)
        if self.reference_mode == "previous":
            return half
        if half == "idle":  # the pre-arming reference of ī − lag
            pre = (not self.armed_once and isinstance(self.activation, int) and self.reference_lag > 0
                   and i == self.activation - self.reference_lag and not self._stored)
            return "store" if pre else "idle"
        if half == "store":
            return "idle" if self._stored else "store"
        return "test" if self._stored else "idle"

    def store(self, payload: Any) -> None:
        """Line 6: keep ``payload`` (the batch and parameters of this iteration) for its test."""
        i = self.iteration
        if (role := self._role(i)) != "store":
            raise RuntimeError(f"iteration {i} is not a store iteration (role {role!r})")
        self._stored[i] = payload

    def reference(self) -> Any:
        """Lines 9–10: the payload stored at ``i − k`` for the test at this iteration (removed).

        With ``reference="fixed"``: the arming's reference payload, kept for the next tests.
        """
        if self.reference_mode == "fixed":
            if self._role(self.iteration) != "test":
                raise RuntimeError(f"iteration {self.iteration} is not a test iteration with a reference")
            return next(iter(self._stored.values()))
        ref = self.cusum.reference_iteration(self.iteration)
        if ref not in self._stored:
            raise RuntimeError(f"no stored batch for iteration {ref}")
        return self._stored.pop(ref)

    def end_iteration(self, record: dict, result=None, *, skipped: str | None = None) -> dict:
        """Feed the test ``result`` (role ``"test"``) to the CUSUM; on an alarm, adapt.

        Args:
            record: the dict :meth:`begin_iteration` returned.
            result: the change test's outcome (a
                :class:`~torchrl_nsd.detection.ChangeTestResult`, or anything with ``reject``,
                ``ess_new`` and ``ess_old``); required at test iterations unless ``skipped``.
            skipped: why the engine could not test at this test iteration (e.g. too few
                complete episodes); the test is recorded as ``degenerate`` and ``skipped`` and
                left out of the CUSUM, like a degenerate one (the engine warns).

        Returns:
            The completed record: ``m``, ``alarm``, and at test iterations ``pvalue``,
            ``statistic``, ``reject``, ``ess``, ``degenerate`` (and the estimates).
        """
        i = record["iteration"]
        if i != self.iteration:
            raise RuntimeError(f"end_iteration for iteration {i}, but the schedule is at {self.iteration}")
        alarm = False
        if record["role"] == "test" and skipped is not None:
            record.update(degenerate=True, skipped=str(skipped))
        elif record["role"] == "test":
            if result is None:
                raise ValueError(f"iteration {i} is a test iteration: end_iteration needs its change-test result")
            ess = min(float(result.ess_new), float(result.ess_old))
            degenerate = not ess >= MIN_EFFECTIVE_SAMPLE_SIZE
            record.update(reject=bool(result.reject), ess=ess, degenerate=degenerate)
            for key in ("pvalue", "statistic", "estimate_new", "estimate_old"):
                if hasattr(result, key):
                    record[key] = float(getattr(result, key))
            if degenerate:
                logger.warning(
                    "NSD-RL iteration %d: degenerate change test (effective sample size %.4g < %g): "
                    "too few episodes, or policies too far apart for importance sampling; the test "
                    "is left out of the CUSUM", i, ess, MIN_EFFECTIVE_SAMPLE_SIZE,
                )
            else:
                alarm = self.cusum.update(i, result.reject)  # Eq. 25–26
            if alarm:  # lines 16–18
                self.detections.append(i)
                self._stored.clear()
                logger.info("NSD-RL: change detected at iteration %d", i)
                for cb in self.on_alarm:
                    cb(i)
        record.update(m=self.cusum.statistic, alarm=alarm)
        self.history.append(record)
        self.iteration += 1
        return record

    # -- checkpointing ---------------------------------------------------------------
    def state_dict(self, store_fn: Callable[[Any], Any] = lambda p: p) -> dict:
        """Plain state; ``store_fn`` turns each stored payload into something checkpointable."""
        state = {
            "iteration": self.iteration,
            "cusum": self.cusum.state_dict(),
            "detections": list(self.detections),
            "history": [dict(r) for r in self.history],
            "returns": list(self.returns),
            "armed_once": self.armed_once,
            "stored": {int(k): store_fn(v) for k, v in self._stored.items()},
        }
        if self.reference_mode == "fixed":  # absent for "previous": its checkpoints are as before
            state["reference"] = {"mode": "fixed", "lag": self.reference_lag}
        return state

    def load_state_dict(self, state_dict: dict, load_fn: Callable[[Any], Any] = lambda p: p) -> None:
        """Restore :meth:`state_dict`; ``load_fn`` rebuilds each stored payload."""
        saved = state_dict.get("reference", {"mode": "previous", "lag": 1})
        if (saved["mode"], int(saved["lag"])) != (self.reference_mode, self.reference_lag):
            raise ValueError(
                f"the state dict is of reference={saved['mode']!r}, reference_lag={saved['lag']!r}; this schedule "
                f"has reference={self.reference_mode!r}, reference_lag={self.reference_lag!r}"
            )
        self.iteration = int(state_dict["iteration"])
        self.cusum.load_state_dict(state_dict["cusum"])
        self.detections = [int(d) for d in state_dict["detections"]]
        self.history = [dict(r) for r in state_dict["history"]]
        self.returns = [float(r) for r in state_dict["returns"]]
        self.armed_once = bool(state_dict["armed_once"])
        self._stored = {int(k): load_fn(v) for k, v in state_dict["stored"].items()}
