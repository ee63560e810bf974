"""Many seeds of one configuration trained as one batched tensor program.

The paper's evidence is 50 seeds per configuration (Section 6). Run one after another, each
seed's iteration is a few hundred tiny tensor operations ([100, 32] matrices), dominated by
per-call overhead. :class:`SeedBatchedRunner` trains ``S`` seeds of one
:class:`~torchrl_nsd.NSDConfig` at once:

* **env**: the ``S × N`` trajectories step together through the env's own pure-tensor
  ``dynamics`` (:class:`~torchrl_nsd.envs.pendulum.VectorControlEnv`), with the drift of the
  config's own :class:`~torchrl_nsd.envs.DriftTransform` (Eq. 28–29) at the iteration clock;
  the initial states of seed ``s`` come from seed ``s``'s env generator.
* **policy**: the actor of :func:`~torchrl_nsd.make_mlp_policy` (32-32 tanh MLP,
  state-independent scale), one parameter set per seed, evaluated with
  :func:`torch.func.vmap` over the stacked parameters (:func:`torch.func.functional_call`).
  Seed ``s`` starts from the parameters the one-run :func:`make_nsd_trainer` builds for it.
* **learning**: G(PO)MDP (Eq. 2, :func:`~torchrl_nsd.objectives.gpomdp_surrogate`, the
  function :class:`~torchrl_nsd.objectives.GPOMDPLoss` calls) and one
  :class:`torch.optim.Adam` per seed, so each seed has its own moments, step count and
  learning rate, and an alarm resets only that seed's Adam.
* **detection**: one :class:`~torchrl_nsd.detection.NSDSchedule` per seed runs Algorithm 1's
  schedule (arming, windows, CUSUM, the stored batches, re-arming) and one
  :class:`~torchrl_nsd.adaptation.OptimizerReset` per seed adapts (regime learning rate, Adam
  reset) — the objects :class:`~torchrl_nsd.NonStationarityDetector` drives in the TorchRL
  path, built from the same :func:`~torchrl_nsd.engines.trainer.schedule_kwargs` and stepped by
  the same :class:`~torchrl_nsd.detection.protocol.ScheduleDriver`; the change tests of all
  seeds testing at an iteration are one call of
  :func:`~torchrl_nsd.detection.change_tests.nsd_rl.change_test_from_distributions`, with the bootstrap of each
  seed drawn from that seed's own generator.

Each seed's objects (config, env, policy, Adam, generators, schedule, adaptation, returns) are
one :class:`SeedState` (``runner.states[j]``); a batch is one ``[S, N, T]``
:class:`~tensordict.TensorDict` in TorchRL's layout (:meth:`SeedBatchedRunner.collect`).

Every random stream is per seed (env generator, action noise, bootstrap), and every
operation treats the seeds' slices alike (a batch of one is padded, see
:func:`~torchrl_nsd.engines._stacked.stacked_module`), so a seed's result does not depend on
which other seeds share its batch (bitwise, tested at the paper's N = 100). Results are
*statistically* those of the one-run Trainer path, not bitwise: the action noise of a batch is
drawn in one call per seed instead of one per step. Supported: the paper's continuous tasks
(``"pendulum"``, ``"mountain_car"``) with a Gaussian policy.

Examples:
    >>> from torchrl_nsd import NSDConfig
    >>> cfg = NSDConfig(iterations=3, num_envs=4, horizon=10, drift_onset=1, activation=0,
    ...                     window=2, num_resamples=50, progress_bar=False)
    >>> runner = SeedBatchedRunner(cfg, seeds=[0, 1, 2])
    >>> results = runner.run()
    >>> [len(r.returns) for r in results], [r.config["seed"] for r in results]
    ([3, 3, 3], [0, 1, 2])
    >>> batch = runner.collect()  # one more batch, without learning from it
    >>> batch.batch_size, batch["next", "reward"].shape, runner.states[2].returns[-1] == runner.last_returns[2]
    (torch.Size([3, 4, 10]), torch.Size([3, 4, 10, 1]), True)
"""
from __future__ import annotations

