"""The benchmark's scenarios: an :class:`~torchrl_nsd.NSDConfig` plus a drift schedule each.

All drifts are sensor drifts on the velocity the policy observes (θ̇ on Pendulum, ẋ on Mountain
Car, Eq. 28), built from :mod:`torchrl_nsd.envs.schedules`:

* ``pendulum-paper`` / ``mountain_car-paper``: Section 6's ramps (e = 0.2, c = 20, i* = 300;
  e = 0.09, c = 15, i* = 100), the reproduction's own configurations (ī = i* − 50);
* ``pendulum-slow-ramp``: e = 0.02, c = 100 (the same ramp ten times slower, plateau 2);
* ``pendulum-step-phase{0,5,10,15}``: a step of 1 rad/s at ī + 0, k/2, k, 3k/2 (k = 10): the
  onset opens a store half-window (0), falls in its middle (5), opens a test half (10) or
  falls in its middle (15);
* ``pendulum-successive``: three steps, up by 1 at 300, back to 0 at 380, up again at 460;
* ``pendulum-stationary``: no drift, K = 2, α = 0.2 (ARL0 = 30 tests: false alarms observable);
* ``pendulum-reward-step``: a reward change, −0.1 per step from i* = 300 (the dynamics and what the
  policy observes are unchanged: only the returns move, by −20);
* ``pendulum-actuator-fault``: a dynamics change, the maximal torque halved (2 → 1) at i* = 300;
* ``pendulum-paper-e0.15-c30``, ``pendulum-paper-c10``, ``pendulum-paper-onset200``: the paper's
  other Pendulum rows of Table 4 (ramps e = 0.15, c = 30; e = 0.2, c = 10; i* = 200 with ī = 150);
* ``pendulum-ramp-e{0.01,0.02,0.05,0.1}``: ramps of the paper's duration c = 20, slower (plateau
  20 e: 0.2 to 2 rad/s against the paper's 4);
* ``pendulum-gravity`` / ``-mass`` / ``-length``, ``mountain_car-power``: changes of the dynamics
  P themselves (the paper's Section 3 speaks of a change of P): g 10 → 12.5, m 1 → 1.25,
  l 1 → 1.25, Mountain Car's engine power 0.0015 → 0.001125, steps at i*;
* ``pendulum-learning-fast``: the paper's ramp while the policy still learns fast: armed at ī = 20
  with no regime learning rate (Adam at 0.005 throughout), i* = 100: consecutive policies differ,
  the regime where NSD-RL's importance sampling is meant to matter.
* ``pendulum-learning-step`` / ``-gravity`` / ``-actuator``: the same learning run with another
  change at i* = 100: a step of 1 rad/s on the observed velocity, g 10 → 12.5, max torque 2 → 1
  (the learning family of the benchmark's issue; the sentinel test's scenarios,
  ``docs/benchmark/sentinel_faults.md``).

Examples:
    >>> s = benchmark_scenarios()["pendulum-step-phase5"]
    >>> s.changes, s.activation, s.iterations, s.arms
    ((255,), 250, 355, ('none',))
    >>> s.schedule()(torch.tensor([254, 255]))
    tensor([0., 1.])
    >>> [(c.changes, c.target) for c in benchmark_scenarios(quick=True).values()][-4:]
    [((50,), 'observation'), ((50,), 'observation'), ((50,), 'g'), ((50,), 'max_torque')]
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch

from ...engines.trainer import NSDConfig
from ...envs.schedules import ClampedRamp, Constant, Schedule, Step, SumSchedule

__all__ = ["ARMS", "EXTRA_ARMS", "TARGETS", "BenchmarkScenario", "benchmark_scenarios"]

ARMS = ("none", "adam_reset", "oracle_reset")
"""Adaptation arms: observe only (regime lr, no reset); the paper's Adam reset on NSD-RL's alarm;
the same reset at the true onset."""

EXTRA_ARMS = ("shrink_perturb",)
"""Further arms: :class:`~torchrl_nsd.adaptation.ShrinkAndPerturb` (λ = 0.8, σ = 0.01, then the
Adam reset) on NSD-RL's alarm."""

TARGETS = ("observation", "reward", "max_torque", "g", "m", "l", "power")
"""What a scenario's drift changes: the observed velocity (sensor drift, Eq. 28), the reward
(``DriftTransform(in_keys=["reward"])``: an additive offset per step) or a parameter of the
dynamics (:class:`~torchrl_nsd.envs.parameter_drift.EnvParameterDrift`: the offset is added to the
env's value): Pendulum's maximal torque (2.0: an actuator fault), gravity ``g`` (10), mass ``m``
(1) and length ``l`` (1); Mountain Car's engine ``power`` (0.0015)."""


