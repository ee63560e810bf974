"""Compose env + drift, Gaussian/categorical actor, Collector, G(PO)MDP, Adam, Trainer and hooks.

The defaults are the paper's Table 3 (Pendulum-v0 column) and Section 6:
32-32 tanh network, N = 100 trajectories of horizon 200, γ = 0.99, Adam(0.005, β = (0.9, 0.999)),
regime learning rate 1e-5, K = 3, α = 0.05, k = 10, drift ν of Eq. 29 on θ̇.
"""
from __future__ import annotations

import dataclasses
import inspect
import os
import warnings
from dataclasses import dataclass, field

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.checkpoint import Checkpoint
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.record.loggers import Logger
from torchrl.modules import MLP, IndependentNormal, OneHotCategorical, ProbabilisticActor
from torchrl.trainers import DefaultOptimizationStepper, LRSchedulerHook, Trainer

from .._validation import (
    check_bool,
    check_choice,
    check_positive_int,
    check_positive_real,
    check_probability,
    check_reference,
    check_seed,
)
from ..collectors import TensorRolloutCollector
from ..detection.schedule import NSDSchedule
from ..envs import TASKS, ClampedRamp, DriftClockHook, DriftTransform, drift_transforms
from ..envs.schedules import _check_finite_real
from ..objectives import GPOMDPLoss
from ..hooks.detector import NonStationarityDetector
from ..hooks.recorder import IterationRecorder
from ..hooks.progress import IterationProgressBar
from ..hooks.rng import RNGStateHook

__all__ = [
    "NSDConfig", "attach_nsd", "baseline_lr_scheduler", "detection_fields", "detector_kwargs", "drift_schedule",
    "make_detector", "make_nsd_trainer", "schedule_kwargs",
]

# Which consumer takes a setting, declared once on the field (``metadata={"detection": ...}``):
# "schedule": an argument of NSDSchedule (schedule_kwargs); "detector": one of the hook's own
# (NonStationarityDetector: the test and the adaptation, detector_kwargs); "switch": whether and how
# detection runs at all. detection_fields() is every one of them.
_SCHEDULE, _DETECTOR, _SWITCH = ({"detection": g} for g in ("schedule", "detector", "switch"))