import copy
import dataclasses
import time
import warnings
from collections.abc import Sequence

import torch
from tensordict import TensorDict
from tensordict.nn import AddStateIndependentNormalScale
from torch import nn
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType
from torchrl.modules import IndependentNormal

from .._trajectories import first_episode_mask, mean_return
from .._validation import check_device, check_seed
from ..adaptation import OptimizerReset
from ..collectors._policy import _PolicyPlan
from ..collectors.rollout import BatchDrift, rollout_steps, split_env
from ..detection.change_tests import change_test_from_distributions
from ..detection.protocol import ScheduleDriver
from ..detection.schedule import NSDSchedule
from ..envs.tasks import TASKS
from ..estimators import PerDecisionISEstimator
from ..objectives.gpomdp import gpomdp_surrogate
from ._stacked import stacked_forward, stacked_module
from .result import RunResult
from .trainer import (
    NSDConfig, baseline_lr_scheduler, detection_fields, drift_schedule, make_mlp_policy, make_task_env, schedule_kwargs,
)

__all__ = ["SeedBatchedRunner"]

_TEST_CHUNK = 4  # testing seeds per change-test call (see SeedBatchedRunner._chunked_tests)


FORK_DRIFT_FIELDS = frozenset({"iterations", "drift", "drift_onset", "drift_slope", "drift_duration"})
"""What :meth:`SeedBatchedRunner.fork` may change at any iteration (the drift only where it has not acted)."""

FORK_DETECTION_FIELDS = detection_fields()
"""What :meth:`SeedBatchedRunner.fork` may change before the activation ī: nothing of it has acted yet."""


@dataclasses.dataclass(eq=False)
class SeedState:
    """Everything one seed of a :class:`SeedBatchedRunner` owns: what it learns with, its random
    streams, its detection and the mean returns it has collected.

    Attributes:
        config: the runner's :class:`~torchrl_nsd.NSDConfig` with this seed.
        env: the seed's env (:func:`~torchrl_nsd.make_task_env`); its generator draws the initial states.
        policy: the seed's actor (:func:`~torchrl_nsd.make_mlp_policy`).
        net: the ``nn.Module`` inside ``policy`` mapping the observation to ``(loc, scale)``
            (its parameters are the policy's).
        optimizer: the seed's :class:`torch.optim.Adam`.
        noise: the generator of the seed's action noise (on the CPU).
        returns: the mean return of every batch collected so far (line 4 of Algorithm 1).
        schedule: Algorithm 1's :class:`~torchrl_nsd.detection.NSDSchedule` (it holds the stored
            batches); ``None`` for the G(PO)MDP baseline.
        adaptation: what the schedule's alarms and arming call
            (:class:`~torchrl_nsd.adaptation.OptimizerReset`, or an arm's own); ``None`` without
            detection.
        bootstrap: the generator of the seed's change-test bootstrap; ``None`` without detection.
        lr_scheduler: the baseline's learning-rate schedule (``baseline_regime_lr``), else ``None``.
    """

    config: NSDConfig
    env: EnvBase
    policy: nn.Module
    net: nn.Module
    optimizer: torch.optim.Optimizer
    noise: torch.Generator
    returns: list[float] = dataclasses.field(default_factory=list)
    schedule: NSDSchedule | None = None
    adaptation: OptimizerReset | None = None
    bootstrap: torch.Generator | None = None
    lr_scheduler: torch.optim.lr_scheduler.LRScheduler | None = None

    def build_detection(self, iteration: int) -> None:
        """The schedule, adaptation and bootstrap stream (NSD-RL) or learning-rate schedule
        (the baseline) of :attr:`config`, as of ``iteration`` (a run that has not armed yet)."""
        c, opt = self.config, self.optimizer
        self.schedule = self.adaptation = self.bootstrap = self.lr_scheduler = None
        if c.detector:
            self.adaptation = OptimizerReset(opt, regime_lr=c.regime_lr, params=self.policy.parameters())
            self.schedule = NSDSchedule(**schedule_kwargs(c), on_arm=[self.adaptation.on_arm],
                                        on_alarm=[self.adaptation.on_alarm], first_iteration=iteration)
            self.bootstrap = torch.Generator().manual_seed(int(c.seed))
        elif c.baseline_regime_lr:
            self.lr_scheduler = baseline_lr_scheduler(opt, c)
            with warnings.catch_warnings():  # torch warns of a step before the first optimizer step
                warnings.simplefilter("ignore", UserWarning)
                for _ in range(iteration):  # one step per update already made (factor 1 before ī)
                    self.lr_scheduler.step()


