"""Argument checks shared by the fits: each raises ``ValueError`` naming the argument."""

from __future__ import annotations

import math
import operator
from typing import Any

import numpy as np

__all__ = [
    "as_integer",
    "choice",
    "fraction",
    "is_finite_number",
    "nonnegative_float",
    "nonnegative_int",
    "positive_float",
    "positive_int",
    "seed_number",
]


def _is_bool(value: Any) -> bool:
    """A Python, numpy or torch bool: no count, rate or temperature, though int() and
    float() take it."""
    return isinstance(value, bool) or str(getattr(value, "dtype", "")) in ("bool", "torch.bool")


def is_finite_number(value: Any) -> bool:
    """Whether ``value`` is a number and finite (None, NaN and infinities are not): a
    report's figure that may be missing or undefined."""
    return value is not None and math.isfinite(float(value))


def as_integer(value: Any) -> int | None:
    """``value`` as a Python ``int`` when it is an integer of any kind (``int``, a numpy
    integer such as gymnasium's ``Discrete.n``, a one-element integer tensor), else None;
    a bool is not a count."""
    if _is_bool(value):
        return None
    try:
        return operator.index(value)
    except TypeError:
        return None


def positive_int(value: Any, name: str, allow_none: bool = False) -> int | None:
    """``value`` as an ``int`` when it is a positive integer (``as_integer``: numpy and
    one-element tensor integers too), or None with ``allow_none``."""
    if value is None and allow_none:
        return None
    out = as_integer(value)
    if out is None or out <= 0:
        raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    return out


def _real(value: Any) -> float:
    """``float(value)``; ``TypeError`` for a bool (``_is_bool``) or a string: ``float()``
    takes both, but ``lr="0.1"`` is a caller's mistake (the CLI parses its words itself)."""
    if _is_bool(value) or isinstance(value, str | bytes):
        raise TypeError("not a number")
    if getattr(value, "shape", ()) != () and getattr(value, "size", None) is not None:
        # A one-element array as a one-element tensor: ``float()`` takes the tensor but
        # numpy 2 refuses the array, and ``as_integer`` takes both kinds alike.
        size = value.numel() if callable(value.size) else value.size
        if size == 1:
            return float(value.reshape(()).item())
    return float(value)


def positive_float(value: Any, name: str, what: str = "value") -> float:
    """``float(value)`` when it is finite and > 0; ``what`` names it in the message."""
    try:
        out = _real(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a finite positive {what}, got {value!r}") from None
    if not (math.isfinite(out) and out > 0):
        raise ValueError(f"{name}: expected a finite positive {what}, got {value!r}")
    return out


def nonnegative_float(value: Any, name: str) -> float:
    """``float(value)`` when it is finite and >= 0."""
    try:
        out = _real(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}") from None
    if not (math.isfinite(out) and out >= 0):
        raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
    return out


def fraction(value: Any, name: str, what: str = "fraction") -> float:
    """``float(value)`` when it is a number in ``[0, 1)``: a hold-out share, a slip
    probability, a discount factor, a decay rate; ``what`` names it in the message."""
    try:
        out = _real(value)
    except (TypeError, ValueError):
        out = math.nan
    if not 0.0 <= out < 1.0:  # NaN fails it too
        raise ValueError(f"{name}: expected a {what} in [0, 1), got {value!r}")
    return out


def nonnegative_int(value: Any, name: str) -> int:
    """``value`` as an ``int`` when it is an integer >= 0 (of any kind: ``as_integer``)."""
    out = as_integer(value)
    if out is None or out < 0:
        raise ValueError(f"{name}: expected an integer >= 0, got {value!r}")
    return out


def seed_number(value: Any, name: str = "seed", negative: bool = False) -> int:
    """``value`` as a seed ``int``: an integer of any kind (``as_integer``) or a float that
    is a whole number (``1.0``, which ``int()`` took before); >= 0 unless ``negative``
    (numpy's generators take no negative seed; torch's take any, and a saved model may
    hold one). A bool, None or a fraction is refused: the same seed must mean one draw."""
    out = as_integer(value)
    if out is None and isinstance(value, float | np.floating) and float(value).is_integer():
        out = int(value)
    if out is None or (out < 0 and not negative):
        what = "an integer" if negative else "an integer >= 0"
        raise ValueError(f"{name}: expected {what}, got {value!r}")
    return out


def choice(value: Any, name: str, choices: tuple[str, ...]) -> str:
    """``value`` when it is one of ``choices`` (case as given)."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name}: expected one of {', '.join(choices)}, got {value!r}")
    return value
