"""Shared pieces of the ``vrirl`` subcommands: argument types, the run, output and scale
flags, the process-group session, progress bars and tables, and ``run_command``, the one
error handler. The report folder is ``vrirl.cli.report_dir``'s; a run's saved options and
``--resume`` are ``vrirl.cli.resume``'s."""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vrirl.cli.errors import CliError
from vrirl.cli.options import add_options, argument_type
from vrirl.cli.options import dest as option_dest
from vrirl.cli.options import flag as option_flag
from vrirl.cli.report_dir import COMMAND, check_writable, release_out
from vrirl.config import path as path_arg
from vrirl.config import thread_count
from vrirl.experiments import config
from vrirl.experiments.config import option
from vrirl.memory import GIB

__all__ = [
    "Logging",
    "Output",
    "Parser",
    "Progress",
    "Scale",
    "Session",
    "TensorBoard",
    "add_common",
    "add_logging",
    "add_output",
    "add_scale_args",
    "check_device",
    "check_grid",
    "checkpoint_options",
    "command_name",
    "default_out",
    "finite_float",
    "fraction",
    "int_tuple",
    "memory_gate",
    "memory_limit",
    "nonnegative_int",
    "positive_float",
    "positive_int",
    "print_table",
    "probability",
    "refuse_other_mode",
    "refuse_unused",
    "run_command",
    "set_threads",
    "warn",
    "warn_if_untrained",
]


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are a single line and exit status 2.

    It also records, in ``args.given_options``, the destinations of the options that were
    spelled out on the command line, so that ``--resume`` can tell an explicit option
    (checked against the saved run) from a default (replaced by the saved value).
    """

    # argparse takes a token for an option unless it reads as a negative number, and its
    # own test knows only -1 and -1.5: -1e-3 and -inf were "expected one argument", and
    # never reached the flag's parser and its message. No vrirl option looks like a number.
    _NEGATIVE_NUMBER = re.compile(
        r"^-(\d+\.?\d*|\.\d+)(e[-+]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE
    )

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = self._NEGATIVE_NUMBER

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)

    def parse_known_args(  # type: ignore[override]
        self, args: Any = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        tokens = list(sys.argv[1:] if args is None else args)
        ns, rest = super().parse_known_args(tokens, namespace)
        given = set(getattr(ns, "given_options", ()))
        for token in tokens:
            if token == "--":
                break
            if not token.startswith("-") or token == "-":
                continue
            name = token.split("=", 1)[0]
            action = self._option_string_actions.get(name)
            if action is None and self.allow_abbrev and name.startswith("--"):
                hits = [a for o, a in self._option_string_actions.items() if o.startswith(name)]
                action = hits[0] if len({id(a) for a in hits}) == 1 else None
            if action is not None:
                given.add(action.dest)
        ns.given_options = given
        if not hasattr(ns, "parse_saved"):  # the innermost subcommand's parser sets these
            ns.parse_saved, ns.prog = self.parse_saved, self.prog
            ns.flags = {
                a.dest: max(a.option_strings, key=len) for a in self._actions if a.option_strings
            }
        return ns, rest

    def parse_saved(self, dest: str, value: Any, current: Any) -> Any:
        """``value`` for ``dest`` as read from a saved run's ``config.json``, checked as if
        typed on this command line: a flag's word through its parser and choices, a
        switch's as true or false, so that a hand-edited file is held to the checks a
        typed value meets (``current``: the parser's value, for a destination no flag
        has). Raises ``ValueError`` saying what is wrong."""
        action = next((a for a in self._actions if a.dest == dest), None)
        if action is None:
            if not _same_kind(current, value):
                raise ValueError(f"{value!r} is not a value of its kind ({type(current).__name__})")
            return value
        if action.nargs == 0:  # a switch (store_true): true or false, nothing else
            if not isinstance(value, bool):
                raise ValueError(f"expected true or false, got {value!r}")
            return value
        if value is None:
            return value  # not given: the default, or a preset's
        if isinstance(value, bool):  # JSON's true/false is no word a flag takes
            raise ValueError(f"expected a value, got {json.dumps(value)}")
        if callable(action.type):
            try:
                value = action.type(_typed(value))
            except (argparse.ArgumentTypeError, ValueError, TypeError) as exc:
                raise ValueError(str(exc)) from None
        elif not isinstance(value, str):  # a flag without a parser takes the word itself
            raise ValueError(f"expected a word, got {value!r}")
        if action.choices is not None and value not in action.choices:
            shown = ", ".join(repr(c) for c in action.choices)
            raise ValueError(f"invalid choice {value!r} (choose from {shown})")
        return value


def _typed(value: Any) -> str:
    """A saved option's value spelled as a command line would type it; floats by ``repr``,
    which reads back to the same float (and spells NaN ``nan``)."""
    if isinstance(value, list | tuple):
        return ",".join(_typed(v) for v in value) or "()"
    return repr(value) if isinstance(value, float) else str(value)


# The parsers of vrirl.experiments.config as argparse types, for flags still declared by
# hand (add_argument).
positive_int = argument_type(config.positive_int)
nonnegative_int = argument_type(config.nonnegative_int)
finite_float = argument_type(config.finite_float)
positive_float = argument_type(config.positive_float)
fraction = argument_type(config.fraction)
probability = fraction
int_tuple = argument_type(config.int_tuple)


@dataclass
class Output:
    """Where a subcommand writes its report, and how it runs and prints."""

    out: Path | None = field(
        default=None,
        metadata=option("report directory (default runs/{out_name}-<date>-<time>)", parse=path_arg),
    )
    threads: int | None = field(
        default=None,
        metadata=option("CPU threads for torch (default: torch's own choice)", parse=thread_count),
    )
    quiet: bool = field(default=False, metadata=option("no progress bars or tables"))


@dataclass
class Logging:
    """Where a training subcommand logs its history for TensorBoard."""

    tensorboard: Path | None = field(
        default=None,
        metadata=option(
            "log each history row (loss, held-out loss, Pearson or Q error, seconds per "
            "step) as TensorBoard scalars under DIR (the 'tensorboard' extra)",
            parse=path_arg,
            metavar="DIR",
        ),
    )


class TensorBoard:
    """History rows as TensorBoard scalars through torch's ``SummaryWriter``.

    A no-op without a directory, and on every rank but 0 under ``torchrun``. Each numeric
    entry of a row becomes the scalar ``<prefix><key>`` at the row's step, plus
    ``<prefix>seconds_per_step`` between consecutive rows of one prefix.
    """

    def __init__(self, log_dir: Path | None, main: bool = True) -> None:
        self.writer: Any = None
        self.last: dict[str, tuple[int, float]] = {}
        if log_dir is None or not main:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise CliError(
                '--tensorboard: needs the tensorboard package: pip install "vrirl[tensorboard]"'
            ) from None
        if log_dir.exists() and not log_dir.is_dir():
            raise CliError(f"--tensorboard {log_dir}: not a folder")
        try:
            self.writer = SummaryWriter(str(log_dir))
        except OSError as exc:  # a folder it cannot make (no permission, a file on the way)
            raise CliError(f"--tensorboard {log_dir}: {exc.strerror or exc}") from None

    def log(self, row: dict[str, Any], prefix: str = "", step: int | None = None) -> None:
        """Write ``row``'s numbers at ``step`` (default ``row["step"]``)."""
        if self.writer is None:
            return
        step = int(row["step"]) if step is None else int(step)
        for key, value in row.items():
            if key == "step" or isinstance(value, bool) or not isinstance(value, int | float):
                continue
            if math.isfinite(value):
                self.writer.add_scalar(f"{prefix}{key}", value, step)
        seconds = row.get("seconds")
        if isinstance(seconds, int | float):
            before = self.last.get(prefix)
            if before is not None and step > before[0]:
                rate = (seconds - before[1]) / (step - before[0])
                self.writer.add_scalar(f"{prefix}seconds_per_step", rate, step)
            self.last[prefix] = (step, float(seconds))

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()

    def __enter__(self) -> TensorBoard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def add_logging(parser: argparse.ArgumentParser) -> None:
    """``--tensorboard DIR`` (``Logging``) on a training subcommand."""
    add_options(parser, Logging)


