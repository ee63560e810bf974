"""A collector that runs whole batched rollouts on plain tensors, with ``Collector``'s layout.

TorchRL's :class:`~torchrl.collectors.Collector` steps ``env.step_and_maybe_reset`` and the
policy's :class:`~tensordict.nn.TensorDictModule` once per time step: for the paper's batches
(Table 3: ``N = 100`` trajectories of ``T = 200`` steps, a 32-32 MLP) the tensordict
bookkeeping of each step costs far more than its maths, and one learning iteration of the
:class:`~torchrl.trainers.Trainer` is 7-8x slower than a bare torch loop.

:class:`TensorRolloutCollector` keeps the collector interface (iterator, ``set_seed``,
``state_dict``, ``shutdown``, ...) and the batch layout, but runs the ``T`` steps as one
tensor program: the env's own pure-tensor functions (``initial_state``, ``observation``,
``dynamics`` of :class:`~torchrl_nsd.envs.pendulum.VectorControlEnv`), the policy's
``nn.Module`` on plain tensors, and each :class:`~torchrl_nsd.envs.DriftTransform`'s own
perturbation at its current clock. It consumes the env's and torch's random streams exactly
as ``Collector(reset_at_each_iter=...)`` does (same draws, same order, including the
auto-resets after ``done``), so with the same seeds both produce the same batch.

Supported: a :class:`~torchrl_nsd.envs.pendulum.VectorControlEnv`, bare or in a
``TransformedEnv`` whose transforms are ``DriftTransform(clock="iteration")``; a
``ProbabilisticActor`` made of plain ``TensorDictModule``\\ s. Anything else raises
:class:`UnsupportedRolloutError` (use torchrl's ``Collector`` then).
"""
from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.collectors import BaseCollector
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType

from torchrl_nsd._validation import check_positive_int
from torchrl_nsd.collectors._policy import UnsupportedRolloutError, _PolicyPlan
from torchrl_nsd.collectors.rollout import BatchDrift, rollout_steps, split_env

__all__ = ["TensorRolloutCollector", "UnsupportedRolloutError"]

logger = logging.getLogger(__name__)


