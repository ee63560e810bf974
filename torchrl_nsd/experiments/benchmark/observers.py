"""Detectors and adaptation arms as observers of :class:`~torchrl_nsd.engines.SeedBatchedRunner`.

Every detector of the benchmark sees the very batches NSD-RL sees: it is an *observer* of the
seed-batched engine (``observers=[...]``; ``on_iteration(runner, batch)`` runs after NSD-RL's own
schedules handled the batch and before the G(PO)MDP update), so the comparison of detectors is
exact on identical data:

* :class:`ReturnsTestObserver`: NSD-RL's schedule (an :class:`~torchrl_nsd.detection.NSDSchedule`
  with the run's k, K, ī and re-arming, windowed CUSUM of Eq. 25–26) over the plain two-sample
  bootstrap test of the *returns* (:func:`~torchrl_nsd.detection.returns_change_test`) between
  ``D_i`` and ``D_{i−k}``, instead of the importance-sampling test of Eq. 10;
* :class:`StreamingObserver`: Page–Hinkley or ADWIN (river) on each seed's per-iteration mean
  return, armed at ī, paused ``rearm_after`` iterations after an alarm like NSD-RL, on a
  standardised stream (see :func:`batch_noise_scale`).

The adaptation arms steer training through the same API: :class:`NoAdaptation` (NSD-RL's regime
learning rate from ī on, never a reset: every detector only observes) and :class:`OracleReset`
(Adam reset at each true change onset). The paper's arm, ``adam_reset``, is the runner as it is.

Examples:
    >>> from torchrl_nsd import NSDConfig
    >>> from torchrl_nsd.engines import SeedBatchedRunner
    >>> cfg = NSDConfig(iterations=6, num_envs=8, horizon=10, drift_onset=3, activation=0,
    ...                 window=2, threshold=1, num_resamples=50, progress_bar=False)
    >>> plain = ReturnsTestObserver()
    >>> runner = SeedBatchedRunner(cfg, seeds=[0, 1], observers=[NoAdaptation(), plain])
    >>> _ = runner.run()
    >>> [len(s.history) for s in plain.schedules], plain.alarms() == [s.detections for s in plain.schedules]
    ([6, 6], True)
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from ..._trajectories import trajectory_returns
from ...adaptation import ShrinkAndPerturb
from ...detection.change_tests import ShortHorizonTest, returns_change_test
from ...detection.protocol import ScheduleDriver
from ...detection.schedule import NSDSchedule
from ...detection.streaming_schedule import StreamingSchedule
from ...engines.trainer import schedule_kwargs

__all__ = [
    "EnvParameterSchedule", "NoAdaptation", "OracleReset", "ShrinkPerturbArm", "ReturnsTestObserver", "ShortHorizonObserver", "StreamingObserver", "batch_noise_scale",
    "BOOTSTRAP_SEED_OFFSET",
]

BOOTSTRAP_SEED_OFFSET = 1 << 32
"""The plain test's bootstrap generator of seed ``s`` is seeded with ``s + BOOTSTRAP_SEED_OFFSET``
(its own stream: the runner's generators are never drawn from, so training is unchanged)."""


def batch_rows(batch: TensorDict, j: int) -> TensorDict:
    """Seed ``j``'s ``[N, T]`` trajectories of a runner batch in the layout of :func:`returns_change_test`
    (rewards and dones ``[N, T]``, the mask)."""
    return TensorDict(
        {"next": {"reward": batch["next", "reward"][j].squeeze(-1), "done": batch["next", "done"][j].squeeze(-1)},
         "collector": {"mask": batch["collector", "mask"][j]}},
        batch_size=batch.batch_size[1:],
    )


def batch_noise_scale(batch: TensorDict) -> torch.Tensor:
    """Per seed, the standard error of the batch's mean return: ``sd(returns over N) / sqrt(N)``.

    At the regime learning rate consecutive batches are i.i.d. draws of one policy, so this is
    the standard deviation of the per-iteration mean-return stream: the "measured scale" of
    the noise model the streaming detectors are calibrated on.
    """
    reward = batch["next", "reward"].squeeze(-1).to(torch.float64)
    per_traj = trajectory_returns(reward, batch["collector", "mask"])  # [S, N]
    return per_traj.std(-1) / math.sqrt(per_traj.shape[-1])


def observer_schedules(runner, **overrides) -> list[NSDSchedule]:
    """One :class:`NSDSchedule` per seed with the runner's k, K, ī and re-arming (and ``overrides``),
    no callbacks, at the runner's iteration (an observer bound to a forked run sees the iterations
    from there)."""
    return [NSDSchedule(**{**schedule_kwargs(runner.cfg), **overrides}, first_iteration=runner.iteration)
            for _ in range(runner.num_seeds)]


class ReturnsTestObserver:
    """The plain returns test under NSD-RL's schedule, one :class:`NSDSchedule` per seed.

    Args:
        method: ``"bootstrap"`` (the same test as NSD-RL, B = the run's ``num_resamples``) or
            ``"welch"``.
        name: the detector's name in the results.

    The window k, threshold K, activation ī and re-arming come from the runner's config
    (:func:`~torchrl_nsd.engines.trainer.schedule_kwargs`), α and B too; the schedules have no
    callbacks (the plain test never adapts).
    """

    def __init__(self, *, method: str = "bootstrap", name: str = "returns_test"):
        self.method, self.name = method, name
        self.schedules: list[NSDSchedule] = []
        self.generators: list[torch.Generator] = []

    def bind(self, runner) -> None:
        cfg = runner.cfg
        self.alpha, self.num_resamples = cfg.alpha, cfg.num_resamples
        self.schedules = observer_schedules(runner)
        self.generators = [torch.Generator().manual_seed(s + BOOTSTRAP_SEED_OFFSET) for s in runner.seeds[: runner.num_seeds]]

    def on_iteration(self, runner, batch: TensorDict) -> None:
        def test(testing, refs, _records):
            new = torch.stack([batch_rows(batch, j) for j in testing])
            res = returns_change_test(new, torch.stack(refs), alpha=self.alpha, num_resamples=self.num_resamples,
                                      generator=[self.generators[j] for j in testing], method=self.method)
            return [res[q] for q in range(len(testing))]

        ScheduleDriver(self.schedules).step(runner.last_returns, payload=lambda j: batch_rows(batch, j).clone(),
                                            test=test)

    def alarms(self) -> list[list[int]]:
        """Per seed, the alarm iterations."""
        return [list(s.detections) for s in self.schedules]


class ShortHorizonObserver:
    """The short-horizon test (:class:`~torchrl_nsd.detection.ShortHorizonTest`) under NSD-RL's schedule.

    Args:
        test: the :class:`~torchrl_nsd.detection.ShortHorizonTest` (its H grid and ESS floor);
            default ``ShortHorizonTest()``.
        name: the detector's name in the results.
        **overrides: schedule settings that replace the run's (e.g. ``threshold=``).

    One :class:`NSDSchedule` per seed with the run's k, K, ī and re-arming, no callbacks; it
    stores the runner's :meth:`~torchrl_nsd.engines.SeedBatchedRunner.payload` (the batch and the
    parameters) and tests through :meth:`~torchrl_nsd.engines.SeedBatchedRunner.change_tests`
    with ``test=`` this test, on the batches NSD-RL sees, with its own bootstrap streams (seeded
    ``s + 2 * BOOTSTRAP_SEED_OFFSET``). :attr:`horizons` records, per seed, the H of each test.
    """

    def __init__(self, test=None, *, name: str = "short_horizon", **overrides):
        self.test = ShortHorizonTest() if test is None else test
        self.name, self.overrides = name, overrides
        self.schedules: list[NSDSchedule] = []
        self.horizons: list[dict[int, int]] = []

    def bind(self, runner) -> None:
        self.schedules = observer_schedules(runner, **self.overrides)
        seeds = runner.seeds[: runner.num_seeds]
        self.generators = [torch.Generator().manual_seed(s + 2 * BOOTSTRAP_SEED_OFFSET) for s in seeds]
        self.horizons = [{} for _ in seeds]

    def on_iteration(self, runner, batch: TensorDict) -> None:
        def test(testing, refs, records):
            res = runner.change_tests(batch, testing, refs, generators=[self.generators[j] for j in testing],
                                      test=self.test.from_distributions)
            for j, rec, r in zip(testing, records, res):
                self.horizons[j][rec.iteration] = r.horizon
            return res

        ScheduleDriver(self.schedules).step(runner.last_returns, payload=lambda j: runner.payload(batch, j), test=test)

    def alarms(self) -> list[list[int]]:
        """Per seed, the alarm iterations."""
        return [list(s.detections) for s in self.schedules]


class StreamingObserver:
    """A river detector (Page–Hinkley, ADWIN) on each seed's standardised mean-return stream.

    Args:
        detector_cls: :class:`~torchrl_nsd.detection.PageHinkleyDetector` or
            :class:`~torchrl_nsd.detection.ADWINDetector`.
        params: its parameters (e.g. the calibrated ``threshold`` / ``delta``).
        name: the detector's name in the results.
        value_scale: the stream fed is ``value_scale * R_i / σ`` (σ: :func:`batch_noise_scale`
            of the last batch before ī, of the batch at ī when ī = 0), i.e. Gaussian noise of
            standard deviation ``value_scale`` on a stationary run, the noise model of the
            calibration.

    Each seed's stream is a :class:`~torchrl_nsd.detection.StreamingSchedule` (armed at ī, one
    value per iteration, silent ``rearm_after`` iterations after an alarm, then a fresh detector,
    as NSD-RL re-arms; ī and ``rearm_after`` are the run's), fed the seed's mean return and
    :func:`batch_noise_scale`.
    """

    def __init__(self, detector_cls, params: dict, *, name: str, value_scale: float = 1.0):
        self.detector_cls, self.params, self.name, self.value_scale = detector_cls, dict(params), name, float(value_scale)

    def bind(self, runner) -> None:
        cfg = runner.cfg
        if not isinstance(cfg.activation, int):
            raise ValueError("StreamingObserver needs a fixed activation iteration, not 'auto'")
        self.schedules = [
            StreamingSchedule(self.detector_cls, self.params, activation=cfg.activation, rearm_after=cfg.rearm_after,
                              value_scale=self.value_scale, first_iteration=runner.iteration)
            for _ in range(runner.num_seeds)
        ]

    @property
    def values(self) -> list[list[float]]:
        """Per seed, the values fed to its detectors."""
        return [[r.value for r in s.history if r.value is not None] for s in self.schedules]

    def on_iteration(self, runner, batch: TensorDict) -> None:
        ScheduleDriver(self.schedules).step(runner.last_returns, noise_scales=batch_noise_scale(batch).tolist())

    def alarms(self) -> list[list[int]]:
        """Per seed, the alarm iterations."""
        return [list(s.detections) for s in self.schedules]


class NoAdaptation:
    """Arm ``"none"``: NSD-RL's regime learning rate from ī on, and no Adam reset on its alarms.

    It is also a detection hook's adaptation strategy that does nothing:
    ``NonStationarityDetector(policy, adaptation=NoAdaptation())`` (or a ``StreamingChangeDetector``'s)
    leaves the learning rates and the optimizers alone at arming and on an alarm, so a detector only
    observes the training it watches (pass it no ``optimizer``: it binds to none).

    >>> import torch
    >>> from torchrl_nsd import NonStationarityDetector, VectorPendulumEnv, make_mlp_policy
    >>> policy = make_mlp_policy(VectorPendulumEnv(num_envs=2, max_steps=5, seed=0))
    >>> det = NonStationarityDetector(policy, adaptation=NoAdaptation())
    >>> det.adaptation.on_arm(0), det.adaptation.on_alarm(3)
    (None, None)
    """

    name = "none"

    def on_arm(self, iteration: int) -> None:
        """As a hook's adaptation: nothing at arming (no regime learning rate)."""

    def on_alarm(self, iteration: int) -> None:
        """As a hook's adaptation: nothing on an alarm (no optimizer reset)."""

    def bind(self, runner) -> None:
        for sched in runner.schedules:
            if sched is None:
                raise ValueError("the adaptation arms need NSDConfig(detector=True)")
            sched.on_alarm = []

    def on_iteration(self, runner, batch: TensorDict) -> None:
        pass


class OracleReset:
    """Arm ``"oracle_reset"``: the paper's adaptation triggered at the true change onsets.

    At ī the regime learning rate; at each onset ``c`` Adam's state is erased and the
    adaptation learning rate restored (``OptimizerReset.on_alarm``), and the regime learning
    rate returns at ``c + rearm_after`` (when NSD-RL would re-arm). NSD-RL's own schedule keeps
    running and recording, without callbacks.

    Args:
        onsets: the iterations at which the environment changes.
    """

    name = "oracle_reset"

    def __init__(self, onsets):
        self.onsets = sorted(int(c) for c in onsets)

    def bind(self, runner) -> None:
        NoAdaptation().bind(runner)
        for sched in runner.schedules:
            sched.on_arm = []
        cfg = runner.cfg
        self.activation = cfg.activation
        self.rearm = {c + cfg.rearm_after for c in self.onsets} - set(self.onsets)

    def on_iteration(self, runner, batch: TensorDict) -> None:
        i = runner.iteration
        for adapt in runner.adaptations:
            if i in self.onsets:
                adapt.on_alarm(i)
            elif i == self.activation or i in self.rearm:
                adapt.on_arm(i)


class ShrinkPerturbArm:
    """Arm ``"shrink_perturb"``: on NSD-RL's alarm, :class:`~torchrl_nsd.adaptation.ShrinkAndPerturb`.

    Each seed's schedule calls, instead of the runner's :class:`~torchrl_nsd.adaptation.OptimizerReset`,
    a :class:`ShrinkAndPerturb` of the seed's Adam and policy (the same regime learning rate and
    adaptation learning rate, plus ``θ ← shrink · θ + noise · ε`` on the alarm; ε from the
    strategy's generator, seeded ``seed + SHRINK_PERTURB_SEED_OFFSET``).

    Args:
        shrink: λ. noise: σ.
    """

    name = "shrink_perturb"

    def __init__(self, shrink: float = 0.8, noise: float = 0.01):
        self.shrink, self.noise = shrink, noise

    def bind(self, runner) -> None:
        NoAdaptation().bind(runner)
        for state in runner.states:
            adapt = ShrinkAndPerturb(state.optimizer, shrink=self.shrink, noise=self.noise,
                                     params=state.policy.parameters(), regime_lr=runner.cfg.regime_lr,
                                     seed=state.config.seed + SHRINK_PERTURB_SEED_OFFSET)
            state.schedule.on_arm, state.schedule.on_alarm = [adapt.on_arm], [adapt.on_alarm]
            state.adaptation = adapt

    def on_iteration(self, runner, batch: TensorDict) -> None:
        pass


SHRINK_PERTURB_SEED_OFFSET = 3 << 32
"""Seed ``s``'s shrink-and-perturb noise generator is seeded with ``s + SHRINK_PERTURB_SEED_OFFSET``."""


class EnvParameterSchedule:
    """A dynamics change (:class:`~torchrl_nsd.envs.parameter_drift.EnvParameterDrift`) driven by the runner's iteration.

    The runner's seeds share one ``dynamics`` (``runner.base``): its attribute is set for
    iteration 0 when bound, and for iteration ``i + 1`` after iteration ``i``'s batch.
    """

    def __init__(self, drift):
        self.drift = drift

    def bind(self, runner) -> None:
        self.drift.set_clock(runner.base, runner.iteration)

    def on_iteration(self, runner, batch: TensorDict) -> None:
        self.drift.set_clock(runner.base, runner.iteration + 1)
