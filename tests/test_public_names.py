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
    # make_env / make_policy read as generic factories: renamed, the old names kept as aliases
    assert torchrl_nsd.make_env is torchrl_nsd.make_task_env
    assert torchrl_nsd.make_policy is torchrl_nsd.make_mlp_policy
    assert "make_env" not in torchrl_nsd.__all__ and "make_policy" not in torchrl_nsd.__all__
