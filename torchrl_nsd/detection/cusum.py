"""Windowed CUSUM change detector of NSD-RL and its run-length formulas (paper Section 5).

The figure of merit ``m_i = max(0, m_{i-1} + Te_i)`` (Eq. 25) accumulates the
outcomes ``Te = ±1`` of the bootstrap test (Eq. 10); a change is signalled when
``m_i >= K`` (Eq. 26). With independent tests of size ``a`` the statistic is the
reflected random walk on ``{0, ..., K}`` of Eq. 27:

* from ``j`` it moves to ``j + 1`` with probability ``a`` and to ``max(0, j - 1)``
  with probability ``1 - a``;
* the expected number of steps from ``j`` to ``j + 1`` is
  ``T_j = (1/a) * sum_{i <= j} r^i`` with ``r = (1 - a) / a``;
* the expected number of tests until ``m`` first reaches ``K`` from 0 is
  ``E[N_K] = sum_{j < K} T_j``.

With ``a = alpha`` this is the in-control average run length :func:`arl0`; with
``a = power`` it is the detection delay :func:`expected_delay`. The paper's
``u (I - P_alpha)^{-1} 1`` (Eq. 27) also counts the visit to the absorbing alarm
state, so it equals ``E[N_K] + 1`` (``count_alarm_step=True``).
"""
from __future__ import annotations

import math
from numbers import Integral, Real

from torchrl_nsd._validation import check_positive_int, check_positive_real, check_probability

__all__ = ["WindowedCUSUM", "arl0", "expected_delay", "threshold_for_arl0"]

_ROLES = ("idle", "store", "test")

#: Largest threshold :func:`threshold_for_arl0` searches (reached only for ``alpha >= 0.5``).
MAX_THRESHOLD = 100_000


def _expected_tests_to_level(threshold: int, a: float) -> float:
    """``E[N_K] = sum_{j<K} (1/a) sum_{i<=j} r^i`` for the reflected ±1 walk (Eq. 27)."""
    if a == 1.0:
        return float(threshold)
    # T_j = (1/a) sum_{i<=j} r^i obeys T_0 = 1/a, T_j = (1 + (1 - a) T_{j-1}) / a; this form
    # avoids the rounding of r = (1 - a)/a (arl0(3, 0.05) is exactly 8040.0).
    step = 0.0  # T_j
    total = 0.0
    for _ in range(threshold):
        step = (1.0 + (1.0 - a) * step) / a
        total += step
        if total == math.inf:  # a < 0.5: T_j grows geometrically and overflows within ~1e4 terms
            break
    return total


def _check_threshold(threshold) -> int:
    threshold = check_positive_int("threshold", threshold)
    if threshold > MAX_THRESHOLD:  # the run-length formulas loop over the K levels
        raise ValueError(f"threshold must be at most {MAX_THRESHOLD}, got {threshold!r}")
    return threshold


def arl0(threshold: int, alpha: float, *, count_alarm_step: bool = False) -> float:
    """Expected number of tests until a false alarm (``m >= K``, Eq. 26), from ``m = 0``.

    Assumes independent tests of size ``alpha`` (the windows of :class:`WindowedCUSUM`
    guarantee this). Closed form: ``sum_{j<K} (1/alpha) sum_{i<=j} r^i`` with
    ``r = (1 - alpha)/alpha``. The paper's Eq. 27, ``u (I - P_alpha)^{-1} 1``, counts the
    alarm state as one more step and equals this value ``+ 1``.

    Args:
        threshold: change-detection threshold ``1 <= K <= MAX_THRESHOLD``.
        alpha: size (type I error) of each test, in ``(0, 1)``.
        count_alarm_step: if True, return the paper's convention of Eq. 27 (``+ 1``).

    Returns:
        The average run length under H0 (``inf`` if it overflows a float).

    >>> arl0(3, 0.05)
    8040.0
    >>> arl0(3, 0.05, count_alarm_step=True)
    8041.0
    """
    threshold = _check_threshold(threshold)
    alpha = check_probability("alpha", alpha)
    if not isinstance(count_alarm_step, bool):
        raise ValueError(f"count_alarm_step must be a bool, got {count_alarm_step!r}")
    value = _expected_tests_to_level(threshold, alpha)
    return value + 1.0 if count_alarm_step else value


