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
    "check_reference",
    "check_bool",
    "check_seed",
    "check_key",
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
    # NaN and ±inf propagate through a sum, so a finite sum means finite entries (one
    # cheap reduction); a non-finite sum may be an overflow: then check element-wise
    finite = value.numel() == 0 or bool(value.detach().sum().isfinite())
    if not finite and not bool(torch.isfinite(value).all()):
        raise ValueError(f"{name} contains NaN or inf values")
    return value


def check_positive_tensor(name: str, value: torch.Tensor) -> torch.Tensor:
    """``value`` must be finite and strictly positive everywhere."""
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if not torch.is_floating_point(value):
        value = value.to(torch.get_default_dtype())
    if value.numel():
        # one reduction for both checks: min and max propagate NaN
        lo, hi = (float(x) for x in torch.aminmax(value.detach()))
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"{name} contains NaN or inf values")
        if not lo > 0:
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


#: what NSD-RL compares a test iteration's batch with (:class:`~torchrl_nsd.detection.NSDSchedule`)
REFERENCES = ("previous", "fixed")


def check_reference(reference, lag) -> tuple[str, int]:
    """``reference`` one of :data:`REFERENCES`; ``lag`` an integer ``>= 0``, other than 1 only for ``"fixed"``."""
    reference = check_choice("reference", reference, REFERENCES)
    lag = check_positive_int("reference_lag", lag, minimum=0)
    if reference == "previous" and lag != 1:
        raise ValueError(f"reference_lag only applies to reference='fixed', got reference_lag={lag!r}")
    return reference, lag


def check_bool(name: str, value) -> bool:
    """``value`` must be a Python (or numpy) bool."""
    if not isinstance(value, bool) and type(value).__name__ != "bool_":
        raise ValueError(f"{name} must be a bool, got {value!r}")
    return bool(value)


#: torch generators accept seeds in [0, 2**64 - 1]
_MAX_SEED = 2**64 - 1


def check_seed(name: str, value) -> int:
    """``value`` must be an integer seed in ``[0, 2**64 - 1]`` (what ``torch.Generator`` accepts)."""
    seed = check_positive_int(name, value, minimum=0)
    if seed > _MAX_SEED:
        raise ValueError(f"{name} must be at most 2**64 - 1, got {value!r}")
    return seed


def check_key(name: str, value):
    """``value`` must be a tensordict key: a non-empty str or a non-empty tuple of them (nested)."""
    from tensordict.utils import unravel_key

    def leaves_ok(v) -> bool:
        if isinstance(v, str):
            return v != ""
        return isinstance(v, tuple) and len(v) > 0 and all(leaves_ok(x) for x in v)

    if not leaves_ok(value):
        raise ValueError(f"{name} must be a non-empty string or a tuple of them, got {value!r}")
    return unravel_key(value)


def check_device(device) -> torch.device:
    """``device`` must name a torch device that exists on this machine."""
    if device is None:
        return torch.device("cpu")
    try:
        device = torch.device(device)
        torch.empty(0, device=device)
    except (RuntimeError, TypeError, AssertionError) as err:  # unknown name / not compiled in
        raise ValueError(f"device must be an available torch device, got {device!r}: {err}") from None
    return device
