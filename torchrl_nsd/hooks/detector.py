"""NSD-RL as a TorchRL trainer hook: Algorithm 1 (PG-NSD-RL), lines 5–20.

:class:`NonStationarityDetector` runs at the trainer's ``"pre_steps_log"`` stage, i.e. after the
batch ``D_i`` has been collected by π_{θ_i} and before the policy update of line 21. It

* stores ``(D_i, θ_i)`` in the first half of each window of 2k iterations (line 6),
* in the second half tests ``D_i`` against ``D_{i−k}`` (lines 9–10, :func:`change_test`)
  and feeds the outcome to a :class:`~torchrl_nsd.detection.WindowedCUSUM` (Eq. 25–26),
* holds Adam's learning rate at the regime value while armed (paper: 1e-5) and, on an
  alarm, resets Adam's moments and step count and restores the adaptation learning rate
  (paper: 0.005, line 18), then re-arms after ``rearm_after`` iterations (line 17).
"""
from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictModule
from torchrl.trainers import TrainerHookBase

from .._trajectories import valid_step_mask
from .._validation import check_key, check_positive_int, check_positive_real, check_probability, check_seed
from ..detection.batch_comparison import ChangeTestResult, change_test
from ..detection.cusum import WindowedCUSUM, threshold_for_arl0
from ..estimators import PerDecisionISEstimator

__all__ = ["NonStationarityDetector", "reset_adam"]

logger = logging.getLogger(__name__)


def reset_adam(optimizer: torch.optim.Optimizer, lr: float | None = None) -> None:
    """Erase Adam's first and second moments and step counts (Section 5); optionally set ``lr``."""
    if not isinstance(optimizer, (torch.optim.Adam, torch.optim.AdamW)):
        raise ValueError(f"reset_adam needs a torch.optim.Adam optimizer, got {type(optimizer).__name__}")
    optimizer.state.clear()  # Adam re-creates exp_avg, exp_avg_sq and step lazily at the next step
    if lr is not None:
        _set_lr(optimizer, lr)


def _behaviour_log_prob_key(policy):
    """The key where a probabilistic actor writes the log-probability of its actions, if it does."""
    for module in policy.modules():
        if isinstance(module, ProbabilisticTensorDictModule) and module.return_log_prob:
            return module.log_prob_key
    return None


def _as_tensordict(value, batch_size) -> TensorDictBase:
    """A stored batch or parameter set as a TensorDict.

    A TorchRL :class:`~torchrl.checkpoint.Checkpoint` round-trips the TensorDicts nested in a
    hook's state dict as plain nested dicts, which lose their batch size: rebuild them.
    """
    if isinstance(value, TensorDictBase):
        return value
    if batch_size is None:  # a state dict written before the batch size was saved
        return TensorDict(value, batch_size=[]).auto_batch_size_(batch_dims=2)
    return TensorDict(value, batch_size=[int(s) for s in batch_size])


def _set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    for group in optimizer.param_groups:
        if isinstance(group["lr"], torch.Tensor):
            group["lr"].fill_(lr)
        else:
            group["lr"] = lr