@dataclass(frozen=True)
class BenchmarkScenario:
    """One scenario: a task, a drift (a sum of ramps and steps), the detector's settings.

    Attributes:
        name: identifier (file names, the CSV).
        description: one line for the report.
        env: ``"pendulum"`` or ``"mountain_car"``.
        iterations: I.
        activation: ī, where every detector is armed.
        terms: the drift, a tuple of ``("ramp", onset, slope, duration)`` and
            ``("step", onset, magnitude)`` terms (summed).
        changes: the change onsets the metrics score against (empty: stationary).
        arms: the adaptation arms run (:data:`ARMS`).
        threshold: K. alpha: α of each test.
        config: further :class:`NSDConfig` fields (``num_envs``, ``horizon``, ...).
        target: what the drift changes (:data:`TARGETS`).
    """

    name: str
    description: str
    env: str
    iterations: int
    activation: int
    terms: tuple
    changes: tuple[int, ...]
    arms: tuple[str, ...] = ("none",)
    threshold: int = 3
    alpha: float = 0.05
    config: dict = field(default_factory=dict)
    target: str = "observation"

    def schedule(self) -> Schedule:
        """The drift ν(i) of the scenario."""
        parts = []
        for term in self.terms:
            if term[0] == "ramp":
                parts.append(ClampedRamp(onset=term[1], slope=term[2], duration=term[3]))
            elif term[0] == "step":
                parts.append(Step(onset=term[1], magnitude=term[2]))
            else:
                raise ValueError(f"unknown drift term {term!r}")
        return SumSchedule(*parts) if len(parts) > 1 else (parts[0] if parts else Constant(0.0))

    def nsd_config(self, *, num_resamples: int = 1000, **overrides) -> NSDConfig:
        """The run's :class:`NSDConfig` (NSD-RL armed at ī; the drift is :meth:`schedule`).

        A single ramp is the config's own drift (the reproduction's runs exactly); any other
        drift replaces the config's schedule in the runner (the config then says ``drift_slope=0``).
        """
        ramp = self.config_ramp
        kw = dict(
            env=self.env, iterations=self.iterations, activation=self.activation, window=10,
            threshold=self.threshold, alpha=self.alpha, num_resamples=num_resamples, detector=True,
            drift=True, drift_onset=self.changes[0] if self.changes else self.iterations,
            drift_slope=self.terms[0][2] if ramp else 0.0, drift_duration=self.terms[0][3] if ramp else 20,
            progress_bar=False, num_threads=1,
        )
        kw.update(self.config)
        kw.update(overrides)
        return NSDConfig(**kw)

    @property
    def config_ramp(self) -> bool:
        """Whether the drift is the config's own (one ramp of the observed velocity)."""
        return self.target == "observation" and len(self.terms) == 1 and self.terms[0][0] == "ramp"

    def replaced(self, **changes) -> BenchmarkScenario:
        return dataclasses.replace(self, **changes)


