"""Argument checks shared by the fits: each raises ``ValueError`` naming the argument."""

from __future__ import annotations

import math
from typing import Any

__all__ = ["nonnegative_float", "positive_float", "positive_int"]


def positive_int(value: Any, name: str, allow_none: bool = False) -> int | None:
    """``value`` when it is a positive ``int`` (or None with ``allow_none``)."""
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    return value


def positive_float(value: Any, name: str, what: str = "value") -> float:
    """``float(value)`` when it is finite and > 0; ``what`` names it in the message."""
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a finite positive {what}, got {value!r}") from None
    if not (math.isfinite(out) and out > 0):
        raise ValueError(f"{name}: expected a finite positive {what}, got {value!r}")
    return out


def nonnegative_float(value: Any, name: str) -> float:
    """``float(value)`` when it is finite and >= 0."""
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}") from None
    if not (math.isfinite(out) and out >= 0):
        raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
    return out
