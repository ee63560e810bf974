"""The API reference pages, generated from ``torchrl_nsd.__all__`` (and each subpackage's ``__all__``).

Every public name is placed on the page of the concept its subpackage names (envs and drift,
estimators, detection, hooks, adaptation, objectives, engines, experiments), so a name added to or
removed from ``__all__`` appears on or leaves its page with no hand-kept list. A public name whose
subpackage has no page is an error (``tests/test_docs_api.py`` runs :func:`api_pages` without Sphinx).
"""
from __future__ import annotations

import importlib
import inspect
import re
from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class Group:
    """One page of the reference: a concept and the subpackages whose names it shows.

    The page opens with the subpackages' own docstrings (what the concept is, with its equations).
    """

    slug: str
    title: str
    packages: tuple[str, ...]
    modules: tuple[str, ...] = field(default=())  # documented whole (their own ``__all__``), e.g. experiments


_EXPERIMENTS = tuple(f"torchrl_nsd.experiments.{m}" for m in (
    "single_run", "guess_a_number", "scenarios", "sweep", "reproduce", "aggregate", "benchmark", "plotting", "stats",
    "ppo"))
_TITLES = {"envs": "Envs and drift", "estimators": "Estimators", "detection": "Detection", "hooks": "Hooks",
           "adaptation": "Adaptation", "objectives": "Objectives", "engines": "Engines and collectors"}
GROUPS = tuple(Group(slug, title, (f"torchrl_nsd.{slug}",) + (("torchrl_nsd.collectors",) if slug == "engines" else ()))
               for slug, title in _TITLES.items()) + (
    Group("experiments", "Experiments", ("torchrl_nsd.experiments",), modules=_EXPERIMENTS),)


def _directive(obj) -> str:
    if inspect.isclass(obj):
        return "autoclass"
    if callable(obj):
        return "autofunction"
    return "autodata"


def group_of(name: str, obj, packages: dict[str, list[str]]) -> Group:
    """The group of a top-level name: the first group whose subpackage exports it, else its defining module's."""
    for group in GROUPS:  # the same object, not only the same name (detection.Schedule is not envs.Schedule)
        if any(name in packages[p] and getattr(importlib.import_module(p), name) is obj for p in group.packages):
            return group
    module = getattr(obj, "__module__", "") or ""
    for group in GROUPS:
        if any(module == p or module.startswith(p + ".") for p in group.packages + group.modules):
            return group
    raise LookupError(f"torchrl_nsd.{name} (module {module!r}) belongs to no page of docs/_ext/nsd_api.py: "
                      "add its subpackage to a Group")


def _entries(qualified: str, obj) -> list[str]:
    lines = [f".. {_directive(obj)}:: {qualified}"]
    if inspect.isclass(obj):
        lines.append("   :members:")
    return lines + [""]


def _module_names(module_name: str) -> list[str]:
    module = importlib.import_module(module_name)
    return list(getattr(module, "__all__", []))


def api_pages() -> dict[str, str]:
    """``{slug: reStructuredText}`` for every group: what ``docs/api/`` holds after a build.

    Each object is documented once, under its first public name: ``torchrl_nsd.X`` for the names of
    ``torchrl_nsd.__all__``, then ``torchrl_nsd.<subpackage>.X`` for the rest of each subpackage's
    ``__all__``, then the experiments' modules (names each defines in its ``__all__``).
    """
    top = importlib.import_module("torchrl_nsd")
    packages = {p: _module_names(p) for g in GROUPS for p in g.packages}
    by_group: dict[str, list[str]] = {g.slug: [] for g in GROUPS}
    for name in top.__all__:
        by_group[group_of(name, getattr(top, name), packages).slug].append(name)
    seen = {id(getattr(top, n)) for n in top.__all__}
    pages = {}
    for group in GROUPS:
        names = sorted(by_group[group.slug], key=str.lower)
        text = [group.title, "=" * len(group.title), ""]
        for package in group.packages:  # the concept, in the subpackage's own words
            text += [f".. automodule:: {package}", ""]
        if names:
            text += _section("Exported from ``torchrl_nsd``", "torchrl_nsd", top, names)
        for package in group.packages:
            module = importlib.import_module(package)
            extra = sorted((n for n in packages[package] if id(getattr(module, n)) not in seen), key=str.lower)
            seen |= {id(getattr(module, n)) for n in extra}
            if extra:
                text += _section(f"Also in ``{package}``", package, module, extra)
        for module_name in group.modules:
            module = importlib.import_module(module_name)
            own = [n for n in _module_names(module_name) if id(getattr(module, n)) not in seen]
            seen |= {id(getattr(module, n)) for n in own}
            text += _section(f"``{module_name}``", module_name, module, own, automodule=True)
        pages[group.slug] = "\n".join(text)
    return pages


