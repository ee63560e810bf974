"""An anytime-valid change detector by betting: Shiryaev–Roberts over a conformal test martingale.

The windowed CUSUM (Eq. 25–26) turns two-batch tests into a stopping rule whose ARL0 (Eq. 27) needs
independent tests: one batch each, disjoint windows, so a change at a window's first iteration has no
batch on its other side. When the data are a stream of i.i.d. episodes under H0 (the returns of a
*frozen* copy of the policy, e.g. the episodes of a :class:`~torchrl_nsd.collectors.SentinelProbe`,
whatever the learner does), a sequential test can use all of them at once:

* **conformal p-values** (Vovk, Gammerman & Shafer, *Algorithmic Learning in a Random World*, 2005,
  §7; Vovk, Nouretdinov & Gammerman, "Testing exchangeability on-line", ICML 2003): each new return
  ``x`` is ranked among the ``n`` returns seen since the copy was taken,
  ``p = (#{y < x} + θ (#{y = x} + 1)) / (n + 1)`` with ``θ ~ U(0, 1)``. Under exchangeability the
  sequence of p-values is i.i.d. uniform on (0, 1), whatever the distribution of the returns;
* **betting**: a bettor multiplies its capital by ``f_λ(p) = exp(λ z − λ²/2)`` with the normal
  score ``z = Φ⁻¹(1 − p)``, a standard normal under H0, so ``E f_λ(p) = 1`` and its capital is a
  test martingale (Shafer & Vovk, *Game-Theoretic Foundations for Probability and Finance*, 2019);
  ``λ > 0`` bets on "the returns fell", ``λ < 0`` on "rose" (the Gaussian likelihood ratio of a mean
  shift, applied to the ranks: valid whatever the returns' distribution). The capital of an
  iteration is the product over its episodes;
* **Shiryaev–Roberts** (Vovk, Petej, Nouretdinov, Ahlberg, Carlsson & Gammerman, "Retrain or not
  retrain: conformal test martingales for change-point detection", COPA 2021): a new bettor enters
  at every iteration, ``S_t = (S_{t−1} + 1) F_t`` (``F_t``: the iteration's factor), averaged over
  the stakes λ of :attr:`ConformalShiryaevRoberts.bets`. ``S_t − t`` is a martingale under H0, so an
  alarm at ``S_t ≥ c`` has ``E[τ] ≥ c`` iterations (optional stopping): **the ARL0 is at least the
  threshold**, with no simulation, no noise model and no independence between tests to assume.

:class:`ConformalShiryaevRoberts` is one such statistic on one stream; :class:`ConformalRule` runs
``lanes`` of them under the one :class:`~torchrl_nsd.detection.protocol.Schedule`, each on its own
frozen copy, re-started (a fresh copy) every ``lifetime`` iterations, staggered by
``lifetime / lanes``: at every iteration one lane holds at least ``lifetime / lanes`` iterations of
returns from before it, so no iteration is a blind spot. A re-start only lowers a lane's statistic,
so the sum of the lanes minus ``lanes · t`` is a supermartingale and an alarm at
``sum ≥ lanes · target_arl0`` keeps ``E[τ] ≥ target_arl0`` iterations.

Examples:
    One lane, returns i.i.d. N(−200, 30²) for 40 iterations, then 20 lower by 30, 8 episodes each:

    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> sr = ConformalShiryaevRoberts(seed=0)
    >>> before = [sr.update(-200 + 30 * torch.randn(8, generator=g)) for _ in range(40)]
    >>> max(before) < 100  # E[S_t] = t under H0
    True
    >>> after = [sr.update(-230 + 30 * torch.randn(8, generator=g)) for _ in range(20)]
    >>> next(t for t, s in enumerate(after) if s >= 16080) < 15
    True
"""
from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Sequence
from typing import Any

import torch

from .._validation import check_positive_int, check_positive_real, check_seed
from .protocol import DecisionRule, Schedule, ScheduleRecord

__all__ = ["DEFAULT_BETS", "ConformalRule", "ConformalSchedule", "ConformalShiryaevRoberts", "conformal_pvalue"]

DEFAULT_BETS = (0.1, 0.2, 0.4)
"""The stakes λ averaged over, each on "lower" (+λ) and on "higher" (−λ) returns."""


