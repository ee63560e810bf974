"""Compose env + drift, Gaussian/categorical actor, Collector, G(PO)MDP, Adam, Trainer and hooks.

The defaults are the paper's Table 3 (Pendulum-v0 column) and Section 6:
32-32 tanh network, N = 100 trajectories of horizon 200, γ = 0.99, Adam(0.005, β = (0.9, 0.999)),
regime learning rate 1e-5, K = 3, α = 0.05, k = 10, drift ν of Eq. 29 on θ̇.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.checkpoint import Checkpoint
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.modules import MLP, IndependentNormal, OneHotCategorical, ProbabilisticActor
from torchrl.trainers import DefaultOptimizationStepper, Trainer

from .._validation import (
    check_bool,
    check_choice,
    check_positive_int,
    check_positive_real,
    check_probability,
    check_seed,
)
from ..collectors import TensorRolloutCollector
from ..envs import ClampedRamp, DriftClockHook, DriftTransform, VectorMountainCarEnv, VectorPendulumEnv
from ..envs.schedules import _check_finite_real
from ..objectives import GPOMDPLoss
from ..hooks.detector import NonStationarityDetector
from ..hooks.recorder import IterationRecorder
from ..hooks.rng import RNGStateHook

__all__ = ["NSDConfig", "make_env", "make_policy", "make_detector", "make_nsd_trainer", "attach_nsd"]

# observation component perturbed by the paper's drift: θ̇ for Pendulum, ẋ for Mountain Car
DRIFT_INDEX = {"pendulum": 2, "mountain_car": 1}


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
        lr: Adam's learning rate (Table 3: 0.005), restored on a detection.
        regime_lr: learning rate while the detector is armed (Section 6: 1e-5).
        baseline_regime_lr: also lower the baseline's learning rate at ``activation`` (the
            same schedule as NSD-RL without detection); default ``False``: the baseline keeps ``lr``.
        betas: Adam's (β1, β2).
        gamma: discount factor of G(PO)MDP.
        hidden: hidden layer sizes.
        init_scale: initial standard deviation of the Gaussian policy.
        progress_bar: show the Trainer's tqdm bar.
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
        extra_hooks: further hooks (objects with ``register(trainer)``) appended after NSD-RL's.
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
    detector: bool = True
    activation: int | str | None = None
    window: int = 10
    alpha: float = 0.05
    threshold: int = 3
    num_resamples: int = 1000
    rearm_after: int = 50
    lr: float = 0.005
    regime_lr: float = 1e-5
    baseline_regime_lr: bool = False
    betas: tuple[float, float] = (0.9, 0.999)
    gamma: float = 0.99
    hidden: tuple[int, ...] = (32, 32)
    init_scale: float = 1.0
    progress_bar: bool = True
    num_threads: int | None = 1
    checkpoint_path: str | None = None
    checkpoint_every: int = 10
    fast_collector: bool = True
    extra_hooks: list = field(default_factory=list)

    def __post_init__(self):
        check_choice("env", self.env, set(DRIFT_INDEX))
        check_positive_int("num_envs", self.num_envs, minimum=2)
        check_positive_int("iterations", self.iterations)
        if self.horizon is None:
            self.horizon = 200 if self.env == "pendulum" else 500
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
    if not isinstance(cfg.extra_hooks, (list, tuple)) or not all(
        callable(getattr(h, "register", None)) for h in cfg.extra_hooks
    ):
        raise ValueError(f"extra_hooks must be a list of hooks with a register(trainer) method, got {cfg.extra_hooks!r}")


def make_env(cfg: NSDConfig) -> EnvBase:
    """The batched task of ``cfg`` with the drift transform (Eq. 28–29) when enabled."""
    cls = VectorPendulumEnv if cfg.env == "pendulum" else VectorMountainCarEnv
    base = cls(num_envs=cfg.num_envs, max_steps=cfg.horizon, seed=cfg.seed)
    # both tasks observe their velocity in the paper's units: e applies as it is
    slope = cfg.drift_slope if cfg.drift else 0.0
    schedule = ClampedRamp(onset=cfg.drift_onset, slope=slope, duration=cfg.drift_duration)
    return TransformedEnv(base, DriftTransform(schedule, in_keys=["observation"], index=DRIFT_INDEX[cfg.env]))


def make_policy(env: EnvBase, hidden=(32, 32), init_scale: float = 1.0) -> ProbabilisticActor:
    """A 32-32 tanh network: Gaussian (state-independent scale) or categorical policy.

    Examples:
        >>> from torchrl_nsd.envs import VectorPendulumEnv
        >>> actor = make_policy(VectorPendulumEnv(num_envs=4))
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