@dataclass
class Scale:
    """Long runs: resuming, checkpoints, evaluation in chunks and the memory gate."""

    resume: Path | None = field(
        default=None,
        metadata=option(
            "continue the run whose --out was DIR from DIR/checkpoint.pt, with its saved "
            "options (options given here must agree with them)",
            parse=path_arg,
            metavar="DIR",
        ),
    )
    checkpoint_every: int | None = field(
        default=None,
        metadata=option(
            "steps between checkpoints in the report directory (default: --eval-every)",
            parse=config.positive_int,
            metavar="N",
        ),
    )
    chunk_rows: int | None = field(
        default=None,
        metadata=option(
            "evaluate f and Q on at most N rows at a time, bounding memory for any S "
            "(default: all at once)",
            parse=config.positive_int,
            metavar="N",
        ),
    )
    max_memory: float | None = field(
        default=None,
        metadata=option(
            "refuse to start when the memory plan exceeds GIB per process (default: the "
            "available RAM divided among this node's ranks)",
            parse=config.positive_float,
            metavar="GIB",
        ),
    )


def add_common(parser: argparse.ArgumentParser, out_name: str) -> None:
    """Add ``--seed``, ``--device`` (``vrirl.experiments.config.Run``) and ``--out``, ``--threads``,
    ``--quiet`` (``Output``); the report directory defaults to ``runs/<out_name>-...``."""
    add_options(parser, config.Run)
    add_output(parser, out_name)