def conformal_pvalue(bag: Sequence[float], x: float, theta: float) -> float:
    """The smoothed conformal p-value of ``x`` against ``bag`` (sorted ascending): small when ``x`` is low.

    ``p = (#{y < x} + θ (#{y = x} + 1)) / (n + 1)``; ``θ`` uniform on (0, 1) breaks ties at random.

    >>> conformal_pvalue([1.0, 2.0, 3.0], 0.0, 0.5), conformal_pvalue([1.0, 2.0, 3.0], 2.0, 0.5)
    (0.125, 0.5)
    """
    lo, hi = bisect.bisect_left(bag, x), bisect.bisect_right(bag, x)
    return (lo + theta * (hi - lo + 1)) / (len(bag) + 1)


class ConformalShiryaevRoberts:
    """Shiryaev–Roberts over conformal p-values of a stream of batches of returns (one lane).

    Args:
        bets: the stakes λ in (0, 1], each bet on low and on high returns (``2 · len(bets)`` bettors
            per entry time, averaged).
        seed: the seed of the tie-breaking θ's (a private generator).

    :meth:`update` takes one iteration's returns and gives ``S_t``; :meth:`restart` empties the bag
    (a new frozen copy: the returns before are of another policy).
    """

    def __init__(self, bets: Sequence[float] = DEFAULT_BETS, *, seed: int = 0) -> None:
        bets = tuple(float(b) for b in bets)
        if not bets or not all(0.0 < b <= 1.0 for b in bets):
            raise ValueError(f"bets must be stakes in (0, 1], got {bets!r}")
        self.bets = bets
        self._lam = torch.tensor(bets + tuple(-b for b in bets), dtype=torch.float64)
        self._gen = torch.Generator().manual_seed(check_seed("seed", seed))
        self.restart()

    def restart(self) -> None:
        """Forget the returns and the bettors (a new frozen copy)."""
        self.bag: list[float] = []
        self.components = torch.zeros_like(self._lam)  # S_t per stake
        self.iterations = 0

    @property
    def statistic(self) -> float:
        """``S_t``, the mean over stakes (0 before the first update)."""
        return float(self.components.mean())

    def update(self, values) -> float:
        """Bet on one iteration's returns (a 1-D tensor or sequence), then add them to the bag; ``S_t``."""
        values = torch.as_tensor(values, dtype=torch.float64).reshape(-1)
        if values.numel() == 0:
            raise ValueError("update needs at least one return")
        if not bool(torch.isfinite(values).all()):
            raise ValueError(f"returns must be finite, got {values.tolist()}")
        thetas = torch.rand(values.numel(), generator=self._gen, dtype=torch.float64).tolist()
        p = []
        for x, theta in zip(values.tolist(), thetas):
            p.append(conformal_pvalue(self.bag, x, theta))
            bisect.insort(self.bag, x)
        z = torch.special.ndtri(1.0 - torch.tensor(p, dtype=torch.float64)).clamp(-40.0, 40.0)  # N(0, 1) under H0
        lam = self._lam
        log_factor = (lam[:, None] * z[None, :] - lam[:, None] ** 2 / 2).sum(-1)  # Σ log f_λ(p)
        self.components = (self.components + 1.0) * log_factor.exp()  # S_t = (S_{t−1} + 1) F_t
        self.iterations += 1
        return self.statistic

    def state_dict(self) -> dict:
        return {"bag": list(self.bag), "components": self.components.clone(), "iterations": self.iterations,
                "generator": self._gen.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.bag = [float(v) for v in state["bag"]]
        self.components = state["components"].to(torch.float64).clone()
        self.iterations = int(state["iterations"])
        self._gen.set_state(state["generator"])


class ConformalRule(DecisionRule):
    """Staggered lanes of :class:`ConformalShiryaevRoberts`; an alarm when their sum reaches ``lanes · target_arl0``.

    Args:
        target_arl0: the guaranteed lower bound on the expected number of iterations to a false
            alarm (the default, 16 080, is the windowed CUSUM's ARL0 at the paper's K = 3, α = 0.05:
            ``2 · arl0(3, 0.05)`` iterations, so the two detectors state the same false-alarm rate).
        lanes: frozen copies held at once (each on its own share of the probe's episodes).
        lifetime: iterations a copy is held before it is re-taken (a lane re-starts); lane ``j``
            re-starts at ``ī + j · lifetime / lanes + n · lifetime``.
        bets: the stakes of :class:`ConformalShiryaevRoberts`.
        seed: lane ``j`` draws its θ's from ``seed + j``.

    While armed every iteration is ``"feed"``: the engine first asks :meth:`restarting` which lanes
    take a new copy, then passes the iteration's returns per lane as the result of
    :meth:`Schedule.end_iteration` (a list of 1-D tensors, ``None`` for a lane with none).
    """

    name = "conformal"

    def __init__(self, target_arl0: float = 16080.0, *, lanes: int = 2, lifetime: int = 40,
                 bets: Sequence[float] = DEFAULT_BETS, seed: int = 0) -> None:
        self.target_arl0 = check_positive_real("target_arl0", target_arl0)
        if self.target_arl0 < 1:
            raise ValueError(f"target_arl0 must be at least 1 iteration, got {target_arl0!r}")
        self.lanes = check_positive_int("lanes", lanes)
        self.lifetime = check_positive_int("lifetime", lifetime, minimum=self.lanes)
        self.seed = check_seed("seed", seed)
        self.statistics = [ConformalShiryaevRoberts(bets, seed=self.seed + j) for j in range(self.lanes)]
        self.armed_at: int | None = None

    @property
    def threshold(self) -> float:
        """The alarm level of the lanes' summed statistic, ``lanes · target_arl0``."""
        return self.lanes * self.target_arl0

    def validate_activation(self, activation) -> None:
        if not isinstance(activation, int) or isinstance(activation, bool):
            raise ValueError(f"activation must be an integer >= 0 (a fixed iteration), got {activation!r}")

    def arm(self, schedule: Schedule, i: int) -> None:
        self.armed_at = i
        for s in self.statistics:
            s.restart()

    def disarm(self, schedule: Schedule, i: int) -> None:
        self.armed_at = None

    def role(self, schedule: Schedule, i: int) -> str:
        return "feed" if schedule.armed else "idle"

    def restarting(self, i: int) -> list[int]:
        """The lanes that take a new frozen copy before batch ``i`` (all of them at the arming)."""
        if self.armed_at is None:
            return []
        age = i - self.armed_at
        if age == 0:
            return list(range(self.lanes))
        return [j for j in range(self.lanes) if (age - (j * self.lifetime) // self.lanes) % self.lifetime == 0
                and age >= (j * self.lifetime) // self.lanes]

    def decide(self, schedule: Schedule, record: ScheduleRecord, result, skipped: str | None) -> bool:
        """Restart the lanes due, bet on each lane's returns; alarm when the sum reaches :attr:`threshold`."""
        if skipped is not None:
            record.skipped = str(skipped)
        if self.armed_at is None or record.role != "feed":
            return False
        for j in self.restarting(record.iteration):
            self.statistics[j].restart()
        if skipped is None and result is not None:
            if len(result) != self.lanes:
                raise ValueError(f"expected the returns of {self.lanes} lanes, got {len(result)}")
            for stat, values in zip(self.statistics, result):
                if values is not None and len(values):
                    stat.update(values)
        total = sum(s.statistic for s in self.statistics)
        record.value = math.log10(total) if total > 0 else -math.inf
        return total >= self.threshold

    def state_dict(self, store_fn: Callable[[Any], Any]) -> dict:
        return {"armed_at": self.armed_at, "lanes": [s.state_dict() for s in self.statistics]}

    def load_state_dict(self, state_dict: dict, load_fn: Callable[[Any], Any]) -> None:
        if len(state_dict["lanes"]) != self.lanes:
            raise ValueError(f"the state has {len(state_dict['lanes'])} lanes, this rule {self.lanes}")
        self.armed_at = state_dict["armed_at"]
        for s, st in zip(self.statistics, state_dict["lanes"]):
            s.load_state_dict(st)


class ConformalSchedule(Schedule):
    """A :class:`~torchrl_nsd.detection.protocol.Schedule` with the :class:`ConformalRule`.

    Args:
        target_arl0, lanes, lifetime, bets, seed: the rule's.
        activation, rearm_after, on_arm, on_alarm, first_iteration: the schedule's.

    The record's ``value`` is ``log10`` of the lanes' summed statistic (alarm at
    ``log10(lanes · target_arl0)``).
    """

    def __init__(self, target_arl0: float = 16080.0, *, lanes: int = 2, lifetime: int = 40,
                 bets: Sequence[float] = DEFAULT_BETS, seed: int = 0, activation: int = 0, rearm_after: int = 50,
                 on_arm: Sequence[Callable[[int], Any]] = (), on_alarm: Sequence[Callable[[int], Any]] = (),
                 first_iteration: int = 0) -> None:
        super().__init__(ConformalRule(target_arl0, lanes=lanes, lifetime=lifetime, bets=bets, seed=seed),
                         activation=activation, rearm_after=rearm_after, on_arm=on_arm, on_alarm=on_alarm,
                         first_iteration=first_iteration)