def threshold_for_arl0(target: float, alpha: float, *, count_alarm_step: bool = False) -> int:
    """Smallest threshold ``K`` whose :func:`arl0` is at least ``target``.

    Runs in ``O(K)``: ``K = O(log target)`` for ``alpha < 0.5``; for the (unusual) sizes
    ``alpha >= 0.5`` the run length grows only polynomially (``alpha = 0.5``) or linearly
    (``alpha > 0.5``) in ``K``, so a huge target needs a huge ``K``: a :class:`ValueError`
    is raised when the answer would exceed :data:`MAX_THRESHOLD`.

    Args:
        target: desired average run length under H0 (expected tests to a false alarm), > 0.
        alpha: size of each test, in ``(0, 1)``.
        count_alarm_step: compare ``target`` with the paper's Eq. 27 value (``arl0 + 1``).

    Returns:
        The smallest integer ``K >= 1`` with ``arl0(K, alpha) >= target``.

    >>> threshold_for_arl0(8000, 0.05), threshold_for_arl0(8041, 0.05)
    (3, 4)
    """
    target = check_positive_real("target", target)
    alpha = check_probability("alpha", alpha)
    if not isinstance(count_alarm_step, bool):
        raise ValueError(f"count_alarm_step must be a bool, got {count_alarm_step!r}")
    offset = 1.0 if count_alarm_step else 0.0
    step, total, threshold = 0.0, 0.0, 0
    while threshold == 0 or total + offset < target:
        if threshold >= MAX_THRESHOLD:
            raise ValueError(
                f"an ARL0 of {target:g} tests needs a threshold above {MAX_THRESHOLD} at alpha={alpha:g}; "
                "lower alpha or the target"
            )
        step = (1.0 + (1.0 - alpha) * step) / alpha  # T_j, see _expected_tests_to_level
        total += step
        threshold += 1
    return threshold


def expected_delay(threshold: int, power: float) -> float:
    """Expected number of tests until an alarm from ``m = 0`` when each test rejects w.p. ``power``.

    The same chain as :func:`arl0` with ``a = power``: after a change, tests reject with
    probability ``power`` and the detection delay (in tests) is ``E[N_K]``. It is at
    least ``K`` (reached for ``power = 1``) and infinite for ``power = 0``.

    Args:
        threshold: change-detection threshold ``1 <= K <= MAX_THRESHOLD``.
        power: probability that one test rejects, in ``[0, 1]``.

    Returns:
        The expected number of tests to the alarm (``inf`` for ``power = 0``).

    >>> expected_delay(3, 0.5), round(expected_delay(3, 0.8), 2), expected_delay(3, 1.0)
    (12.0, 4.45, 3.0)
    """
    threshold = _check_threshold(threshold)
    ok = isinstance(power, Real) and not isinstance(power, bool) and 0.0 <= float(power) <= 1.0
    if not ok:
        raise ValueError(f"power must be a number in the closed interval [0, 1], got {power!r}")
    power = float(power)
    if power == 0.0:
        return math.inf
    return _expected_tests_to_level(threshold, power)


def _check_iteration(value) -> int:
    return check_positive_int("iteration", value, minimum=0)


