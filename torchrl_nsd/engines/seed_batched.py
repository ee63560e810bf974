"""Many seeds of one configuration trained as one batched tensor program.

The paper's evidence is 50 seeds per configuration (Section 6). Run one after another, each
seed's iteration is a few hundred tiny tensor operations ([100, 32] matrices), dominated by
per-call overhead. :class:`SeedBatchedRunner` trains ``S`` seeds of one
:class:`~torchrl_nsd.NSDConfig` at once:

* **env**: the ``S × N`` trajectories step together through the env's own pure-tensor
  ``dynamics`` (:class:`~torchrl_nsd.envs.pendulum.VectorControlEnv`), with the drift of the
  config's own :class:`~torchrl_nsd.envs.DriftTransform` (Eq. 28–29) at the iteration clock;
  the initial states of seed ``s`` come from seed ``s``'s env generator.
* **policy**: the actor of :func:`~torchrl_nsd.make_policy` (32-32 tanh MLP,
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
  path, built from the same :func:`~torchrl_nsd.engines.trainer.schedule_kwargs`; the change
  tests of all seeds testing at an iteration are one call of
  :func:`~torchrl_nsd.detection.change_test_from_distributions`, with the bootstrap of each
  seed drawn from that seed's own generator.

Every random stream is per seed (env generator, action noise, bootstrap), and every
operation treats the seeds' slices alike (a batch of one is padded, see
:func:`_stacked_forward`), so a seed's result does not depend on which other seeds share its
batch (bitwise, tested at the paper's N = 100). Results are *statistically* those of
the one-run Trainer path, not bitwise: the action noise of a batch is drawn in one call per
seed instead of one per step. Supported: the paper's continuous tasks (``"pendulum"``,
``"mountain_car"``) with a Gaussian policy.

Examples:
    >>> from torchrl_nsd import NSDConfig
    >>> cfg = NSDConfig(iterations=3, num_envs=4, horizon=10, drift_onset=1, activation=0,
    ...                     window=2, num_resamples=50, progress_bar=False)
    >>> results = SeedBatchedRunner(cfg, seeds=[0, 1, 2]).run()
    >>> [len(r.returns) for r in results], [r.config["seed"] for r in results]
    ([3, 3, 3], [0, 1, 2])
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
from torch.func import functional_call, vmap
from torchrl.envs.utils import ExplorationType
from torchrl.modules import MLP, IndependentNormal

from .._trajectories import first_episode_mask
from .._trajectories import mean_return
from .._validation import check_device, check_seed
from ..adaptation import OptimizerReset
from ..collectors._policy import _PolicyPlan
from ..collectors.rollout import BatchDrift, rollout_steps, split_env
from ..detection.batch_comparison import change_test_from_distributions
from ..detection.schedule import NSDSchedule
from ..envs.tasks import TASKS
from ..estimators import PerDecisionISEstimator
from ..objectives.gpomdp import gpomdp_surrogate
from .result import RunResult
from .trainer import (
    NSDConfig, baseline_lr_scheduler, detection_fields, drift_schedule, make_env, make_policy, schedule_kwargs,
)

__all__ = ["SeedBatchedRunner"]

_TEST_CHUNK = 4  # testing seeds per change-test call (see SeedBatchedRunner._detect)


# activations whose in-place form autograd differentiates from the result alone (as the
# out-of-place one), so they may overwrite a Linear's output (see _stacked_module)
_IN_PLACE = {nn.Tanh: torch.Tensor.tanh_}


def _stacked_module(module: nn.Module, params: dict, prefix: str = ""):
    """``module`` with stacked parameters ``params[name]`` of shape ``[S, ...]``, as a function of ``x``.

    The same as ``vmap(functional_call(module, ...))``, which it falls back to, with a fast
    path for the layers of an MLP: ``nn.Linear`` as one ``baddbmm`` over the seeds (about
    twice as fast as vmap's batching rule on these shapes) and parameter-free modules
    (activations) applied directly. Built once per set of parameters and applied many times
    (the rollout applies it at every step): the weights' transposes and the biases' views
    are made here, once, so a step runs (and its backward goes through) only the layers'
    own operations.
    """
    if type(module) in (nn.Sequential, MLP):
        single = next(iter(params.values())).shape[0] == 1
        layers, previous = [], None
        for name, child in module.named_children():
            layer = _stacked_module(child, params, f"{prefix}{name}.")
            in_place = _IN_PLACE.get(type(child))
            if in_place is not None and type(previous) is nn.Linear and not single and not (
                child._forward_hooks or child._forward_pre_hooks
            ):
                # the activation in place on the Linear's fresh output: the same numbers without
                # a new [S, M, width] tensor per layer and step (measured ~30% less time for the
                # MLP forward of 200 steps at S = 50, whose activations the backward keeps)
                layer = in_place
            layers.append(layer)
            previous = child

        def forward(x):
            for layer in layers:
                x = layer(x)
            return x

        return forward
    if type(module) is nn.Linear:
        w, b = params[f"{prefix}weight"], params.get(f"{prefix}bias")
        wt, bias, out_dim = w.transpose(1, 2), None if b is None else b.unsqueeze(1), w.shape[1]
        single = w.shape[0] == 1
        if single:  # a batch of one takes another GEMM path with other roundings: pad to two
            wt = wt.expand(2, -1, -1)
            bias = None if bias is None else bias.expand(2, -1, -1)

        def linear(x):
            flat = x if x.ndim == 3 else x.reshape(x.shape[0], -1, x.shape[-1])  # [S, M, in]
            if single:
                flat = flat.expand(2, -1, -1)
            out = torch.bmm(flat, wt) if bias is None else torch.baddbmm(bias, flat, wt)
            if single:
                out = out[:1]
            return out if x.ndim == 3 else out.reshape(*x.shape[:-1], out_dim)

        return linear
    if next(module.parameters(recurse=True), None) is None and not list(module.buffers()):
        return module  # activation: elementwise, nothing per seed
    own = {k[len(prefix):]: v for k, v in params.items() if k.startswith(prefix)}
    return lambda x: vmap(lambda p, y: functional_call(module, p, (y,)))(own, x)


def _stacked_forward(module: nn.Module, params: dict, x: torch.Tensor, prefix: str = ""):
    """``module`` applied once with stacked parameters ``params[name]`` (``[S, ...]``) to ``x``."""
    return _stacked_module(module, params, prefix)(x)


FORK_DRIFT_FIELDS = frozenset({"iterations", "drift", "drift_onset", "drift_slope", "drift_duration"})
"""What :meth:`SeedBatchedRunner.fork` may change at any iteration (the drift only where it has not acted)."""

FORK_DETECTION_FIELDS = detection_fields()
"""What :meth:`SeedBatchedRunner.fork` may change before the activation ī: nothing of it has acted yet."""


def _activation(cfg: NSDConfig) -> float:
    """ī of ``cfg`` as a number (``"auto"``: 0, it may arm at any iteration)."""
    return cfg.activation if isinstance(cfg.activation, int) else 0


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
            (``runner.schedules[j].history[-1]`` is seed ``j``'s record of this iteration),
            before the G(PO)MDP update; ``runner.iteration`` is the batch's iteration. The
            ``batch`` is :meth:`collect`'s dict (rows ``runner.num_seeds`` and beyond are
            the shadow copy of a lone seed). An observer that only reads leaves every
            number of the run bitwise unchanged (it must not draw from the runner's
            generators); the benchmark's detectors
            (:mod:`torchrl_nsd.experiments.benchmark`) are observers.
        device: where the seeds' parameters, batches, rollout, G(PO)MDP step and change tests
            run (default: the CPU; ``"cuda"`` where one is available). Every random stream
            stays on the CPU (the parameters' initialisation, the env's initial states, the
            action noise, the bootstrap), its draws moved to ``device``: a seed draws the same
            numbers on every device, and its results differ from the CPU's only by the
            device's roundings.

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
        self.configs = [dataclasses.replace(cfg, seed=s, progress_bar=False) for s in seeds]
        self.envs, self.policies, self.optimizers, self.noise = [], [], [], []
        with torch.random.fork_rng(devices=[]):  # the caller's global RNG is left as it was
            for c in self.configs:  # the construction order of make_nsd_trainer, seed by seed
                torch.manual_seed(c.seed)
                env = make_env(c)
                # initialised on the CPU from the seed's stream, then moved: a seed starts from the
                # same parameters on every device
                policy = make_policy(env, c.hidden, c.init_scale).to(self.device)
                self.envs.append(env)
                self.policies.append(policy)
                # foreach: the per-tensor update of the default CPU path (the same numbers,
                # checked bitwise) with the seed's tensors in one call per operation
                self.optimizers.append(torch.optim.Adam(policy.parameters(), lr=c.lr, betas=tuple(c.betas),
                                                        foreach=True))
                g = torch.Generator()  # on the CPU, whatever the device: the same streams everywhere
                g.set_state(torch.get_rng_state())  # the action noise continues the seed's stream
                self.noise.append(g)
        self.base, drifts = split_env(self.envs[0])
        self._terminates_early = TASKS[cfg.env].terminates_early
        self.drift = drifts  # every seed's drift follows the same iteration clock
        # the policy as plain-tensor calls, as the TensorRolloutCollector runs it: one nn.Module
        # mapping the observation to (loc, scale) of a Gaussian
        plans = [_PolicyPlan(p, ExplorationType.RANDOM) for p in self.policies]
        plan = plans[0]
        if not plan.lean or len(plan.steps) != 1 or plan.steps[0][1] != ["observation"] or (
            plan.steps[0][2] != [plan.loc_key, plan.scale_key]
        ):
            raise ValueError("SeedBatchedRunner supports Gaussian (IndependentNormal) policies of one module "
                             "observation -> (loc, scale) only")
        self._nets = [pl.steps[0][0] for pl in plans]  # each seed's nn.Module (its parameters)
        self.net = self._nets[0]  # the architecture (nn.Sequential(MLP, AddStateIndependentNormalScale))
        self._state_independent_scale = (
            isinstance(self.net, nn.Sequential) and len(self.net) == 2
            and type(self.net[1]) is AddStateIndependentNormalScale
        )
        # Algorithm 1 per seed: the schedule (it holds the stored batches), the adaptation of
        # this seed's Adam and the seed's bootstrap stream, as NonStationarityDetector has them
        self.estimator = PerDecisionISEstimator()
        self.returns: list[list[float]] = [[] for _ in seeds]
        self.iteration = 0
        self._build_detection()
        self.observers = []
        self._bind(observers)

    def _build_detection(self) -> None:
        """Each seed's schedule, adaptation and bootstrap stream (or baseline learning-rate
        schedule), as of :attr:`iteration` (the detection of a run that has not armed yet)."""
        self.schedules: list[NSDSchedule | None] = []
        self.adaptations: list[OptimizerReset | None] = []
        self.generators: list[torch.Generator | None] = []
        self.lr_schedulers: list = []
        for c, policy, opt in zip(self.configs, self.policies, self.optimizers):
            sched = adapt = gen = lr_sched = None
            if c.detector:
                adapt = OptimizerReset(opt, regime_lr=c.regime_lr, params=policy.parameters())
                sched = NSDSchedule(**schedule_kwargs(c), on_arm=[adapt.on_arm], on_alarm=[adapt.on_alarm])
                sched.iteration = self.iteration
                gen = torch.Generator().manual_seed(int(c.seed))
            elif c.baseline_regime_lr:
                lr_sched = baseline_lr_scheduler(opt, c)
                with warnings.catch_warnings():  # torch warns of a step before the first optimizer step
                    warnings.simplefilter("ignore", UserWarning)
                    for _ in range(self.iteration):  # one step per update already made (factor 1 before ī)
                        lr_sched.step()
            self.schedules.append(sched)
            self.adaptations.append(adapt)
            self.generators.append(gen)
            self.lr_schedulers.append(lr_sched)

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
        if rebuild and not self.iteration <= min(_activation(self.cfg), _activation(cfg)):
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
        child.configs = [dataclasses.replace(cfg, seed=s, progress_bar=False) for s in child.seeds]
        for transform in child.drift:
            transform.schedule = drift_schedule(cfg)
        if rebuild:
            child._build_detection()
        child._bind(observers)
        return child

    # ------------------------------------------------------------------ policy
    def _stacked_params(self, seeds_idx: Sequence[int] | None = None) -> dict:
        idx = range(len(self.seeds)) if seeds_idx is None else seeds_idx
        named = [dict(self._nets[j].named_parameters()) for j in idx]
        return {k: torch.stack([p[k] for p in named]) for k in named[0]}

    def _dist_params(self, params: dict, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loc, scale)`` of every seed's policy on its observations ``[S, ..., obs_dim]``."""
        if self._state_independent_scale:  # the MLP on the states, the scale once per seed
            loc = _stacked_forward(self.net[0], params, obs, "0.")
            return loc, self._scale(params, loc.shape)
        return _stacked_forward(self.net, params, obs)

    def _scale(self, params: dict, shape: torch.Size) -> torch.Tensor:
        """The state-independent scale of every seed, expanded to ``shape`` (``[S, ..., d]``)."""
        probe = torch.zeros((shape[0], 1, shape[-1]), dtype=next(self.net[1].parameters()).dtype, device=self.device)
        scale = _stacked_forward(self.net[1], params, probe, "1.")[1]  # [S, 1, d]
        return scale.reshape(shape[0], *(1,) * (len(shape) - 2), shape[-1]).expand(shape)

    # ----------------------------------------------------------------- rollout
    def _rollout(self, params: dict) -> dict:
        """One ``[S, N, T]`` batch; ``loc`` keeps its graph to ``params`` for the G(PO)MDP step."""
        cfg, base = self.cfg, self.base
        for t in self.drift:
            t.set_clock(self.iteration)
        drift = BatchDrift(self.drift)
        n, horizon = cfg.num_envs, cfg.horizon
        # the random draws on the CPU (each seed's own generators), moved to the device
        state = torch.stack([env.base_env.initial_state(n) for env in self.envs]).to(self.device)  # [S, N, d]
        carrier = drift.perturb({"observation": base.observation(state), "state": state})
        act_dim = self.envs[0].full_action_spec[self.envs[0].action_key].shape[-1]
        eps = torch.stack([torch.randn((n, horizon, act_dim), generator=g, device=g.device)
                           for g in self.noise]).to(self.device)
        if self._state_independent_scale:
            # the scale is the same in every state: it and the action noise eps * scale are
            # computed once per batch (elementwise, the numbers of a product per step), the
            # noise step-major so that a step reads a contiguous slice
            scale = self._scale(params, (len(self.seeds), n, act_dim))
            with torch.no_grad():
                noise = (eps * scale.unsqueeze(2)).movedim(2, 0).contiguous()  # [T, S, N, act_dim]
            mlp = _stacked_module(self.net[0], params, "0.")

            def act(t: int, values: dict) -> None:
                loc = mlp(values["observation"])
                values.update(loc=loc, scale=scale, action=loc.detach() + noise[t])
        else:
            policy = _stacked_module(self.net, params)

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
        batch["reward"] = batch["reward"].squeeze(-1)
        done = batch.pop("done").squeeze(-1)
        done[..., -1] = True  # truncated at the horizon
        batch["done"] = done
        batch["mask"] = first_episode_mask(done)  # steps after a termination are padding
        batch["scale"] = values["scale"].unsqueeze(2).expand_as(batch["loc"])
        return batch

    # -------------------------------------------------------------- detection
    def _as_tensordict(self, b: dict, seeds_idx: list[int]) -> TensorDict:
        est = self.estimator
        q, (n, horizon) = len(seeds_idx), b["reward"].shape[-2:]
        idx = torch.as_tensor(seeds_idx, device=self.device)
        td = TensorDict(batch_size=[q, n, horizon], device=self.device)
        td.set("action", b["action"][idx])
        td.set(est.behaviour_log_prob_key, b["log_prob"][idx])
        td.set(est.reward_key, b["reward"][idx].unsqueeze(-1))
        td.set(est.done_key, b["done"][idx].unsqueeze(-1))
        return td

    def _detect(self, batch: dict, params: dict, returns: Sequence[float]) -> None:
        records, testing = {}, []
        for j, sched in enumerate(self.schedules):
            if sched is None:
                continue
            records[j] = sched.begin_iteration(returns[j])
            role = records[j].role
            if role == "store":  # line 6: the schedule keeps seed j's batch and parameters
                sched.store(self._payload(batch, params, j))
            elif role == "test":
                testing.append(j)
        results = {}
        # lines 9–10, a few testing seeds per call on the CPU: the evaluations of 20 000 states
        # per seed stay in cache (all 50 seeds at once were measured ~1.4x slower per seed); on
        # another device (a GPU) every testing seed in one call (fewer kernel launches)
        size = _TEST_CHUNK if self.device.type == "cpu" else max(1, len(testing))
        for start in range(0, len(testing), size):
            chunk = testing[start : start + size]
            results.update(zip(chunk, self._change_tests(batch, params, chunk)))
        for j, record in records.items():
            self.schedules[j].end_iteration(record, results.get(j))

    @staticmethod
    def _payload(batch: dict, params: dict, j: int) -> tuple[dict, dict]:
        """Seed ``j``'s batch and parameters as a test reference (what line 6 stores)."""
        return (
            {k: batch[k][j : j + 1] for k in ("observation", "action", "log_prob", "reward", "done", "loc", "scale")},
            {k: v[j : j + 1].detach().clone() for k, v in params.items()},
        )

    def _change_tests(self, batch: dict, params: dict, testing: list[int], refs: list | None = None,
                      generators: list | None = None) -> list:
        """Te (Eq. 10) of each seed in ``testing`` between its batch and its stored D_{i−k}.

        ``refs`` (one ``(batch, params)`` per testing seed, as :meth:`_detect` stores them) and
        ``generators`` replace the schedules' references and the seeds' bootstrap streams
        (an observer's own test, e.g. against a fixed reference batch).
        """
        if refs is None:
            refs = [self.schedules[j].reference() for j in testing]
        old = {k: torch.cat([r[0][k] for r in refs]) for k in refs[0][0]}
        old_params = {k: torch.cat([r[1][k] for r in refs]) for k in refs[0][1]}
        idx = torch.as_tensor(testing, device=self.device)
        new_params = {k: v[idx].detach() for k, v in params.items()}
        with torch.no_grad():
            on_new = ((batch["loc"][idx], batch["scale"][idx]), self._dist_params(old_params, batch["observation"][idx]))
            on_old = (self._dist_params(new_params, old["observation"]), (old["loc"], old["scale"]))
        cfg = self.cfg
        res = change_test_from_distributions(
            "gaussian", on_new, on_old, self._as_tensordict(batch, testing),
            self._as_tensordict(old, list(range(len(testing)))), estimator=self.estimator,
            alpha=cfg.alpha, num_resamples=cfg.num_resamples,
            generator=[self.generators[j] for j in testing] if generators is None else generators,
        )
        return [res[q] for q in range(len(testing))]

    # --------------------------------------------------------------- training
    def collect(self) -> dict:
        """Collect one ``[S, N, T]`` batch with the current parameters (line 4 of Algorithm 1).

        Returns a dict of tensors: ``observation``, ``action``, ``reward``, ``done``, ``mask``
        (first episode), ``loc``/``scale``/``log_prob`` (detached), the per-seed mean
        ``returns`` and, for :meth:`backward`, ``params`` and the ``log_prob`` graph.
        """
        params = self._stacked_params()
        batch = self._rollout(params)
        loc, scale, mask, reward = batch["loc"], batch["scale"], batch["mask"], batch["reward"]
        log_prob = IndependentNormal(loc, scale).log_prob(batch["action"])  # [S, N, T], with graph
        batch.update(params=params, log_prob=log_prob.detach(), loc=loc.detach(), scale=scale.detach())
        batch["_log_prob_graph"] = log_prob
        batch["returns"] = mean_return(reward, mask)  # [S]
        return batch

    def backward(self, batch: dict) -> None:
        """Every seed's G(PO)MDP gradient (Eq. 2, average discounted reward baseline) in ``.grad``.

        The loss of seed ``s`` is ``GPOMDPLoss``'s: ``-(1/N) Σ_j Σ_t w_{j,t} log π(a_{j,t}|s_{j,t})``;
        the seeds' losses are summed (they share no parameter).
        """
        per_traj = gpomdp_surrogate(batch["_log_prob_graph"], batch["reward"], batch["mask"], self.cfg.gamma)
        for opt in self.optimizers:
            opt.zero_grad(set_to_none=True)
        per_traj.mean(-1).sum().backward()

    def step(self) -> None:
        """One learning iteration of every seed: collect, detect, observe, update (Algorithm 1)."""
        batch = self.collect()
        returns = batch["returns"].tolist()  # one read of the device
        for j, r in enumerate(returns):
            self.returns[j].append(r)
        self._detect(batch, batch["params"], returns)  # may reset a seed's Adam, set its lr
        for obs in self.observers:  # after detection, before the update (see __init__)
            obs.on_iteration(self, batch)
        self.backward(batch)  # line 21
        for opt in self.optimizers:
            opt.step()
        for lr_sched in self.lr_schedulers:
            if lr_sched is not None:
                lr_sched.step()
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
            RunResult.of(c, self.returns[j], sched.detections if sched is not None else [], seconds)
            for j, (c, sched) in enumerate(zip(self.configs, self.schedules))
        ][: self.num_seeds]
