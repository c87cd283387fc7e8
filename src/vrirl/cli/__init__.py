"""The ``vrirl`` command line: one module per subcommand, each with ``register(subparsers)``.

Every subcommand takes ``--seed`` and ``--device``, shows progress bars on long work and
writes a report directory (JSON metrics, arrays, PNG plots) atomically. User errors print
one line and exit with status 2.
"""

from __future__ import annotations

import gc
import importlib
import sys
from collections.abc import Sequence

from vrirl.cli.common import Parser, run_command
from vrirl.interrupts import Terminated, terminate_as_interrupt

__all__ = ["console", "main"]

# Subcommand modules under vrirl.cli; each defines register(subparsers).
_COMMANDS = ("grid", "fit", "transfer", "sweep", "bench", "jigsaws")


def build_parser() -> Parser:
    """The top-level parser with every available subcommand registered."""
    from vrirl import __version__

    parser = Parser(
        prog="vrirl",
        description="Model-based IRL and RL with a VR function f = r + gamma V* (Li & Burdick).",
    )
    parser.add_argument("--version", action="version", version=f"vrirl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    for name in _COMMANDS:
        try:
            module = importlib.import_module(f"vrirl.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"vrirl.cli.{name}":
                continue  # subcommand not installed in this build
            raise
        module.register(sub)
    return parser


def _interrupted() -> int:
    """An interrupt before a subcommand runs (importing its modules, parsing): one line
    and status 130, as ``run_command`` answers one during the command."""
    sys.stderr.write("vrirl: interrupted\n")
    return 130


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``vrirl`` console script; returns the exit status."""
    try:
        args = build_parser().parse_args(argv)
    except KeyboardInterrupt:
        return _interrupted()
    return run_command(args)


def console() -> None:
    """The ``vrirl`` console script (and ``python -m vrirl``): ``main``, then exit with its
    status.

    ``gc.freeze()`` puts the objects alive once the subcommands are imported (torch's
    hundreds of thousands of functions, modules and types, which live until the process
    ends) out of the cyclic collector's reach: the collections during the command then
    walk only what the command makes (on ``vrirl grid``, 0.24-0.36 s of collection during
    the command instead of 0.60-0.67 s), and, frozen again after ``main``, the
    interpreter's exit does not walk them once more (about half a second of every
    command). Reference counting frees
    everything as before; frozen objects are only never searched for cycles.
    """
    terminate_as_interrupt()  # a SIGTERM cleans up as Ctrl-C does (status 143)
    try:
        parser = build_parser()
        gc.freeze()
        args = parser.parse_args()
    except Terminated:
        sys.stderr.write("vrirl: terminated\n")
        sys.exit(128 + 15)
    except KeyboardInterrupt:
        sys.exit(_interrupted())
    status = run_command(args)
    gc.freeze()
    sys.exit(status)


if __name__ == "__main__":  # pragma: no cover
    console()
