"""Argparse flags generated from config dataclasses, and configs built back from the flags.

Each field whose metadata is ``vrirl.config.option(...)`` becomes one flag:
``--`` and the field name with ``-`` for ``_`` (or its ``flag``), the field's default
(``False``: a ``store_true`` flag; none: a required flag), its ``choices`` and
``metavar``, its ``parse`` as the argparse type, and its help with ``(default X)``
appended. The namespace destination is argparse's own for that flag (``--objects`` ->
``objects``), so saved run configs keep their keys::

    add_options(parser, GridConfig)                 # one flag per option field
    args = parser.parse_args(["--dims", "3"])
    cfg = from_args(GridConfig, args, device="cpu")  # GridConfig(dims=3, ..., device="cpu")

``unset`` names fields whose flag defaults to None instead ("not given"): ``from_args``
then leaves them out, so the dataclass's default, or a preset's, applies; their help still
shows the dataclass's default. ``as_typed`` names fields whose flag defaults to the word
that would be typed for the dataclass's default (``SuperTrialOut,UserOut``), where scripts
know the default as that word; argparse parses it like a typed one. ``spelled`` writes
field values as flags, for help texts that describe a preset::

    spelled(GridConfig, {"dims": 3, "hidden": (8, 8)})  # "--dims 3 --hidden 8,8"
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
from collections.abc import Callable, Collection, Mapping
from typing import Any, TypeVar

from vrirl.config import OPTION, Option

__all__ = [
    "add_options",
    "argument_type",
    "dest",
    "flag",
    "from_args",
    "option_values",
    "spelled",
]

T = TypeVar("T")


def argument_type(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    """``parse`` as an argparse ``type``: its ``ValueError`` or ``TypeError`` becomes the
    one-line error ``argument --flag: <message>, got '<word>'``."""

    def typed(text: str) -> Any:
        try:
            return parse(text)
        except (ValueError, TypeError) as exc:
            message = str(exc)  # int()'s and float()'s own messages already quote the word
            got = "" if repr(text) in message else f", got {text!r}"
            raise argparse.ArgumentTypeError(f"{message}{got}") from None

    typed.__name__ = getattr(parse, "__name__", "value")
    return typed


def _options(cls: type) -> list[tuple[dataclasses.Field[Any], Option]]:
    """The option fields of ``cls``: its own first, then those of the groups it inherits."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"expected a dataclass, got {cls!r}")
    own = inspect.get_annotations(cls)  # this class body only, not its bases
    found = [(f, f.metadata[OPTION]) for f in dataclasses.fields(cls) if OPTION in f.metadata]
    return sorted(found, key=lambda item: item[0].name not in own)  # stable: field order kept


def _lookup(cls: type, name: str) -> Option:
    for f, opt in _options(cls):
        if f.name == name:
            return opt
    raise KeyError(f"{cls.__name__}.{name} is not a command-line option")


def flag(cls: type, name: str) -> str:
    """The flag of field ``name`` of ``cls`` (``flag(GridConfig, "n_objects") == "--objects"``)."""
    return _lookup(cls, name).flag or "--" + name.replace("_", "-")


def dest(cls: type, name: str) -> str:
    """Where argparse puts field ``name`` of ``cls`` in the namespace (from its flag)."""
    return flag(cls, name).lstrip("-").replace("-", "_")