def _section(heading: str, prefix: str, module, names: list[str], automodule: bool = False) -> list[str]:
    text = [heading, "-" * len(heading), ""]
    if automodule:  # the module's docstring, then its names
        text += [f".. automodule:: {prefix}", ""]
    text += [f".. currentmodule:: {prefix}", ""]
    if names:
        text += [".. autosummary::", "", *(f"   {n}" for n in names), ""]
    for n in names:
        text += _entries(f"{prefix}.{n}", getattr(module, n))
    return text


def documented_names(pages: dict[str, str]) -> list[str]:
    """Every fully qualified name an ``auto*`` directive of ``pages`` documents (modules excluded)."""
    return [m.group(2) for text in pages.values()
            for m in re.finditer(r"^\.\. auto(class|function|data|exception):: (\S+)$", text, flags=re.M)]


def write_api_pages(folder: str | Path) -> list[Path]:
    """Write :func:`api_pages` into ``folder`` (``docs/api/``), removing pages of groups that are gone."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    pages = api_pages()
    for stale in folder.glob("*.rst"):
        if stale.stem not in pages:
            stale.unlink()
    written = []
    for slug, text in pages.items():
        path = folder / f"{slug}.rst"
        if not path.exists() or path.read_text() != text:  # unchanged pages keep their mtime: no rebuild
            path.write_text(text)
        written.append(path)
    return written


# --- Sphinx side: references to the project's names under another path ---------------------------

def _lookup(path: str):
    """The object a dotted path names (``torchrl_nsd.detection.schedule.NSDSchedule``), or ``None``.

    Attributes win over submodules of the same name (a name a package exports is the object it
    exports, not a module of that name beside it).
    """
    parts = path.split(".")
    try:
        obj = importlib.import_module(parts[0])
    except ImportError:
        return None
    for cut, part in enumerate(parts[1:], start=2):
        if hasattr(obj, part):
            obj = getattr(obj, part)
            continue
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            return None
    return obj


_PRIMITIVES = (int, float, str, bool, bytes, type(None))


def resolve_alias(app, env, node, contnode):
    """``missing-reference``: a reference to a project object documented under another name links there.

    ``:class:`torchrl_nsd.detection.NSDSchedule``` and ``:class:`NSDConfig``` (inside
    ``torchrl_nsd.experiments.sweep``) name objects the reference documents as ``torchrl_nsd.NSDSchedule``
    and ``torchrl_nsd.NSDConfig``: they link to that entry. A reference to an object that exists but is not
    documented (private helpers, undocumented methods) renders as plain code. A reference to nothing that
    exists stays a warning, so a stale name fails the build.
    """
    if node.get("refdomain") != "py":
        return None
    target = node["reftarget"]
    module, klass = node.get("py:module") or "", node.get("py:class") or ""
    candidates = [f"{module}.{klass}.{target}" if klass else None, f"{module}.{target}" if module else None]
    source = str(node.source or "")  # "<file>:docstring of torchrl_nsd.detection.cusum.threshold_for_arl0"
    if "docstring of " in source:  # the names around the object's own definition
        where = source.split("docstring of ", 1)[1].split(":")[0].split(".")
        candidates += [".".join(where[:cut] + [target]) for cut in range(len(where), 1, -1)]
        for cut in range(len(where), 1, -1):  # and the module that defines it (a package re-exports it)
            home = getattr(_lookup(".".join(where[:cut])), "__module__", None)
            if isinstance(home, str):
                candidates.append(f"{home}.{target}")
                break
    candidates += [target, f"torchrl_nsd.{target}"]
    for candidate in filter(None, candidates):
        if not candidate.startswith("torchrl_nsd"):
            continue
        entry = env.get_domain("py").objects.get(candidate)
        if entry is not None:  # documented under exactly this name (e.g. an ``Attributes:`` field)
            from sphinx.util.nodes import make_refnode

            return make_refnode(app.builder, node["refdoc"], entry.docname, entry.node_id, contnode, candidate)
        obj = _lookup(candidate)
        if obj is None and candidate.count(".") and _lookup(candidate.rsplit(".", 1)[0]) is None:
            continue
        if obj is None:  # e.g. an instance attribute set in __init__: the class exists, the name is its field
            owner = _lookup(candidate.rsplit(".", 1)[0])
            if not inspect.isclass(owner) or target.rsplit(".", 1)[-1] not in _instance_fields(owner):
                continue
            return contnode
        entry = None if isinstance(obj, _PRIMITIVES) else _documented(env).get(id(obj))
        if entry is None:
            return contnode  # exists, not on a page: plain text
        from sphinx.util.nodes import make_refnode

        return make_refnode(app.builder, node["refdoc"], entry.docname, entry.node_id, contnode, entry.node_id)
    return None


def _instance_fields(klass) -> set[str]:
    fields = set(getattr(klass, "__annotations__", {}))
    try:
        fields |= set(inspect.getsource(klass).replace("self.", " self.").split())  # cheap: names after self.
    except (OSError, TypeError):
        pass
    return {f.removeprefix("self.").split("=")[0].split(".")[0].strip(",():[]") for f in fields}


def _documented(env) -> dict:
    cache = getattr(env, "_nsd_documented", None)
    if cache is None:
        cache = {}
        for fullname, entry in env.get_domain("py").objects.items():
            obj = _lookup(fullname) if fullname.startswith("torchrl_nsd") else None
            if obj is not None and not isinstance(obj, _PRIMITIVES):
                cache.setdefault(id(obj), entry)
        env._nsd_documented = cache
    return cache


def drop_inherited_type_docs(app, what, name, obj, options, lines):
    """``autodoc-process-docstring``: a constant (a dict, a tuple) shows its own comment, not ``dict.__doc__``."""
    if what == "data" and type(obj).__doc__ and "\n".join(lines).strip() == inspect.cleandoc(type(obj).__doc__):
        lines.clear()


_ABBREVIATION = re.compile(r"\b(Eqs?|Sec|Alg|Fig|vs|w\.p|e\.g|i\.e)\. ")
_DOT = "\u2024"  # one dot leader: a period autosummary does not end a sentence at


def _summary_keeping_abbreviations(extract_summary):
    """autosummary's one-line summary ends at the first period: "Te of Eq." for "Te of Eq. 10, ...".

    The paper's abbreviations (Eq., Sec., Alg., ...) are shielded while it looks for the sentence's end.
    """
    def extract(doc, document):
        shielded = [_ABBREVIATION.sub(lambda m: m.group(1).replace(".", _DOT) + _DOT + " ", line) for line in doc]
        return extract_summary(shielded, document).replace(_DOT, ".")

    return extract


def setup(app):
    from sphinx.ext import autosummary

    if not getattr(autosummary.extract_summary, "_nsd", False):
        autosummary.extract_summary = _summary_keeping_abbreviations(autosummary.extract_summary)
        autosummary.extract_summary._nsd = True
    app.connect("missing-reference", resolve_alias)
    app.connect("autodoc-process-docstring", drop_inherited_type_docs)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