class NonStationarityDetector(TrainerHookBase):
    """PG-NSD-RL's change detector and adaptation (Algorithm 1) as a trainer hook.

    Args:
        policy: the probabilistic actor being trained (``ProbabilisticActor`` with a
            Gaussian or categorical distribution and ``return_log_prob=True``).
        window: k, the distance between the compared iterations (windows are 2k long).
        alpha: level α of each bootstrap test.
        threshold: CUSUM threshold K (alarm when m_i ≥ K, Eq. 26). Mutually exclusive
            with ``target_arl0``; default 3 (the paper's value).
        target_arl0: choose the smallest K whose ARL0 (Eq. 27) reaches this many tests.
        num_resamples: bootstrap resamples B.
        activation: iteration ī at which detection starts, or ``"auto"`` to start once the
            mean return has converged (see ``convergence_window``/``convergence_rtol``).
        regime_lr: Adam's learning rate while the detector is armed (paper: 1e-5);
            ``None`` leaves it alone.
        adapt_lr: learning rate restored on an alarm; default: the optimizer's learning
            rate at registration (paper: 0.005).
        rearm_after: iterations of adaptation after an alarm before re-arming (with
            ``activation="auto"`` the convergence rule re-arms instead).
        on_detection: callables ``f(detector, iteration)`` run after each alarm.
        optimizer: the Adam optimizer to reset; default: the trainer's at :meth:`register`.
        estimator: the PDIS estimator (default keys: ``"action_log_prob"``, ``("next", "reward")``).
        action_key: the action entry of the batch.
        convergence_window: iterations compared by the ``"auto"`` activation rule.
        convergence_rtol: the mean return of the last ``convergence_window / 2``
            iterations must be within this relative distance of the previous half.
        seed: seed of the bootstrap's generator.

    Examples:
        >>> from torchrl_nsd import make_nsd_trainer, NSDConfig   # doctest: +SKIP
        >>> trainer = make_nsd_trainer(NSDConfig(iterations=20))           # doctest: +SKIP
        >>> trainer.train()                                                 # doctest: +SKIP
    """

    def __init__(
        self,
        policy,
        *,
        window: int = 10,
        alpha: float = 0.05,
        threshold: int | None = None,
        target_arl0: float | None = None,
        num_resamples: int = 1000,
        activation: int | str = 0,
        regime_lr: float | None = 1e-5,
        adapt_lr: float | None = None,
        rearm_after: int = 50,
        on_detection: Sequence[Callable] = (),
        optimizer: torch.optim.Optimizer | None = None,
        estimator: PerDecisionISEstimator | None = None,
        action_key="action",
        convergence_window: int = 20,
        convergence_rtol: float = 0.05,
        seed: int = 0,
    ) -> None:
        if not hasattr(policy, "get_dist"):
            raise ValueError("policy must be a probabilistic actor exposing get_dist(), e.g. ProbabilisticActor")
        lp_key = _behaviour_log_prob_key(policy)
        if lp_key is None:
            raise ValueError(
                "policy must store the behaviour log-probability: build it with return_log_prob=True"
            )
        window = check_positive_int("window", window, minimum=2)
        alpha = check_probability("alpha", alpha)
        if threshold is not None and target_arl0 is not None:
            raise ValueError("give either threshold or target_arl0, not both")
        if target_arl0 is not None:
            threshold = threshold_for_arl0(check_positive_real("target_arl0", target_arl0), alpha)
        threshold = check_positive_int("threshold", 3 if threshold is None else threshold)
        if activation != "auto":
            activation = check_positive_int("activation", activation, minimum=0)
        if regime_lr is not None:
            regime_lr = check_positive_real("regime_lr", regime_lr)
        if adapt_lr is not None:
            adapt_lr = check_positive_real("adapt_lr", adapt_lr)
        if optimizer is not None:
            self._check_adam(optimizer)
        if isinstance(on_detection, str) or not isinstance(on_detection, Sequence):
            raise ValueError(f"on_detection must be a list of callables, got {on_detection!r}")
        for cb in on_detection:
            if not callable(cb):
                raise ValueError(f"on_detection entries must be callable, got {cb!r}")
        if estimator is not None and not isinstance(estimator, PerDecisionISEstimator):
            raise ValueError(f"estimator must be a PerDecisionISEstimator, got {type(estimator).__name__}")
        action_key = check_key("action_key", action_key)
        seed = check_seed("seed", seed)
        self.policy = policy
        self.alpha = alpha
        self.threshold = threshold
        self.num_resamples = check_positive_int("num_resamples", num_resamples)
        self.activation = activation
        self.regime_lr = regime_lr
        self.adapt_lr = adapt_lr
        self.rearm_after = check_positive_int("rearm_after", rearm_after)
        self.on_detection = list(on_detection)
        self.optimizer = optimizer
        if estimator is None:  # the behaviour log-prob is where the actor writes it
            estimator = PerDecisionISEstimator(behaviour_log_prob_key=lp_key)
        self.estimator = estimator
        self.action_key = action_key
        self.convergence_window = check_positive_int("convergence_window", convergence_window, minimum=2)
        self.convergence_rtol = check_positive_real("convergence_rtol", convergence_rtol)
        self.cusum = WindowedCUSUM(window, threshold)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.iteration = 0
        self.detections: list[int] = []
        self.history: list[dict] = []
        self._returns: list[float] = []
        self._buffer: dict[int, tuple[TensorDictBase, TensorDictBase]] = {}
        self._armed_once = False

    # -- configuration ---------------------------------------------------------------
    @staticmethod
    def _check_adam(optimizer) -> None:
        if not isinstance(optimizer, (torch.optim.Adam, torch.optim.AdamW)):
            raise ValueError(
                "NSD-RL adapts by resetting Adam's moments: the optimizer must be torch.optim.Adam, "
                f"got {type(optimizer).__name__}"
            )

    @property
    def window(self) -> int:
        return self.cusum.window

    def register(self, trainer, name: str = "nsd_detector") -> None:
        """Append the hook to ``trainer`` (stage ``"pre_steps_log"``) and checkpoint its state."""
        if self.optimizer is None:
            if getattr(trainer, "optimizer", None) is None:
                raise ValueError("the trainer has no optimizer: pass optimizer= to NonStationarityDetector")
            self._check_adam(trainer.optimizer)
            self.optimizer = trainer.optimizer
        if self.adapt_lr is None:
            lr = self.optimizer.param_groups[0]["lr"]
            self.adapt_lr = float(lr)
        trainer.register_op("pre_steps_log", self)
        trainer.register_module(name, self)

    # -- Algorithm 1 -----------------------------------------------------------------
    def _mean_return(self, batch: TensorDictBase) -> float:
        reward = self.estimator_reward(batch)
        mask = valid_step_mask(batch, self.estimator.done_key, self.estimator.mask_key)
        reward = torch.where(mask, reward, torch.zeros((), dtype=reward.dtype))  # padding may hold garbage
        total = reward.sum()
        if not bool(torch.isfinite(reward).all()):
            raise ValueError(
                f"NSD-RL iteration {self.iteration}: the batch's {self.estimator.reward_key!r} holds NaN "
                "or inf values in valid steps (a broken env?); the change test needs finite rewards"
            )
        return float(total / batch.shape[0])

    def estimator_reward(self, batch: TensorDictBase) -> torch.Tensor:
        reward = batch.get(self.estimator.reward_key)
        return reward.reshape(batch.shape) if reward.numel() == batch.numel() else reward

    def _converged(self) -> bool:
        w = self.convergence_window
        if len(self._returns) < w:
            return False
        recent = torch.tensor(self._returns[-w:], dtype=torch.float64)
        first, second = recent[: w // 2].mean(), recent[w // 2 :].mean()
        return bool((second - first).abs() <= self.convergence_rtol * first.abs().clamp_min(1e-12))

    def _arm(self, iteration: int) -> None:
        self.cusum.activate(iteration)
        self._buffer.clear()
        self._armed_once = True
        if self.regime_lr is not None and self.optimizer is not None:
            _set_lr(self.optimizer, self.regime_lr)
        logger.info("NSD-RL armed at iteration %d", iteration)

    def _maybe_arm(self, i: int) -> None:
        if self.cusum.active:
            return
        last = self.detections[-1] if self.detections else None
        if self.activation == "auto":
            if (last is None or i - last >= self.rearm_after // 2) and self._converged():
                self._arm(i)
        elif last is None:
            if i >= self.activation and not self._armed_once:
                self._arm(i)
        elif i - last >= self.rearm_after:
            self._arm(i)

    def _snapshot(self, batch: TensorDictBase) -> TensorDictBase:
        keys = list(self.policy.in_keys) + [
            self.action_key,
            self.estimator.behaviour_log_prob_key,
            self.estimator.reward_key,
            self.estimator.done_key,
            self.estimator.mask_key,
        ]
        return batch.select(*keys, strict=False).clone()

    def _params(self) -> TensorDictBase:
        return TensorDict.from_module(self.policy).data

    def __call__(self, batch: TensorDictBase) -> dict:
        record = self.begin_iteration(self._mean_return(batch))
        i, role = record["iteration"], record["role"]
        result = None
        if role == "store":  # line 6
            self._buffer[i] = (self._snapshot(batch), self._params().clone())
        elif role == "test":  # lines 9–10
            ref = self._buffer.pop(self.cusum.reference_iteration(i), None)
            if ref is None:
                raise RuntimeError(f"no stored batch for iteration {self.cusum.reference_iteration(i)}")
            result = change_test(
                self.policy,
                batch,
                self._params(),
                ref[0],
                ref[1],
                estimator=self.estimator,
                alpha=self.alpha,
                num_resamples=self.num_resamples,
                generator=self.generator,
                action_key=self.action_key,
            )
        return self.end_iteration(record, result)

    def begin_iteration(self, mean_return: float) -> dict:
        """First half of one iteration: record ``mean_return``, arm if due, return the role.

        :meth:`__call__` is ``begin_iteration`` → store or test → :meth:`end_iteration`. An
        engine that stores batches and computes the change tests itself (e.g. many seeds at
        once, :class:`~torchrl_nsd.engines.seed_batched.SeedBatchedRunner`) calls the two
        halves around its own test, so that Algorithm 1's schedule (arming, windows, CUSUM,
        Adam reset, re-arming) is this class's in every engine.

        Returns:
            The iteration's record so far: ``iteration``, ``role`` (``"store"``, ``"test"`` or
            ``None``) and ``mean_return``.
        """
        i = self.iteration
        self._returns.append(float(mean_return))
        self._maybe_arm(i)
        return {"iteration": i, "role": self.cusum.role(i), "mean_return": self._returns[-1]}

    def end_iteration(self, record: dict, result: ChangeTestResult | None = None) -> dict:
        """Second half: feed the test ``result`` (role ``"test"``) to the CUSUM, adapt on an alarm.

        Returns:
            The trainer-log dict of the iteration (``nsd_m``, ``nsd_alarm``, ``nsd_pvalue``, ...).
        """
        i = record["iteration"]
        if i != self.iteration:
            raise RuntimeError(f"end_iteration for iteration {i}, but the detector is at {self.iteration}")
        alarm = False
        if record["role"] == "test":
            if result is None:
                raise ValueError(f"iteration {i} is a test iteration: end_iteration needs its change-test result")
            if min(result.ess_new, result.ess_old) < 2.0:
                logger.warning(
                    "NSD-RL iteration %d: degenerate change test (effective sample size %.3g < 2): "
                    "the compared policies are too far apart for importance sampling, so this "
                    "test carries no information", i, min(result.ess_new, result.ess_old),
                )
            alarm = self.cusum.update(i, result.reject)  # Eq. 25–26
            record.update(
                pvalue=result.pvalue,
                statistic=result.statistic,
                reject=result.reject,
                ess=min(result.ess_new, result.ess_old),
                estimate_new=result.estimate_new,
                estimate_old=result.estimate_old,
            )
            if alarm:
                self._on_alarm(i)
        record.update(m=self.cusum.statistic, alarm=alarm, lr=self._current_lr())
        self.history.append(record)
        self.iteration += 1
        out = {"nsd_m": float(record["m"]), "nsd_alarm": float(alarm), "log_pbar": False}
        for key in ("pvalue", "statistic", "ess"):
            if key in record:
                out[f"nsd_{key}"] = float(record[key])
        return out

    def _current_lr(self) -> float | None:
        if self.optimizer is None:
            return None
        lr = self.optimizer.param_groups[0]["lr"]
        return float(lr)

    def _on_alarm(self, i: int) -> None:
        """Lines 16–18: record, reset Adam, restore the learning rate, prepare re-arming."""
        self.detections.append(i)
        self._buffer.clear()
        if self.optimizer is not None:
            reset_adam(self.optimizer, self.adapt_lr)
        logger.info("NSD-RL: change detected at iteration %d", i)
        for cb in self.on_detection:
            cb(self, i)

    # -- checkpointing ---------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "iteration": self.iteration,
            "cusum": self.cusum.state_dict(),
            "generator": self.generator.get_state(),
            "detections": list(self.detections),
            "history": [dict(r) for r in self.history],
            "returns": list(self._returns),
            "armed_once": self._armed_once,
            "adapt_lr": self.adapt_lr,
            "buffer": {
                int(k): {"batch": b, "params": p, "batch_size": list(b.batch_size)}
                for k, (b, p) in self._buffer.items()
            },
        }

    def load_state_dict(self, state_dict: dict) -> None:
        self.iteration = int(state_dict["iteration"])
        self.cusum.load_state_dict(state_dict["cusum"])
        self.generator.set_state(state_dict["generator"])
        self.detections = [int(d) for d in state_dict["detections"]]
        self.history = [dict(r) for r in state_dict["history"]]
        self._returns = [float(r) for r in state_dict["returns"]]
        self._armed_once = bool(state_dict["armed_once"])
        self.adapt_lr = state_dict["adapt_lr"]
        self._buffer = {
            int(k): (_as_tensordict(v["batch"], v.get("batch_size")), _as_tensordict(v["params"], []))
            for k, v in state_dict["buffer"].items()
        }
        # the learning rate follows the restored phase (armed: regime, adapting: adapt_lr)
        if self.optimizer is not None:
            if self.cusum.active and self.regime_lr is not None:
                _set_lr(self.optimizer, self.regime_lr)
            elif self._armed_once and self.adapt_lr is not None:
                _set_lr(self.optimizer, self.adapt_lr)