def make_detector(policy, cfg: NSDConfig, optimizer: torch.optim.Optimizer | None = None) -> NonStationarityDetector:
    """The :class:`NonStationarityDetector` of ``cfg`` (K, α, k, B, ī, learning rates, seed).

    ``optimizer``: the Adam it resets (default: the trainer's, at ``register``).
    """
    return NonStationarityDetector(
        policy,
        window=cfg.window,
        alpha=cfg.alpha,
        threshold=cfg.threshold,
        num_resamples=cfg.num_resamples,
        activation=cfg.activation,
        regime_lr=cfg.regime_lr,
        adapt_lr=cfg.lr,
        rearm_after=cfg.rearm_after,
        seed=cfg.seed,
        optimizer=optimizer,
    )


def attach_nsd(trainer: Trainer, policy, env: EnvBase, cfg: NSDConfig) -> dict:
    """Append the NSD-RL hooks to an existing ``trainer`` (the path a TorchRL user takes).

    Registers, in this order: the detector (``pre_steps_log``), the iteration recorder
    (``pre_steps_log``), the drift clock (``post_steps``) and the RNG state
    (:class:`~torchrl_nsd.hooks.rng.RNGStateHook`, checkpointed only, so that a run
    resumed from a checkpoint continues exactly). Returns them by name.
    """
    hooks = {}
    if cfg.detector:
        det = make_detector(policy, cfg)
        det.register(trainer)
        hooks["detector"] = det
    elif cfg.baseline_regime_lr:
        hooks["lr_schedule"] = _BaselineLR(cfg.activation, cfg.regime_lr)
        hooks["lr_schedule"].register(trainer)
    rec = IterationRecorder(detector=hooks.get("detector"))
    rec.register(trainer)
    hooks["recorder"] = rec
    drift = _find_drift(env)
    if drift is not None:
        clock = DriftClockHook(drift)
        clock.register(trainer)
        hooks["drift_clock"] = clock
    hooks["rng_state"] = RNGStateHook(env)
    hooks["rng_state"].register(trainer)
    for hook in cfg.extra_hooks:
        hook.register(trainer)
    return hooks


def _find_drift(env) -> DriftTransform | None:
    t = getattr(env, "transform", None)
    if isinstance(t, DriftTransform):
        return t
    for sub in getattr(t, "transforms", []) or []:
        if isinstance(sub, DriftTransform):
            return sub
    return None


class _BaselineLR:
    """Vanilla G(PO)MDP with the regime learning rate from ``activation`` on (no detection)."""

    def __init__(self, activation: int, regime_lr: float):
        self.activation, self.regime_lr, self.iteration = activation, regime_lr, 0

    def __call__(self, batch):
        if self.iteration == self.activation:
            for g in self.trainer.optimizer.param_groups:
                g["lr"] = self.regime_lr
        self.iteration += 1

    def register(self, trainer, name="baseline_lr"):
        self.trainer = trainer
        trainer.register_op("pre_steps_log", self)
        trainer.register_module(name, self)

    def state_dict(self):
        return {"iteration": self.iteration}

    def load_state_dict(self, sd):
        self.iteration = sd["iteration"]


def make_nsd_trainer(cfg: NSDConfig | None = None, **overrides) -> tuple[Trainer, dict]:
    """Build a plain TorchRL :class:`~torchrl.trainers.Trainer` running PG-NSD-RL.

    Args:
        cfg: the configuration (default: the paper's Pendulum setting).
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
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    env = make_env(cfg)
    policy = make_policy(env, cfg.hidden, cfg.init_scale)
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
        progress_bar=cfg.progress_bar,
        log_interval=cfg.frames_per_batch,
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
    hooks = attach_nsd(trainer, policy, env, cfg)
    hooks["policy"] = policy
    return trainer, hooks
