"""Shared test fixtures."""
from __future__ import annotations

import pytest
import torch


def pytest_collection_finish(session):
    """The tutorials' execution test is selected: start the notebooks in the background now
    (``tests/test_tutorials.py``), so that they run beside the rest of the suite."""
    if session.config.getoption("collectonly"):
        return
    items = [item for item in session.items
             if getattr(item, "originalname", None) == "test_notebook_executes_and_renders_figures"]
    if items:  # (doctest items have no originalname)
        items[0].module.start_in_background([item.callspec.params["path"] for item in items])


@pytest.fixture(autouse=True)
def _one_thread():
    """Run every test on one intra-op thread: the tensors here are tiny, and two threads on a
    busy 2-core machine make single ops ~100x slower (see NSDConfig.num_threads)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ----------------------------------------------------------------------------- factories
# Factory fixtures: each returns a callable, so that a test passes its own seeds and sizes.


@pytest.fixture
def make_policy_small():
    """``make(seed=0)``: the Gaussian ``make_mlp_policy`` actor of a 2-env VectorPendulumEnv
    (32-32 tanh MLP, state-independent scale), built right after ``torch.manual_seed(seed)``."""
    from torchrl_nsd import VectorPendulumEnv, make_mlp_policy

    def make(seed=0):
        torch.manual_seed(seed)
        return make_mlp_policy(VectorPendulumEnv(num_envs=2))

    return make


@pytest.fixture
def make_batch():
    """``make(policy, g, shift=0.0, *, n=20, t=5, lengths=None, keep_loc_scale=True)``: a synthetic
    ``[n, t]`` batch collected by ``policy``, reward ``-a² + shift + 0.3·noise`` per step.

    ``g`` is a ``torch.Generator`` (drawn from, so consecutive batches differ) or an int seed
    (a fresh generator). ``lengths`` (one per row) ends each row's episode early (``done`` at
    that step; otherwise every row ends at the last step). ``keep_loc_scale``: the batch keeps
    the ``loc``/``scale`` the policy wrote into it (as a collector's batch does); ``False``
    leaves only observation, action, action_log_prob and ("next", "reward"/"done").
    """
    from tensordict import TensorDict

    def make(policy, g, shift=0.0, *, n=20, t=5, lengths=None, keep_loc_scale=True):
        if not isinstance(g, torch.Generator):
            g = torch.Generator().manual_seed(g)
        td = TensorDict({"observation": torch.randn(n, t, 3, generator=g)}, [n, t])
        with torch.no_grad():
            dist = policy.get_dist(td if keep_loc_scale else td.copy())
            action = dist.mean + dist.stddev * torch.randn(dist.mean.shape, generator=g)
            log_prob = dist.log_prob(action)
        done = torch.zeros(n, t, 1, dtype=torch.bool)
        if lengths is None:
            done[:, -1] = True
        else:
            for row, length in enumerate(lengths):
                done[row, length - 1] = True
        reward = -(action**2) + shift + 0.3 * torch.randn(n, t, 1, generator=g)
        td.update({"action": action, "action_log_prob": log_prob, "next": {"reward": reward, "done": done}})
        return td

    return make


@pytest.fixture
def make_detector():
    """``make(policy, *, lr=1e-3, **kw)``: a NonStationarityDetector on ``policy`` bound to a new
    ``Adam(policy.parameters(), lr)`` (``detector.optimizer``); ``window=2`` and
    ``num_resamples=200`` unless ``kw`` says otherwise, every other argument the library's default."""
    from torchrl_nsd import NonStationarityDetector

    def make(policy, *, lr=1e-3, **kw):
        opt = torch.optim.Adam(policy.parameters(), lr=lr)
        kw.setdefault("window", 2)
        kw.setdefault("num_resamples", 200)
        return NonStationarityDetector(policy, optimizer=opt, **kw)

    return make


@pytest.fixture
def clone_params():
    """``clone(module)``: a detached copy of ``module``'s parameters as a TensorDict (θ of Eq. 10)."""
    from tensordict import TensorDict

    return lambda module: TensorDict.from_module(module).data.clone()


@pytest.fixture
def run_change_test():
    """``run(policy, new, p_new, old, p_old, *, seed=0, num_resamples=200, **kw)``: ``change_test``
    with the PDIS estimator and a bootstrap generator seeded with ``seed``."""
    from torchrl_nsd.detection import change_test
    from torchrl_nsd.estimators import PerDecisionISEstimator

    def run(policy, new, p_new, old, p_old, *, seed=0, num_resamples=200, **kw):
        return change_test(policy, new, p_new, old, p_old, estimator=PerDecisionISEstimator(),
                           num_resamples=num_resamples, generator=torch.Generator().manual_seed(seed), **kw)

    return run


# --------------------------------------------------------------------------------- sweeps
# a few seconds a run: 4 trajectories of 10 steps, 6 iterations, detector armed at 0, drift at 3
_TINY_SWEEP = dict(iterations=6, num_envs=4, horizon=10, drift_onset=3, activation=0, num_resamples=20)


@pytest.fixture(scope="session")
def tiny_spec():
    """``spec(**kw)``: the tiny SweepSpec, scenario pendulum-e0.2-c20-i300, 2 seeds, the trainer
    engine, ``overrides`` a few seconds of training a run (``spec().overrides``); ``kw`` replaces any."""
    from torchrl_nsd.experiments.sweep import SweepSpec

    def spec(**kw):
        return SweepSpec(**{"scenarios": ["pendulum-e0.2-c20-i300"], "seeds": 2, "overrides": dict(_TINY_SWEEP),
                            "engine": "trainer", **kw})

    return spec


@pytest.fixture(scope="session")
def pool_sweep(tmp_path_factory, tiny_spec):
    """The tiny sweep, run once on 2 spawned worker processes: ``(output folder, SweepOutcome)``."""
    from torchrl_nsd.experiments.sweep import run_sweep

    out = tmp_path_factory.mktemp("pool_sweep")
    outcome = run_sweep(tiny_spec(), out, workers=2, progress=False)
    return out, outcome
