"""A run's options, saved beside its checkpoint (``config.json``) and read back by
``--resume DIR``: the options not typed again take the saved values, and those typed must
agree with them, except the ones that only change where and how the run goes."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
from collections.abc import Iterator
from dataclasses import fields
from pathlib import Path
from typing import Any

from vrirl.cli.common import Logging, Output, Scale, command_name
from vrirl.cli.errors import CliError
from vrirl.cli.options import dest as option_dest
from vrirl.cli.report_dir import live_writer, read_report
from vrirl.experiments import config
from vrirl.experiments.jigsaws_config import JigsawsConfig

__all__ = [
    "BOOKKEEPING",
    "PREVIOUS_CONFIG",
    "recover_run_config",
    "report_command",
    "restore_run_config",
    "run_config",
    "save_run_config",
]


# Options a resumed run may change: where and how it runs (Output, Scale, --device), not
# what it computes.
_RESUME_FREE = {option_dest(group, f.name) for group in (Output, Scale) for f in fields(group)}


_RESUME_FREE.add(option_dest(config.Run, "device"))
# Where the fits run and where their curves are logged, not what they compute: the folds
# fingerprint leaves --workers out for that reason.
_RESUME_FREE |= {option_dest(Logging, "tensorboard"), option_dest(JigsawsConfig, "workers")}


BOOKKEEPING = frozenset({"run", "given_options", "parse_saved", "prog", "flags"})
"""Namespace entries that are the parser's bookkeeping, not options."""


_NOT_OPTIONS = BOOKKEEPING | {"out_name", "command"}


def _saved_form(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value.resolve())  # a resumed run may start from another directory
    if isinstance(value, tuple):
        return [_saved_form(v) for v in value]
    return value


def save_run_config(out: Path, args: argparse.Namespace) -> None:
    """Write ``out/config.json``: the subcommand, its options and which are paths/tuples."""
    from vrirl.report import atomic_write_json

    items = {k: v for k, v in vars(args).items() if k not in _NOT_OPTIONS | {"resume"}}
    atomic_write_json(
        out / "config.json",
        {
            "command": args.command,
            "options": {k: _saved_form(v) for k, v in items.items()},
            "paths": sorted(k for k, v in items.items() if isinstance(v, Path)),
            "tuples": sorted(k for k, v in items.items() if isinstance(v, tuple)),
        },
    )


PREVIOUS_CONFIG = ".config.previous.json"
"""Where ``run_config`` keeps the folder's earlier ``config.json`` while a run that has
written its own has not yet written its state (``recover_run_config``)."""


@contextlib.contextmanager
def run_config(
    out: Path, args: argparse.Namespace, save: bool = True, state: str = "checkpoint.pt"
) -> Iterator[None]:
    """``save_run_config`` for the run inside the block (``save``: False saves nothing), so
    that a ``--resume`` finds it beside the checkpoint; but a block that fails before
    writing ``out/<state>`` (a checkpoint file, or the folder of a JIGSAWS evaluation's
    folds, which a fresh evaluation replaces when it stores its first; options refused, no
    usable input, no expert to learn from) puts the folder's previous ``config.json`` back
    (or removes the new one): the earlier run's report stays whole and resumable. A fit
    that diverged removes the checkpoint it wrote, which would only diverge again.

    The previous file is kept on disk (``PREVIOUS_CONFIG``) until the block ends, so that
    a run killed outright (SIGKILL) before its state is written has it put back by the
    next command in the folder (``recover_run_config``)."""
    if not save:
        yield
        return
    recover_run_config(out, state)
    path, kept, checkpoint = out / "config.json", out / PREVIOUS_CONFIG, out / state
    from vrirl.report import atomic_write

    if path.is_file():
        previous = path.read_bytes()
        atomic_write(kept, lambda fh: fh.write(previous))
    stamp = _mtime(checkpoint)
    save_run_config(out, args)
    try:
        yield
    except BaseException as exc:
        from vrirl.fit.loop import DivergenceError

        diverged = isinstance(exc, DivergenceError) and checkpoint.is_file()
        if diverged and _mtime(checkpoint) != stamp:
            # Its checkpoint holds nothing to continue: resumed (with the same options, as
            # --resume asks) it diverges again, and left there it would refuse the next
            # fresh run as unfinished. The folder goes back to its report.
            checkpoint.unlink()
            stamp = None
        if _mtime(checkpoint) == stamp:  # this run wrote no checkpoint to resume from
            if kept.is_file():
                os.replace(kept, path)
            else:
                path.unlink(missing_ok=True)
        raise
    finally:
        kept.unlink(missing_ok=True)


