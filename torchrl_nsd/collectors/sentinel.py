"""Sentinel episodes: a share ε of the envs acts with a copy of the policy frozen at arming.

:class:`SentinelPolicy` wraps the learner's actor for a collector over a batched env. It routes
by env index: the envs of ``sentinel_envs`` act with a frozen copy of the actor, the others with
the live actor; every output entry (action, distribution parameters, the behaviour log-probability)
is the one of the policy that actually acted, and ``"sentinel"`` says which (per env, copied into
every step). :meth:`SentinelPolicy.refresh` copies the live weights into the frozen copy.

When to refresh. The two batches a test compares must hold sentinel episodes of *one* frozen
policy, so the copy may change only before the first batch of an arming or of a 2k window (the
store half's first iteration). :meth:`SentinelPolicy.prepare`, called after each detector step and
policy update (before the next collection), does that: it refreshes when the next batch starts an
arming (an integer ī, or the re-arming ``rearm_after`` after an alarm) or, with
``every_window=True`` (default), any 2k window, so that the sentinels lag the learner by at most 2k
iterations (measured in ``docs/benchmark/sentinel.md``: the policy frozen at ī had no power on the
ramp at i* = 100, the one refreshed per window 96 %). With episodes that span batches, an episode
under way at a refresh mixes two policies: use rows that start episodes (``reset_at_each_iter=True``
or fixed horizons).

The sentinel rows are what :func:`~torchrl_nsd.detection.sentinel_change_test` (``test="sentinel"``)
compares; under H0 their returns are i.i.d. whatever the learner does. They are **not** on-policy
data for the learner: leave them out of its loss, e.g. ``batch[~sentinel_rows(batch)]`` on an
``[N, T]`` batch (:func:`~torchrl_nsd.detection.change_tests.sentinel_rows`), or
``flat[~flat["sentinel"]]`` on a flattened one. That costs the learner ε of its data.

Examples:
    >>> import torch
    >>> from torchrl.collectors import Collector
    >>> from torchrl_nsd import VectorPendulumEnv, make_policy
    >>> from torchrl_nsd.detection.change_tests import sentinel_rows
    >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
    <torch._C.Generator object at ...>
    >>> env = VectorPendulumEnv(num_envs=10, max_steps=5, seed=0)
    >>> actor = make_policy(env)
    >>> policy = SentinelPolicy.with_share(actor, num_envs=10, share=0.2)  # the last 2 envs
    >>> with torch.no_grad():
    ...     _ = actor.module[0].module[0][0].bias.add_(1.0)  # the learner moves; the sentinels do not
    >>> collector = Collector(env, policy, frames_per_batch=50, total_frames=50, reset_at_each_iter=True,
    ...                       auto_register_policy_transforms=False)
    >>> batch = next(iter(collector))
    >>> sentinel_rows(batch).tolist()
    [False, False, False, False, False, False, False, False, True, True]
    >>> frozen_loc = policy.frozen(batch.select("observation").clone())["loc"]  # as if all were sentinels
    >>> torch.allclose(batch[8:]["loc"], frozen_loc[8:]), torch.allclose(batch[:8]["loc"], frozen_loc[:8])
    (True, False)
"""
from __future__ import annotations

import copy

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ..detection.change_tests.sentinel import SENTINEL_KEY
from .tensor_rollout import TensorRolloutCollector

__all__ = ["SentinelPolicy", "SentinelProbe"]