@dataclass
class NSDConfig:
    """Every knob of one PG-NSD-RL (or vanilla G(PO)MDP) run.

    Attributes:
        env: ``"pendulum"`` or ``"mountain_car"``.
        num_envs: trajectories per batch N (Table 3: 100).
        horizon: task horizon T (Table 3: 200 for Pendulum, 500 for Mountain Car; ``None`` = task default).
        iterations: learning iterations I (one batch each).
        seed: seed of the env, the policy initialisation and the bootstrap.
        drift: inject the clamped ramp of Eq. 28–29.
        drift_slope: e, the speed of the anomaly, in the paper's units (both tasks observe velocities in them).
        drift_duration: c, the duration of its transient.
        drift_onset: i*, the first perturbed iteration.
        detector: run NSD-RL (``False``: the vanilla G(PO)MDP baseline).
        activation: ī, the iteration at which the detector is armed (paper: i* − 50); ``"auto"``.
        window: k.
        alpha: level of each bootstrap test.
        threshold: CUSUM threshold K.
        num_resamples: bootstrap resamples B.
        rearm_after: iterations after an alarm before re-arming.
        reference: ``"previous"`` (NSD-RL: ``D_i`` against ``D_{i−k}``) or ``"fixed"``: each
            test-half batch against one reference batch per arming
            (:class:`~torchrl_nsd.detection.NSDSchedule`).
        reference_lag: the first fixed reference is the batch of ī − ``reference_lag``.
        lr: Adam's learning rate (Table 3: 0.005), restored on a detection.
        regime_lr: learning rate while the detector is armed (Section 6: 1e-5).
        baseline_regime_lr: also lower the baseline's learning rate at ``activation`` (the
            same schedule as NSD-RL without detection); default ``False``: the baseline keeps ``lr``.
        betas: Adam's (β1, β2).
        gamma: discount factor of G(PO)MDP.
        hidden: hidden layer sizes.
        init_scale: initial standard deviation of the Gaussian policy.
        progress_bar: show a tqdm bar over learning iterations (mean return, m_i).
        num_threads: ``torch.set_num_threads`` applied by :func:`make_nsd_trainer` (``None``: leave
            it). The tensors of one step are tiny ([100, 32]); with 2 intra-op threads on a
            busy 2-core machine a single ``tanh`` was measured at 568 µs against 5 µs with one
            thread, so one thread per run is the default (parallel sweeps use one process per core).
        checkpoint_path: save a TorchRL :class:`~torchrl.checkpoint.Checkpoint` of the whole
            trainer (policy, Adam, collector, detector, drift clock, recorder) here; resume
            with ``trainer.load_from_file(path)``.
        checkpoint_every: save every this many iterations (and at the end).
        fast_collector: collect with :class:`~torchrl_nsd.collectors.TensorRolloutCollector`
            (whole-horizon tensor rollouts: the same batches as torchrl's ``Collector``, ~5x
            faster) when it supports the env and policy; ``False``: torchrl's ``Collector``.
    """

    env: str = "pendulum"
    num_envs: int = 100
    horizon: int | None = None
    iterations: int = 500
    seed: int = 0
    drift: bool = True
    drift_slope: float = 0.2
    drift_duration: float = 20
    drift_onset: int = 300
    detector: bool = field(default=True, metadata=_SWITCH)
    activation: int | str | None = field(default=None, metadata=_SCHEDULE)
    window: int = field(default=10, metadata=_SCHEDULE)
    alpha: float = field(default=0.05, metadata=_DETECTOR)
    threshold: int = field(default=3, metadata=_SCHEDULE)
    num_resamples: int = field(default=1000, metadata=_DETECTOR)
    rearm_after: int = field(default=50, metadata=_SCHEDULE)
    reference: str = field(default="previous", metadata=_SCHEDULE)
    reference_lag: int = field(default=1, metadata=_SCHEDULE)
    lr: float = 0.005
    regime_lr: float = field(default=1e-5, metadata=_DETECTOR)
    baseline_regime_lr: bool = field(default=False, metadata=_SWITCH)
    betas: tuple[float, float] = (0.9, 0.999)
    gamma: float = 0.99
    hidden: tuple[int, ...] = (32, 32)
    init_scale: float = 1.0
    progress_bar: bool = True
    num_threads: int | None = 1
    checkpoint_path: str | None = None
    checkpoint_every: int = 10
    fast_collector: bool = True

    def __post_init__(self):
        check_choice("env", self.env, set(TASKS))
        check_positive_int("num_envs", self.num_envs, minimum=2)
        check_positive_int("iterations", self.iterations)
        if self.horizon is None:
            self.horizon = TASKS[self.env].horizon
        check_positive_int("horizon", self.horizon)
        for name in ("lr", "regime_lr"):  # Adam step sizes; beyond 1 they overflow float32 updates
            if check_positive_real(name, getattr(self, name)) > 1.0:
                raise ValueError(f"{name} must be in (0, 1], got {getattr(self, name)!r}")
        check_positive_real("init_scale", self.init_scale)
        _check_config_fields(self)
        if self.activation is None:
            self.activation = max(0, int(self.drift_onset) - 50)

    @property
    def frames_per_batch(self) -> int:
        return self.num_envs * self.horizon

    @property
    def earliest_activation(self) -> int:
        """The first iteration ī at which detection may act, as a number (``"auto"``: 0, it may
        arm at any iteration). Before it, the detection settings have had no effect on a run."""
        return self.activation if isinstance(self.activation, int) else 0


def _check_config_fields(cfg: NSDConfig) -> None:
    """The checks of :class:`NSDConfig` beyond sizes and learning rates (ValueError).

    ``gamma`` and ``betas`` are checked by :class:`GPOMDPLoss` and :class:`torch.optim.Adam`
    when :func:`make_nsd_trainer` builds them.
    """
    check_positive_int("window", cfg.window, minimum=2)
    check_probability("alpha", cfg.alpha)
    check_positive_int("threshold", cfg.threshold)
    check_positive_int("num_resamples", cfg.num_resamples)
    check_positive_int("rearm_after", cfg.rearm_after)
    check_reference(cfg.reference, cfg.reference_lag)
    check_positive_int("checkpoint_every", cfg.checkpoint_every)
    check_seed("seed", cfg.seed)
    check_positive_int("drift_onset", cfg.drift_onset, minimum=0)
    _check_finite_real("drift_slope", cfg.drift_slope)
    check_positive_real("drift_duration", cfg.drift_duration, allow_zero=True)
    if cfg.activation is not None and cfg.activation != "auto":
        check_positive_int("activation", cfg.activation, minimum=0)
    if not isinstance(cfg.hidden, (tuple, list)):
        raise ValueError(f"hidden must be a tuple of layer sizes, got {cfg.hidden!r}")
    for size in cfg.hidden:
        check_positive_int("hidden sizes", size)
    for name in ("drift", "detector", "baseline_regime_lr", "progress_bar", "fast_collector"):
        if hasattr(cfg, name):
            check_bool(name, getattr(cfg, name))
    if cfg.num_threads is not None:
        check_positive_int("num_threads", cfg.num_threads)
    if cfg.checkpoint_path is not None and not isinstance(cfg.checkpoint_path, (str, os.PathLike)):
        raise ValueError(f"checkpoint_path must be a path or None, got {cfg.checkpoint_path!r}")