class TensorRolloutCollector(BaseCollector):
    """Whole-horizon rollouts of a batched control env, laid out as torchrl's ``Collector``.

    Each batch is a ``[N, T]`` tensordict (``T = frames_per_batch // N``) with the keys,
    dtypes and values ``Collector(env, policy, frames_per_batch=N*T, ...)`` produces: the root
    entries at time ``t`` (``observation``, ``state``, ``step_count``, the ``done`` flags, the
    drift entries, the policy outputs such as ``loc``, ``scale``, ``action``,
    ``action_log_prob``), ``("next", ...)`` (observation, state, step_count, reward, flags,
    drift) and ``("collector", "traj_ids")``. After ``done`` the env auto-resets and a new
    episode continues in the row, with a new trajectory id (``Collector``'s layout).

    Args:
        env: a :class:`~torchrl_nsd.envs.pendulum.VectorControlEnv`, optionally in a
            ``TransformedEnv`` of :class:`~torchrl_nsd.envs.DriftTransform` (``"iteration"``
            clock; the drift is read once per batch with :meth:`DriftTransform.current_drift`).
        policy: a ``ProbabilisticActor`` built from plain ``TensorDictModule``\\ s, on the
            env's device. Its parameters are used in place (no copy).

    Keyword Args:
        frames_per_batch: frames per batch, a multiple of ``N``.
        total_frames: frames after which iteration stops (``-1``: never).
        reset_at_each_iter: reset every env before each batch (each row then starts at
            ``t = 0``, what G(PO)MDP needs). Default ``False``, as ``Collector``.
        exploration_type: the sampling mode (default ``ExplorationType.RANDOM``).

    Raises:
        UnsupportedRolloutError: for any other env, transform or policy.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_nsd.envs import DriftTransform, VectorPendulumEnv, Step
        >>> from torchrl_nsd import make_mlp_policy
        >>> env = TransformedEnv(VectorPendulumEnv(4, max_steps=10, seed=0), DriftTransform(Step(0, 1.0), index=2))
        >>> collector = TensorRolloutCollector(env, make_mlp_policy(env), frames_per_batch=40, total_frames=80)
        >>> batches = list(collector)
        >>> len(batches), batches[0].batch_size, float(batches[0]["next", "drift"][0, 0])
        (2, torch.Size([4, 10]), 1.0)
    """

    def __init__(
        self,
        env: EnvBase,
        policy,
        *,
        frames_per_batch: int,
        total_frames: int = -1,
        reset_at_each_iter: bool = False,
        exploration_type: ExplorationType = ExplorationType.RANDOM,
    ) -> None:
        super().__init__()
        self._base, self._drifts = split_env(env)
        self._plan = _PolicyPlan(policy, exploration_type)
        n = self._base.num_envs
        frames_per_batch = check_positive_int("frames_per_batch", frames_per_batch)
        if frames_per_batch % n:
            raise ValueError(f"frames_per_batch ({frames_per_batch}) must be a multiple of the number of envs ({n})")
        roots = {"observation", "state", "step_count", *(t.drift_key for t in self._drifts)}
        missing = [k for k in self._plan.in_keys if k not in roots]
        if missing:
            raise UnsupportedRolloutError(f"the policy reads {missing}, which the env does not produce")
        for p in policy.parameters():
            if p.device != self._base.device:
                raise UnsupportedRolloutError(f"policy parameters on {p.device}, env on {self._base.device}")
        self.env = env
        self.policy = policy
        self.n_env = n
        self.frames_per_batch = frames_per_batch // n  # per env, as Collector.frames_per_batch
        self.requested_frames_per_batch = frames_per_batch
        self.total_frames = float("inf") if total_frames is None or total_frames < 0 else int(total_frames)
        self.reset_at_each_iter = bool(reset_at_each_iter)
        self.exploration_type = exploration_type
        self.init_random_frames = 0
        self.closed = False
        self._frames = 0
        self._iter = -1
        self._next_traj_id = 0
        self._carrier = self._reset_carrier()  # as Collector: one reset at construction

    @staticmethod
    def supports(env: EnvBase, policy, exploration_type: ExplorationType = ExplorationType.RANDOM) -> bool:
        """Whether this collector reproduces ``Collector`` for ``env`` and ``policy`` (else logs why)."""
        try:
            split_env(env)
            _PolicyPlan(policy, exploration_type)
        except UnsupportedRolloutError as err:
            logger.info("TensorRolloutCollector not used: %s", err)
            return False
        return True

    # ------------------------------------------------------------------ rollout parts
    def _new_traj_ids(self, n: int) -> torch.Tensor:
        ids = torch.arange(self._next_traj_id, self._next_traj_id + n, device=self._base.device)
        self._next_traj_id += n
        return ids

    def _initial(self, drift: BatchDrift) -> dict:
        """Fresh reset data for every env (draws ``initial_state(N)`` as ``env.reset``)."""
        state = self._base.initial_state(self.n_env)
        return drift.perturb({"observation": self._base.observation(state), "state": state})

    def _reset_carrier(self, drift: BatchDrift | None = None) -> dict:
        drift = BatchDrift(self._drifts) if drift is None else drift
        drift.note_resets(self.n_env, self.n_env)
        carrier = self._initial(drift)
        carrier["step_count"] = torch.zeros((self.n_env, 1), dtype=torch.int64, device=self._base.device)
        carrier["traj_ids"] = self._new_traj_ids(self.n_env)
        carrier["drift"] = drift.entries(self.n_env)
        return carrier

    @torch.no_grad()
    def rollout(self) -> TensorDictBase:
        """Collects one ``[N, T]`` batch (the env's and torch's RNG used as by ``Collector``)."""
        n, plan = self.n_env, self._plan
        drift = BatchDrift(self._drifts)  # "iteration" clock: constant within the batch
        if self.reset_at_each_iter:
            self._carrier = self._reset_carrier(drift)
        carrier = dict(self._carrier)
        # without a reset, time 0 carries the drift entries of the previous batch's last step
        first_drift, drift_values = carrier.pop("drift"), drift.entries(n)

        def act(t: int, values: dict) -> None:
            values.update(drift_values if t else first_drift)
            plan.act(values)

        def reset(done: torch.Tensor, c: dict) -> None:  # EnvBase.maybe_reset: fresh draws for all, kept where done
            fresh = self._initial(drift)
            c["observation"] = torch.where(done, fresh["observation"], c["observation"])
            c["state"] = torch.where(done, fresh["state"], c["state"])
            c["step_count"] = c["step_count"].masked_fill(done, 0)
            mask = done.squeeze(-1)
            resets = int(mask.sum())
            drift.note_resets(resets, n)
            c["traj_ids"] = c["traj_ids"].masked_scatter(mask, self._new_traj_ids(resets))

        root = {k: [] for k in ("observation", "state", "step_count", "traj_ids", *plan.out_keys)}
        nxt = {k: [] for k in ("observation", "state", "step_count", "reward", "done", "terminated", "truncated")}
        steps = rollout_steps(self._base, drift, carrier, act, self.frames_per_batch, action_key=plan.action_key, reset=reset)
        plan.begin()
        try:
            for values, out in steps:
                for key, lst in root.items():
                    lst.append(values[key])
                for key, lst in nxt.items():
                    lst.append(out[key])
        finally:
            plan.end()
        self._carrier = {**carrier, "drift": drift_values}
        return self._assemble(root, nxt, drift, first_drift)

    def _assemble(self, root: dict, nxt: dict, drift: BatchDrift, first_drift: dict) -> TensorDictBase:
        n, t_len = self.n_env, self.frames_per_batch
        ids = torch.stack(root.pop("traj_ids"), 1)
        data = {k: torch.stack(v, 1) for k, v in root.items()}
        false = torch.zeros((n, t_len, 1), dtype=torch.bool, device=self._base.device)
        data.update(done=false, terminated=false.clone(), truncated=false.clone())
        next_data = {k: torch.stack(v, 1) for k, v in nxt.items()}
        batch = TensorDict(
            {**data, "next": next_data, "collector": {"traj_ids": ids}}, batch_size=[n, t_len]
        )
        for t, nu in drift.values:
            entry = nu.expand(n, t_len, 1).clone()
            entry[:, 0] = first_drift[t.drift_key]
            batch.set(t.drift_key, entry)
            batch.set(("next", t.drift_key), nu.expand(n, t_len, 1).clone())
        self._plan.finish(batch)
        batch.refine_names(..., "time")
        return batch

    # ------------------------------------------------------------------ collector API
    def iterator(self) -> Iterator[TensorDictBase]:
        while self._frames < self.total_frames:
            if self.pre_collect_hook is not None:
                self.pre_collect_hook()
            self._iter += 1
            batch = self.rollout()
            self._frames += batch.numel()
            if self.post_collect_hook is not None:
                self.post_collect_hook(batch)
            yield batch

    def reset(self, index=None, **kwargs) -> None:
        """Resets every env (new trajectories); partial resets are not supported."""
        if index is not None:
            raise UnsupportedRolloutError("TensorRolloutCollector.reset does not support index")
        self._carrier = self._reset_carrier()

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Seeds the env (as ``Collector.set_seed``); returns the env's next seed."""
        return self.env.set_seed(seed, static_seed=static_seed)

    def update_policy_weights_(self, policy_or_weights=None, **kwargs) -> None:
        """The policy runs in place in this process: no-op without weights, else loads them."""
        if policy_or_weights is None:
            return
        if isinstance(policy_or_weights, nn.Module):
            policy_or_weights = TensorDict.from_module(policy_or_weights)
        if not isinstance(policy_or_weights, TensorDictBase):
            raise TypeError(f"expected a module or a TensorDict of weights, got {type(policy_or_weights).__name__}")
        policy_or_weights.data.to_module(self.policy)

    def state_dict(self) -> OrderedDict:
        """``Collector``'s format: env (transform) and policy state, frames, iteration, traj ids."""
        env_state = self.env.transform.state_dict() if isinstance(self.env, TransformedEnv) else OrderedDict()
        return OrderedDict(
            policy_state_dict=self.policy.state_dict(),
            env_state_dict=env_state,
            frames=self._frames,
            iter=self._iter,
            traj_pool={"traj_id": torch.tensor(self._next_traj_id, dtype=torch.int32)},
        )

    def load_state_dict(self, state_dict: OrderedDict, **kwargs) -> None:
        """Loads a state dict of this collector or of ``Collector`` (a fresh trajectory follows)."""
        strict = kwargs.get("strict", True)
        if strict or "env_state_dict" in state_dict:
            self.env.load_state_dict(state_dict["env_state_dict"], **kwargs)
        if strict or "policy_state_dict" in state_dict:
            self.policy.load_state_dict(state_dict["policy_state_dict"], **kwargs)
        self._frames = state_dict["frames"]
        self._iter = state_dict["iter"]
        pool = state_dict.get("traj_pool")
        if pool is not None:
            self._next_traj_id = int(pool["traj_id"])
        # as Collector: the running episodes cannot be restored; they get fresh ids
        self._carrier["traj_ids"] = self._new_traj_ids(self.n_env)

    def shutdown(self, timeout: float | None = None, close_env: bool = True, raise_on_error: bool = True) -> None:
        """Closes the env (as ``Collector.shutdown``)."""
        if self.closed:
            return
        self.closed = True
        try:
            if close_env and not self.env.is_closed:
                self.env.close(raise_if_closed=raise_on_error)
        except Exception:
            if raise_on_error:
                raise

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(env={type(self._base).__name__}(num_envs={self.n_env}), "
            f"frames_per_batch={self.requested_frames_per_batch}, total_frames={self.total_frames}, "
            f"reset_at_each_iter={self.reset_at_each_iter}, lean_policy={self._plan.lean})"
        )