def add_output(parser: argparse.ArgumentParser, out_name: str) -> None:
    """Add ``--out``, ``--threads`` and ``--quiet`` (for a parser whose config has
    ``--seed`` and ``--device`` already)."""
    add_options(parser, Output, context={"out_name": out_name})
    parser.set_defaults(out_name=out_name)


def add_scale_args(parser: argparse.ArgumentParser) -> None:
    """Add ``--resume``, ``--checkpoint-every``, ``--chunk-rows`` and ``--max-memory``."""
    add_options(parser, Scale)


MIB = 1024**2

# The memory bounds that users' scripts spell, with their units: --max-memory GIB (grid,
# fit) and --max-memory-mb MIB (jigsaws). memory_limit is the one place that converts them.
_MEMORY_FLAGS = (("max_memory", GIB), ("max_memory_mb", MIB))


def memory_limit(args: argparse.Namespace) -> int | None:
    """The memory bound given on the command line, in bytes (None: none given)."""
    for name, unit in _MEMORY_FLAGS:
        value = getattr(args, name, None)
        if value is not None:
            # A bound beyond any machine (1e300 GiB) is no bound, not an overflow.
            return int(min(value * unit, 2.0**62))
    return None


def checkpoint_options(args: argparse.Namespace, out: Path) -> dict[str, Any]:
    """The checkpoint and chunking keywords of a fit (``fit_irl``/``fit_rl``) that the
    ``Scale`` flags ask for, checkpointing into the report directory ``out`` (a fresh run
    over an unfinished one's checkpoint is refused before, by ``report_dir.refuse_unfinished``).
    """
    path = out / "checkpoint.pt"
    extra: dict[str, Any] = {
        "checkpoint": path,
        "checkpoint_every": args.checkpoint_every,
        "resume": args.resume is not None,
    }
    if args.chunk_rows is not None:
        extra["chunk_rows"] = args.chunk_rows
    return extra


def check_grid(problem: config.GridProblem) -> None:
    """Refuse, as user errors, a grid of one cell per dimension, or one too large for a
    process (more than 5e8 state-action pairs)."""
    if problem.size < 2:
        raise CliError(f"argument --size: expected at least 2 cells, got {problem.size}")
    # In logarithms first: size**dims of a huge --dims is an integer too long to compute.
    if problem.dims * math.log(3 * problem.size) > math.log(5e8):
        raise CliError(
            f"--dims {problem.dims} --size {problem.size}: {problem.size}^{problem.dims} "
            f"states x 3^{problem.dims} actions is too large for one process"
        )


def refuse_unused(args: argparse.Namespace, cls: type, names: Iterable[str], why: str) -> None:
    """Refuse, by flag, a ``cls`` field among ``names`` given on the command line that this
    run would not read (``why`` says so): it would be silently ignored."""
    given = getattr(args, "given_options", set())
    for name in names:
        if option_dest(cls, name) in given:
            raise CliError(f"argument {option_flag(cls, name)}: {why}")


def refuse_other_mode(
    args: argparse.Namespace, cls: type, mode: str, mode_only: dict[str, tuple[str, ...]]
) -> None:
    """Refuse, by flag, a ``cls`` field given on the command line that only another mode
    reads (``mode_only``: mode -> its own fields): it would be silently ignored."""
    for other, names in mode_only.items():
        if other != mode:
            why = f"only for --mode {other}; --mode {mode} does not use it"
            refuse_unused(args, cls, names, why)


