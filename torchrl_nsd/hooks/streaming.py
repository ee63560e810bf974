"""Page–Hinkley or ADWIN on the mean return as a TorchRL trainer hook, with NSD-RL's adaptation.

:class:`StreamingChangeDetector` is the streaming counterpart of
:class:`~torchrl_nsd.hooks.NonStationarityDetector`: instead of testing ``D_i`` against ``D_{i−k}``
it feeds one number per iteration, the mean return of the episodes that completed in the batch
(assembled from any collector layout by an :class:`~torchrl_nsd.estimators.EpisodeAssembler`),
standardised by the noise scale, to a river detector
(:class:`~torchrl_nsd.detection.PageHinkleyDetector`, :class:`~torchrl_nsd.detection.ADWINDetector`).
The schedule (arming at ī, re-arming ``rearm_after`` iterations after an alarm, the noise scale) is a
:class:`~torchrl_nsd.detection.StreamingSchedule`, the one the benchmark's
:class:`~torchrl_nsd.experiments.benchmark.StreamingObserver` drives, and the adaptation (regime
learning rate while armed, optimizer reset on an alarm) is an
:class:`~torchrl_nsd.adaptation.OptimizerReset` unless another strategy is given.

The noise scale σ, unless ``scale`` is given, is the standard error of the mean return of the last
batch before ī (of ī's batch when ī = 0): ``sd(episode returns) / sqrt(n)``. The values fed,
``R_i / σ``, then have unit-Gaussian noise on a stationary stream, the noise model ``target_arl0``
calibrates on. A batch with fewer than ``min_episodes`` complete episodes feeds nothing: its
record says ``skipped`` (one ``UserWarning``).
"""
from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase

from ..adaptation import OptimizerReset
from ..detection.protocol import ScheduleDriver, ScheduleRecord, SkippedTest
from ..detection.streaming import StreamingDetector
from ..detection.streaming_schedule import STREAMING_DETECTORS, StreamingSchedule
from ._episodes import _EpisodeHook

__all__ = ["StreamingChangeDetector"]

logger = logging.getLogger(__name__)


def _make_schedule(detector, params, target_arl0, value_scale, calibration_seed, **kwargs) -> StreamingSchedule:
    """The schedule of a detector given by name (optionally calibrated) or as an instance."""
    if isinstance(detector, StreamingDetector):
        if target_arl0 is not None or params is not None:
            raise ValueError("give either a StreamingDetector instance, or a detector name with "
                             "target_arl0=/params=, not both")
        return StreamingSchedule.like(detector, value_scale=value_scale, **kwargs)
    if not isinstance(detector, str) or detector not in STREAMING_DETECTORS:
        raise ValueError(
            f"detector must be one of {sorted(STREAMING_DETECTORS)} or a StreamingDetector instance, got {detector!r}"
        )
    cls, params = STREAMING_DETECTORS[detector], dict(params or {})
    if target_arl0 is not None:  # on the noise of the standardised stream: Gaussian, sd value_scale
        params = cls.from_arl0(target_arl0, noise_scale=value_scale, seed=calibration_seed, **params).params
        logger.info("%s calibrated to an ARL0 of %g iterations: %s", cls.__name__, target_arl0, params)
    return StreamingSchedule(cls, params, value_scale=value_scale, **kwargs)


