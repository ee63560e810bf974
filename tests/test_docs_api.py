"""The API reference follows ``torchrl_nsd.__all__``: every public name is on a page, nothing stale is.

The pages of ``docs/api/`` are generated at each build by ``docs/_ext/nsd_api.py``; these tests read
what it generates (without Sphinx) and check it against the package itself, so an export added or
removed by a merge either lands on its page or fails here. The hand-written pages (concepts, guide)
are checked for class names that no longer exist.
"""
from __future__ import annotations

import importlib
import inspect
import pkgutil
import re
import sys
from pathlib import Path

import pytest

import torchrl_nsd

DOCS = Path(__file__).resolve().parents[1] / "docs"
sys.path.insert(0, str(DOCS / "_ext"))
nsd_api = importlib.import_module("nsd_api")

PAGES = nsd_api.api_pages()
DIRECTIVE = re.compile(r"^\.\. auto(class|function|data|exception):: (\S+)$", re.M)
# the page each subpackage's names belong on (the concepts of the list)
PAGE_OF_SUBPACKAGE = {"envs": "envs", "estimators": "estimators", "detection": "detection", "hooks": "hooks",
                      "adaptation": "adaptation", "objectives": "objectives", "engines": "engines",
                      "collectors": "engines", "experiments": "experiments"}


def _documented() -> dict[str, str]:
    """``{qualified name: page}`` of every ``auto*`` directive in the generated pages."""
    found: dict[str, str] = {}
    for slug, text in PAGES.items():
        for match in DIRECTIVE.finditer(text):
            assert match.group(2) not in found, f"{match.group(2)} documented twice"
            found[match.group(2)] = slug
    return found


DOCUMENTED = _documented()


def test_the_pages_are_the_concepts_of_the_toctree():
    toctree = re.search(r"```\{toctree\}\n(.*?)```", (DOCS / "api" / "index.md").read_text(), flags=re.S).group(1)
    listed = [line.strip() for line in toctree.splitlines() if line.strip() and not line.startswith(":")]
    assert listed == list(PAGES)
    assert set(PAGE_OF_SUBPACKAGE.values()) == set(PAGES)


@pytest.mark.parametrize("name", torchrl_nsd.__all__)
def test_every_public_name_is_on_the_page_of_its_concept(name):
    assert f"torchrl_nsd.{name}" in DOCUMENTED, f"torchrl_nsd.{name} is on no API page"
    obj = getattr(torchrl_nsd, name)
    subpackage = obj.__module__.split(".")[1]
    assert DOCUMENTED[f"torchrl_nsd.{name}"] == PAGE_OF_SUBPACKAGE[subpackage]


def test_nothing_stale_is_documented():
    for qualified in DOCUMENTED:
        module_name, name = qualified.rsplit(".", 1)
        module = importlib.import_module(module_name)
        assert name in getattr(module, "__all__", []), f"{qualified} is documented but not in {module_name}.__all__"


def test_every_subpackage_export_is_documented_once():
    documented_objects = [id(nsd_api._lookup(q)) for q in DOCUMENTED]
    assert len(set(documented_objects)) == len(documented_objects), "an object documented under two names"
    for package in ("envs", "estimators", "detection", "hooks", "adaptation", "objectives", "engines", "collectors"):
        module = importlib.import_module(f"torchrl_nsd.{package}")
        for name in module.__all__:
            assert id(getattr(module, name)) in documented_objects, f"torchrl_nsd.{package}.{name} is on no page"


def test_each_example_shown_is_a_docstring_example():
    """The pages document objects with autodoc, which renders their docstrings: every top-level class or
    function with an example keeps it in its own docstring (not only in a module's)."""
    for name in torchrl_nsd.__all__:
        obj = getattr(torchrl_nsd, name)
        if (inspect.isclass(obj) or inspect.isfunction(obj)) and ">>>" in (obj.__doc__ or ""):
            assert directive_kind(f"torchrl_nsd.{name}") in {"class", "function"}


def directive_kind(qualified: str) -> str:
    for text in PAGES.values():
        for match in DIRECTIVE.finditer(text):
            if match.group(2) == qualified:
                return match.group(1)
    raise KeyError(qualified)


def test_lookup_finds_real_paths_and_rejects_stale_ones():
    from torchrl_nsd.detection.schedule import NSDSchedule

    assert nsd_api._lookup("torchrl_nsd.detection.schedule.NSDSchedule") is NSDSchedule
    assert nsd_api._lookup("torchrl_nsd.NSDSchedule") is NSDSchedule
    assert nsd_api._lookup("torchrl_nsd.detection.NoSuchSchedule") is None
    assert nsd_api._lookup("torchrl_nsd.no_such_module.NSDSchedule") is None


def test_an_unmapped_export_fails_loudly():
    fake = type("Orphan", (), {"__module__": "torchrl_nsd.somewhere_new"})
    with pytest.raises(LookupError, match="belongs to no page"):
        nsd_api.group_of("Orphan", fake, {p: [] for g in nsd_api.GROUPS for p in g.packages})


# --- hand-written pages: no class name that no longer exists ------------------------------------

HAND_WRITTEN = ["index.md", "concepts.md", "guide.md", "benchmark/index.md", "reproduction/index.md", "speed.md"]
OUTSIDE = ["torchrl.envs", "torchrl.collectors", "torchrl.trainers", "torchrl.objectives", "torchrl.objectives.value",
           "torchrl.modules", "torchrl.record.loggers", "torchrl.data", "torch.optim", "torch.distributions",
           "tensordict", "tensordict.nn"]


def _known_names() -> set[str]:
    names = set()
    for info in pkgutil.walk_packages(torchrl_nsd.__path__, "torchrl_nsd."):
        names |= set(vars(importlib.import_module(info.name)))
    for module in OUTSIDE:
        names |= set(vars(importlib.import_module(module)))
    return names


@pytest.mark.parametrize("page", HAND_WRITTEN)
def test_hand_written_pages_name_only_existing_classes(page):
    text = (DOCS / page).read_text()
    camel = set(re.findall(r"`([A-Z][a-z0-9]+[A-Z][A-Za-z0-9]*)`", text))  # `NSDSchedule`, `ClampedRamp`
    calls = set(re.findall(r"`((?:make|attach|run)_[a-z_]+)\(", text))  # `make_nsd_trainer(...)`
    stale = sorted((camel | calls) - _known_names())
    assert not stale, f"docs/{page} names what does not exist: {stale}"