def _same_kind(current: Any, value: Any) -> bool:
    """Whether a saved ``value`` can stand where the parser put ``current`` (None either
    side, an int for a float, or the same type)."""
    if current is None or value is None:
        return True
    if isinstance(current, bool) or isinstance(value, bool):
        return isinstance(current, bool) and isinstance(value, bool)
    if isinstance(current, float) and isinstance(value, int):
        return True
    return isinstance(value, type(current))


def memory_gate(
    args: argparse.Namespace,
    plan_for: Callable[[int, int | None], Any],
    world_size: int,
    main: bool = True,
    device: Any = "cpu",
) -> dict[str, Any]:
    """Print the memory plan (rank 0, unless ``--quiet``) and refuse one that won't fit.

    ``plan_for(world_size, chunk_rows)`` builds a ``vrirl.memory.MemoryPlan``; the
    available memory is ``--max-memory`` (``memory_limit``) or the node's available RAM
    shared among its ranks. Returns the plan as stored in ``metrics.json`` under ``memory_plan``.
    Under a process group every rank refuses when any does (``parallel.refuse_together``
    on ``device``): each rank reads its own node's available memory, and a rank that
    went on alone would wait in the fit's first collective until the group's timeout.
    """
    from vrirl.memory import check_plan, suggest
    from vrirl.parallel import refuse_together

    plan = plan_for(world_size, args.chunk_rows)
    limit = memory_limit(args)
    if limit is not None:
        plan.available = limit
    if main and not args.quiet:
        print(plan.format())
    error: ValueError | None = None
    if not plan.fits:

        def again(w: int, c: int | None) -> Any:
            other = plan_for(w, c)
            other.available = plan.available
            return other

        bound = "--max-memory" if limit is not None else "this machine's available memory"
        try:
            check_plan(plan, suggest(again, plan), bound=bound)
        except MemoryError as exc:
            error = ValueError(str(exc))
    try:
        refuse_together(error, "memory plan", device)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    return plan.as_dict()


def check_device(args: argparse.Namespace) -> None:
    """Fail early, as a user error, when ``--device cuda`` has no CUDA device."""
    from vrirl.device import resolve_device

    try:
        resolve_device(args.device)
    except ValueError:
        raise CliError(f"--device {args.device}: no CUDA device is available") from None


class Session:
    """A subcommand's process-group membership: ``info`` (rank, world size) and ``device``.

    Under ``torchrun`` it joins the process group (gloo on CPU, NCCL on CUDA, one GPU per
    local rank) and leaves it on exit; every rank but 0 runs quietly, and only rank 0
    writes files (``main``).
    """

    def __init__(self, args: argparse.Namespace) -> None:
        from vrirl.parallel import init_distributed, launched

        check_device(args)
        self.owned = launched()
        try:
            self.info, device = init_distributed(args.device)
        except ValueError as exc:
            raise CliError(f"--device {args.device}: {exc}") from None
        except (RuntimeError, OSError) as exc:
            raise CliError(f"cannot join the torchrun process group ({exc})") from None
        self.device = str(device)
        if not self.info.is_main:
            args.quiet = True

    @property
    def main(self) -> bool:
        """True on the rank that prints and writes (rank 0)."""
        return self.info.is_main

    def check_writable(self, out: Path, resuming: bool = False) -> None:
        """``check_writable(out, resuming)`` on rank 0, which alone writes. Under torchrun
        every rank then learns whether it passed: a refusal ends each rank with one line
        (exit 2), where the others waited in their first collective until rank 0's exit
        broke it and printed gloo's traceback."""
        error = None
        if self.main:
            try:
                check_writable(out, resuming)
            except CliError as exc:
                error = exc
        if self.info.world_size > 1:
            from vrirl.parallel import all_reduce_max

            refused = all_reduce_max([float(error is not None)], self.device)[0]
            if refused and error is None:
                raise CliError(f"--out {out}: refused on rank 0 (its message says why)")
        if error is not None:
            raise error

    def fit_device(self, args: argparse.Namespace) -> str:
        """The device this rank fits on: its own GPU under torchrun with several ranks,
        else ``--device`` as typed (``"auto"`` stays ``"auto"``). Not written into
        ``args``: a saved run keeps the device as typed, which a resumed run reads back."""
        return self.device if self.info.active else args.device

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.owned:
            from vrirl.parallel import destroy_distributed

            destroy_distributed()


