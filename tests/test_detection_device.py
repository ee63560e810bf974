"""Detection, estimators and adaptation follow the device of their inputs.

Every tensor these functions create must be made on the device of their inputs
(``torch.zeros(..., device=x.device)``, ``zeros_like``, ...), and every random draw on the
device of its generator (then moved to the data): the CPU ``torch.Generator``s give the same
streams whatever the device of the data.

``TestDefaultDeviceMeta`` checks this without a GPU, with torch's default-device context:
under ``with torch.device("meta"):`` a factory call that forgets ``device=`` makes a meta
tensor, and any arithmetic mixing it with the CPU inputs raises (an index on the meta device
silently picks garbage instead, so the values are compared too). Each case is run on CPU
inputs normally, then on the same inputs with fresh generators inside the context, and the
two results must be bitwise equal (and on CPU).

``TestCuda`` runs the same cases on CUDA inputs and compares them with CPU (to a tolerance:
CUDA kernels round differently); it is skipped without a GPU.
"""
from __future__ import annotations

import copy
import dataclasses
import math
from unittest import mock

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import OneHotCategorical, ProbabilisticActor, TanhNormal

from torchrl_nsd.adaptation import OptimizerReset, ShrinkAndPerturb
from torchrl_nsd.detection import (
    NSDSchedule,
    PageHinkleyDetector,
    StreamingSchedule,
    bootstrap_mean_test,
    change_test,
    episode_returns,
    log_d2_categorical,
    log_d2_gaussian,
    optimal_target_categorical,
    optimal_target_gaussian,
    policy_distribution_params,
    returns_change_test,
    welch_statistic,
)
from torchrl_nsd.detection import bootstrap as bootstrap_module
from torchrl_nsd.detection import target_policy as target_policy_module
from torchrl_nsd.detection.change_tests.nsd_rl import change_test_from_distributions
from torchrl_nsd.estimators import EpisodeAssembler, PerDecisionISEstimator

B = 200  # bootstrap resamples


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _to(obj, device):
    """``obj`` with every tensor (TensorDict, module: a moved copy) on ``device``."""
    if isinstance(obj, (torch.Tensor, TensorDictBase)):
        return obj.to(device)
    if isinstance(obj, nn.Module):
        return copy.deepcopy(obj).to(device)
    if isinstance(obj, tuple):
        return tuple(_to(x, device) for x in obj)
    if isinstance(obj, list):
        return [_to(x, device) for x in obj]
    return obj


def _leaves(obj, path=""):
    """``(path, leaf)`` of every tensor and Python scalar in a result (dataclasses, TensorDicts, containers)."""
    if isinstance(obj, torch.Tensor):
        yield path, obj
    elif isinstance(obj, TensorDictBase):
        for key in sorted(obj.keys(True, True), key=str):
            yield from _leaves(obj.get(key), f"{path}/{key}")
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            yield from _leaves(getattr(obj, f.name), f"{path}.{f.name}")
    elif isinstance(obj, dict):
        for key, value in obj.items():
            yield from _leaves(value, f"{path}[{key!r}]")
    elif isinstance(obj, (list, tuple)):
        for k, value in enumerate(obj):
            yield from _leaves(value, f"{path}[{k}]")
    else:
        yield path, obj


def _assert_bitwise(got, expected):
    got, expected = list(_leaves(got)), list(_leaves(expected))
    assert [p for p, _ in got] == [p for p, _ in expected]
    for (path, a), (_, b) in zip(got, expected):
        if isinstance(b, torch.Tensor):
            assert isinstance(a, torch.Tensor), path
            assert a.device == b.device == torch.device("cpu"), path
            torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True, msg=lambda m: f"{path}: {m}")
        elif isinstance(b, float) and math.isnan(b):
            assert isinstance(a, float) and math.isnan(a), path
        else:
            assert type(a) is type(b) and a == b, (path, a, b)


# ----------------------------------------------------------------------------- the cases
# Each case takes a device, builds its inputs on CPU from seeded generators, moves them to the
# device and returns a function of no argument that runs the code under test (with fresh
# generators at every call) and returns its results.
CASES = {}


