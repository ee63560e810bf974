"""TorchRL's key convention for the library's TensorDict readers: ``_AcceptedKeys`` + ``set_keys``.

TorchRL's losses declare the entries they read in a nested ``_AcceptedKeys`` dataclass, expose it
as ``tensor_keys`` (the defaults as ``default_keys``) and rename entries with
``set_keys(name=key)`` (:meth:`torchrl.objectives.LossModule.set_keys`: an unknown name raises
``ValueError``, ``None`` restores the default). The per-step entries of the *next* step are
given by their leaf name, as in :class:`~torchrl.objectives.ReinforceLoss`: after
``set_keys(reward="my_r")`` the entry read is ``("next", "my_r")``.

:class:`KeyedMixin` gives the library's estimators and hooks, which are not losses, the same
three members; :meth:`KeyedMixin.key` is the full nested key a name is read from.

>>> from dataclasses import dataclass
>>> class Reader(KeyedMixin):
...     @dataclass
...     class _AcceptedKeys:
...         reward: str = "reward"
...         mask: tuple = ("collector", "mask")
...     default_keys = _AcceptedKeys
...     _next_keys = frozenset({"reward"})
>>> r = Reader()
>>> r.set_keys(reward="my_r")
>>> r.key("reward"), r.key("mask")
(('next', 'my_r'), ('collector', 'mask'))
>>> r.set_keys(reward=None); r.key("reward")
('next', 'reward')
"""
from __future__ import annotations

import dataclasses

from tensordict.utils import NestedKey, unravel_key

from ._validation import check_key

__all__ = ["KeyedMixin", "key_property"]


def key_property(name: str, doc: str) -> property:
    """A read-only property holding the full nested key of the entry ``name`` (:meth:`KeyedMixin.key`)."""
    return property(lambda self: self.key(name), doc=doc)


class KeyedMixin:
    """``tensor_keys`` / ``default_keys`` / ``set_keys`` with TorchRL's semantics.

    A subclass defines a nested dataclass ``_AcceptedKeys`` (every field a key with its default),
    ``default_keys = _AcceptedKeys``, and ``_next_keys``, the names read under ``"next"`` (given by
    their leaf name). :meth:`_keys_changed` runs after every :meth:`set_keys`: override it to check
    the keys together or to rebuild ``in_keys`` / ``out_keys``; if it raises, the keys are restored.
    """

    _AcceptedKeys: type
    default_keys: type
    _next_keys: frozenset = frozenset()

    @property
    def tensor_keys(self):
        """The keys in use (an ``_AcceptedKeys`` instance; rename them with :meth:`set_keys`)."""
        if "_tensor_keys" not in self.__dict__:
            self.__dict__["_tensor_keys"] = self._AcceptedKeys()
        return self.__dict__["_tensor_keys"]

    def set_keys(self, **kwargs) -> None:
        """Rename the entries read or written, ``set_keys(name=key)``; ``key=None`` restores the default.

        Raises:
            ValueError: ``name`` is not a field of ``_AcceptedKeys``, or ``key`` is not a tensordict key.
        """
        fields = {f.name for f in dataclasses.fields(self._AcceptedKeys)}
        values = {}
        for name, value in kwargs.items():
            if name not in fields:
                raise ValueError(f"{name} is not an accepted tensordict key. Accepted keys are: {sorted(fields)}.")
            values[name] = getattr(self.default_keys(), name) if value is None else check_key(name, value)
        before = dataclasses.replace(self.tensor_keys)
        for name, value in values.items():
            setattr(self.tensor_keys, name, value)
        try:
            self._keys_changed()
        except Exception:
            self.__dict__["_tensor_keys"] = before
            self._keys_changed()
            raise

    def key(self, name: str) -> NestedKey:
        """The full nested key the entry ``name`` is read from (``("next", leaf)`` for the next-step entries)."""
        value = getattr(self.tensor_keys, name)
        return unravel_key(("next", value)) if name in self._next_keys else value

    def _keys_changed(self) -> None:
        """Hook run after :meth:`set_keys` (and by the subclass at construction)."""

    def _set_full_keys(self, **full_keys) -> None:
        """:meth:`set_keys` from full nested keys (the ``*_key=`` constructor arguments kept for
        compatibility): a next-step entry must be given under ``"next"``; ``None`` keeps the default."""
        leaves = {}
        for name, key in full_keys.items():
            if key is None:
                continue
            key = check_key(f"{name}_key", key)
            if name in self._next_keys:
                if not (isinstance(key, tuple) and len(key) > 1 and key[0] == "next"):
                    raise ValueError(
                        f"{name}_key must be a key under 'next' (e.g. ('next', {name!r})), got {key!r}; "
                        f"or call set_keys({name}=leaf), which reads ('next', leaf)"
                    )
                key = unravel_key(key[1:])
            leaves[name] = key
        if leaves:
            self.set_keys(**leaves)