def make_task_env(cfg: NSDConfig) -> EnvBase:
    """The batched task ``cfg.env`` (one of the paper's, :data:`~torchrl_nsd.envs.TASKS`) with the
    drift transform (Eq. 28–29) when enabled."""
    task = TASKS[cfg.env]
    base = task.env_class(num_envs=cfg.num_envs, max_steps=cfg.horizon, seed=cfg.seed)
    return TransformedEnv(base, DriftTransform(drift_schedule(cfg), in_keys=["observation"], index=task.drift_index))


def drift_schedule(cfg: NSDConfig) -> ClampedRamp:
    """ν of ``cfg`` (Eq. 29): the clamped ramp, zero everywhere when ``cfg.drift`` is off.

    Both tasks observe their velocity in the paper's units: e applies as it is.
    """
    slope = cfg.drift_slope if cfg.drift else 0.0
    return ClampedRamp(onset=cfg.drift_onset, slope=slope, duration=cfg.drift_duration)


def make_mlp_policy(env: EnvBase, hidden=(32, 32), init_scale: float = 1.0) -> ProbabilisticActor:
    """The paper's 32-32 tanh MLP policy for any env with an ``"observation"`` entry: Gaussian
    (state-independent scale) for a continuous action, categorical (one-hot) for a discrete one.

    Examples:
        >>> from torchrl_nsd.envs import VectorPendulumEnv
        >>> actor = make_mlp_policy(VectorPendulumEnv(num_envs=4))
        >>> actor(VectorPendulumEnv(num_envs=4).reset())["action"].shape
        torch.Size([4, 1])
    """
    obs_dim = env.observation_spec["observation"].shape[-1]
    action_spec = env.full_action_spec[env.action_key]
    discrete = not torch.is_floating_point(torch.zeros((), dtype=action_spec.dtype))
    n_out = action_spec.shape[-1]
    net = MLP(in_features=obs_dim, out_features=n_out, num_cells=list(hidden), activation_class=nn.Tanh)
    if discrete:
        module = TensorDictModule(net, in_keys=["observation"], out_keys=["logits"])
        return ProbabilisticActor(
            module, in_keys=["logits"], distribution_class=OneHotCategorical,
            return_log_prob=True, spec=action_spec,
        )
    scale = AddStateIndependentNormalScale(n_out, init_value=float(torch.log(torch.tensor(init_scale))))
    module = TensorDictModule(nn.Sequential(net, scale), in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module, in_keys=["loc", "scale"], distribution_class=IndependentNormal,
        return_log_prob=True, spec=action_spec,
    )


def _deprecated_alias(old: str, new):
    """``old``, a former name of ``new``: calls it after a ``DeprecationWarning``."""
    def alias(*args, **kwargs):
        warnings.warn(f"{old} is deprecated and will be removed: use {new.__name__}", DeprecationWarning, stacklevel=2)
        return new(*args, **kwargs)
    alias.__name__ = alias.__qualname__ = old
    alias.__doc__ = f"Deprecated name of :func:`{new.__name__}` (it reads as a generic factory)."
    return alias


# the former names, deprecated (they read as generic factories): kept so existing code runs
make_env = _deprecated_alias("make_env", make_task_env)
make_policy = _deprecated_alias("make_policy", make_mlp_policy)


def _declared(cfg: NSDConfig, *groups: str) -> dict:
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.metadata.get("detection") in groups}


def detection_fields() -> frozenset[str]:
    """The :class:`NSDConfig` fields of the detection (declared by their ``metadata``).

    Examples:
        >>> sorted(detection_fields())[:4]
        ['activation', 'alpha', 'baseline_regime_lr', 'detector']
    """
    return frozenset(f.name for f in dataclasses.fields(NSDConfig) if "detection" in f.metadata)