class SentinelPolicy(TensorDictModuleBase):
    """The live actor on the learner's envs, a frozen copy of it on the sentinel envs.

    Args:
        policy: the learner's actor (e.g. a ``ProbabilisticActor`` with ``return_log_prob=True``).
        sentinel_envs: a boolean mask of the env batch's shape (``True``: a sentinel env).
        sentinel_key: where the per-env flag is written.

    The frozen copy starts as the actor at construction; :meth:`refresh` (``f(iteration)``,
    an ``on_arm`` callback) copies the live weights into it. Both policies are evaluated on
    every env (twice the policy's cost) and their outputs merged by the mask.
    """

    def __init__(self, policy, sentinel_envs: torch.Tensor, *, sentinel_key="sentinel") -> None:
        super().__init__()
        mask = torch.as_tensor(sentinel_envs)
        if mask.dtype != torch.bool or mask.ndim == 0 or not bool(mask.any()):
            raise ValueError(f"sentinel_envs must be a non-empty boolean mask over the envs, got {sentinel_envs!r}")
        self.policy = policy
        self.frozen = copy.deepcopy(policy).requires_grad_(False)
        self.register_buffer("sentinel_envs", mask)
        self.sentinel_key = sentinel_key
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys) + [sentinel_key]

    @classmethod
    def with_share(cls, policy, num_envs: int, share: float = 0.1, **kwargs) -> SentinelPolicy:
        """The last ``max(1, round(share · num_envs))`` of ``num_envs`` envs as sentinels."""
        if not 0.0 < share < 1.0:
            raise ValueError(f"share must be in (0, 1), got {share!r}")
        n = max(1, round(share * num_envs))
        if n >= num_envs:
            raise ValueError(f"a share of {share} of {num_envs} envs leaves the learner none")
        return cls(policy, torch.arange(num_envs) >= num_envs - n, **kwargs)

    @property
    def share(self) -> float:
        return float(self.sentinel_envs.float().mean())

    @torch.no_grad()
    def refresh(self, iteration: int | None = None) -> None:
        """Copy the live actor's weights into the frozen copy."""
        self.frozen.load_state_dict(self.policy.state_dict())

    def prepare(self, schedule, *, every_window: bool = True) -> bool:
        """Refresh if ``schedule``'s next batch starts an arming (or, ``every_window``, a 2k window).

        Call it after each detector step and policy update, before the next collection.
        ``schedule`` is the detector's :class:`~torchrl_nsd.detection.NSDSchedule`
        (``detector.schedule``); an ``activation="auto"`` arming cannot be foreseen and is not
        prepared for. Returns whether it refreshed.
        """
        nxt = schedule.iteration
        if not schedule.armed:
            last = schedule.detections[-1] if schedule.detections else None
            if schedule.activation == "auto":
                due = False
            elif last is None:
                due = not schedule.armed_once and nxt >= schedule.activation
            else:
                due = nxt - last >= schedule.rearm_after
        else:
            cusum = schedule.cusum
            due = every_window and cusum.role(nxt) == "store" and cusum.role(nxt - 1) != "store"
        if due:
            self.refresh(nxt)
        return due

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        mask = self.sentinel_envs
        lead = tensordict.batch_size[: mask.ndim]
        if tuple(lead) != tuple(mask.shape):
            raise ValueError(f"the batch's env dimensions {list(lead)} do not match sentinel_envs {list(mask.shape)}")
        live = self.policy(tensordict.copy())
        frozen = self.frozen(tensordict.copy())
        for key in self.policy.out_keys:  # what the actor writes: the action, its distribution, its log-prob
            a, b = live.get(key), frozen.get(key)
            m = mask.reshape(*mask.shape, *(1,) * (a.ndim - mask.ndim)).to(a.device)
            tensordict.set(key, torch.where(m, b, a))
        flag = mask.reshape(*mask.shape, *(1,) * (tensordict.batch_dims - mask.ndim)).expand(tensordict.batch_size)
        tensordict.set(self.sentinel_key, flag.clone())
        return tensordict


