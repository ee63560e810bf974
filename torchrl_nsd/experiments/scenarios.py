"""The drift configurations of Section 6: a panel of Figure 1 and a row of Table 4 each.

Pendulum (I = 500): (e, c, i*) = (0.2, 20, 300), (0.2, 10, 300), (0.15, 30, 300), (0.2, 20, 200);
Mountain Car (I = 300): (0.09, 15, 100); the detector is armed at ī = i* − 50 (Section 6).
"""
from __future__ import annotations

from dataclasses import dataclass

from ..envs.tasks import TASKS

__all__ = ["Scenario", "PAPER_SCENARIOS", "ALGORITHMS"]

ALGORITHMS = {"nsd_rl": True, "gpomdp": False}
"""Algorithm name → ``NSDConfig.detector`` (PG-NSD-RL, or the vanilla G(PO)MDP baseline)."""


@dataclass(frozen=True)
class Scenario:
    """One drift configuration of Section 6 (a panel of Figure 1, a row of Table 4).

    Attributes:
        name: identifier used on the command line and in file names.
        panel: Figure 1 panel letter.
        env: ``"pendulum"`` or ``"mountain_car"``.
        drift_slope: e of Eq. 29.
        drift_duration: c of Eq. 29.
        drift_onset: i*.
        iterations: I.
        paper: the paper's Table 4 row (``fpr``, ``fnr``, ``dd``, ``dd_std``); ``None`` where
            the paper does not report it (e = 0.2, c = 10: "equivalent" to c = 20).
        quick: the :class:`NSDConfig` overrides of the scaled-down quick mode.

    Examples:
        >>> s = PAPER_SCENARIOS["pendulum-e0.2-c20-i300"]
        >>> s.panel, s.label, s.task, s.paper["dd"]
        ('a', 'e = 0.2, c = 20', 'Pendulum-v0', 4.26)
    """

    name: str
    panel: str
    env: str
    drift_slope: float
    drift_duration: float
    drift_onset: int
    iterations: int
    paper: dict | None
    quick: dict

    @property
    def label(self) -> str:
        return f"e = {self.drift_slope:g}, c = {self.drift_duration:g}"

    @property
    def task(self) -> str:
        return TASKS[self.env].label


# quick mode, a check of the whole pipeline in minutes on 2 cores: ~1/4 of the iterations with
# i* scaled with them, 50 trajectories of 100 (Pendulum) or 200 (Mountain Car) steps, and the
# detector armed at i* − 20. Pendulum barely learns in 50-step episodes (the drift then leaves the
# return unchanged and nothing is detected), hence T = 100. With ī = i* − 20 the onset opens the
# *store* half of a 2k = 20 window, so the first tests compare batches ~10 iterations into the
# ramp with its first ones (delays ≥ 12 by construction); with the paper's phase (ī = i* − 50:
# the onset opens a test half) the barely trained quick policies rarely react to the small early
# drift. Quick results are a smoke test, not comparable with Table 4.
_QUICK_PENDULUM = {"iterations": 120, "num_envs": 50, "horizon": 100}
_QUICK_MOUNTAIN_CAR = {"iterations": 80, "num_envs": 50, "horizon": 200}


def _scenario(name, panel, env, e, c, onset, iterations, paper, quick_onset):
    quick = dict(_QUICK_PENDULUM if env == "pendulum" else _QUICK_MOUNTAIN_CAR)
    quick.update(drift_onset=quick_onset, activation=max(0, quick_onset - 20))
    return Scenario(name, panel, env, e, c, onset, iterations, paper, quick)


PAPER_SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        _scenario("pendulum-e0.2-c20-i300", "a", "pendulum", 0.2, 20, 300, 500,
                  {"fpr": 0.0, "fnr": 0.0, "dd": 4.26, "dd_std": 0.955}, 80),
        _scenario("pendulum-e0.2-c10-i300", "b", "pendulum", 0.2, 10, 300, 500, None, 80),
        _scenario("pendulum-e0.15-c30-i300", "c", "pendulum", 0.15, 30, 300, 500,
                  {"fpr": 0.0, "fnr": 0.0, "dd": 4.76, "dd_std": 1.141}, 80),
        _scenario("pendulum-e0.2-c20-i200", "d", "pendulum", 0.2, 20, 200, 500,
                  {"fpr": 0.0, "fnr": 0.0, "dd": 3.74, "dd_std": 0.743}, 60),
        _scenario("mountain_car-e0.09-c15-i100", "e", "mountain_car", 0.09, 15, 100, 300,
                  {"fpr": 0.0, "fnr": 0.0, "dd": 4.66, "dd_std": 0.839}, 50),
    )
}
"""Section 6's five configurations, in Figure 1's panel order (a)–(e)."""