def schedule_kwargs(cfg: NSDConfig) -> dict:
    """The :class:`~torchrl_nsd.detection.NSDSchedule` arguments of ``cfg`` (k, K, ī, re-arming).

    Both engines build Algorithm 1's schedule from this one mapping: the fields declared
    ``"schedule"``.

    Examples:
        >>> sorted(schedule_kwargs(NSDConfig()))
        ['activation', 'rearm_after', 'reference', 'reference_lag', 'threshold', 'window']
    """
    return _declared(cfg, "schedule")


def detector_kwargs(cfg: NSDConfig) -> dict:
    """The :class:`NonStationarityDetector` arguments of ``cfg`` beside its schedule: the test's and
    the adaptation's (the fields declared ``"detector"``), and the seed of the bootstrap."""
    return {**_declared(cfg, "detector"), "seed": cfg.seed}


_SCHEDULE_ARGS = frozenset(inspect.signature(NSDSchedule).parameters) - {"on_arm", "on_alarm", "alpha"}


def _detector(policy, cfg: NSDConfig, optimizer=None, **overrides) -> NonStationarityDetector:
    """The detector of ``cfg``: its :class:`~torchrl_nsd.detection.NSDSchedule` built from
    :func:`schedule_kwargs`, the rest from :func:`detector_kwargs`; ``overrides`` go to whichever takes them."""
    kw = {**detector_kwargs(cfg), **{k: v for k, v in overrides.items() if k not in _SCHEDULE_ARGS}}
    sched = {**schedule_kwargs(cfg), **{k: v for k, v in overrides.items() if k in _SCHEDULE_ARGS}}
    if sched.get("target_arl0") is not None:  # the level of the tests whose ARL0 it targets
        sched["alpha"] = kw.get("alpha", cfg.alpha)
    return NonStationarityDetector(policy, schedule=NSDSchedule(**sched), optimizer=optimizer, **kw)


def make_detector(policy, cfg: NSDConfig, optimizer: torch.optim.Optimizer | None = None) -> NonStationarityDetector:
    """The :class:`NonStationarityDetector` of ``cfg`` (K, α, k, B, ī, regime learning rate, seed).

    ``optimizer``: the optimizer it adapts (default: the trainer's, at ``register``). On an
    alarm the policy's learning rate returns to its value at registration (``cfg.lr`` in
    :func:`make_nsd_trainer`).
    """
    return _detector(policy, cfg, optimizer)


def baseline_lr_scheduler(optimizer: torch.optim.Optimizer, cfg: NSDConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """Vanilla G(PO)MDP with NSD-RL's learning-rate schedule and no detection (``baseline_regime_lr``).

    The learning rate is ``cfg.lr`` for the updates of iterations ``< cfg.activation`` and
    ``cfg.regime_lr`` from then on; step it once per update.
    """
    factor = cfg.regime_lr / cfg.lr
    activation = cfg.activation
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda i: 1.0 if i < activation else factor)


def attach_nsd(
    trainer: Trainer, policy, env: EnvBase | None = None, cfg: NSDConfig | None = None, *, detector: bool | None = None,
    **overrides,
) -> dict:
    """Append the NSD-RL hooks to an existing ``trainer`` (the path a TorchRL user takes).

    Args:
        trainer: a TorchRL ``Trainer`` with an optimizer (or pass ``optimizer=``).
        policy: the probabilistic actor it trains (``return_log_prob=True``).
        env: the training env; its :class:`~torchrl_nsd.envs.DriftTransform` (if any) gets
            its clock hook, and its generator is checkpointed. Any TorchRL env.
        cfg: take the detector's settings (and ``detector``, ``baseline_regime_lr``) from
            an :class:`NSDConfig`; default: :class:`NonStationarityDetector`'s defaults.
        detector: run NSD-RL (default: ``cfg.detector``, or True without ``cfg``).
        **overrides: arguments of :class:`NonStationarityDetector` (override ``cfg``).

    On an alarm the policy's learning rate goes back to the value it had when the hooks
    were attached (the user's own). Registers, in this order: the detector
    (``pre_steps_log``), the iteration recorder (``pre_steps_log``), the drift clock
    (``post_steps``), the RNG state (:class:`~torchrl_nsd.hooks.rng.RNGStateHook`,
    checkpointed only, so that a run resumed from a checkpoint continues exactly). Returns them
    by name.

    Examples:
        >>> trainer, hooks = make_nsd_trainer(iterations=2, num_envs=4, horizon=10, progress_bar=False)
        >>> sorted(hooks)
        ['detector', 'drift_clock', 'policy', 'recorder', 'rng_state']
    """
    hooks = {}
    run_detector = (cfg.detector if cfg is not None else True) if detector is None else bool(detector)
    if run_detector:
        det = NonStationarityDetector(policy, **overrides) if cfg is None else _detector(policy, cfg, **overrides)
        det.register(trainer)
        hooks["detector"] = det
    elif cfg is not None and cfg.baseline_regime_lr:
        hooks["lr_schedule"] = LRSchedulerHook(baseline_lr_scheduler(trainer.optimizer, cfg))
        hooks["lr_schedule"].register(trainer)
    rec = IterationRecorder(detector=hooks.get("detector"))
    rec.register(trainer)
    hooks["recorder"] = rec
    drift = _find_drift(env) if env is not None else None
    if drift is not None:
        clock = DriftClockHook(drift)
        clock.register(trainer)
        hooks["drift_clock"] = clock
    if env is not None:
        hooks["rng_state"] = RNGStateHook(env)
        hooks["rng_state"].register(trainer)
    return hooks