class SentinelProbe:
    """Sentinel episodes from an env of their own: ``m`` short episodes of a frozen copy per test.

    :class:`SentinelPolicy` takes its sentinel episodes out of the learner's batch, which needs
    rows that start episodes. A probe needs nothing of the learner's layout (PPO's lockstep
    episodes spanning batches, a flat single-env batch, rows a collector cuts): at each iteration
    whose batch the detector stores or tests, it resets ``env`` (a batched TorchRL env of ``m``
    envs of the same task, e.g. a second ``VectorPendulumEnv`` or ``SerialEnv``) and rolls out
    ``horizon`` steps of a frozen copy of the actor (``env.rollout(horizon, frozen,
    break_when_any_done=False)``). Each row's first episode, cut at ``horizon`` steps, is one
    sentinel trajectory; its return estimates J_H of the frozen policy from the start
    distribution (the finite-horizon return of Guo, Thomas & Brunskill, NIPS 2017, without
    importance weights). The copy is re-taken at the first stored batch of each 2k window (and of
    each arming), so both batches of a test come from one fixed policy: under H0 their returns are
    i.i.d., whatever the learner does, and the two-sample test has its nominal size; the batches of
    a window are disjoint, so the windowed CUSUM's ARL0 (Eq. 27) holds.

    Give it to the detector, ``NonStationarityDetector(actor, probe=probe)`` (``test="sentinel"``
    then): the detector rolls it out itself, only at the iterations that store or test. The
    learner's batches are untouched (no regret in data); the cost is ``m * horizon`` env steps
    and policy evaluations per stored or tested iteration. Where
    :class:`~torchrl_nsd.collectors.TensorRolloutCollector` supports the env and the actor (a
    :class:`~torchrl_nsd.envs.VectorPendulumEnv` or ``VectorMountainCarEnv``, bare or with
    iteration-clock drifts), the rollout runs as one tensor program with it
    (``reset_at_each_iter=True``: the same layout, the env's random stream drawn as torchrl's
    ``Collector`` draws it), about twice as fast as ``env.rollout`` for 16 pendulums and 50 steps
    (``benchmarks/bench_detector_cost.py``); any other batched env goes through ``env.rollout``. A drift clock in ``env`` must move with the
    learner's (tick its :class:`~torchrl_nsd.envs.DriftTransform` too): in the real world the probe
    shares the learner's environment; in a simulation it is a second instance.

    Args:
        env: a batched TorchRL env (``batch_size == [m]``, ``m >= 2``) of the learner's task.
        policy: the learner's actor; the frozen copy is ``copy.deepcopy(policy)``.
        horizon: steps per sentinel episode (the estimand's horizon H).
        copies: frozen copies held at once, each re-taken on its own (``refresh(lane=j)``): the
            staggered lanes of :class:`~torchrl_nsd.hooks.ConformalChangeDetector`. Each copy rolls
            out ``m`` episodes (one rollout of ``env`` per copy: ``copies · m · horizon`` steps), rows
            :meth:`lane_rows` of the ``[copies · m, horizon]`` batch. NSD-RL's windowed test needs
            one (the default).
        sentinel_key: where the rollout's per-step flag (all ``True``) is written.

    Examples:
        >>> import torch
        >>> from torchrl_nsd import VectorPendulumEnv, make_mlp_policy
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> actor = make_mlp_policy(VectorPendulumEnv(num_envs=4, max_steps=200, seed=0))
        >>> probe = SentinelProbe(VectorPendulumEnv(num_envs=8, max_steps=200, seed=1), actor, horizon=30)
        >>> batch = probe.rollout()
        >>> batch.batch_size, bool(batch["sentinel"].all())
        (torch.Size([8, 30]), True)
        >>> with torch.no_grad():
        ...     _ = actor.module[0].module[0][0].bias.add_(1.0)  # the learner moves; the copy does not
        >>> probe.frozen.module[0].module[0][0].bias.equal(actor.module[0].module[0][0].bias)
        False
        >>> probe.refresh()
        >>> probe.frozen.module[0].module[0][0].bias.equal(actor.module[0].module[0][0].bias)
        True
    """

    def __init__(self, env, policy, *, horizon: int, copies: int = 1, sentinel_key=SENTINEL_KEY) -> None:
        from .._validation import check_positive_int

        batch = tuple(getattr(env, "batch_size", ()))
        if not callable(getattr(env, "rollout", None)) or len(batch) != 1 or batch[0] < 2:
            raise ValueError(
                "env must be a batched TorchRL env of m >= 2 envs (batch_size [m]), e.g. "
                f"VectorPendulumEnv(num_envs=16) or SerialEnv(16, make_env); got {type(env).__name__} "
                f"with batch_size {list(batch)}"
            )
        self.env = env
        self.policy = policy
        self.copies = check_positive_int("copies", copies)
        lanes = [copy.deepcopy(policy).requires_grad_(False) for _ in range(self.copies)]
        self.frozen = lanes[0] if self.copies == 1 else torch.nn.ModuleList(lanes)
        self.horizon = check_positive_int("horizon", horizon, minimum=2)
        self.sentinel_key = sentinel_key
        self.refreshes = 0  # how many times the copy was re-taken
        self._tensor_rollouts = None  # the library's whole-horizon rollouts (one per copy), where it supports env and policy
        if TensorRolloutCollector.supports(env, lanes[0]):
            self._tensor_rollouts = [TensorRolloutCollector(
                env, lane, frames_per_batch=self.num_envs * self.horizon, reset_at_each_iter=True) for lane in lanes]

    @property
    def num_envs(self) -> int:
        return int(self.env.batch_size[0])

    @property
    def lanes(self) -> list:
        """The frozen copies (one with ``copies=1``: :attr:`frozen`)."""
        return [self.frozen] if self.copies == 1 else list(self.frozen)

    def lane_rows(self, lane: int) -> slice:
        """The rows of :meth:`rollout`'s batch that copy ``lane`` acted in."""
        if not 0 <= lane < self.copies:
            raise IndexError(f"lane {lane} of a probe with {self.copies} copies")
        return slice(lane * self.num_envs, (lane + 1) * self.num_envs)

    @torch.no_grad()
    def refresh(self, iteration: int | None = None, *, lane: int | None = None) -> None:
        """Copy the live actor's weights into the frozen copy (with ``copies > 1``: into copy ``lane``, or all)."""
        state = self.policy.state_dict()
        if lane is not None and not 0 <= lane < self.copies:
            raise IndexError(f"lane {lane} of a probe with {self.copies} copies")
        for j in range(self.copies) if lane is None else [lane]:
            self.lanes[j].load_state_dict(state)
        self.refreshes += 1

    @torch.no_grad()
    def rollout(self) -> TensorDictBase:
        """``m`` sentinel trajectories of ``horizon`` steps from the env's reset per copy, as a ``[copies · m, H]`` batch."""
        parts = []
        for j, lane in enumerate(self.lanes):
            if self._tensor_rollouts is not None:
                td = self._tensor_rollouts[j].rollout()  # every env reset, then H steps as one tensor program
            else:
                td = self.env.rollout(self.horizon, lane, auto_reset=True, break_when_any_done=False)
            if tuple(td.batch_size) != (self.num_envs, self.horizon):
                raise ValueError(f"the probe's rollout has batch_size {list(td.batch_size)}, expected "
                                 f"[{self.num_envs}, {self.horizon}]: give the probe an env with batch_size [m]")
            parts.append(td)
        td = parts[0] if self.copies == 1 else torch.cat(parts, 0)
        td.set(self.sentinel_key, torch.ones(td.batch_size, dtype=torch.bool, device=td.device))
        return td

    def state_dict(self) -> dict:
        return {"frozen": self.frozen.state_dict(), "refreshes": self.refreshes, "copies": self.copies}

    def load_state_dict(self, state: dict) -> None:
        if int(state.get("copies", 1)) != self.copies:
            raise ValueError(f"the checkpoint's probe holds {state.get('copies', 1)} copies, this one {self.copies}")
        self.frozen.load_state_dict(state["frozen"])
        self.refreshes = int(state["refreshes"])