class WindowedCUSUM:
    """Streaming windowed CUSUM of NSD-RL (Algorithm 1, Eq. 25-26).

    After :meth:`activate` at iteration ``ī``, time is cut into windows of ``2k``
    iterations. In the window ``[ī, ī + 2k - 1]`` the iterations ``ī .. ī + k - 1`` are
    only stored (role ``"store"``), and each iteration ``i`` in ``ī + k .. ī + 2k - 1``
    is tested against the stored iteration ``i - k`` (role ``"test"``). No batch is used
    by two tests, so the tests are independent and :func:`arl0` applies. After the last
    test of a window ``ī += 2k``; the statistic ``m`` is carried across windows. If the
    caller skips iterations, roles are those of the window (``ī`` advanced by a multiple
    of ``2k``) containing the queried iteration, and :meth:`update` moves ``ī`` there
    (the caller must then hold the reference data). :meth:`role` and
    :meth:`reference_iteration` are pure queries and never change the state.

    Algorithm 1 of the paper writes ``i > ī`` and ``m_i > K``; this class stores from
    ``i = ī`` and raises the alarm at ``m_i >= K`` (Eq. 26 and the matrix of Eq. 27).
    After an alarm ``m = 0`` and the detector is inactive until :meth:`activate`.

    Args:
        window: distance ``k >= 1`` between the two tested iterations (window ``2k``).
        threshold: alarm threshold ``K >= 1`` (choose it with :func:`threshold_for_arl0`).

    >>> det = WindowedCUSUM(window=2, threshold=2)
    >>> det.activate(10)
    >>> [det.role(i) for i in range(9, 15)]
    ['idle', 'store', 'store', 'test', 'test', 'store']
    >>> det.reference_iteration(12)
    10
    >>> det.update(12, reject=True), det.update(13, reject=True), det.num_alarms
    (False, True, 1)
    """

    def __init__(self, window: int, threshold: int) -> None:
        self.window = check_positive_int("window", window)
        self.threshold = check_positive_int("threshold", threshold)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Return to the freshly constructed state (inactive, no alarms recorded)."""
        self.statistic: int = 0
        self.active: bool = False
        self.window_start: int | None = None
        self.num_alarms: int = 0
        self.last_alarm: int | None = None
        self._last_tested: int | None = None

    def activate(self, iteration: int) -> None:
        """Arm the detector: ``ī = iteration`` and ``m = 0`` (Eq. 25 with ``m_{ī+k-1} = 0``)."""
        iteration = _check_iteration(iteration)
        self.active = True
        self.window_start = iteration
        self.statistic = 0
        self._last_tested = None

    def _locate(self, iteration: int) -> tuple[int, int] | None:
        """Start and offset of the window containing ``iteration``, without changing state.

        The start is ``ī`` advanced by the multiple of ``2k`` that brings ``iteration``
        into ``[ī, ī + 2k)``; None when inactive or before ``ī``.
        """
        if not self.active or self.window_start is None or iteration < self.window_start:
            return None
        span = 2 * self.window
        offset = iteration - self.window_start
        start = self.window_start + span * (offset // span)
        return start, offset % span

    def role(self, iteration: int) -> str:
        """What the caller must do at ``iteration``: ``"idle"``, ``"store"`` or ``"test"``.

        Args:
            iteration: the current training iteration (``>= 0``).

        Returns:
            ``"idle"`` if inactive or before ``ī``; ``"store"`` for the first ``k``
            iterations of the current window; ``"test"`` for its last ``k``.
        """
        located = self._locate(_check_iteration(iteration))
        if located is None:
            return "idle"
        return "store" if located[1] < self.window else "test"

    def reference_iteration(self, iteration: int) -> int:
        """The stored iteration ``i - k`` that a test at ``iteration`` compares against.

        Args:
            iteration: an iteration whose role is ``"test"``.

        Returns:
            ``iteration - k``.
        """
        if self.role(iteration) != "test":
            raise ValueError(f"iteration {iteration} is not a test iteration of the current window")
        return iteration - self.window

    def update(self, iteration: int, reject: bool) -> bool:
        """Feed the outcome of the test at ``iteration``; return whether an alarm fired.

        ``Te = +1`` if ``reject`` else ``-1``; ``m = max(0, m + Te)`` (Eq. 25); alarm iff
        ``m >= K`` (Eq. 26), after which ``m = 0``, the alarm is recorded and the
        detector deactivates. Otherwise, at the last test of a window, ``ī += 2k``.

        Args:
            iteration: an iteration whose role is ``"test"``, later than any tested before.
            reject: whether the bootstrap test rejected H0 (a bool or 0-d bool tensor).

        Returns:
            True iff the change-detection alarm fired at this iteration.
        """
        iteration = _check_iteration(iteration)
        if self._last_tested is not None and iteration <= self._last_tested:
            raise ValueError(
                f"iteration {iteration} must be later than the last tested iteration "
                f"{self._last_tested}"
            )
        role = self.role(iteration)
        if role != "test":
            raise ValueError(
                f"update is only valid at a test iteration, but iteration {iteration} has role "
                f"{role!r}"
            )
        self.window_start, offset = self._locate(iteration)  # catch up over skipped windows
        te = 1 if bool(reject) else -1  # Eq. 10
        self.statistic = max(0, self.statistic + te)  # Eq. 25
        self._last_tested = iteration
        if self.statistic >= self.threshold:  # Eq. 26
            self.statistic = 0
            self.num_alarms += 1
            self.last_alarm = iteration
            self.active = False
            return True
        if offset == 2 * self.window - 1:
            self.window_start += 2 * self.window  # Algorithm 1, line 12
        return False

    # ----------------------------------------------------------- persistence
    def state_dict(self) -> dict:
        """Plain-Python snapshot of the detector, restored by :meth:`load_state_dict`.

        Returns:
            A dict of ints, bools and Nones.
        """
        return {
            "window": self.window,
            "threshold": self.threshold,
            "statistic": self.statistic,
            "active": self.active,
            "window_start": self.window_start,
            "num_alarms": self.num_alarms,
            "last_alarm": self.last_alarm,
            "last_tested": self._last_tested,
        }

    def load_state_dict(self, state_dict: dict) -> None:
        """Restore a snapshot taken by :meth:`state_dict` from a detector of the same config.

        Args:
            state_dict: the dict returned by :meth:`state_dict`.
        """
        if not isinstance(state_dict, dict):
            raise ValueError(f"state_dict must be a dict, got {type(state_dict).__name__}")
        missing = set(self.state_dict()) - set(state_dict)
        if missing:
            raise ValueError(f"state_dict is missing keys {sorted(missing)}")
        for key in ("window", "threshold"):
            if state_dict[key] != getattr(self, key):
                raise ValueError(
                    f"state_dict {key}={state_dict[key]!r} does not match this detector's "
                    f"{key}={getattr(self, key)!r}"
                )

        def optional_int(key: str):
            value = state_dict[key]
            if value is None:
                return None
            if isinstance(value, bool) or not isinstance(value, Integral):
                raise ValueError(f"state_dict[{key!r}] must be an int or None, got {value!r}")
            return int(value)

        statistic = check_positive_int("state_dict['statistic']", state_dict["statistic"], 0)
        num_alarms = check_positive_int("state_dict['num_alarms']", state_dict["num_alarms"], 0)
        if not isinstance(state_dict["active"], bool):
            raise ValueError(f"state_dict['active'] must be a bool, got {state_dict['active']!r}")
        self.statistic = statistic
        self.num_alarms = num_alarms
        self.active = state_dict["active"]
        self.window_start = optional_int("window_start")
        self.last_alarm = optional_int("last_alarm")
        self._last_tested = optional_int("last_tested")

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(window={self.window}, threshold={self.threshold}, "
            f"statistic={self.statistic}, active={self.active}, "
            f"window_start={self.window_start}, num_alarms={self.num_alarms})"
        )
