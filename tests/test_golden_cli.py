"""Golden test: every subcommand's flags and their defaults stay as users' scripts know them.

The pinned file is ``tests/golden/cli_options.json``. A change that adds a flag updates it
on purpose (``VRIRL_UPDATE_GOLDEN=1 python -m pytest tests/test_golden_cli.py``); a change
that renames or drops one, or moves a default, fails here.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

from vrirl.cli import build_parser

GOLDEN = Path(__file__).parent / "golden" / "cli_options.json"


def _default(value: object) -> object:
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, tuple | list):
        return [_default(v) for v in value]
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return repr(value)


def _options(parser: argparse.ArgumentParser, prefix: str, out: dict) -> None:
    flags = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                _options(sub, f"{prefix} {name}".strip(), out)
        elif action.option_strings and not isinstance(action, argparse._HelpAction):
            flags[" ".join(action.option_strings)] = _default(action.default)
    if prefix:
        out[prefix] = flags


def current_options() -> dict:
    out: dict = {}
    _options(build_parser(), "", out)
    return out


def test_every_subcommand_keeps_its_flags_and_defaults():
    now = current_options()
    if os.environ.get("VRIRL_UPDATE_GOLDEN"):
        GOLDEN.write_text(json.dumps(now, indent=1, sort_keys=True) + "\n")
    pinned = json.loads(GOLDEN.read_text())
    assert set(now) >= set(pinned), "a subcommand disappeared"
    for command, flags in pinned.items():
        missing = set(flags) - set(now[command])
        assert not missing, f"vrirl {command}: flags removed or renamed: {sorted(missing)}"
        moved = {f: (d, now[command][f]) for f, d in flags.items() if now[command][f] != d}
        assert not moved, f"vrirl {command}: defaults changed (pinned, now): {moved}"