def refuse_torchrun(command: str) -> None:
    """``CliError`` under torchrun with several ranks, for a subcommand that runs in one
    process: every rank would run the whole of it and race for its ``--out`` (the loser
    ended with exit 1 and an empty folder), or, without ``--out``, write a copy each.
    Read from torchrun's environment, the same on every rank, so each ends with this one
    line without joining a process group."""
    from vrirl.parallel import launched  # imports torch.distributed

    try:
        ranks = int(os.environ.get("WORLD_SIZE", "1"))
    except ValueError:
        ranks = 1
    if launched() and ranks > 1:
        raise CliError(f"vrirl {command} runs in one process (not under torchrun)")


def default_out(args: argparse.Namespace) -> Path:
    """``args.out`` or a fresh ``runs/<name>-<timestamp>`` directory (``-2``, ``-3``, ...
    after the stamp where one of that name is already there)."""
    if args.out is not None:
        return Path(args.out)
    base = Path("runs") / f"{args.out_name}-{time.strftime('%Y%m%d-%H%M%S')}"
    # Runs started within one second share a stamp: the later one takes the next free
    # name rather than replace the report of one that ended within that second.
    out, n = base, 1
    while out.exists() or out.is_symlink():
        n += 1
        out = base.with_name(f"{base.name}-{n}")
    return out


def set_threads(args: argparse.Namespace) -> None:
    """Apply ``--threads`` to torch."""
    if getattr(args, "threads", None):
        import torch

        torch.set_num_threads(args.threads)


class Progress:
    """A tqdm bar on stderr that a fit's callback advances by history rows.

    ``update_to(step, **postfix)`` moves the bar to ``step``; disabled with ``--quiet``.
    """

    def __init__(self, total: int, desc: str, quiet: bool = False) -> None:
        from tqdm.auto import tqdm

        self.bar = tqdm(
            total=total, desc=desc, disable=quiet, file=sys.stderr, leave=False, dynamic_ncols=True
        )
        self.pos = 0

    def update_to(self, step: int, **postfix: Any) -> None:
        if step > self.pos:
            self.bar.update(step - self.pos)
            self.pos = step
        if postfix:
            self.bar.set_postfix(
                {k: f"{v:.4g}" for k, v in postfix.items() if v is not None}, refresh=False
            )

    def close(self) -> None:
        self.bar.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def print_table(rows: list[tuple[str, Any]], quiet: bool = False) -> None:
    """Print ``name  value`` rows aligned (numbers to 4 significant digits; a value the
    report holds as null, None or NaN, as ``n/a``)."""
    if quiet:
        return
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        if value is None or (isinstance(value, float) and math.isnan(value)):
            text = "n/a"
        else:
            text = f"{value:.4g}" if isinstance(value, float) else str(value)
        print(f"{name.ljust(width)}  {text}")


def run_command(args: argparse.Namespace) -> int:
    """Run a parsed subcommand (``args.run``): the command line's one error handler.

    A user error (``CliError``), a fit that diverged (``vrirl.fit.loop.DivergenceError``:
    the step and what went non-finite) or a file that cannot be written (``OSError``
    naming its file, e.g. ``vrirl.report.WriteError`` on a full disk) is one line on stderr,
    ``vrirl <cmd>: error: <message>``, and exit status 2; an interrupt is status 130 (a
    SIGTERM answered as one, ``vrirl.interrupts.Terminated``: 143).
    Report directories claimed by the command are released however it ends.
    """
    token = COMMAND.set(command_name(args))
    try:
        return int(args.run(args) or 0)
    except CliError as exc:  # the library's refusals among them: named by the flag typed
        return _fail(args, as_flags(args, " ".join(str(exc).split())))
    except FloatingPointError as exc:
        from vrirl.fit.loop import DivergenceError

        if not isinstance(exc, DivergenceError):
            raise
        return _fail(args, str(exc))
    except OSError as exc:
        from vrirl.report import WriteError

        if isinstance(exc, WriteError):
            return _fail(args, str(exc))
        if exc.filename is None:
            raise
        return _fail(args, f"{exc.filename}: {exc.strerror or exc}")
    except MemoryError as exc:  # numpy's allocation errors among them
        return _fail(args, f"out of memory: {_first_line(exc)}")
    except RuntimeError as exc:
        if not _is_out_of_memory(exc):
            raise
        return _fail(args, f"out of memory: {_first_line(exc)}")
    except KeyboardInterrupt as exc:
        from vrirl.interrupts import Terminated

        if isinstance(exc, Terminated):  # SIGTERM, answered as Ctrl-C: 128 + 15
            sys.stderr.write(f"{command_name(args)}: terminated\n")
            return 128 + signal.SIGTERM
        sys.stderr.write(f"{command_name(args)}: interrupted\n")
        return 130
    finally:
        COMMAND.reset(token)
        release_out()


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    # torch's allocator prefixes the C++ check that failed ("[enforce fail at ...] err
    # == 0."): the reason follows it.
    text = re.sub(r"^\[enforce fail[^\]]*\]\s*[^.]*\.\s*", "", text)
    return text.splitlines()[0] if text else type(exc).__name__