class StreamingChangeDetector(_EpisodeHook):
    """Page–Hinkley / ADWIN change detection on the mean return, and adaptation, as a trainer hook.

    Args:
        detector: ``"page_hinkley"``, ``"adwin"``, or a :class:`~torchrl_nsd.detection.StreamingDetector`
            instance whose class and parameters the schedule uses (a fresh copy at each arming).
        params: with a name, the detector's parameters (e.g. ``{"threshold": 20.0}``; with
            ``target_arl0``, the ones held fixed while the sensitivity is calibrated).
        target_arl0: with a name, calibrate the sensitivity (Page–Hinkley ``threshold``, ADWIN
            ``delta``) so that the expected number of iterations to a false alarm on the
            standardised stream (unit Gaussian noise) is this (:meth:`~torchrl_nsd.detection.StreamingDetector.from_arl0`).
        activation: iteration ī at which detection starts.
        rearm_after: iterations of adaptation after an alarm before a fresh detector is armed.
        regime_lr: the policy's learning rate while armed; ``None`` leaves it alone. Ignored when
            ``adaptation`` is given.
        adapt_lr: learning rate restored on an alarm (default: the one at binding).
        optimizer: the optimizer(s) to adapt; default: the trainer's at :meth:`register`.
        adaptation: an adaptation strategy (``on_arm(i)``, ``on_alarm(i)``, ``bind(optimizers, params)``);
            default :class:`~torchrl_nsd.adaptation.OptimizerReset`.
        policy: optionally the policy, so that the learning rates are set on its parameter groups
            only (default: every group of the optimizer).
        scale: the noise scale σ (in return units); ``None``: measured (see the module docstring).
        value_scale: the values fed are ``value_scale * R_i / σ``.
        min_episodes: a batch with fewer complete episodes feeds nothing (at least 2: the
            standard error needs two).
        layout: ``"auto"`` (whole episodes of any collector batch) or ``"rows"`` (each row one
            trajectory from ``t = 0``).
        reward_key, done_key, mask_key: full nested keys, kept for compatibility:
            ``reward_key=("next", "r")`` is ``set_keys(reward="r")``. ``None`` (the default) keeps
            the default entries (``tensor_keys``).
        first_batch_starts_episodes: see :class:`~torchrl_nsd.estimators.EpisodeAssembler`.
        on_detection: callables ``f(detector, iteration)`` run after each alarm.
        calibration_seed: the seed of the simulated streams of ``target_arl0``.

    Examples:
        >>> import torch
        >>> from torchrl.collectors import Collector
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_nsd import DriftTransform, Step, StreamingChangeDetector, VectorPendulumEnv, make_mlp_policy
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> drift = DriftTransform(Step(onset=8, magnitude=-5.0), in_keys=["reward"])
        >>> env = TransformedEnv(VectorPendulumEnv(num_envs=16, max_steps=20, seed=0), drift)
        >>> policy = make_mlp_policy(env)
        >>> opt = torch.optim.Adam(policy.parameters(), lr=5e-3)
        >>> det = StreamingChangeDetector("page_hinkley", params={"threshold": 20.0, "min_instances": 3},
        ...                               activation=2, rearm_after=10, optimizer=opt)
        >>> collector = Collector(env, policy, frames_per_batch=320, total_frames=320 * 12,
        ...                       reset_at_each_iter=True, auto_register_policy_transforms=False)
        >>> for batch in collector:
        ...     log = det.step(batch)
        ...     drift.step_clock()
        >>> det.detections, opt.param_groups[0]["lr"]
        ([10], 0.005)

        The entries read are renamed with :meth:`set_keys` (``reward`` and ``done`` are leaf names
        read under ``"next"``, as in TorchRL's losses); the episode assembler follows:

        >>> det.set_keys(reward="my_r")
        >>> det.reward_key, det.assembler.keys[0]
        (('next', 'my_r'), ('next', 'my_r'))
    """

    _label = "StreamingChangeDetector"

    def __init__(
        self,
        detector: str | StreamingDetector = "page_hinkley",
        *,
        params: dict | None = None,
        target_arl0: float | None = None,
        activation: int = 0,
        rearm_after: int = 50,
        regime_lr: float | None = 1e-5,
        adapt_lr: float | None = None,
        optimizer: torch.optim.Optimizer | Sequence[torch.optim.Optimizer] | None = None,
        adaptation=None,
        policy=None,
        scale: float | None = None,
        value_scale: float = 1.0,
        min_episodes: int = 2,
        layout: str = "auto",
        reward_key=None,
        done_key=None,
        mask_key=None,
        first_batch_starts_episodes: bool = True,
        on_detection: Sequence[Callable] = (),
        calibration_seed: int = 0,
    ) -> None:
        if isinstance(on_detection, str) or not isinstance(on_detection, Sequence) or not all(map(callable, on_detection)):
            raise ValueError(f"on_detection must be a list of callables, got {on_detection!r}")
        if policy is not None and not callable(getattr(policy, "parameters", None)):
            raise ValueError(f"policy must be a module with parameters(), got {policy!r}")
        self._policy_params = None if policy is None else list(policy.parameters())
        if adaptation is None:
            adaptation = OptimizerReset(regime_lr=regime_lr, adapt_lr=adapt_lr, params=self._policy_params)
        elif not all(callable(getattr(adaptation, m, None)) for m in ("on_arm", "on_alarm")):
            raise ValueError(f"adaptation must have on_arm(i) and on_alarm(i) methods, got {adaptation!r}")
        self.schedule = _make_schedule(
            detector, params, target_arl0, value_scale, calibration_seed, activation=activation,
            rearm_after=rearm_after, scale=scale, on_arm=[adaptation.on_arm], on_alarm=[adaptation.on_alarm, self._notify],
        )
        self.driver = ScheduleDriver([self.schedule])
        self.adaptation = adaptation
        if optimizer is not None:
            adaptation.bind(optimizer, self._policy_params)
        self.on_detection = list(on_detection)
        self._init_episodes(
            layout=layout, min_episodes=min_episodes, first_batch_starts_episodes=first_batch_starts_episodes,
        )
        self._set_full_keys(reward=reward_key, done=done_key, mask=mask_key)

    # -- views of the schedule (iteration, detections, history, activation: the base's) --
    @property
    def params(self) -> dict:
        """The parameters of the streaming detector (calibrated ones with ``target_arl0``)."""
        return dict(self.schedule.params)

    def register(self, trainer, name: str = "streaming_detector") -> None:
        """Append the hook to ``trainer`` (stage ``"pre_steps_log"``) and checkpoint its state."""
        self._register(trainer, name, self._policy_params)

    # -- one iteration ---------------------------------------------------------------
    def step(self, batch: TensorDictBase) -> dict:
        """Feed the mean return of the batch's complete episodes; on an alarm, adapt.

        Call it after each collection and before the policy update (a ``Trainer`` calls it at
        ``"pre_steps_log"``). Returns the iteration's log dict (``streaming_alarm``,
        ``streaming_value`` when a value was fed, ``streaming_episodes``).
        """
        self._check_clocks()
        returns = self._episode_returns(self.episodes(batch))
        n = 0 if returns is None else int(returns.numel())
        if n < self.min_episodes:
            self._warn_once(
                "insufficient", f"{self._label} iteration {self.iteration}: the batch holds {n} complete episodes "
                f"(min_episodes={self.min_episodes}); nothing is fed to the detector (this warning is shown once; "
                "the history's records say skipped=...)",
            )
            mean = sem = None
            skipped = SkippedTest(f"{n} complete episodes < min_episodes={self.min_episodes}")
        else:
            returns = returns.to(torch.float64)
            mean, sem, skipped = float(returns.mean()), float(returns.std() / math.sqrt(n)), None
        records = self.driver.begin([mean], noise_scales=[sem], episodes=[n])
        (record,) = self.driver.end(records, {0: skipped})
        return self._log(record)

    __call__ = step

    def _log(self, record: ScheduleRecord) -> dict:
        record.lr = self._current_lr()
        out = {"streaming_alarm": float(record.alarm), "streaming_episodes": float(record.episodes),
               "log_pbar": False}
        if record.value is not None:
            out["streaming_value"] = float(record.value)
        return out

    def _notify(self, i: int) -> None:
        for cb in self.on_detection:
            cb(self, i)

    # -- checkpointing ---------------------------------------------------------------
    def state_dict(self) -> dict:
        return self._state_dict()

    def load_state_dict(self, state_dict: dict) -> None:
        self._load_state_dict(state_dict)