def benchmark_scenarios(quick: bool = False) -> dict[str, BenchmarkScenario]:
    """Every scenario, at the paper's sizes or (``quick``) a pipeline-check scale.

    Full: Pendulum N = 100, T = 200 (Table 3), ī = 250, i* = 300; Mountain Car N = 100,
    T = 500, ī = 50, i* = 100. Runs end 100 iterations after the last change (the paper's
    500 / 300 iterations are longer; NSD-RL's detections before the end are the same).
    Quick: N = 50, T = 100 (Pendulum) / 200 (Mountain Car), ī = 60, i* = 80 (Mountain Car:
    ī = 30, i* = 50); not comparable with the full numbers.
    """
    if quick:
        pend, act, onset, gap = {"num_envs": 50, "horizon": 100}, 60, 80, 60
        car, car_act, car_onset = {"num_envs": 50, "horizon": 200}, 30, 50
        after, stat_act, stat_iter = 40, 20, 120
        fast_act, fast_onset, earlier = 10, 50, 60
    else:
        pend, act, onset, gap = {"num_envs": 100, "horizon": 200}, 250, 300, 80
        car, car_act, car_onset = {"num_envs": 100, "horizon": 500}, 50, 100
        after, stat_act, stat_iter = 100, 100, 500
        fast_act, fast_onset, earlier = 20, 100, 200
    k = 10
    steps = [(onset + j * gap, m) for j, m in enumerate((1.0, -1.0, 1.0))]
    out = [
        BenchmarkScenario("pendulum-paper", "Pendulum, Section 6 ramp e = 0.2, c = 20", "pendulum",
                          onset + after, act, (("ramp", onset, 0.2, 20),), (onset,), ARMS + EXTRA_ARMS, config=pend),
        BenchmarkScenario("mountain_car-paper", "Mountain Car, Section 6 ramp e = 0.09, c = 15", "mountain_car",
                          car_onset + after, car_act, (("ramp", car_onset, 0.09, 15),), (car_onset,), ARMS, config=car),
        BenchmarkScenario("pendulum-slow-ramp", "Pendulum, slow ramp e = 0.02, c = 100", "pendulum",
                          onset + 150, act, (("ramp", onset, 0.02, 100),), (onset,), config=pend),
    ]
    for offset in (0, k // 2, k, 3 * k // 2):
        out.append(BenchmarkScenario(
            f"pendulum-step-phase{offset}", f"Pendulum, step of 1 rad/s at ī + {offset} (2k = {2 * k} window)",
            "pendulum", act + offset + after, act, (("step", act + offset, 1.0),), (act + offset,), config=pend))
    out.append(BenchmarkScenario(
        "pendulum-successive", f"Pendulum, steps +1, -1, +1 rad/s at {', '.join(str(c) for c, _ in steps)}",
        "pendulum", steps[-1][0] + after, act, tuple(("step", c, m) for c, m in steps),
        tuple(c for c, _ in steps), ARMS + EXTRA_ARMS, config=pend))
    out.append(BenchmarkScenario(
        "pendulum-stationary", "Pendulum, no drift, K = 2, alpha = 0.2", "pendulum", stat_iter, stat_act,
        (), (), threshold=2, alpha=0.2, config=pend))
    out.append(BenchmarkScenario(
        "pendulum-reward-step", "Pendulum, reward offset of -0.1 per step from i* (-20 per episode)", "pendulum",
        onset + after, act, (("step", onset, -0.1),), (onset,), config=pend, target="reward"))
    out.append(BenchmarkScenario(
        "pendulum-actuator-fault", "Pendulum, actuator fault: max torque 2 -> 1 at i*", "pendulum",
        onset + after, act, (("step", onset, -1.0),), (onset,), ARMS + EXTRA_ARMS, config=pend, target="max_torque"))
    # the paper's other Table 4 configurations (e = 0.15, c = 30; c = 10; i* = 200, ī = 150)
    for name, e, c, at in (("e0.15-c30", 0.15, 30, onset), ("c10", 0.2, 10, onset), ("onset200", 0.2, 20, earlier)):
        out.append(BenchmarkScenario(
            f"pendulum-paper-{name}", f"Pendulum, Section 6 ramp e = {e}, c = {c}, i* = {at}", "pendulum",
            at + after, act - (onset - at), (("ramp", at, e, c),), (at,), config=pend))
    for e in (0.01, 0.02, 0.05, 0.1):  # slower ramps of the paper's length c = 20: plateau 20 e
        out.append(BenchmarkScenario(
            f"pendulum-ramp-e{e}", f"Pendulum, ramp e = {e}, c = 20 (plateau {20 * e:g} rad/s)", "pendulum",
            onset + after, act, (("ramp", onset, e, 20),), (onset,), config=pend))
    for target, base, what in (("g", 10.0, "gravity"), ("m", 1.0, "mass"), ("l", 1.0, "length")):
        out.append(BenchmarkScenario(
            f"pendulum-{what}", f"Pendulum, dynamics: {what} {target} {base:g} -> {1.25 * base:g} at i*", "pendulum",
            onset + after, act, (("step", onset, 0.25 * base),), (onset,), config=pend, target=target))
    out.append(BenchmarkScenario(
        "mountain_car-power", "Mountain Car, dynamics: engine power 0.0015 -> 0.001125 at i*", "mountain_car",
        car_onset + after, car_act, (("step", car_onset, -0.25 * 0.0015),), (car_onset,), config=car, target="power"))
    out.append(BenchmarkScenario(
        "pendulum-learning-fast", "Pendulum, Section 6 ramp while learning fast (no regime lr, armed at 20)",
        "pendulum", fast_onset + after, fast_act, (("ramp", fast_onset, 0.2, 20),), (fast_onset,),
        config={**pend, "regime_lr": 0.005}))
    # the learning family: pendulum-learning-fast's run (armed at ī = 20, Adam at 0.005 throughout, i* = 100)
    # with other changes at i*: a step of the observed velocity, gravity, an actuator fault
    for what, desc, delta, target in (
        ("step", "a step of 1 rad/s on the observed velocity", 1.0, "observation"),
        ("gravity", "gravity g 10 -> 12.5", 2.5, "g"),
        ("actuator", "actuator fault, max torque 2 -> 1", -1.0, "max_torque"),
    ):
        out.append(BenchmarkScenario(
            f"pendulum-learning-{what}", f"Pendulum, {desc} at i* while learning fast (no regime lr, armed at 20)",
            "pendulum", fast_onset + after, fast_act, (("step", fast_onset, delta),), (fast_onset,),
            config={**pend, "regime_lr": 0.005}, target=target))
    return {s.name: s for s in out}