def _is_out_of_memory(exc: RuntimeError) -> bool:
    """Whether torch failed to allocate (its CPU allocator's and CUDA's messages), as a
    problem too large for the machine: a user's size, not a defect to trace."""
    import torch

    if isinstance(exc, torch.cuda.OutOfMemoryError):
        return True
    text = str(exc)
    return "can't allocate memory" in text or "out of memory" in text.lower()


def _fail(args: argparse.Namespace, message: str) -> int:
    line = " ".join(message.split())  # one line, whatever the message holds
    sys.stderr.write(f"{command_name(args)}: error: {line}\n")
    return 2


def as_flags(args: argparse.Namespace, message: str) -> str:
    """``message`` with a leading Python parameter name (``batch_size: ...``, as the library
    names what it refuses) spelled as the flag the user typed, in argparse's own words
    (``argument --batch-size: ...``). Only a flag given on this command line is named: a
    name no typed flag set (an ``--mdp`` file's own ``gamma``) stays as the library wrote
    it. Later in the message, a snake_case name of a typed flag is spelled as the flag too
    (``lbfgs runs ... without --chunk-rows``); a plain word (``steps``) is left as prose.
    """
    flags, given = getattr(args, "flags", {}), getattr(args, "given_options", ())

    def typed(name: str) -> str | None:
        return flags.get(name) if name in given else None

    def spell(match: re.Match[str]) -> str:
        return typed(match.group(0)) or match.group(0)

    head, sep, rest = message.partition(": ")
    flag = typed(head) if sep else None
    if flag is None:
        return message
    return f"argument {flag}: {re.sub(_SNAKE_CASE, spell, rest)}"


# A Python parameter's name as the library's messages write it (``chunk_rows``), as a
# word of its own: not part of a path or file name (``runs/batch_size/m.npz``).
_SNAKE_CASE = r"(?<![\w/.\\-])[a-z]+(?:_[a-z0-9]+)+(?![\w/.\\-])"


def warn(args: argparse.Namespace, message: str) -> None:
    """``message`` as one warning line on stderr, ``vrirl <cmd>: warning: <message>``: the
    run goes on, and its report is written."""
    line = " ".join(message.split())
    sys.stderr.write(f"{command_name(args)}: warning: {line}\n")


def warn_of_constant_reward(
    args: argparse.Namespace, source: str, true_r: Any, undefined: str
) -> None:
    """One line on stderr where the true reward ``true_r [S]`` of ``source`` (the flag and
    file it came from) is constant: ``undefined`` (the metrics it leaves without meaning,
    null in ``metrics.json``) are then no measurement of the fit."""
    import numpy as np

    r = np.asarray(true_r, dtype=np.float64)
    if r.size and float(r.max() - r.min()) == 0.0:
        warn(
            args,
            f"{source}: true_reward is constant ({float(r[0]):g} everywhere): {undefined} "
            "are undefined (null in metrics.json)",
        )


def warn_if_untrained(args: argparse.Namespace, metrics: dict[str, Any]) -> None:
    """One line on stderr where early stopping found the held-out loss never improving on
    the start (``stopped_early`` with ``best_step`` 0): the saved model is then the
    untrained one, which a report's numbers alone do not say. A fit too short for its
    first improvement to pass the tolerance says nothing."""
    if metrics.get("best_step") == 0 and metrics.get("stopped_early"):
        warn(
            args,
            "the held-out loss never improved on the starting point (early-stopped at step "
            f"{metrics.get('steps')}), so the model saved is the untrained one (best_step 0); "
            "a smaller --lr may help",
        )


def command_name(args: argparse.Namespace) -> str:
    """The command as its parser's own errors name it (``vrirl jigsaws evaluate``), so that
    every error of one command starts alike."""
    return getattr(args, "prog", None) or f"vrirl {args.command}"