def _default(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _shown(value: Any) -> str:
    """``value`` as a command line would spell it (``(64, 64)`` -> ``64,64``)."""
    if isinstance(value, tuple | list):
        return ",".join(str(v) for v in value) or "()"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _help(opt: Option, default: Any, context: Mapping[str, Any] | None) -> str:
    text = opt.help.format_map(context) if context else opt.help
    if "(default" in text or default is None or isinstance(default, bool):
        return text  # the text says its own default, or there is none worth printing
    if default is dataclasses.MISSING:
        return f"{text} (required)"
    return f"{text} (default {_shown(default)})"


def add_options(
    parser: argparse._ActionsContainer,
    cls: type,
    *,
    only: Collection[str] | None = None,
    skip: Collection[str] = (),
    unset: Collection[str] = (),
    as_typed: Collection[str] = (),
    context: Mapping[str, Any] | None = None,
) -> None:
    """Add one flag per ``option`` field of the dataclass ``cls``, in field order, the
    fields ``cls`` declares itself before those it inherits.

    Args:
        parser: a parser, subparser, argument group or mutually exclusive group.
        cls: the config dataclass; its fields without an ``Option`` are not flags.
        only: add just these fields (default: all).
        skip: leave these fields out.
        unset: these fields' flags default to None, "not given" (see ``from_args``).
        as_typed: these fields' flags default to their default as typed (a string that
            the field's ``parse`` turns back into the default).
        context: values for ``{name}`` placeholders in these fields' help texts.
    """
    for f, opt in _options(cls):
        if f.name in skip or (only is not None and f.name not in only):
            continue
        default = _default(f)
        kwargs: dict[str, Any] = {
            "dest": dest(cls, f.name),
            "help": _help(opt, default, context).replace("%", "%%"),
        }
        if isinstance(default, bool):
            if default or opt.parse or opt.choices or opt.metavar:
                raise TypeError(
                    f"{cls.__name__}.{f.name}: a boolean is a store_true flag: default False, "
                    "no parse, choices or metavar"
                )
            kwargs.update(action="store_true", default=False)
        else:
            if default is dataclasses.MISSING:
                kwargs["required"] = True
            elif f.name in unset:
                kwargs["default"] = None
            elif f.name in as_typed:
                kwargs["default"] = _typed_default(cls, f.name, opt, default)
            else:
                kwargs["default"] = default
            if opt.parse is not None:
                # A type (int, Path) keeps argparse's own message; a parser gets ours.
                is_type = isinstance(opt.parse, type)
                kwargs["type"] = opt.parse if is_type else argument_type(opt.parse)
            if opt.choices is not None:
                kwargs["choices"] = opt.choices
            if opt.metavar is not None:
                kwargs["metavar"] = opt.metavar
        parser.add_argument(flag(cls, f.name), **kwargs)


def _typed_default(cls: type, name: str, opt: Option, default: Any) -> str:
    """The word for ``default`` that ``opt.parse`` reads back as ``default``: argparse parses
    a string default like a typed word, so the namespace holds the value either way."""
    word = _shown(default)
    if opt.parse is None or opt.parse(word) != default:
        raise TypeError(f"{cls.__name__}.{name}: its parse does not read {word!r} as its default")
    return word


def spelled(cls: type, values: Mapping[str, Any]) -> str:
    """The flags of ``cls`` that set these field values, as typed: ``--dims 3 --hidden 8,8``
    (for help texts that say what a preset sets)."""
    return " ".join(f"{flag(cls, name)} {_shown(value)}" for name, value in values.items())


def option_values(
    cls: type, args: argparse.Namespace, *, skip: Collection[str] = ()
) -> dict[str, Any]:
    """``{field name: value}`` of the ``option`` fields of ``cls`` found in ``args``.

    A None value is left out: it means "not given" (an ``unset`` flag, or a field whose
    default is None anyway), so the dataclass's default or a preset's applies.
    """
    values: dict[str, Any] = {}
    for f, _ in _options(cls):
        if f.name in skip:
            continue
        value = getattr(args, dest(cls, f.name), None)
        if value is not None:
            values[f.name] = value
    return values


def from_args(cls: type[T], args: argparse.Namespace, **overrides: Any) -> T:
    """The config ``cls`` that ``args`` describes, with ``overrides`` for other fields (or
    for ones the command line resolves further, such as the device)."""
    return cls(**option_values(cls, args, skip=overrides), **overrides)
