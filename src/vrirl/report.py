"""Atomic file output: a reader never sees a half-written report or checkpoint.

Each writer puts the bytes in a temporary file in the destination's folder, flushes it to
disk and renames it over the destination (``os.replace`` is atomic on POSIX and Windows),
so an interrupted run leaves either the old file or the new one, never a torn one.

A write that fails (a full disk, a read-only folder) raises ``WriteError`` naming the
destination, which is left as it was. Inside ``atomic_group`` the renames wait until every
file of the group is written, so a failure leaves the whole previous report in place.
A writer killed mid-file leaves its temporary (``.<name>.<random>.tmp``) behind, never the
destination; ``remove_temporaries`` clears them when no writer is live. A group's renames
are all or none: a rename that fails puts back the destinations already renamed over.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

from vrirl.interrupts import interrupts_held

__all__ = [
    "WriteError",
    "atomic_group",
    "atomic_remove",
    "atomic_savefig",
    "atomic_savez",
    "atomic_torch_save",
    "atomic_write",
    "atomic_write_json",
    "atomic_write_text",
    "remove_temporaries",
    "to_jsonable",
]

_TMP = ".tmp"
# mkstemp's names for atomic_write's temporaries: "." + the destination's name + "." + 8
# random characters + _TMP.
_TMP_NAME = re.compile(r"\..+\.[a-z0-9_]{8}\.tmp")
# (temporary, destination) pairs of the innermost open atomic_group, a None temporary for
# a destination to remove (atomic_remove); None outside a group.
_PENDING: ContextVar[list[tuple[str | None, Path]] | None] = ContextVar("_PENDING", default=None)


class WriteError(OSError):
    """A file could not be written (no space left, a read-only folder, ...).

    ``path`` is the destination, which is unchanged; ``errno`` and ``strerror`` are the
    operating system's. ``str()`` is one line: ``<path>: cannot write (<reason>)``.
    """

    def __init__(self, path: str | os.PathLike[str], cause: OSError) -> None:
        super().__init__(cause.errno, cause.strerror or str(cause) or type(cause).__name__)
        self.path = Path(path)

    def __str__(self) -> str:
        return f"{self.path}: cannot write ({self.strerror})"


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], None]) -> Path:
    """Call ``write(fh)`` on a temporary file beside ``path``, then rename it to ``path``
    (inside ``atomic_group``: when the group ends).

    Raises ``WriteError`` naming ``path`` when the folder or the file cannot be written;
    ``path`` is then unchanged and the temporary removed.
    """
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=_TMP, dir=path.parent)
        # mkstemp creates the file 0600; give the report the permissions of an ordinary file.
        os.chmod(tmp, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        pending = _PENDING.get()
        if pending is not None:
            pending.append((tmp, path))
            return path
        os.replace(tmp, path)
    except BaseException as exc:
        _unlink(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, WriteError):
            raise WriteError(path, exc) from exc
        raise
    return path


def _unlink(tmp: str | None) -> None:
    if tmp is not None:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass


def atomic_remove(path: str | os.PathLike[str]) -> None:
    """Remove the file ``path`` if it is there; inside ``atomic_group``, only once every
    file of the group is in place (a group that fails leaves it, as it leaves the rest),
    and not where the group writes ``path`` itself. A removal that fails once the group is
    in place (a folder by that name) leaves the file, and raises nothing."""
    pending = _PENDING.get()
    if pending is None:
        _unlink(str(path))
    else:
        pending.append((None, Path(path)))


@contextmanager
def atomic_group() -> Iterator[None]:
    """Write several files as one: each ``atomic_write`` inside the block writes its
    temporary, and the renames happen, in order, when the block ends without error.

    A failure inside the block (``WriteError``, or any other) removes the temporaries, so
    the previous version of every file stays. A group inside a group joins the outer one.
    """
    if _PENDING.get() is not None:
        yield
        return
    pending: list[tuple[str | None, Path]] = []
    token = _PENDING.set(pending)
    try:
        yield
    except BaseException:
        for tmp, _ in pending:
            _unlink(tmp)
        raise
    finally:
        _PENDING.reset(token)
    # Every rename made, or all undone: never a report of two runs' files.
    with interrupts_held():
        _commit(pending)


def _commit(pending: list[tuple[str | None, Path]]) -> None:
    """Rename each temporary over its destination, all or none: each destination's previous
    version is kept (a hard link beside it) until every rename has succeeded; a rename that
    fails (the destination is a directory, say) puts the earlier ones back. The removals
    come after every rename has succeeded."""
    done: list[tuple[Path, str | None]] = []
    for i, (tmp, path) in enumerate(pending):
        if tmp is None:
            continue  # a removal: below, once the group's files are all in place
        previous = None
        try:
            previous = _keep_previous(path)
            os.replace(tmp, path)
        except OSError as exc:
            _unlink(previous)
            for later, _ in pending[i:]:
                _unlink(later)
            for done_path, kept in reversed(done):
                if kept is None:
                    _unlink(str(done_path))  # it did not exist before the group
                else:
                    os.replace(kept, done_path)
            raise WriteError(path, exc) from exc
        done.append((path, previous))
    for _, kept in done:
        _unlink(kept)
    written = {path for path, _ in done}
    for tmp, path in pending:
        if tmp is None and path not in written:  # a file the group wrote anew stays
            try:
                if path.is_file() or path.is_symlink():
                    os.unlink(path)
            except OSError:
                pass  # the group is in place; a file left over is no reason to fail it


def _keep_previous(path: Path) -> str | None:
    """A second name (a temporary's, so ``remove_temporaries`` knows it) for the file at
    ``path``, or None when there is none: a hard link, else a copy."""
    if not path.is_file():
        return None
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=_TMP, dir=path.parent)
    os.close(fd)
    os.unlink(name)
    try:
        os.link(path, name)
    except OSError:  # a filesystem without hard links
        shutil.copy2(path, name)
    return name


def remove_temporaries(
    directory: str | os.PathLike[str], other_runs: str | None = None
) -> list[Path]:
    """Delete the temporaries that killed writers left under ``directory``; return them.

    Only for a folder no live process is writing to (the command line holds its lock).
    A subfolder holding a file named ``other_runs`` (another run's lock file) is another
    run's folder, perhaps live: it and what lies below it are left alone.
    """
    removed = []
    for folder, subfolders, files in os.walk(directory):
        if other_runs is not None:
            subfolders[:] = [
                d for d in subfolders if not os.path.lexists(Path(folder, d, other_runs))
            ]
        for name in files:
            tmp = Path(folder, name)
            if _TMP_NAME.fullmatch(name) and tmp.is_file() and not tmp.is_symlink():
                _unlink(str(tmp))
                removed.append(tmp)
    return removed


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def to_jsonable(obj: Any) -> Any:
    """Numbers, arrays and tensors to plain JSON types; NaN/inf become None."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if hasattr(obj, "detach"):  # torch tensor
        obj = obj.detach().cpu().numpy()
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) atomically."""
    return atomic_write(path, lambda fh: fh.write(text.encode("utf-8")))


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as indented JSON atomically (see ``to_jsonable``)."""
    return atomic_write_text(path, json.dumps(to_jsonable(obj), indent=2) + "\n")


def atomic_savez(path: str | os.PathLike[str], **arrays: Any) -> Path:
    """``np.savez_compressed`` atomically; tensors are converted to numpy."""
    conv = {
        k: (v.detach().cpu().numpy() if hasattr(v, "detach") else np.asarray(v))
        for k, v in arrays.items()
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **conv)
    return atomic_write(path, lambda fh: fh.write(buf.getvalue()))


def png_bytes(fig: Any, dpi: int = 120) -> bytes:
    """A matplotlib Figure as PNG bytes (what ``atomic_savefig`` writes)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return buf.getvalue()


def atomic_savefig(path: str | os.PathLike[str], fig: Any, dpi: int = 120) -> Path:
    """Save a matplotlib Figure as PNG atomically."""
    data = png_bytes(fig, dpi)
    return atomic_write(path, lambda fh: fh.write(data))


def atomic_torch_save(obj: Any, path: str | os.PathLike[str]) -> Path:
    """``torch.save`` atomically."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return atomic_write(path, lambda fh: fh.write(buf.getvalue()))