def recover_run_config(out: Path, state: str = "checkpoint.pt") -> None:
    """Put back the folder's earlier ``config.json`` where a run killed outright had
    replaced it and written no state of its own (``out/<state>`` older than its
    ``config.json``): the options then match the state again, and ``--resume`` continues
    the run that state is of. Where the killed run did write its state, its own options
    stay, and the kept copy goes."""
    kept = out / PREVIOUS_CONFIG
    if not kept.is_file() or live_writer(out):  # a live run's own copy: its to handle
        return
    written, config = _mtime(out / state), _mtime(out / "config.json")
    try:
        if written is None or config is None or config > written:
            os.replace(kept, out / "config.json")
        else:
            kept.unlink()
    except FileNotFoundError:  # another rank of the same resume got there first
        pass


def _mtime(path: Path) -> int | None:
    try:
        return path.stat().st_mtime_ns
    except OSError:
        return None


def restore_run_config(
    args: argparse.Namespace, state: str = "checkpoint.pt", older: dict[str, Any] | None = None
) -> Path:
    """For ``--resume DIR``: take DIR's saved options; return DIR (the report directory).

    ``DIR/config.json`` and ``DIR/<state>`` (what the run continues from: its checkpoint,
    or the folder of a JIGSAWS evaluation's finished folds) must exist.

    Options not spelled out on this command line take their saved values. Those spelled
    out must equal the saved ones, except the ones that only change where and how the run
    goes (``--device``, ``--threads``, ``--quiet``, ``--checkpoint-every``,
    ``--chunk-rows``, ``--max-memory``). Raises ``CliError``.
    """
    out = Path(args.resume)
    if not out.is_dir():  # before --out: the folder to continue is what is wrong
        what = "a file, not a run's folder" if out.exists() else "no such folder"
        raise CliError(f"--resume {out}: no run to continue ({what})")
    if args.out is not None and Path(args.out).resolve() != out.resolve():
        raise CliError(f"--resume {out}: --out {args.out} names another directory")
    recover_run_config(out, state)
    config_path, ckpt = out / "config.json", out / state
    if not config_path.is_file() or not ckpt.exists():
        missing = config_path if not config_path.is_file() else ckpt
        raise CliError(f"--resume {out}: no run to continue ({missing.name} is missing)")
    try:
        saved = json.loads(config_path.read_text(encoding="utf-8"))
        options = saved["options"]
        if not isinstance(options, dict):
            raise TypeError(f"options: expected an object, got {type(options).__name__}")
        # Options added since the run was saved: the values it ran with.
        options = {**(older or {}), **options}
    except (ValueError, KeyError, TypeError) as exc:
        raise CliError(f"--resume {out}: {config_path.name} is unreadable ({exc})") from None
    if saved.get("command") != args.command:
        raise CliError(
            f"--resume {out}: the saved run is 'vrirl {saved.get('command')}', "
            f"not 'vrirl {args.command}'"
        )
    report = report_command(out / "metrics.json")
    if report is not None and report != command_name(args) and _newer(out / "metrics.json", ckpt):
        # Another subcommand wrote its report here after this run's last state: resuming
        # would replace that report with this run's (one written before the run is its
        # folder's past, which any run there replaces).
        raise CliError(
            f"--resume {out}: the folder's report was written by '{report}' after this "
            "run; resume a copy of the folder made before it, or run afresh elsewhere"
        )
    given = getattr(args, "given_options", set())
    for dest, value in options.items():
        if dest in ("resume", "out") or dest in _NOT_OPTIONS or not hasattr(args, dest):
            continue
        current = getattr(args, dest)
        if dest in given and (dest in _RESUME_FREE or _saved_form(current) == value):
            continue  # an allowed change, or a repetition of the saved value
        if dest in given:
            flag = "--" + dest.replace("_", "-")
            # None: the run gave no value, so the option's default ran (it printed "None").
            theirs = (
                f"default (it gave no {flag}: resume without it)"
                if value is None
                else f"{flag} {_show(value)}"
            )
            raise CliError(
                f"--resume {out}: {flag} {_show(current)} conflicts with the saved run's {theirs}"
            )
        if dest in saved.get("tuples", ()) and isinstance(value, list):
            value = tuple(value)
        elif dest in saved.get("paths", ()) and isinstance(value, str):
            value = Path(value)
        flag = "--" + dest.replace("_", "-")
        try:  # a hand-edited file: refused, not run
            value = args.parse_saved(dest, value, current)
        except ValueError as exc:
            raise CliError(f"--resume {out}: {config_path.name}: {flag}: {exc}") from None
        setattr(args, dest, value)
    args.out = out
    return out


def report_command(metrics_path: Path) -> str | None:
    """The command that wrote the report ``metrics_path`` (``report_metrics``), or None
    (no report, an unreadable one, or one written before reports recorded it)."""
    command = read_report(metrics_path).get("command")
    return command if isinstance(command, str) else None


def _newer(path: Path, than: Path) -> bool:
    """Whether ``path`` was modified after ``than`` (False when either is missing)."""
    a, b = _mtime(path), _mtime(than)
    return a is not None and b is not None and a > b


def _show(value: Any) -> str:
    if isinstance(value, list | tuple):
        return ",".join(str(v) for v in value) or "linear"
    return str(value)
