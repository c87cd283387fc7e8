"""Config fields that describe their own command-line option.

A config is a dataclass; a field whose ``metadata`` is ``option(help, ...)`` keeps there
what a command line needs to offer it as a flag: the help text, and where needed the
flag's spelling, a parser for the word typed, choices and a metavar. So a default and its
help are written once, in the config, and ``vrirl.cli.options`` builds the argparse flags
(and the config back from the parsed namespace) from them::

    @dataclass
    class Demo:
        dims: int = field(default=4, metadata=option("grid dimensions", parse=positive_int))
        hidden: tuple[int, ...] = field(
            default=(64, 64), metadata=option("hidden widths", parse=int_tuple)
        )
        mode: str = field(default="irl", metadata=option("what to fit", choices=("irl", "rl")))
        quick: bool = field(default=False, metadata=option("a small problem"))  # store_true

The parsers here turn one command-line word into a value or raise ``ValueError`` saying
what was expected (the CLI adds the flag and the word). This module imports nothing of
vrirl, so a config at any layer (an experiment's, ``vrirl.surgical``'s) can use it.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "OPTION",
    "Option",
    "distinct_ints",
    "finite_float",
    "fraction",
    "int_tuple",
    "nonnegative_int",
    "open_fraction",
    "option",
    "positive_float",
    "positive_int",
    "prior_mass",
    "refuse_repeats",
    "softmax_level",
]

OPTION = "vrirl.option"
"""The ``dataclasses.field`` metadata key under which a field keeps its ``Option``."""


@dataclass(frozen=True)
class Option:
    """How a config field appears on a command line (``option`` makes the metadata)."""

    help: str
    """One line of ``--help``. Unless it states its own default, the field's default is
    appended as ``(default X)``."""
    flag: str | None = None
    """The flag's spelling; None: ``--`` and the field name with ``-`` for ``_``."""
    parse: Callable[[str], Any] | None = None
    """The typed word to the value: a type (``int``, ``Path``), whose errors argparse words
    itself, or a function raising ``ValueError`` with what it expected; None: the word."""
    choices: tuple[Any, ...] | None = None
    """The values allowed, if only a few are."""
    metavar: str | None = None
    """The value's name in ``--help``; None: argparse's own (the flag in capitals)."""


def option(
    help: str,
    *,
    flag: str | None = None,
    parse: Callable[[str], Any] | None = None,
    choices: tuple[Any, ...] | None = None,
    metavar: str | None = None,
) -> dict[str, Option]:
    """The ``metadata`` of a dataclass field that is also a command-line option:
    ``field(default=4, metadata=option("grid dimensions", parse=positive_int))``.

    Args:
        help: the option's help text.
        flag, parse, choices, metavar: as in ``Option``.

    The flag's default is the field's (``False``: a ``store_true`` flag, which takes no
    ``parse``, ``choices`` or ``metavar``; none: a required flag).
    """
    if not help:
        raise ValueError("help: expected the option's help text")
    return {OPTION: Option(help, flag, parse, choices, metavar)}


# ------------------------------------------------------------------- parsers of one word
def _integer(text: str, expected: str) -> int:
    """``int(text)``; ``ValueError(expected)`` for a word that is no integer (``1.5``,
    ``x``), in the same words as an integer out of range."""
    try:
        return int(text)
    except ValueError:
        raise ValueError(expected) from None


def positive_int(text: str) -> int:
    """An integer > 0."""
    value = _integer(text, "expected a positive integer")
    if value <= 0:
        raise ValueError("expected a positive integer")
    return value


def at_least_two_actions(text: str) -> int:
    """A count of actions (clusters) > 1: with one, every policy takes it with probability
    1, so eq. 9's likelihood is constant and there is nothing to learn."""
    value = _integer(text, "expected an integer of at least 2")
    if value < 2:
        raise ValueError(
            "expected at least 2 (with one action every frame's is certain: the likelihood "
            "is constant and there is nothing to learn)"
        )
    return value


def nonnegative_int(text: str) -> int:
    """An integer >= 0."""
    value = _integer(text, "expected a non-negative integer")
    if value < 0:
        raise ValueError("expected a non-negative integer")
    return value


def path(text: str) -> Path:
    """A file or folder name; an empty one is refused (``Path("")`` is the current folder,
    which no one means by typing nothing)."""
    if not text.strip():
        raise ValueError("expected a path")
    return Path(text)


SEED_LIMIT = 2**31
"""Seeds are below 2^31: scikit-learn's ``random_state`` takes at most 2^32 - 1, and a
seed that is offset per fold or run stays under it."""


def seed_int(text: str) -> int:
    """A seed: an integer in ``[0, SEED_LIMIT)``."""
    expected = f"expected an integer from 0 to {SEED_LIMIT - 1}"
    value = _integer(text, expected)
    if not 0 <= value < SEED_LIMIT:
        raise ValueError(expected)
    return value