class SeedBatchedRunner:
    """Train the seeds ``seeds`` of ``cfg`` (``cfg.seed`` is ignored) as one batched program.

    Args:
        cfg: the configuration shared by every seed (``"pendulum"`` or ``"mountain_car"``).
        seeds: distinct seeds (non-negative integers).
        progress: show a tqdm bar over iterations.
        observers: objects watching (or, for an adaptation of their own, steering) training
            without changing it: each may define ``bind(runner)``, called once at the end of
            construction, and must define ``on_iteration(runner, batch)``, called at every
            iteration after the batch is collected and NSD-RL's schedules have handled it
            (``runner.states[j].schedule.history[-1]`` is seed ``j``'s record of this
            iteration, ``runner.last_returns[j]`` its mean return), before the G(PO)MDP
            update; ``runner.iteration`` is the batch's iteration and :attr:`params` its
            parameters. The ``batch`` is :meth:`collect`'s, detached (rows
            ``runner.num_seeds`` and beyond are the shadow copy of a lone seed);
            :meth:`payload` and :meth:`change_tests` run NSD-RL's test on it. An observer that
            only reads leaves every number of the run bitwise unchanged (it must not draw from
            the runner's generators); the benchmark's detectors
            (:mod:`torchrl_nsd.experiments.benchmark`) are observers.
        device: where the seeds' parameters, batches, rollout, G(PO)MDP step and change tests
            run (default: the CPU; ``"cuda"`` where one is available). Every random stream
            stays on the CPU (the parameters' initialisation, the env's initial states, the
            action noise, the bootstrap), its draws moved to ``device``: a seed draws the same
            numbers on every device, and its results differ from the CPU's only by the
            device's roundings.

    Attributes:
        states: one :class:`SeedState` per seed (and the shadow copy of a lone seed).
        params: every seed's policy parameters when the last batch was collected, stacked
            (``[S]``, detached): what :meth:`payload` stores and :meth:`change_tests` compares.
        iteration: the iteration of the next batch.

    Raises:
        ValueError: no seeds, duplicate seeds, a checkpoint path or extra hooks (the
            batched engine writes results, not trainer checkpoints), or a policy that is not
            Gaussian.
    """

    def __init__(self, cfg: NSDConfig, seeds: Sequence[int], *, progress: bool = False, observers: Sequence = (),
                 device: torch.device | str | None = None):
        if not isinstance(cfg, NSDConfig):
            raise ValueError(f"cfg must be a NSDConfig, got {type(cfg).__name__}")
        seeds = [check_seed("seed", s) for s in seeds]
        if not seeds or len(set(seeds)) != len(seeds):
            raise ValueError(f"seeds must be a non-empty list of distinct seeds, got {seeds!r}")
        if cfg.checkpoint_path is not None:
            raise ValueError("SeedBatchedRunner does not take checkpoint_path; use make_nsd_trainer")
        # a single seed trains beside a shadow copy of itself (its results are dropped): with one
        # seed the batched kernels (GEMMs, reductions) take other paths with other roundings, and
        # a seed's numbers must not depend on how many seeds share its batch (measured: a seed
        # alone drifted from the same seed in a batch of 2 or 50 from iteration 13 on)
        self.num_seeds = len(seeds)
        if len(seeds) == 1:
            seeds = seeds * 2
        self.cfg, self.seeds, self.progress = cfg, seeds, bool(progress)
        self.device = check_device(device)
        self.states: list[SeedState] = []
        with torch.random.fork_rng(devices=[]):  # the caller's global RNG is left as it was
            for s in seeds:  # the construction order of make_nsd_trainer, seed by seed
                c = dataclasses.replace(cfg, seed=s, progress_bar=False)
                torch.manual_seed(c.seed)
                env = make_task_env(c)
                # initialised on the CPU from the seed's stream, then moved: a seed starts from the
                # same parameters on every device
                policy = make_mlp_policy(env, c.hidden, c.init_scale).to(self.device)
                # foreach: the per-tensor update of the default CPU path (the same numbers,
                # checked bitwise) with the seed's tensors in one call per operation
                opt = torch.optim.Adam(policy.parameters(), lr=c.lr, betas=tuple(c.betas), foreach=True)
                g = torch.Generator()  # on the CPU, whatever the device: the same streams everywhere
                g.set_state(torch.get_rng_state())  # the action noise continues the seed's stream
                # the policy as plain-tensor calls, as the TensorRolloutCollector runs it: one
                # nn.Module mapping the observation to (loc, scale) of a Gaussian
                plan = _PolicyPlan(policy, ExplorationType.RANDOM)
                if not plan.lean or len(plan.steps) != 1 or plan.steps[0][1] != ["observation"] or (
                    plan.steps[0][2] != [plan.loc_key, plan.scale_key]
                ):
                    raise ValueError("SeedBatchedRunner supports Gaussian (IndependentNormal) policies of one "
                                     "module observation -> (loc, scale) only")
                self.states.append(SeedState(c, env, policy, plan.steps[0][0], opt, g))
        self.base, drifts = split_env(self.states[0].env)
        self._terminates_early = TASKS[cfg.env].terminates_early
        self.drift = drifts  # every seed's drift follows the same iteration clock
        self.net = self.states[0].net  # the architecture (nn.Sequential(MLP, AddStateIndependentNormalScale))
        self._state_independent_scale = (
            isinstance(self.net, nn.Sequential) and len(self.net) == 2
            and type(self.net[1]) is AddStateIndependentNormalScale
        )
        # Algorithm 1 per seed: the schedule (it holds the stored batches), the adaptation of
        # this seed's Adam and the seed's bootstrap stream, as NonStationarityDetector has them
        self.estimator = PerDecisionISEstimator()
        self.iteration = 0
        self.params: TensorDict | None = None
        for state in self.states:
            state.build_detection(self.iteration)
        self.observers = []
        self._bind(observers)

    # the seeds' states as parallel read-only views (one entry per seed, the shadow copy included)
    schedules = property(lambda self: tuple(s.schedule for s in self.states), doc="Each seed's schedule.")
    adaptations = property(lambda self: tuple(s.adaptation for s in self.states), doc="Each seed's adaptation.")
    policies = property(lambda self: tuple(s.policy for s in self.states), doc="Each seed's actor.")
    optimizers = property(lambda self: tuple(s.optimizer for s in self.states), doc="Each seed's Adam.")
    returns = property(lambda self: tuple(s.returns for s in self.states), doc="Each seed's mean returns.")

    @property
    def last_returns(self) -> list[float]:
        """Each seed's mean return of the last batch collected (``states[j].returns[-1]``)."""
        return [s.returns[-1] for s in self.states]

    def _bind(self, observers: Sequence) -> None:
        for obs in observers:
            if not callable(getattr(obs, "on_iteration", None)):
                raise ValueError(f"an observer needs an on_iteration(runner, batch) method, got {obs!r}")
        for obs in observers:
            self.observers.append(obs)
            bind = getattr(obs, "bind", None)
            if bind is not None:
                bind(self)

    # ------------------------------------------------------------------ forking
    def fork(self, cfg: NSDConfig | None = None, *, observers: Sequence = ()) -> SeedBatchedRunner:
        """A copy of the runner as it stands, to continue under ``cfg`` with ``observers``.

        Runs that differ only in what happens *later* (another drift onset or slope, another
        length, other observers or adaptation arms bound from this iteration on) are bitwise
        identical up to their branch point: train the shared prefix once, then fork each
        branch (``tests/test_fork.py`` checks that a forked run equals the unshared run).

        Args:
            cfg: the branch's configuration. It may differ from the runner's in
                ``iterations`` and the drift (:data:`FORK_DRIFT_FIELDS`) if its drift equals the
                runner's at every iteration already run, and in the detection
                (:data:`FORK_DETECTION_FIELDS`: NSD-RL or the baseline, ī, k, K, α, ...) while
                neither run has reached its activation ī (the detection is then rebuilt, as
                of this iteration). Default: the runner's.
            observers: bound to the copy (the runner's own observers are not copied).

        Raises:
            ValueError: ``cfg`` changes anything else, or a change that would have acted on
                an iteration already run.

        Examples:
            >>> from torchrl_nsd import NSDConfig
            >>> cfg = NSDConfig(iterations=6, num_envs=4, horizon=10, activation=2, window=2, drift_onset=4,
            ...                 num_resamples=50, progress_bar=False)
            >>> trunk = SeedBatchedRunner(dataclasses.replace(cfg, drift=False), seeds=[0, 1])
            >>> for _ in range(3):
            ...     trunk.step()
            >>> forked = trunk.fork(cfg).run()
            >>> alone = SeedBatchedRunner(cfg, seeds=[0, 1]).run()
            >>> [r.returns for r in forked] == [r.returns for r in alone]
            True
        """
        cfg = self.cfg if cfg is None else cfg
        if not isinstance(cfg, NSDConfig):
            raise ValueError(f"cfg must be a NSDConfig, got {type(cfg).__name__}")
        changed = {f.name for f in dataclasses.fields(cfg) if getattr(cfg, f.name) != getattr(self.cfg, f.name)}
        if changed - FORK_DRIFT_FIELDS - FORK_DETECTION_FIELDS:
            raise ValueError(f"a fork may change only {sorted(FORK_DRIFT_FIELDS | FORK_DETECTION_FIELDS)}; "
                             f"it changes {sorted(changed - FORK_DRIFT_FIELDS - FORK_DETECTION_FIELDS)}")
        rebuild = bool(changed & FORK_DETECTION_FIELDS)
        if rebuild and not self.iteration <= min(self.cfg.earliest_activation, cfg.earliest_activation):
            raise ValueError(f"the runner is at iteration {self.iteration}, past an activation: a fork may "
                             f"change the detection ({sorted(changed & FORK_DETECTION_FIELDS)}) only before it")
        if cfg.iterations < self.iteration:
            raise ValueError(f"the runner is at iteration {self.iteration}, past the fork's {cfg.iterations} iterations")
        past = torch.arange(self.iteration, device="cpu")  # the drift schedules' clock lives on the CPU
        if not torch.equal(drift_schedule(cfg)(past), drift_schedule(self.cfg)(past)):
            raise ValueError(f"the fork's drift differs from the runner's before iteration {self.iteration}")
        own, self.observers = self.observers, []
        try:
            child = copy.deepcopy(self)
        finally:
            self.observers = own
        child.cfg = cfg
        for state in child.states:
            state.config = dataclasses.replace(cfg, seed=state.config.seed, progress_bar=False)
            if rebuild:
                state.build_detection(child.iteration)
        for transform in child.drift:
            transform.schedule = drift_schedule(cfg)
        child._bind(observers)
        return child


    # ------------------------------------------------------------------ policy
    def _stacked_params(self) -> dict:
        named = [dict(state.net.named_parameters()) for state in self.states]
        return {k: torch.stack([p[k] for p in named]) for k in named[0]}

    def _dist_params(self, params, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loc, scale)`` of every seed's policy on its observations ``[S, ..., obs_dim]``."""
        params = dict(params.items())  # a TensorDict's parameters (:attr:`params`) as the plain dict
        if self._state_independent_scale:  # the MLP on the states, the scale once per seed
            loc = stacked_forward(self.net[0], params, obs, "0.")
            return loc, self._scale(params, loc.shape)
        return stacked_forward(self.net, params, obs)

    def _scale(self, params, shape: torch.Size) -> torch.Tensor:
        """The state-independent scale of every seed, expanded to ``shape`` (``[S, ..., d]``)."""
        probe = torch.zeros((shape[0], 1, shape[-1]), dtype=next(self.net[1].parameters()).dtype, device=self.device)
        scale = stacked_forward(self.net[1], params, probe, "1.")[1]  # [S, 1, d]
        return scale.reshape(shape[0], *(1,) * (len(shape) - 2), shape[-1]).expand(shape)

    # ----------------------------------------------------------------- rollout
    def _rollout(self, params: dict) -> TensorDict:
        """One ``[S, N, T]`` batch; ``loc`` and ``scale`` keep their graph to ``params`` for the G(PO)MDP step."""
        cfg, base = self.cfg, self.base
        for t in self.drift:
            t.set_clock(self.iteration)
        drift = BatchDrift(self.drift)
        n, horizon = cfg.num_envs, cfg.horizon
        # the random draws on the CPU (each seed's own generators), moved to the device
        envs = [state.env for state in self.states]
        state = torch.stack([env.base_env.initial_state(n) for env in envs]).to(self.device)  # [S, N, d]
        carrier = drift.perturb({"observation": base.observation(state), "state": state})
        act_dim = envs[0].full_action_spec[envs[0].action_key].shape[-1]
        eps = torch.stack([torch.randn((n, horizon, act_dim), generator=s.noise, device=s.noise.device)
                           for s in self.states]).to(self.device)
        if self._state_independent_scale:
            # the scale is the same in every state: it and the action noise eps * scale are
            # computed once per batch (elementwise, the numbers of a product per step), the
            # noise step-major so that a step reads a contiguous slice
            scale = self._scale(params, (len(self.seeds), n, act_dim))
            with torch.no_grad():
                noise = (eps * scale.unsqueeze(2)).movedim(2, 0).contiguous()  # [T, S, N, act_dim]
            mlp = stacked_module(self.net[0], params, "0.")

            def act(t: int, values: dict) -> None:
                loc = mlp(values["observation"])
                values.update(loc=loc, scale=scale, action=loc.detach() + noise[t])
        else:
            policy = stacked_module(self.net, params)

            def act(t: int, values: dict) -> None:
                loc, step_scale = policy(values["observation"])
                values.update(loc=loc, scale=step_scale, action=(loc + eps[:, :, t] * step_scale).detach())

        steps = {k: [] for k in ("observation", "action", "loc", "reward", "done")}
        ended = None  # trajectories terminated so far, on a task that can end early
        # no auto-reset: a terminated trajectory's later steps are padding (masked)
        every = 1 if self.device.type == "cpu" else 8  # a check reads the device: not every step on a GPU
        for t, (values, out) in enumerate(rollout_steps(base, drift, carrier, act, horizon)):
            for key, value in (("observation", values["observation"]), ("action", values["action"]),
                               ("loc", values["loc"]), ("reward", out["reward"]), ("done", out["terminated"])):
                steps[key].append(value)
            if self._terminates_early:
                ended = out["terminated"] if ended is None else ended | out["terminated"]
                if t % every == every - 1 and bool(ended.all()):  # every trajectory has ended: the rest is padding
                    break
        batch = {k: torch.stack(v, 2) for k, v in steps.items()}  # [S, N, t, ...]
        run = batch["reward"].shape[2]
        if run < horizon:
            # the padding steps as constants: zeros, done. Their values are masked everywhere
            # (the G(PO)MDP weights and returns select the first episode; the change tests'
            # estimates select valid steps), so learning is bitwise that of stepping on to T
            # (tests/test_seed_batched.py). Mountain Car's episodes end in ~90-170 of its 500
            # steps once it has learned: this skips most of its rollout (and its backward).
            for key, value in batch.items():
                pad = torch.zeros((*value.shape[:2], horizon - run, *value.shape[3:]), dtype=value.dtype,
                                  device=value.device)
                batch[key] = torch.cat((value, pad.fill_(True) if key == "done" else pad), 2)  # [S, N, T, ...]
        done = batch["done"]  # [S, N, T, 1]
        done[:, :, -1] = True  # truncated at the horizon
        loc = batch["loc"]
        return TensorDict(
            {
                "observation": batch["observation"], "action": batch["action"], "loc": loc,
                "scale": values["scale"].unsqueeze(2).expand_as(loc),
                "next": {"reward": batch["reward"], "done": done},
                "collector": {"mask": first_episode_mask(done.squeeze(-1))},  # steps after a termination are padding
            },
            batch_size=loc.shape[:3], device=self.device,
        )

    # -------------------------------------------------------------- detection
    def _detect(self, batch: TensorDict) -> None:
        """Lines 5–19 of Algorithm 1 for every seed: its schedule stepped over ``batch`` by one driver."""
        ScheduleDriver(self.schedules).step(self.last_returns, payload=lambda j: self.payload(batch, j),
                                            test=lambda testing, refs, _: self._chunked_tests(batch, testing, refs))

    def _chunked_tests(self, batch: TensorDict, testing: list[int], refs: list) -> list:
        """:meth:`change_tests` of the testing seeds, a few per call on the CPU: the evaluations of
        20 000 states per seed stay in cache (all 50 seeds at once were measured ~1.4x slower per
        seed); on another device (a GPU) every testing seed in one call (fewer kernel launches)."""
        size = _TEST_CHUNK if self.device.type == "cpu" else max(1, len(testing))
        return [res for start in range(0, len(testing), size)
                for res in self.change_tests(batch, testing[start : start + size], refs[start : start + size])]

    def payload(self, batch: TensorDict, j: int) -> tuple[TensorDict, TensorDict]:
        """Seed ``j``'s part of this iteration's (detached) ``batch`` and its parameters :attr:`params`:
        the test reference line 6 of Algorithm 1 stores, as :meth:`change_tests` reads it.

        Returns:
            ``(rows, params)``: ``batch[j : j + 1]`` (``[1, N, T]``) and a copy of
            ``params[j : j + 1]`` (``[1]``).
        """
        # built from the cloned slices: a third of TensorDict.clone's time (this runs per storing seed)
        params = TensorDict({k: v[j : j + 1].clone() for k, v in self.params.items()}, batch_size=[1])
        return batch[j : j + 1], params

    def change_tests(self, batch: TensorDict, testing: Sequence[int], refs: Sequence | None = None,
                     generators: Sequence[torch.Generator] | None = None, test=None) -> list:
        """Te (Eq. 10) of each seed of ``testing`` between its rows of this iteration's ``batch``
        (collected with :attr:`params`) and a stored batch D_{i−k}, in one batched call of
        :func:`~torchrl_nsd.detection.change_tests.nsd_rl.change_test_from_distributions`.

        Args:
            batch: this iteration's batch, detached (what observers receive).
            testing: the seeds' rows to test.
            refs: one :meth:`payload` per testing seed (default: each seed's schedule's
                :meth:`~torchrl_nsd.detection.NSDSchedule.reference`).
            generators: one bootstrap generator per testing seed (default: the seeds'
                :attr:`SeedState.bootstrap`; an observer's own test passes its own, e.g. against a
                fixed reference batch).
            test: the test run on the evaluated distributions, with the signature of
                :func:`~torchrl_nsd.detection.change_tests.nsd_rl.change_test_from_distributions` (default: that
                function, NSD-RL's Te; e.g. :meth:`~torchrl_nsd.detection.ShortHorizonTest.from_distributions`).

        Returns:
            One result per testing seed, in order (``pvalue``, ``reject``, ``statistic``, ...).
        """
        testing = list(testing)
        if refs is None:
            refs = [self.states[j].schedule.reference() for j in testing]
        if generators is None:
            generators = [self.states[j].bootstrap for j in testing]
        old = torch.cat([r[0] for r in refs])
        old_params = torch.cat([r[1] for r in refs])
        idx = torch.as_tensor(testing, device=self.device)
        new, new_params = batch[idx], self.params[idx]
        with torch.no_grad():
            on_new = ((new["loc"], new["scale"]), self._dist_params(old_params, new["observation"]))
            on_old = (self._dist_params(new_params, old["observation"]), (old["loc"], old["scale"]))
        cfg, est = self.cfg, self.estimator
        keys = ["action", est.behaviour_log_prob_key, est.reward_key, est.done_key]
        res = (change_test_from_distributions if test is None else test)(
            "gaussian", on_new, on_old, new.select(*keys), old.select(*keys), estimator=est,
            alpha=cfg.alpha, num_resamples=cfg.num_resamples, generator=list(generators),
        )
        return [res[q] for q in range(len(testing))]

    # --------------------------------------------------------------- training
    def collect(self) -> TensorDict:
        """Collect one ``[S, N, T]`` batch with the current parameters (line 4 of Algorithm 1).

        Sets :attr:`params` to the parameters it is collected with, and every seed's mean
        return (appended to :attr:`SeedState.returns`).

        Returns:
            A TensorDict of batch size ``[S, N, T]`` in TorchRL's layout: ``"observation"``,
            ``"action"``, the policy's ``"loc"`` / ``"scale"`` and ``"action_log_prob"``
            (``log π_θ(a|s)``), ``("next", "reward")`` and ``("next", "done")`` (``[S, N, T, 1]``),
            ``("collector", "mask")`` (the first episode). ``loc``, ``scale`` and
            ``action_log_prob`` keep their graph to the parameters (what :meth:`backward`
            differentiates); ``batch.detach()`` is the data.
        """
        params = self._stacked_params()
        batch = self._rollout(params)
        batch.set(self.estimator.behaviour_log_prob_key,  # [S, N, T], with graph
                  IndependentNormal(batch["loc"], batch["scale"]).log_prob(batch["action"]))
        self.params = TensorDict({k: v.detach() for k, v in params.items()}, batch_size=[len(self.states)],
                                 device=self.device)
        returns = mean_return(batch["next", "reward"].squeeze(-1), batch["collector", "mask"]).tolist()  # one read
        for state, r in zip(self.states, returns):
            state.returns.append(r)
        return batch

    def backward(self, batch: TensorDict) -> None:
        """Every seed's G(PO)MDP gradient (Eq. 2, average discounted reward baseline) in ``.grad``.

        The loss of seed ``s`` is ``GPOMDPLoss``'s: ``-(1/N) Σ_j Σ_t w_{j,t} log π(a_{j,t}|s_{j,t})``,
        differentiated through :meth:`collect`'s ``action_log_prob``; the seeds' losses are summed
        (they share no parameter).
        """
        per_traj = gpomdp_surrogate(batch[self.estimator.behaviour_log_prob_key], batch["next", "reward"].squeeze(-1),
                                    batch["collector", "mask"], self.cfg.gamma)
        for state in self.states:
            state.optimizer.zero_grad(set_to_none=True)
        per_traj.mean(-1).sum().backward()

    def step(self) -> None:
        """One learning iteration of every seed: collect, detect, observe, update (Algorithm 1)."""
        batch = self.collect()
        data = batch.detach()
        self._detect(data)  # may reset a seed's Adam, set its lr
        for obs in self.observers:  # after detection, before the update (see __init__)
            obs.on_iteration(self, data)
        self.backward(batch)  # line 21
        for state in self.states:
            state.optimizer.step()
        for state in self.states:
            if state.lr_scheduler is not None:
                state.lr_scheduler.step()
        self.iteration += 1

    def run(self) -> list:
        """Train ``cfg.iterations`` iterations; one :class:`~torchrl_nsd.experiments.single_run.RunResult` per seed."""
        from tqdm.auto import tqdm

        if self.cfg.num_threads is not None:
            torch.set_num_threads(self.cfg.num_threads)
        start = time.perf_counter()
        for _ in tqdm(range(self.iteration, self.cfg.iterations), disable=not self.progress,
                      desc=f"{self.num_seeds} seeds", unit="it"):
            self.step()
        seconds = (time.perf_counter() - start) / self.num_seeds  # each seed's share
        return [
            RunResult.of(s.config, s.returns, s.schedule.detections if s.schedule is not None else [], seconds)
            for s in self.states
        ][: self.num_seeds]
