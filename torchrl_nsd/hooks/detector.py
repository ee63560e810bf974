"""NSD-RL as a TorchRL trainer hook: Algorithm 1 (PG-NSD-RL), lines 5–20, on TensorDict batches.

:class:`NonStationarityDetector` runs at the trainer's ``"pre_steps_log"`` stage, i.e. after the
batch ``D_i`` has been collected by π_{θ_i} and before the policy update of line 21. It is a thin
adapter: the schedule (arming, windows, CUSUM, alarm, re-arming, the stored batches) is a
:class:`~torchrl_nsd.detection.NSDSchedule`, the test of lines 9–10 is
:func:`~torchrl_nsd.detection.change_test`, and the adaptation (regime learning rate while
armed, optimizer reset on an alarm) is a strategy such as
:class:`~torchrl_nsd.adaptation.OptimizerReset`. The seed-batched engine drives the same schedule
and adaptation objects.

Without a ``Trainer``, call :meth:`NonStationarityDetector.step` after each collection.

What ``D_i`` is. The detector accepts every batch layout a TorchRL collector yields (see
:mod:`torchrl_nsd.estimators.episodes`) and tests whole episodes only: ``D_i`` is the set of
episodes that *completed* in iteration ``i``, assembled from their fragments by an
:class:`~torchrl_nsd.estimators.EpisodeAssembler`. With ``reset_at_each_iter=True`` (each row one
episode starting at ``t = 0``) that is the batch itself, used as before, bit for bit. An episode
of ``D_i`` may have been collected partly by earlier parameters. The comparison of ``D_i`` with
``D_{i−k}`` stays valid under H0 because (a) PDIS (Eq. 7) weights each step by the behaviour
log-probability stored with it when it was collected, and a behaviour that changes between steps
only as a function of the past keeps the per-decision weights a martingale, so each estimate is
unbiased for the return of the target; (b) π_μ is computed per state from the same pair
(θ_i, θ_{i−k}) on both batches (Eq. 14), so both estimate the same ``J(π_μ)``; (c) every episode
completes in exactly one iteration, so no step enters two batches, and in a stationary
environment the episodes that end in an iteration are distributed like any episode (each episode
has exactly one end, so there is no length bias, unlike the episode that *covers* a given step).
Two caveats: right after the collector's reset only short episodes can have ended (arm after a
warm-up), and envs with *different* fixed horizons kept in lockstep make which envs complete in
``i`` depend on ``i`` (give every env the same task). Fragments are never compared.

Too few episodes. A test for which ``D_i`` or ``D_{i−k}`` holds fewer than ``min_episodes``
complete episodes is skipped: the record says ``insufficient=True`` (and ``degenerate=True``, so it
does not enter the CUSUM, like a test with an effective sample size below 2), with one
``UserWarning``. Batches with fewer than :data:`FEW_EPISODES` episodes warn once when they are
stored or tested: the effective sample size of a test is at most the number of episodes. An
iteration without any complete episode carries no mean return: the ``"auto"`` activation rule
sees only the iterations that completed episodes. The assembler's pending fragments are part of
:meth:`NonStationarityDetector.state_dict`, so a resumed run completes the episodes under way.
"""
from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from .._keys import key_property
from .._validation import check_choice, check_positive_int, check_probability, check_seed
from ..adaptation import OptimizerReset
from ..detection.change_tests import resolve_change_test
from ..detection.policy_support import check_supported_policy
from ..detection.protocol import ScheduleDriver, ScheduleRecord, SkippedTest
from ..detection.schedule import NSDSchedule
from ..estimators import PerDecisionISEstimator
from ._episodes import LAYOUTS, _EpisodeHook

__all__ = ["FEW_EPISODES", "LAYOUTS", "NonStationarityDetector", "SAMPLES"]

SAMPLES = ("episodes", "starts")
"""What a detector's ``D_i`` holds: the episodes that complete, or that start, in iteration i."""

logger = logging.getLogger(__name__)

FEW_EPISODES = 10
"""Below this many complete episodes per batch the detector warns (once) that its tests are weak."""


def _as_tensordict(value, batch_size) -> TensorDictBase:
    """A stored batch or parameter set as a TensorDict.

    A TorchRL :class:`~torchrl.checkpoint.Checkpoint` round-trips the TensorDicts nested in a
    hook's state dict as plain nested dicts, which lose their batch size: rebuild them.
    """
    if isinstance(value, TensorDictBase):
        return value
    return TensorDict(value, batch_size=[int(s) for s in batch_size])


