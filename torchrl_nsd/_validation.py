"""Argument checks shared by every public constructor and function.

Each helper raises :class:`ValueError` naming the offending argument, so bad input
fails at construction time with a message the user can act on.
"""
from __future__ import annotations

import math
from numbers import Integral, Real

import torch

__all__ = [
    "check_probability",
    "check_positive_int",
    "check_positive_real",
    "check_finite_tensor",
    "check_positive_tensor",
    "check_same_shape",
    "check_choice",
]


def check_probability(name: str, value) -> float:
    """``value`` must be a real number strictly inside (0, 1)."""
    if isinstance(value, bool) or not isinstance(value, Real) or not (0.0 < float(value) < 1.0):
        raise ValueError(f"{name} must be a number in the open interval (0, 1), got {value!r}")
    return float(value)


def check_positive_int(name: str, value, minimum: int = 1) -> int:
    """``value`` must be an integer ``>= minimum``."""
    if isinstance(value, bool) or not isinstance(value, Integral) or int(value) < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_positive_real(name: str, value, *, allow_zero: bool = False) -> float:
    """``value`` must be a finite real number ``> 0`` (``>= 0`` with ``allow_zero``)."""
    ok = isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(float(value))
    if ok:
        ok = float(value) >= 0 if allow_zero else float(value) > 0
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be a finite number {bound}, got {value!r}")
    return float(value)


def check_finite_tensor(name: str, value: torch.Tensor) -> torch.Tensor:
    """``value`` must be a floating tensor without NaN or inf."""
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if not torch.is_floating_point(value):
        value = value.to(torch.get_default_dtype())
    if not bool(torch.isfinite(value).all()):
        raise ValueError(f"{name} contains NaN or inf values")
    return value


def check_positive_tensor(name: str, value: torch.Tensor) -> torch.Tensor:
    """``value`` must be finite and strictly positive everywhere."""
    value = check_finite_tensor(name, value)
    if not bool((value > 0).all()):
        raise ValueError(f"{name} must be strictly positive everywhere")
    return value


def check_same_shape(name_a: str, a: torch.Tensor, name_b: str, b: torch.Tensor) -> None:
    """``a`` and ``b`` must have identical shapes."""
    if a.shape != b.shape:
        raise ValueError(
            f"{name_a} and {name_b} must have the same shape, got {tuple(a.shape)} and {tuple(b.shape)}"
        )


def check_choice(name: str, value, choices) -> str:
    """``value`` must be one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {sorted(map(repr, choices))}, got {value!r}")
    return value