def _find_drift(env) -> DriftTransform | None:
    found = drift_transforms(env)
    return found[0] if found else None


def make_nsd_trainer(
    cfg: NSDConfig | None = None, *, hooks: list | tuple = (), logger: Logger | None = None, **overrides
) -> tuple[Trainer, dict]:
    """Build a plain TorchRL :class:`~torchrl.trainers.Trainer` running PG-NSD-RL.

    Args:
        cfg: the configuration (default: the paper's Pendulum setting).
        hooks: further hooks (objects with ``register(trainer)``) appended after NSD-RL's.
        logger: a TorchRL logger (``CSVLogger``, ``TensorboardLogger``, ``WandbLogger``,
            ``MLFlowLogger``, e.g. from :func:`torchrl.record.loggers.get_logger`); every
            iteration's detector record (``nsd_m``, ``nsd_alarm``, ``nsd_pvalue``, ...) and
            mean return reach it.
        **overrides: fields of :class:`NSDConfig` to change.

    Returns:
        ``(trainer, hooks)`` where ``hooks`` maps ``"detector"``, ``"recorder"``,
        ``"drift_clock"`` and ``"rng_state"`` to the registered hooks (and ``"policy"``).

    Examples:
        >>> trainer, hooks = make_nsd_trainer(iterations=2, num_envs=4, horizon=10, progress_bar=False)
        >>> trainer.train()
        >>> len(hooks["recorder"].rows)
        2
    """
    cfg = NSDConfig(**overrides) if cfg is None else cfg
    if isinstance(hooks, str) or not all(callable(getattr(h, "register", None)) for h in hooks):
        raise ValueError(f"hooks must be a list of hooks with a register(trainer) method, got {hooks!r}")
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    env = make_task_env(cfg)
    policy = make_mlp_policy(env, cfg.hidden, cfg.init_scale)
    collector_kwargs = dict(
        frames_per_batch=cfg.frames_per_batch,
        total_frames=cfg.frames_per_batch * cfg.iterations,
        reset_at_each_iter=True,  # every row of a batch is a trajectory starting at t = 0
    )
    if cfg.fast_collector and TensorRolloutCollector.supports(env, policy):
        collector = TensorRolloutCollector(env, policy, **collector_kwargs)
    else:
        collector = Collector(env, policy, auto_register_policy_transforms=False, **collector_kwargs)
    loss = GPOMDPLoss(policy, gamma=cfg.gamma)
    optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.lr, betas=tuple(cfg.betas))
    trainer = Trainer(
        collector=collector,
        total_frames=cfg.frames_per_batch * cfg.iterations,
        frame_skip=1,
        optim_steps_per_batch=1,
        loss_module=loss,
        optimizer=optimizer,
        optimization_stepper=DefaultOptimizationStepper(),
        progress_bar=False,  # TorchRL's bar counts frames: ours counts iterations
        # the Trainer forwards a key to the logger when more than log_interval frames passed
        # since its last entry: one batch minus one frame logs every iteration
        log_interval=cfg.frames_per_batch - 1,
        logger=logger,
        seed=cfg.seed,
        **(
            {
                "checkpoint": Checkpoint(),
                "save_trainer_file": cfg.checkpoint_path,
                "save_trainer_interval": cfg.frames_per_batch * cfg.checkpoint_every - 1,
            }
            if cfg.checkpoint_path is not None
            else {}
        ),
    )
    registered = attach_nsd(trainer, policy, env, cfg)
    if cfg.progress_bar:
        registered["progress_bar"] = IterationProgressBar(cfg.iterations, registered["recorder"])
        registered["progress_bar"].register(trainer)
    for hook in hooks:
        hook.register(trainer)
    registered["policy"] = policy
    return trainer, registered