class NonStationarityDetector(_EpisodeHook):
    """PG-NSD-RL's change detector and adaptation (Algorithm 1) as a trainer hook.

    Args:
        policy: the probabilistic actor being trained (``ProbabilisticActor`` with
            ``return_log_prob=True`` and a Normal/IndependentNormal, TanhNormal or
            categorical distribution; anything else is refused here, see
            :func:`~torchrl_nsd.detection.check_supported_policy`).
        window: k, the distance between the compared iterations (windows are 2k long).
        alpha: level α of each bootstrap test.
        threshold: CUSUM threshold K (alarm when m_i ≥ K, Eq. 26). Mutually exclusive
            with ``target_arl0``; default 3 (the paper's value).
        target_arl0: choose the smallest K whose ARL0 (Eq. 27) reaches this many tests.
        num_resamples: bootstrap resamples B.
        activation: iteration ī at which detection starts, or ``"auto"`` to start once the
            mean return has converged (see ``convergence_window``/``convergence_rtol``).
        regime_lr: the policy's learning rate while the detector is armed (paper: 1e-5,
            with one optimizer step per batch; divide it by the number of steps per batch for
            PPO-like learners); ``None`` leaves it alone. ``"auto"`` (default): 1e-5, except
            with ``test="sentinel"`` (a ``probe`` or a
            :class:`~torchrl_nsd.collectors.SentinelPolicy`), whose test stays valid while the
            policy learns: ``None`` there. Ignored when ``adaptation`` is given.
        adapt_lr: learning rate restored on an alarm; default: the policy's learning rate
            at registration (paper: 0.005). Ignored when ``adaptation`` is given.
        rearm_after: iterations of adaptation after an alarm before re-arming (with
            ``activation="auto"`` the convergence rule re-arms instead).
        on_detection: callables ``f(detector, iteration)`` run after each alarm.
        optimizer: the optimizer(s) to adapt (e.g. actor and critic); default: the
            trainer's at :meth:`register`.
        adaptation: the adaptation strategy (an object with ``on_arm(i)``, ``on_alarm(i)``,
            ``bind(optimizers, params)``); default :class:`~torchrl_nsd.adaptation.OptimizerReset`
            with ``regime_lr``/``adapt_lr``, on the policy's parameter groups.
        estimator: the PDIS estimator; default: one reading the hook's keys. One given must read
            the hook's entries (behaviour log-probability, reward, done, mask), else it is refused;
            :meth:`set_keys` renames the estimator's entries with the hook's.
        action_key: the full key of the action entry, kept for compatibility: ``action_key="a"`` is
            ``set_keys(action="a")``. ``None`` (the default) keeps ``"action"``.
        convergence_window: iterations compared by the ``"auto"`` activation rule.
        convergence_rtol: the mean return of the last ``convergence_window / 2``
            iterations must be within this relative distance of the previous half.
        seed: seed of the bootstrap's generator.
        layout: ``"auto"`` (default: whole episodes out of any collector batch) or ``"rows"``
            (each row one trajectory from ``t = 0``, as :data:`LAYOUTS` says).
        min_episodes: a test whose batches hold fewer complete episodes is skipped (at least 2).
        first_batch_starts_episodes: whether the first fragments seen, when no step count says
            otherwise, start episodes (:class:`~torchrl_nsd.estimators.EpisodeAssembler`).
        test: the change test of lines 9–10: ``"nsd_rl"`` (the default without a ``probe``,
            :func:`~torchrl_nsd.detection.change_test`, importance sampling through π_μ),
            ``"returns"`` (the plain bootstrap test of the returns,
            :func:`~torchrl_nsd.detection.returns_change_test`), ``"sentinel"`` (the default with a
            ``probe``: that test on the rows a :class:`~torchrl_nsd.collectors.SentinelPolicy` or a
            :class:`~torchrl_nsd.collectors.SentinelProbe` ran with its frozen copy,
            :func:`~torchrl_nsd.detection.sentinel_change_test`) or a callable with
            :func:`~torchrl_nsd.detection.change_test`'s signature
            (:mod:`torchrl_nsd.detection.change_tests`). It draws from the detector's generator.
        reference: ``"previous"`` (default: ``D_i`` against ``D_{i−k}``) or ``"fixed"``: each
            test-half batch against one reference batch per arming, the batch of
            ī − ``reference_lag`` at the first arming (it sees a change at ī + 0); see
            :class:`~torchrl_nsd.detection.NSDSchedule`.
        reference_lag: the first fixed reference is the batch of ī − ``reference_lag`` (only
            with ``reference="fixed"``).
        schedule: a ready-made :class:`~torchrl_nsd.detection.NSDSchedule` (then its window,
            threshold, activation, ... are used, and the arguments above that build one are
            ignored); the hook adds the adaptation's and ``on_detection``'s callbacks to it.
        sample: what ``D_i`` holds (:data:`SAMPLES`): ``"episodes"`` (default: the episodes that
            complete in the iteration) or ``"starts"``: the episodes that *start* in it, complete
            or not, each up to the end of its row of the batch (every step collected by π_{θ_i};
            see :attr:`~torchrl_nsd.estimators.EpisodeAssembler.gather_starts`). Only a test on
            a horizon-H prefix reads fragments correctly: use it with ``test="short_horizon"``
            (:class:`~torchrl_nsd.detection.ShortHorizonTest`). The mean return (logs, the
            ``"auto"`` activation rule) stays that of the complete episodes.
        probe: a :class:`~torchrl_nsd.collectors.SentinelProbe`: ``D_i`` is then not the
            learner's batch but the probe's rollout of ``m`` episodes of a frozen copy of the actor,
            made by the detector at each iteration that stores or tests (the copy re-taken at
            the first stored batch of each window). The learner's batch gives only the mean return
            (logs, the ``"auto"`` rule), so any collector layout is tested, and the test stays
            valid at the learner's own learning rate. Needs ``test="sentinel"`` (or
            ``"returns"``, the same test on these all-sentinel batches) and
            ``reference="previous"``.

    Examples:
        A plain loop (no ``Trainer``): collect, :meth:`step`, update.

        >>> import torch
        >>> from torchrl.collectors import Collector
        >>> from torchrl_nsd import NonStationarityDetector, VectorPendulumEnv, make_mlp_policy
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> env = VectorPendulumEnv(num_envs=8, max_steps=20, seed=0)
        >>> policy = make_mlp_policy(env)
        >>> opt = torch.optim.Adam(policy.parameters(), lr=5e-3)
        >>> detector = NonStationarityDetector(policy, window=2, activation=1, num_resamples=200, optimizer=opt)
        >>> collector = Collector(env, policy, frames_per_batch=160, total_frames=160 * 6,
        ...                       reset_at_each_iter=True, auto_register_policy_transforms=False)
        >>> for batch in collector:
        ...     log = detector.step(batch)
        >>> [r.role for r in detector.history]
        ['idle', 'store', 'store', 'test', 'test', 'store']
        >>> detector.optimizer is opt, opt.param_groups[0]["lr"]
        (True, 1e-05)

        The entries read are renamed with :meth:`set_keys`, as in TorchRL's losses (``reward`` and
        ``done`` are leaf names read under ``"next"``); the estimator and the episode assembler the
        hook owns follow:

        >>> detector.set_keys(reward="my_r", action="my_a")
        >>> detector.reward_key, detector.estimator.reward_key, detector.action_key
        (('next', 'my_r'), ('next', 'my_r'), 'my_a')
    """

    @dataclass
    class _AcceptedKeys(_EpisodeHook._AcceptedKeys):
        """Configurable tensordict keys, set with ``set_keys(name=key)``.

        Attributes:
            done, traj_ids, mask, step_count, reward (NestedKey): as for every detection hook
                (``reward`` and ``done`` are leaf names read under ``"next"``; the first four are
                the :class:`~torchrl_nsd.estimators.EpisodeAssembler`'s).
            action (NestedKey): the actions taken. Defaults to ``"action"``.
            sample_log_prob (NestedKey): the behaviour log-probability of each action; the
                constructor sets it to where the policy writes it (its ``log_prob_key``).
                Defaults to ``"action_log_prob"``.
        """

        action: NestedKey = "action"
        sample_log_prob: NestedKey = "action_log_prob"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    _estimator_keys = ("sample_log_prob", "reward", "done", "mask")

    action_key = key_property("action", "Full key of the actions.")
    behaviour_log_prob_key = key_property("sample_log_prob", "Full key of the behaviour log-probability.")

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
        regime_lr: float | None | str = "auto",
        adapt_lr: float | None = None,
        rearm_after: int = 50,
        on_detection: Sequence[Callable] = (),
        optimizer: torch.optim.Optimizer | Sequence[torch.optim.Optimizer] | None = None,
        adaptation=None,
        estimator: PerDecisionISEstimator | None = None,
        action_key=None,
        convergence_window: int = 20,
        convergence_rtol: float = 0.05,
        seed: int = 0,
        layout: str = "auto",
        min_episodes: int = 2,
        first_batch_starts_episodes: bool = True,
        test=None,
        reference: str = "previous",
        reference_lag: int = 1,
        schedule: NSDSchedule | None = None,
        sample: str = "episodes",
        probe=None,
    ) -> None:
        if not hasattr(policy, "get_dist"):
            raise ValueError("policy must be a probabilistic actor exposing get_dist(), e.g. ProbabilisticActor")
        # refuse, now rather than at the first test, a policy the change test cannot handle
        lp_key = check_supported_policy(policy).log_prob_key
        alpha = check_probability("alpha", alpha)
        if isinstance(on_detection, str) or not isinstance(on_detection, Sequence):
            raise ValueError(f"on_detection must be a list of callables, got {on_detection!r}")
        for cb in on_detection:
            if not callable(cb):
                raise ValueError(f"on_detection entries must be callable, got {cb!r}")
        if estimator is not None and not isinstance(estimator, PerDecisionISEstimator):
            raise ValueError(f"estimator must be a PerDecisionISEstimator, got {type(estimator).__name__}")
        if probe is not None:
            from ..collectors.sentinel import SentinelProbe

            if not isinstance(probe, SentinelProbe):
                raise ValueError(f"probe must be a SentinelProbe, got {type(probe).__name__}")
            if probe.copies != 1:
                raise ValueError(f"the windowed test compares batches of one frozen copy: give it a probe with "
                                 f"copies=1, not {probe.copies} (several copies are ConformalChangeDetector's lanes)")
            if test is None:
                test = "sentinel"
            elif test not in ("sentinel", "returns"):
                raise ValueError(
                    f"test={test!r} cannot read a probe's batches (all rolled out by one frozen copy, not by the "
                    "parameters the detector stores): use test='sentinel' (the default with a probe)"
                )
            if reference != "previous" or (schedule is not None and schedule.reference_mode != "previous"):
                raise ValueError("a probe re-takes its frozen copy at each window: it needs reference='previous'")
            if sample != "episodes":
                raise ValueError("sample= is about the learner's batches, which a probe does not test: leave it")
        self.probe = probe
        test = "nsd_rl" if test is None else test
        if isinstance(regime_lr, str):
            if regime_lr != "auto":
                raise ValueError(f"regime_lr must be a positive float, None or 'auto', got {regime_lr!r}")
            regime_lr = None if test == "sentinel" else 1e-5
        if adaptation is None:
            adaptation = OptimizerReset(regime_lr=regime_lr, adapt_lr=adapt_lr, params=list(policy.parameters()))
        elif not all(callable(getattr(adaptation, m, None)) for m in ("on_arm", "on_alarm")):
            raise ValueError(f"adaptation must have on_arm(i) and on_alarm(i) methods, got {adaptation!r}")
        self.change_test = resolve_change_test(test)
        self.sample = check_choice("sample", sample, SAMPLES)
        if schedule is None:
            schedule = NSDSchedule(
                window=window, threshold=threshold, target_arl0=target_arl0, alpha=alpha,
                activation=activation, rearm_after=rearm_after, convergence_window=convergence_window,
                convergence_rtol=convergence_rtol, reference=reference, reference_lag=reference_lag,
            )
        elif not isinstance(schedule, NSDSchedule):
            raise ValueError(f"schedule must be an NSDSchedule, got {type(schedule).__name__}")
        schedule.on_arm.append(adaptation.on_arm)
        schedule.on_alarm += [adaptation.on_alarm, self._notify]
        self.schedule = schedule
        self.driver = ScheduleDriver([self.schedule])
        self.adaptation = adaptation
        if optimizer is not None:
            adaptation.bind(optimizer, list(policy.parameters()))
        self.policy = policy
        self.alpha = alpha
        self.num_resamples = check_positive_int("num_resamples", num_resamples)
        self.on_detection = list(on_detection)
        self.set_keys(sample_log_prob=lp_key)  # the behaviour log-prob is where the actor writes it
        self._set_full_keys(action=action_key)
        if estimator is not None:
            differ = [f"{name}: {getattr(estimator.tensor_keys, name)!r} (the hook's: {getattr(self.tensor_keys, name)!r})"
                      for name in self._estimator_keys
                      if getattr(estimator.tensor_keys, name) != getattr(self.tensor_keys, name)]
            if differ:
                raise ValueError(
                    f"the estimator reads other entries than the hook ({'; '.join(differ)}; the behaviour "
                    f"log-probability is where the policy writes it, {lp_key!r}): pass an estimator with the "
                    "hook's keys, or none and rename the entries with NonStationarityDetector.set_keys()"
                )
        self.estimator = estimator if estimator is not None else PerDecisionISEstimator()
        self.generator = torch.Generator().manual_seed(int(check_seed("seed", seed)))
        self._init_episodes(
            layout=layout, min_episodes=min_episodes, first_batch_starts_episodes=first_batch_starts_episodes,
        )

    # -- views of the schedule -------------------------------------------------------
    @property
    def window(self) -> int:
        return self.schedule.window

    @property
    def threshold(self) -> int:
        return self.schedule.threshold

    @property
    def cusum(self):
        return self.schedule.cusum


    def register(self, trainer, name: str = "nsd_detector") -> None:
        """Append the hook to ``trainer`` (stage ``"pre_steps_log"``) and checkpoint its state."""
        self._register(trainer, name, list(self.policy.parameters()))

    # -- Algorithm 1 -----------------------------------------------------------------
    def _kept_keys(self) -> list:
        return list(self.policy.in_keys) + [
            self.action_key, self.behaviour_log_prob_key, self.reward_key, self.done_key, self.mask_key,
            *getattr(self.change_test, "batch_keys", ()),  # e.g. the sentinel flags of test="sentinel"
        ]

    def _keys_changed(self) -> None:
        """The estimator and the episode assembler read the hook's entries."""
        estimator = self.__dict__.get("estimator")
        if estimator is not None:
            estimator.set_keys(**{name: getattr(self.tensor_keys, name) for name in self._estimator_keys})
        super()._keys_changed()

    def _snapshot(self, batch: TensorDictBase) -> TensorDictBase:
        return batch.select(*self._kept_keys(), strict=False).clone()

    def _params(self) -> TensorDictBase:
        return TensorDict.from_module(self.policy).data

    def step(self, batch: TensorDictBase) -> dict:
        """One iteration of Algorithm 1 on the batch ``D_i`` just collected by the current policy.

        Call it after each collection and before the policy update (a ``Trainer`` calls it
        at ``"pre_steps_log"``). Returns the iteration's log dict (``nsd_m``, ``nsd_alarm``,
        ``nsd_pvalue``, ...).
        """
        self._check_clocks()
        d_i = self.episodes(batch)
        # no complete episode: no mean return (the auto activation rule skips it)
        mean = self._mean_return(d_i)
        if self.probe is not None:  # D_i: the probe's rollout, made only if this iteration stores or tests
            n = self.probe.num_envs
        else:
            if self.sample == "starts" and self.layout != "rows":  # the episodes that start in the batch
                d_i = self.assembler.gather_starts()
            n = int(d_i.batch_size[0])

        notes: list[tuple[str, str]] = []  # warnings, shown once the driver returns (pointing at the caller)

        def payload(j: int):  # line 6
            notes.extend(self._few(n))
            return self._snapshot(self._probe_batch(store=True) if self.probe is not None else d_i), self._params().clone()

        def test(indices, references, records):  # lines 9–10
            notes.extend(self._few(n))
            (ref_batch, ref_params), record = references[0], records[0]
            record.episodes_old = n_old = int(ref_batch.batch_size[0])
            record.insufficient = min(n, n_old) < self.min_episodes
            if record.insufficient:
                notes.append((
                    "insufficient", f"NSD-RL iteration {self.iteration}: the compared batches hold {n} and {n_old} "
                    f"complete episodes (min_episodes={self.min_episodes}); the test is skipped and left out of "
                    "the CUSUM (this warning is shown once; the history's records say insufficient=True)",
                ))
                return [SkippedTest("too few complete episodes")]
            return [self.change_test(
                self.policy, self._probe_batch() if self.probe is not None else d_i, self._params(), ref_batch, ref_params,
                estimator=self.estimator,
                alpha=self.alpha, num_resamples=self.num_resamples, generator=self.generator,
                action_key=self.action_key,
            )]

        (record,) = self.driver.step([mean], payload=payload, test=test, episodes=[n])
        if record.role == "test":
            notes.extend(self._coverage_note())
        for what, message in notes:
            self._warn_once(what, message)
        return self._log(record)

    def coverage(self) -> dict:
        """How many test iterations actually tested (:meth:`~torchrl_nsd.detection.Schedule.coverage`)."""
        return self.schedule.coverage()

    def _coverage_note(self) -> list[tuple[str, str]]:
        """Once two windows of tests have passed: the warning of a detector that tests under half of them."""
        cov = self.schedule.coverage()
        if cov["test_iterations"] < 2 * self.window or cov["share"] >= 0.5:
            return []
        if cov["skipped"] >= cov["degenerate"]:
            cause = ("its batches hold too few complete episodes (episodes that span batches: PPO's usual layout, "
                     "or a flat single-env batch)")
            fix = "collect more whole episodes per batch, or "
        else:
            cause = ("the importance weights between the compared batches collapse (the policy moves too much in k "
                     "iterations: it learns at its own rate)")
            fix = "freeze learning while armed (regime_lr, the paper's 1e-5), or "
        if self.probe is not None:
            fix = "give the probe more envs"
        else:
            fix += ("give it sentinel episodes of their own, probe=SentinelProbe(env, policy, horizon=H) "
                    "(torchrl_nsd.collectors), whose test runs in any layout and keeps its size while the policy learns")
        return [(
            "coverage", f"NSD-RL iteration {self.iteration}: only {cov['tested']} of {cov['test_iterations']} test "
            f"iterations tested ({cov['skipped']} skipped, {cov['degenerate']} with an effective sample size below 2): "
            f"{cause}. The detector sees almost nothing: {fix}. detector.coverage() counts them.",
        )]

    def _probe_batch(self, store: bool = False) -> TensorDictBase:
        """The probe's rollout for this iteration; at a window's (or arming's) first store, the copy re-taken first."""
        history = self.schedule.history
        if store and (not history or history[-1].role != "store"):
            self.probe.refresh(self.iteration)  # both batches of every test of the window: one frozen policy
        td = self.probe.rollout()
        returns = self._episode_returns(td)
        if returns is not None and float(returns.max() - returns.min()) <= 1e-6 * max(1.0, float(returns.abs().max())):
            self._warn_once("probe_flat", (
                f"NSD-RL iteration {self.iteration}: every one of the probe's {returns.numel()} episodes returned "
                f"{float(returns[0]):g} (e.g. a policy that survives the whole horizon of {self.probe.horizon} steps "
                "with a reward per step): identical returns cannot show a change; give the probe a longer horizon"
            ), stacklevel=6)
        return td

    def _few(self, n: int) -> list[tuple[str, str]]:
        """The warning of a stored or tested batch with fewer than :data:`FEW_EPISODES` episodes."""
        if n >= FEW_EPISODES:
            return []
        return [(
            "few", f"NSD-RL iteration {self.iteration}: the batch holds {n} complete episodes (fewer "
            f"than {FEW_EPISODES}): a change test's effective sample size is at most that, so it has "
            f"little power; {self._more_episodes_advice() if self.probe is None else 'give the probe more envs'}",
        )]

    __call__ = step

    def _log(self, record: ScheduleRecord) -> dict:
        record.lr = self._current_lr()
        out = {"nsd_m": float(record.m), "nsd_alarm": float(record.alarm), "log_pbar": False}
        share = self.schedule.coverage()["share"]
        if share == share:  # the share of test iterations that tested, once there was one
            out["nsd_tested_share"] = float(share)
        for key in ("pvalue", "statistic", "ess", "episodes"):
            if getattr(record, key) is not None:
                out[f"nsd_{key}"] = float(getattr(record, key))
        return out

    def _notify(self, i: int) -> None:
        for cb in self.on_detection:
            cb(self, i)

    # -- checkpointing ---------------------------------------------------------------
    def state_dict(self) -> dict:
        state = self._state_dict(
            lambda bp: {"batch": bp[0], "params": bp[1], "batch_size": list(bp[0].batch_size)}
        )
        state["generator"] = self.generator.get_state()
        if self.probe is not None:
            state["probe"] = self.probe.state_dict()
        return state

    def load_state_dict(self, state_dict: dict) -> None:
        self._load_state_dict(
            state_dict,
            lambda v: (_as_tensordict(v["batch"], v["batch_size"]), _as_tensordict(v["params"], [])),
        )
        self.generator.set_state(state_dict["generator"])
        if self.probe is not None:
            if "probe" not in state_dict:
                raise ValueError("this detector has a probe, the checkpoint has none: it was saved without one")
            self.probe.load_state_dict(state_dict["probe"])