def _case(fn):
    CASES[fn.__name__] = fn
    return fn


@_case
def bootstrap(device):
    g = _gen(1)
    x, y = torch.randn(30, generator=g), 0.3 + torch.randn(25, generator=g)  # float32 samples
    xb, yb = torch.randn(4, 3, 12, generator=g, dtype=torch.float64), torch.randn(4, 3, 9, generator=g, dtype=torch.float64)
    xb[1, 2] = 5.0  # a constant sample, and a test with both samples constant
    xb[2, 0], yb[2, 0] = 1.0, 1.0
    x, y, xb, yb = _to((x, y, xb, yb), device)

    def run():
        out = [bootstrap_mean_test(x, y, num_resamples=B, generator=_gen(0))]
        out += [bootstrap_mean_test(x, y, num_resamples=B, generator=_gen(0), alternative=alt, plus_one=True)
                for alt in ("greater", "less")]
        out.append(bootstrap_mean_test(xb, yb, num_resamples=B, generator=_gen(2)))  # one shared generator
        out.append(bootstrap_mean_test(xb, yb, num_resamples=B, generator=[_gen(s) for s in range(12)]))
        with mock.patch.object(bootstrap_module, "_MAX_CHUNK_ELEMENTS", 3 * B * 21):  # chunks of 3 tests
            out.append(bootstrap_mean_test(xb, yb, num_resamples=B, generator=_gen(2)))
        torch.manual_seed(3)  # no generator: the global CPU one
        out.append(bootstrap_mean_test(x, y, num_resamples=B))
        out.append(bootstrap_mean_test(xb[:0], yb[:0], num_resamples=B, generator=_gen(0)))  # no test at all
        out.append(welch_statistic(xb, yb))
        return out

    return run