def thread_count(text: str) -> int:
    """A positive integer, at most 64 threads per CPU of this machine (more is a typo, and
    torch's thread pool fails or hangs creating tens of thousands)."""
    value = positive_int(text)
    most = 64 * (os.cpu_count() or 1)
    if value > most:
        raise ValueError(f"expected at most {most} (64 per CPU; this machine has {most // 64})")
    return value


_INFINITIES = ("inf", "infinity")
"""The words ``float`` reads as infinity (any case, with a sign): an infinity asked for,
unlike a literal past the largest float (``1e309``), which ``float`` also reads as one."""


def _number(text: str, expected: str = "expected a number") -> float:
    """``float(text)``; ``ValueError(expected)`` for a word that is no number (``''``,
    ``abc``, ``1,1``, ``0x10``), in our words rather than ``float``'s. A literal past the
    largest float (``1e309``) is refused as well: ``float`` silently reads it as infinity,
    which no one typing digits means. ``inf``, ``infinity`` and ``nan`` pass, for the
    caller to accept or refuse."""
    try:
        value = float(text)
    except ValueError:
        raise ValueError(expected) from None
    if math.isinf(value) and text.strip().lstrip("+-").lower() not in _INFINITIES:
        raise ValueError(f"expected a number of magnitude at most {sys.float_info.max:.2g}")
    return value


def finite_float(text: str) -> float:
    """A finite number."""
    value = _number(text)
    if not math.isfinite(value):
        raise ValueError("expected a finite number")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = finite_float(text)
    if value <= 0:
        raise ValueError("expected a finite positive number")
    return value


def fraction(text: str) -> float:
    """A number in [0, 1)."""
    value = finite_float(text)
    if not 0 <= value < 1:
        raise ValueError("expected a number in [0, 1)")
    return value


def open_fraction(text: str) -> float:
    """A number in (0, 1): a quantile that must leave mass on both sides."""
    value = finite_float(text)
    if not 0 < value < 1:
        raise ValueError("expected a number in (0, 1)")
    return value


def int_tuple(text: str) -> tuple[int, ...]:
    """Comma-separated positive widths such as ``64,64``; ``linear``, ``none`` or ``()``
    (or nothing) for no hidden layer."""
    text = text.strip()
    if text in ("", "none", "linear", "()"):
        return ()
    return _positive_ints(text, "expected comma-separated positive widths (or 'linear')")


def _positive_ints(text: str, expected: str) -> tuple[int, ...]:
    """``text``'s comma-separated positive integers; ``ValueError(expected, got ...)``
    for anything else (an empty item, a fraction, a word)."""
    words = text.replace(" ", "").split(",")
    try:
        values = tuple(int(w) for w in words)
    except ValueError:
        values = ()
    if not values or any(v <= 0 for v in values):
        raise ValueError(f"{expected}, got {text!r}")
    return values


def distinct_ints(text: str) -> tuple[int, ...]:
    """Comma-separated distinct positive integers (at least one): a sweep's values, each
    one configuration, so a repeat would pool two runs under one label."""
    values = _positive_ints(text.strip(), "expected comma-separated distinct positive integers")
    refuse_repeats(values)
    return values


def refuse_repeats(values: Sequence[Any]) -> None:
    """Raise ``ValueError`` naming the first value given twice (each value of a sweep is
    one configuration: a repeat would pool two runs under one label; a change or a
    baseline of a transfer run one row)."""
    repeated = sorted({v for v in values if list(values).count(v) > 1})
    if repeated:
        raise ValueError(f"{repeated[0]} is given twice (each value is one configuration)")


def positive_floats(text: str) -> tuple[float, ...]:
    """Comma-separated finite positive numbers such as ``3e-2,0.1`` (at least one)."""
    words = [t for t in text.replace(" ", "").split(",") if t]
    if not words:
        raise ValueError("expected comma-separated positive numbers")
    return tuple(positive_float(t) for t in words)


def softmax_level(text: str) -> float | str:
    """The RL generalized-softmax level: a positive number (``inf``: the hard max, as
    ``vrirl.fit.k_schedule`` reads it), or ``anneal`` (``vrirl.fit.k_schedule``)."""
    if text == "anneal":
        return text
    expected = "expected a positive number or 'anneal'"
    value = _number(text, expected)
    if not value > 0:
        raise ValueError(expected)
    return value


def prior_mass(text: str) -> float | str:
    """A Dirichlet prior's mass: a positive number, or ``auto`` (chosen from the data,
    ``vrirl.estimate.loo_alpha``)."""
    if text == "auto":
        return text
    expected = "expected a positive number or 'auto'"
    value = _number(text, expected)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(expected)
    return value
