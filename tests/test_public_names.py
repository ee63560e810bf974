"""The public surface: sorted ``__all__`` lists that hold what they name, and the renamed factories."""
from __future__ import annotations

import importlib

import pytest

import torchrl_nsd

PACKAGES = ["torchrl_nsd", "torchrl_nsd.adaptation", "torchrl_nsd.collectors", "torchrl_nsd.detection",
            "torchrl_nsd.engines", "torchrl_nsd.envs", "torchrl_nsd.estimators", "torchrl_nsd.hooks",
            "torchrl_nsd.objectives"]


@pytest.mark.parametrize("name", PACKAGES)
def test_all_is_sorted_and_importable(name):
    module = importlib.import_module(name)
    assert module.__all__ == sorted(module.__all__)
    assert [n for n in module.__all__ if not hasattr(module, n)] == []


def test_the_baselines_are_exported_next_to_nsd_rl():
    from torchrl_nsd.detection import ADWINDetector, PageHinkleyDetector, returns_change_test

    assert {"change_test", "returns_change_test", "PageHinkleyDetector", "ADWINDetector"} <= set(torchrl_nsd.__all__)
    assert (torchrl_nsd.returns_change_test, torchrl_nsd.PageHinkleyDetector, torchrl_nsd.ADWINDetector) == (
        returns_change_test, PageHinkleyDetector, ADWINDetector)


def test_the_former_factory_names_still_work():
    # make_env / make_policy read as generic factories: renamed, the old names deprecated aliases
    import pytest
    import torch

    with pytest.warns(DeprecationWarning, match="make_env is deprecated.*make_task_env"):
        env = torchrl_nsd.make_env(torchrl_nsd.NSDConfig(num_envs=2))
    assert type(env.base_env) is type(torchrl_nsd.make_task_env(torchrl_nsd.NSDConfig(num_envs=2)).base_env)
    with pytest.warns(DeprecationWarning, match="make_policy is deprecated.*make_mlp_policy"):
        torch.manual_seed(0)
        old = torchrl_nsd.make_policy(env)
    torch.manual_seed(0)
    new = torchrl_nsd.make_mlp_policy(env)
    assert all(torch.equal(a, b) for a, b in zip(old.parameters(), new.parameters(), strict=True))
    for module in (torchrl_nsd, torchrl_nsd.engines, torchrl_nsd.engines.trainer):
        assert "make_env" not in module.__all__ and "make_policy" not in module.__all__
