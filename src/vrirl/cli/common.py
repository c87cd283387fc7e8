"""Shared pieces of the ``vrirl`` subcommands: argument types, errors, progress, output."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = [
    "CliError",
    "Parser",
    "Progress",
    "add_common",
    "default_out",
    "finite_float",
    "fraction",
    "int_tuple",
    "nonnegative_int",
    "positive_float",
    "positive_int",
    "print_table",
    "probability",
    "set_threads",
]


class CliError(Exception):
    """A user error: printed as one line ``vrirl <cmd>: error: <message>``, exit status 2."""


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are a single line and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def _typed(name: str, check: Callable[[str], Any]) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            return check(text)
        except (ValueError, TypeError) as exc:
            raise argparse.ArgumentTypeError(f"{exc}, got {text!r}") from None

    parse.__name__ = name
    return parse


def _positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise ValueError("expected a positive integer")
    return value


def _nonnegative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise ValueError("expected a non-negative integer")
    return value


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError("expected a finite number")
    return value


def _positive_float(text: str) -> float:
    value = _finite(text)
    if value <= 0:
        raise ValueError("expected a finite positive number")
    return value


def _fraction(text: str) -> float:
    value = _finite(text)
    if not 0 <= value < 1:
        raise ValueError("expected a number in [0, 1)")
    return value


def _int_tuple(text: str) -> tuple[int, ...]:
    text = text.strip()
    if text in ("", "none", "linear", "()"):
        return ()
    values = tuple(int(t) for t in text.replace(" ", "").split(","))
    if any(v <= 0 for v in values):
        raise ValueError("expected comma-separated positive widths (or 'linear')")
    return values


positive_int = _typed("positive integer", _positive_int)
nonnegative_int = _typed("non-negative integer", _nonnegative_int)
finite_float = _typed("finite number", _finite)
positive_float = _typed("positive number", _positive_float)
fraction = _typed("fraction", _fraction)
probability = fraction
int_tuple = _typed("widths", _int_tuple)


def add_common(parser: argparse.ArgumentParser, out_name: str) -> None:
    """Add ``--seed``, ``--device``, ``--out``, ``--threads`` and ``--quiet``."""
    parser.add_argument("--seed", type=nonnegative_int, default=0, help="random seed (default 0)")
    parser.add_argument(
        "--device",
        choices=("auto", "cpu", "cuda"),
        default="auto",
        help="where tensors live: auto = CUDA when present (default auto)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"report directory (default runs/{out_name}-<date>-<time>)",
    )
    parser.add_argument(
        "--threads",
        type=positive_int,
        default=None,
        help="CPU threads for torch (default: torch's own choice)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars or tables")
    parser.set_defaults(out_name=out_name)


def default_out(args: argparse.Namespace) -> Path:
    """``args.out`` or a fresh ``runs/<name>-<timestamp>`` directory."""
    if args.out is not None:
        return Path(args.out)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{args.out_name}-{stamp}"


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
    """Print ``name  value`` rows aligned (numbers to 4 significant digits)."""
    if quiet:
        return
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        text = f"{value:.4g}" if isinstance(value, float) else str(value)
        print(f"{name.ljust(width)}  {text}")


def check_writable(path: Path) -> None:
    """Fail early, as a user error, when the report directory cannot be created."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"--out {path}: cannot create directory ({exc.strerror})") from None
    if not os.access(path, os.W_OK):
        raise CliError(f"--out {path}: directory is not writable")


def write_report(
    out: Path,
    metrics: dict[str, Any],
    arrays: dict[str, Any] | None = None,
    figures: dict[str, Any] | None = None,
    history: list[dict[str, Any]] | None = None,
) -> None:
    """Write ``metrics.json``, ``arrays.npz``, ``history.json`` and ``<name>.png`` atomically.

    The figures and arrays go first and ``metrics.json`` last, so a report whose metrics
    exist is complete.
    """
    from vrirl.report import atomic_savefig, atomic_savez, atomic_write_json

    out.mkdir(parents=True, exist_ok=True)
    if arrays:
        atomic_savez(out / "arrays.npz", **arrays)
    for name, fig in (figures or {}).items():
        atomic_savefig(out / f"{name}.png", fig)
    if history is not None:
        atomic_write_json(out / "history.json", history)
    atomic_write_json(out / "metrics.json", metrics)
