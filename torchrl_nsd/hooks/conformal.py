"""Change detection by betting on a probe's sentinel returns, as a TorchRL trainer hook.

:class:`ConformalChangeDetector` watches the episodes of a
:class:`~torchrl_nsd.collectors.SentinelProbe` with ``copies`` frozen copies of the actor (its
lanes): at every armed iteration it rolls the probe out, ``m`` episodes per copy, and feeds each lane's returns to a Shiryaev–Roberts statistic over conformal p-values
(:mod:`torchrl_nsd.detection.conformal`). Copy ``j`` is re-taken from the learner every
``lifetime`` iterations, staggered by ``lifetime / copies``. Under H0 each lane's returns are i.i.d.
(one frozen policy, a stationary env) whatever the learner does and whatever its collector layout,
so the stated ARL0 holds while the policy learns at its own rate: ``E[τ] ≥ target_arl0``
iterations to a false alarm (optional stopping; no calibration by simulation). Every armed
iteration tests: nothing is skipped, and a change is compared with all the returns a lane has
seen since its copy was taken, not with one batch ``k`` iterations back.

The schedule (arming at ī, re-arming ``rearm_after`` iterations after an alarm) is the one
:class:`~torchrl_nsd.detection.protocol.Schedule` every detector shares
(:class:`~torchrl_nsd.detection.ConformalSchedule`); the adaptation on an alarm is an
:class:`~torchrl_nsd.adaptation.OptimizerReset` (the learner keeps its learning rate while armed:
``regime_lr=None``) unless another is given.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase

from ..adaptation import OptimizerReset
from ..collectors.sentinel import SentinelProbe
from ..detection.conformal import DEFAULT_BETS, ConformalSchedule
from ..detection.protocol import ScheduleDriver, ScheduleRecord
from ._episodes import _EpisodeHook

__all__ = ["ConformalChangeDetector"]


class ConformalChangeDetector(_EpisodeHook):
    """Betting on a probe's sentinel returns (conformal Shiryaev–Roberts), and adaptation, as a trainer hook.

    Args:
        policy: the learner's actor (the probe copies it).
        probe: a :class:`~torchrl_nsd.collectors.SentinelProbe` of the learner's task, with
            ``copies`` (default of the probe: 1) frozen copies, one lane each; two (the
            recommended ``SentinelProbe(env, actor, horizon=H, copies=2)``) leave no iteration
            without a lane that has returns from before it.
        target_arl0: the expected number of iterations to a false alarm is at least this
            (default 16 080: the windowed CUSUM's at the paper's K = 3, α = 0.05).
        lifetime: iterations a copy is held before it is re-taken from the learner.
        bets: the stakes λ of the bettors (each on lower and on higher returns).
        activation: iteration ī at which detection starts.
        rearm_after: iterations of adaptation after an alarm before the detector arms again.
        regime_lr: the policy's learning rate while armed; ``None`` (default) leaves it alone.
            Ignored when ``adaptation`` is given.
        adapt_lr: learning rate restored on an alarm (default: the one at binding).
        optimizer: the optimizer(s) to adapt; default: the trainer's at :meth:`register`.
        adaptation: an adaptation strategy (``on_arm(i)``, ``on_alarm(i)``, ``bind(optimizers, params)``);
            default :class:`~torchrl_nsd.adaptation.OptimizerReset`.
        on_detection: callables ``f(detector, iteration)`` run after each alarm.
        seed: the seed of the tie-breaking draws (lane ``j``: ``seed + j``).

    The learner's batch only gives the record's mean return (of its complete episodes, any
    layout); the probe runs once per armed iteration (``copies · m · horizon`` env steps).

    Examples:
        >>> import torch
        >>> from torchrl.collectors import Collector
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_nsd import DriftTransform, Step, VectorPendulumEnv, make_mlp_policy
        >>> from torchrl_nsd.collectors import SentinelProbe
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> env = VectorPendulumEnv(num_envs=4, max_steps=200, seed=0)
        >>> policy = make_mlp_policy(env)
        >>> drift = DriftTransform(Step(onset=30, magnitude=-5.0), in_keys=["reward"])
        >>> probe_env = TransformedEnv(VectorPendulumEnv(num_envs=8, max_steps=200, seed=1), drift)
        >>> probe = SentinelProbe(probe_env, policy, horizon=20, copies=2)
        >>> det = ConformalChangeDetector(policy, probe, target_arl0=1000, lifetime=20, activation=5,
        ...                               optimizer=torch.optim.Adam(policy.parameters(), lr=1e-3))
        >>> collector = Collector(env, policy, frames_per_batch=64, total_frames=64 * 45,
        ...                       auto_register_policy_transforms=False)
        >>> for batch in collector:  # episodes span batches: the probe does not mind
        ...     log = det.step(batch)
        ...     drift.step_clock()
        >>> det.detections
        [30]
        >>> det.coverage()["share"]
        1.0
    """

    _label = "ConformalChangeDetector"

    def __init__(
        self,
        policy,
        probe: SentinelProbe,
        *,
        target_arl0: float = 16080.0,
        lifetime: int = 40,
        bets: Sequence[float] = DEFAULT_BETS,
        activation: int = 0,
        rearm_after: int = 50,
        regime_lr: float | None = None,
        adapt_lr: float | None = None,
        optimizer: torch.optim.Optimizer | Sequence[torch.optim.Optimizer] | None = None,
        adaptation=None,
        on_detection: Sequence[Callable] = (),
        seed: int = 0,
    ) -> None:
        if not isinstance(probe, SentinelProbe):
            raise ValueError(f"probe must be a SentinelProbe (e.g. SentinelProbe(env, policy, horizon=50, copies=2)), "
                             f"got {type(probe).__name__}")
        if probe.policy is not policy:
            raise ValueError("the probe copies another module than policy: build it as SentinelProbe(env, policy, ...)")
        if isinstance(on_detection, str) or not isinstance(on_detection, Sequence) or not all(map(callable, on_detection)):
            raise ValueError(f"on_detection must be a list of callables, got {on_detection!r}")
        if not callable(getattr(policy, "parameters", None)):
            raise ValueError(f"policy must be a module with parameters(), got {policy!r}")
        self.policy, self.probe = policy, probe
        self._policy_params = list(policy.parameters())
        if adaptation is None:
            adaptation = OptimizerReset(regime_lr=regime_lr, adapt_lr=adapt_lr, params=self._policy_params)
        elif not all(callable(getattr(adaptation, m, None)) for m in ("on_arm", "on_alarm")):
            raise ValueError(f"adaptation must have on_arm(i) and on_alarm(i) methods, got {adaptation!r}")
        self.schedule = ConformalSchedule(
            target_arl0, lanes=probe.copies, lifetime=lifetime, bets=bets, seed=seed, activation=activation,
            rearm_after=rearm_after, on_arm=[adaptation.on_arm], on_alarm=[adaptation.on_alarm, self._notify],
        )
        self.driver = ScheduleDriver([self.schedule])
        self.adaptation = adaptation
        if optimizer is not None:
            adaptation.bind(optimizer, self._policy_params)
        self.on_detection = list(on_detection)
        self._init_episodes(layout="auto", min_episodes=2, first_batch_starts_episodes=True)
        self._set_full_keys()

    @property
    def rule(self):
        """The schedule's :class:`~torchrl_nsd.detection.ConformalRule` (threshold, lanes, statistics)."""
        return self.schedule.rule

    @property
    def statistic(self) -> float:
        """The lanes' summed Shiryaev–Roberts statistic (alarm at :attr:`threshold`)."""
        return sum(s.statistic for s in self.rule.statistics)

    @property
    def threshold(self) -> float:
        """The alarm level of :attr:`statistic` (``copies · target_arl0``)."""
        return self.rule.threshold

    def coverage(self) -> dict:
        """How many armed iterations fed the statistic (``share``: of those armed; every one unless skipped)."""
        armed = [r for r in self.history if r.role == "feed"]
        skipped = sum(1 for r in armed if r.skipped)
        return {"test_iterations": len(armed), "tested": len(armed) - skipped, "skipped": skipped,
                "share": (len(armed) - skipped) / len(armed) if armed else float("nan")}

    def register(self, trainer, name: str = "conformal_detector") -> None:
        """Append the hook to ``trainer`` (stage ``"pre_steps_log"``) and checkpoint its state."""
        self._register(trainer, name, self._policy_params)

    def _lane_returns(self, td: TensorDictBase) -> list[torch.Tensor]:
        """Each lane's returns: per row, the first episode cut at the probe's horizon."""
        returns = self._episode_returns(td).to(torch.float64)  # the library's per-row return, NaN/inf refused
        return [returns[self.probe.lane_rows(j)] for j in range(self.probe.copies)]

    def step(self, batch: TensorDictBase) -> dict:
        """Bet on this iteration's probe returns (armed iterations only); on an alarm, adapt.

        Call it after each collection and before the policy update (a ``Trainer`` calls it at
        ``"pre_steps_log"``). Returns the log dict (``conformal_alarm``, ``conformal_log10_statistic``).
        """
        self._check_clocks()
        mean = self._mean_return(self.episodes(batch))
        (record,) = self.driver.begin([mean])
        result = None
        if record.role == "feed":
            for lane in self.rule.restarting(record.iteration):
                self.probe.refresh(record.iteration, lane=lane)
            lanes = self._lane_returns(self.probe.rollout())
            flat = torch.cat(lanes)
            if float(flat.max() - flat.min()) <= 1e-6 * max(1.0, float(flat.abs().max())):
                self._warn_once("probe_flat", (
                    f"{self._label} iteration {self.iteration}: every one of the probe's {flat.numel()} episodes "
                    f"returned {float(flat[0]):g} (e.g. a policy that survives the whole horizon of "
                    f"{self.probe.horizon} steps with a reward per step): identical returns cannot show a change; "
                    "give the probe a longer horizon"), stacklevel=3)
            result = lanes
        (record,) = self.driver.end([record], {0: result})
        return self._log(record)

    __call__ = step

    def _log(self, record: ScheduleRecord) -> dict:
        record.lr = self._current_lr()
        out = {"conformal_alarm": float(record.alarm), "log_pbar": False}
        if record.value is not None:
            out["conformal_log10_statistic"] = float(record.value)
        return out

    def _notify(self, i: int) -> None:
        for cb in self.on_detection:
            cb(self, i)

    # -- checkpointing ---------------------------------------------------------------
    def state_dict(self) -> dict:
        state = self._state_dict()
        state["probe"] = self.probe.state_dict()
        return state

    def load_state_dict(self, state_dict: dict) -> None:
        self._load_state_dict(state_dict)
        self.probe.load_state_dict(state_dict["probe"])