def _gaussian_pairs(g, n, d, dtype=torch.float64):
    """Means and scales of two policies in ``n`` states: near, distant and very distant ones."""
    m1 = torch.randn(n, d, generator=g, dtype=dtype)
    s1 = torch.exp(0.5 * torch.randn(n, d, generator=g, dtype=dtype))
    size = torch.ones(n, 1, dtype=dtype)
    size[: n // 3] = 1e-2  # nearby policies (one Newton step)
    size[-3:] = 30.0  # far apart: backtracking, the dual fallback
    m2 = m1 + size * torch.randn(n, d, generator=g, dtype=dtype)
    s2 = s1 * torch.exp(0.3 * size.clamp(max=3.0) * torch.randn(n, d, generator=g, dtype=dtype))
    return m1, s1, m2, s2


@_case
def renyi_target(device):
    g = _gen(2)
    flat, wide = _gaussian_pairs(g, 40, 1), _gaussian_pairs(g, 40, 3)
    low = tuple(x.float() for x in _gaussian_pairs(g, 10, 2))
    m1, s1, _, s2 = _gaussian_pairs(g, 6, 2)
    far = (m1, s1, m1 + 50.0, s2)  # every state far apart
    p1 = torch.softmax(torch.randn(7, 4, generator=g, dtype=torch.float64), -1)
    p2 = torch.softmax(3.0 * torch.randn(7, 4, generator=g, dtype=torch.float64), -1)
    p2[0, 1] = 0.0  # an action one policy never takes
    p2[0] /= p2[0].sum()
    flat, wide, low, far, p1, p2 = _to((flat, wide, low, far, p1, p2), device)

    def run():
        return [
            optimal_target_gaussian(*flat), optimal_target_gaussian(*wide), optimal_target_gaussian(*low),
            optimal_target_gaussian(*flat, max_iter=2),  # Newton stops early: the dual fallback
            optimal_target_gaussian(*far, max_iter=1),  # ... with every state still active
            log_d2_gaussian(*flat), log_d2_gaussian(*wide),
            optimal_target_categorical(p1, p2), log_d2_categorical(p1, p2),
        ]

    return run


def _steps(g, lead, n, t, lengths=True):
    """Rewards, dones (episodes of different lengths) and a mask of a ``[*lead, n, t]`` batch."""
    shape = (*lead, n, t)
    done = torch.zeros(*shape, 1, dtype=torch.bool)
    ends = torch.randint(1, t + 1, shape[:-1], generator=g) if lengths else torch.full(shape[:-1], t)
    done.view(-1, t)[torch.arange(done.numel() // t), ends.view(-1) - 1] = True
    reward = torch.randn(*shape, 1, generator=g)
    return reward, done


@_case
def pdis(device):
    g = _gen(3)
    reward, done = _steps(g, (2,), 10, 6)
    td = TensorDict({
        "target_log_prob": -1.0 + 0.5 * torch.randn(2, 10, 6, generator=g),
        "action_log_prob": -1.0 + 0.5 * torch.randn(2, 10, 6, generator=g),
        "next": {"reward": reward, "done": done},
        "collector": {"mask": torch.rand(2, 10, 6, generator=g) > 0.1},
    }, [2, 10, 6])
    broken = td.clone()
    broken["target_log_prob"][0, 0, 0] = -float("inf")  # an action the target never takes
    broken["next", "reward"][1, 1, -1] = float("nan")  # garbage in a padded step
    broken["collector", "mask"][1, 1, -1] = False
    td, broken = _to((td, broken), device)

    def run():
        est = PerDecisionISEstimator()
        out = [est(td), est.estimate(td), est(broken)]
        out.append(est.effective_sample_size(out[0]["log_weight"]))
        out.append(est.effective_sample_size(torch.full_like(out[0]["log_weight"], -float("inf"))))
        return out

    return run


def _gaussian_batch(g, lead, n, t, d, m, s):
    reward, done = _steps(g, lead, n, t)
    action = m + s * torch.randn(m.shape, generator=g, dtype=m.dtype)
    log_prob = torch.distributions.Normal(m, s).log_prob(action).sum(-1)
    return TensorDict({"action": action, "action_log_prob": log_prob,
                       "next": {"reward": reward - action.square().sum(-1, keepdim=True), "done": done}},
                      [*lead, n, t])


def _on_batch(g, shape, size):
    """``(loc, scale)`` of π_{θ_i} and π_{θ_{i-k}} on the states of one batch."""
    m1 = torch.randn(shape, generator=g)
    s1 = torch.exp(0.3 * torch.randn(shape, generator=g))
    m2 = m1 + size * torch.randn(shape, generator=g)
    s2 = s1 * torch.exp(size * torch.randn(shape, generator=g))
    return (m1, s1), (m2, s2)


@_case
def change_test_gaussian(device):
    """change_test_from_distributions, "gaussian": one test per seed (3 seeds), 2 action dimensions."""
    g = _gen(4)
    lead, n, t, d = (3,), 16, 5, 2
    on_new, on_old = _on_batch(g, (*lead, n, t, d), 0.05), _on_batch(g, (*lead, n, t, d), 0.05)
    batch_new = _gaussian_batch(g, lead, n, t, d, *on_new[0])
    batch_old = _gaussian_batch(g, lead, n, t, d, *on_old[1])
    on_new, on_old, batch_new, batch_old = _to((on_new, on_old, batch_new, batch_old), device)
    first_new, first_old = (tuple((loc[0], scale[0]) for loc, scale in pair) for pair in (on_new, on_old))

    def run():
        est = PerDecisionISEstimator()
        return [
            change_test_from_distributions("gaussian", on_new, on_old, batch_new, batch_old, estimator=est,
                                           num_resamples=B, generator=[_gen(s) for s in range(3)]),
            change_test_from_distributions("gaussian", first_new, first_old, batch_new[0], batch_old[0], estimator=est,
                                           num_resamples=B, generator=_gen(5)),
        ]

    return run


@_case
def change_test_squashed(device):
    """change_test_from_distributions, "squashed_gaussian" (TanhNormal with bounds)."""
    g = _gen(5)
    n, t, d = 16, 5, 2
    on_new, on_old = _on_batch(g, (n, t, d), 0.1), _on_batch(g, (n, t, d), 0.1)
    low, high = -2.0, 3.0

    def squashed(loc, scale):
        return TanhNormal(loc, scale, low=low, high=high)

    def batch(m, s):
        reward, done = _steps(g, (), n, t)
        u = m + s * torch.randn(m.shape, generator=g)
        dist = squashed(m, s)
        a = u
        for transform in dist.transforms:
            a = transform(a)
        return TensorDict({"action": a, "action_log_prob": dist.log_prob(a),
                           "next": {"reward": reward + a.sum(-1, keepdim=True), "done": done}}, [n, t])

    batch_new, batch_old = batch(*on_new[0]), batch(*on_old[1])
    on_new, on_old, batch_new, batch_old = _to((on_new, on_old, batch_new, batch_old), device)
    # the bijection of a TanhNormal built on the device (its bounds live there)
    on_new, on_old = ([policy_distribution_params(squashed(*p))[1] for p in pair] for pair in (on_new, on_old))

    def run():
        return change_test_from_distributions("squashed_gaussian", on_new, on_old, batch_new, batch_old,
                                              estimator=PerDecisionISEstimator(), num_resamples=B, generator=_gen(6))

    return run


@_case
def change_test_categorical(device):
    """change_test_from_distributions, "categorical" (integer and one-hot actions)."""
    g = _gen(6)
    n, t, k = 16, 5, 4

    def probs(shape):
        p1 = torch.softmax(torch.randn(shape, generator=g, dtype=torch.float64), -1)
        p2 = torch.softmax(p1.log() + 0.2 * torch.randn(shape, generator=g, dtype=torch.float64), -1)
        return (p1,), (p2,)

    on_new, on_old = probs((2, n, t, k)), probs((2, n, t, k))

    def batch(p):
        reward, done = _steps(g, (2,), n, t)
        action = torch.multinomial(p.view(-1, k), 1, generator=g).view(2, n, t, 1)
        log_prob = p.gather(-1, action).log().squeeze(-1)
        return TensorDict({"action": action, "action_log_prob": log_prob,
                           "next": {"reward": reward + action.to(reward.dtype), "done": done}}, [2, n, t])

    batch_new, batch_old = batch(on_new[0][0]), batch(on_old[1][0])
    onehot_new, onehot_old = batch_new.clone(), batch_old.clone()
    for td in (onehot_new, onehot_old):
        td["action"] = nn.functional.one_hot(td["action"].squeeze(-1), k)
    args = _to((on_new, on_old, batch_new, batch_old, onehot_new, onehot_old), device)
    on_new, on_old, batch_new, batch_old, onehot_new, onehot_old = args

    def run():
        est = PerDecisionISEstimator()
        return [
            change_test_from_distributions("categorical", on_new, on_old, batch_new, batch_old, estimator=est,
                                           num_resamples=B, generator=[_gen(7), _gen(8)]),
            change_test_from_distributions("categorical", on_new, on_old, onehot_new, onehot_old, estimator=est,
                                           num_resamples=B, generator=_gen(7)),
        ]

    return run


@_case
def change_test_policies(device):
    """change_test: the policies evaluated on both batches (a Gaussian and a one-hot categorical actor)."""
    from torchrl_nsd import VectorPendulumEnv, make_mlp_policy

    torch.manual_seed(0)
    gaussian = make_mlp_policy(VectorPendulumEnv(num_envs=2))
    torch.manual_seed(1)
    categorical = ProbabilisticActor(TensorDictModule(nn.Linear(3, 3), in_keys=["observation"], out_keys=["logits"]),
                                     in_keys=["logits"], distribution_class=OneHotCategorical, return_log_prob=True)
    g = _gen(7)
    n, t = 12, 5
    pairs = []
    for actor in (gaussian, categorical):
        batches = []
        for shift in (0.0, 0.3):
            params = TensorDict.from_module(actor).data.clone()
            params = params.apply(lambda p: p + shift * 0.1 * torch.randn(p.shape, generator=g))
            td = TensorDict({"observation": torch.randn(n, t, 3, generator=g)}, [n, t])
            with torch.no_grad(), params.to_module(actor):
                td = actor(td)
            reward, done = _steps(g, (), n, t)
            td.set("next", TensorDict({"reward": reward + shift, "done": done}, [n, t]))
            batches.append((td.exclude("loc", "scale", "logits"), params))
        pairs.append((actor, *batches))
    pairs = _to(pairs, device)

    def run():
        return [change_test(actor, b_new, p_new, b_old, p_old, estimator=PerDecisionISEstimator(),
                            num_resamples=B, generator=_gen(9))
                for actor, (b_old, p_old), (b_new, p_new) in pairs]

    return run


@_case
def returns_test(device):
    g = _gen(8)
    lead, n, t = (3,), 14, 6
    batches = []
    for shift in (0.0, 0.5):
        reward, done = _steps(g, lead, n, t)
        batches.append(TensorDict({"next": {"reward": reward + shift, "done": done},
                                   "collector": {"mask": torch.rand(*lead, n, t, generator=g) > 0.1}}, [*lead, n, t]))
    constant = batches[0][0].clone()
    constant["next", "reward"].fill_(1.0)  # equal constant returns: the degenerate Welch case
    new, old, constant = _to((*batches, constant), device)

    def run():
        return [
            episode_returns(new),
            returns_change_test(new, old, num_resamples=B, generator=[_gen(s) for s in range(3)]),
            returns_change_test(new[0], old[0], num_resamples=B, generator=_gen(3)),
            returns_change_test(new, old, method="welch"),
            returns_change_test(constant, constant, method="welch"),
        ]

    return run


@_case
def episode_assembler(device):
    """EpisodeAssembler: fragments across batches, trajectory ids, a padded output with its mask."""
    batches = []
    for t0 in (0, 2, 4, 6):
        t = torch.arange(t0, t0 + 2).expand(3, 2)
        batches.append(TensorDict({"step_count": t % 3, "obs": t.float() + torch.arange(3.0).unsqueeze(-1),
                                   ("next", "done"): (t % 3 == 2).unsqueeze(-1),
                                   ("collector", "traj_ids"): t // 3 + 10 * torch.arange(3).unsqueeze(-1)}, [3, 2]))
    batches = _to(batches, device)

    def run():
        asm = EpisodeAssembler()
        out = [asm(b) for b in batches]
        return out, asm.num_pending, asm.num_dropped

    return run


@_case
def schedules(device):
    """Python-side bookkeeping: the auto-armed schedule, a streaming detector and its calibration."""
    g = _gen(9)
    returns = torch.cat([torch.randn(30, generator=g, dtype=torch.float64), 4 + torch.randn(30, generator=g, dtype=torch.float64)])
    returns = returns.to(device)

    def run():
        s = NSDSchedule(window=2, threshold=2, activation="auto", convergence_window=4, convergence_rtol=0.5)
        records = [s.begin_iteration(mean_return=float(r) - 100.0).role for r in returns[:12]]
        stream = StreamingSchedule(PageHinkleyDetector, {"threshold": 5.0, "min_instances": 5}, activation=5, scale=1.0)
        alarms = [stream.update(r).alarm for r in returns]
        cal = PageHinkleyDetector.calibrate(50.0, reference=returns[:30], num_streams=8, max_iter=4)
        return records, alarms, cal.value, cal.arl0

    return run


@_case
def adaptation(device):
    torch.manual_seed(0)
    net = nn.Linear(3, 2).to(device)

    def run():
        model = copy.deepcopy(net)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        model(torch.ones(4, 3, device=device)).sum().backward()
        opt.step()
        strategy = ShrinkAndPerturb(opt, shrink=0.5, noise=0.1, params=model.parameters(), seed=3)
        strategy.on_arm(1)
        strategy.on_alarm(2)
        reset = OptimizerReset(opt, regime_lr=1e-5)
        reset.on_arm(3)
        return dict(model.named_parameters()), opt.param_groups[0]["lr"], len(opt.state)

    return run


# ----------------------------------------------------------------------------- the tests
class TestDefaultDeviceMeta:
    @pytest.mark.parametrize("name", sorted(CASES))
    @pytest.mark.filterwarnings("ignore:var_mean.*degrees of freedom")  # the bootstrap case's empty batch
    def test_nothing_is_created_on_the_default_device(self, name):
        """Under a meta default device every tensor still comes out on CPU, bitwise as without it."""
        run = CASES[name]("cpu")
        expected = run()
        with torch.device("meta"):
            got = run()
        _assert_bitwise(got, expected)

    def test_the_cases_reach_the_fallbacks(self):
        """The Rényi case goes through Armijo backtracking and the dual fallback of the solve."""
        calls = {"_backtrack": 0, "_dual_solve": 0}
        originals = {name: getattr(target_policy_module, name) for name in calls}

        def counted(name):
            def wrapper(*args, **kwargs):
                calls[name] += 1
                return originals[name](*args, **kwargs)
            return wrapper

        with mock.patch.multiple(target_policy_module, **{name: counted(name) for name in calls}):
            CASES["renyi_target"]("cpu")()
        assert calls["_backtrack"] > 0 and calls["_dual_solve"] > 0, calls

    @pytest.mark.parametrize("per_test", [False, True], ids=["one_generator", "per_test_generators"])
    def test_the_bootstrap_draws_on_the_generators_device(self, per_test):
        """Data on another device than the CPU generators (meta here, CUDA in use): the resampling
        indices are drawn on the generators, exactly as for CPU data, then moved to the data."""
        g = _gen(0)
        dev_x, dev_y = torch.randn(3, 10, generator=g, dtype=torch.float64), torch.randn(3, 7, generator=g, dtype=torch.float64)

        def generators():
            return [_gen(s) for s in range(3)] if per_test else _gen(1)

        on_cpu, on_meta = generators(), generators()
        expected = bootstrap_module._bootstrap_statistics(dev_x, dev_y, B, on_cpu)
        got = bootstrap_module._bootstrap_statistics(dev_x.to("meta"), dev_y.to("meta"), B, on_meta)
        assert got.device.type == "meta" and got.shape == expected.shape
        for a, b in zip(on_meta if per_test else [on_meta], on_cpu if per_test else [on_cpu]):
            assert torch.equal(a.get_state(), b.get_state())  # the same draws

    def test_a_forgotten_device_is_caught(self):
        """The check itself: a factory call without ``device=`` fails under the meta default device."""

        def forgetful(x):
            return x + torch.zeros(x.shape)  # no device=

        x = torch.ones(3)
        with torch.device("meta"), pytest.raises((RuntimeError, NotImplementedError)):
            forgetful(x)


def _assert_close(got, expected):
    got, expected = list(_leaves(got)), list(_leaves(expected))
    assert [p for p, _ in got] == [p for p, _ in expected]
    for (path, a), (_, b) in zip(got, expected):
        if "pvalue" in path or "reject" in path:
            continue  # compared below from the p-values, which CUDA's roundings may move by a few counts
        if isinstance(b, torch.Tensor):
            assert a.device.type == "cuda" or b.device == a.device, path
            torch.testing.assert_close(a.cpu(), b, rtol=1e-5, atol=1e-6, equal_nan=True, msg=lambda m: f"{path}: {m}")
        elif isinstance(b, float):
            assert a == pytest.approx(b, rel=1e-5, abs=1e-6, nan_ok=True), path
        else:
            assert a == b, (path, a, b)
    for (path, a), (_, b) in zip(got, expected):
        if "pvalue" in path:
            a = a.cpu().double() if isinstance(a, torch.Tensor) else torch.tensor(a, dtype=torch.float64)
            b = b.double() if isinstance(b, torch.Tensor) else torch.tensor(b, dtype=torch.float64)
            torch.testing.assert_close(a, b, rtol=0, atol=0.02, msg=lambda m: f"{path}: {m}")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
class TestCuda:
    @pytest.mark.parametrize("name", sorted(CASES))
    def test_cuda_matches_cpu(self, name):
        expected = CASES[name]("cpu")()
        got = CASES[name]("cuda")()
        _assert_close(got, expected)
