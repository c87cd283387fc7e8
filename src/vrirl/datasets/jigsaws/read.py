"""Reading the release's files (``load_jigsaws``): meta files, kinematics and
transcriptions, with the rules for irregular files that ``vrirl.datasets.jigsaws`` lists."""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vrirl.datasets.jigsaws.format import (
    _FRAME_RE,
    _GESTURE_RE,
    _LINE_END_RE,
    _NOT_NUMERIC_RE,
    _NUMBER_RE,
    _TRIAL_RE,
    GRS_ITEM_RANGE,
    GRS_RANGE,
    MAX_ABS_KINEMATICS,
    N_COLUMNS,
    N_GESTURES,
    N_GRS_ITEMS,
    SKILLS,
    TASKS,
    ClippedSegment,
    JigsawsDataset,
    JigsawsFormatError,
    JigsawsWarning,
    SkippedFile,
    Trial,
    _check_task,
    meta_file,
    parse_trial_name,
)


def _shown(text: str, limit: int = 60) -> str:
    """``repr(text)``, cut to about ``limit`` characters: a message quotes the offending
    field or line, which in a damaged file can be megabytes long."""
    return repr(text) if len(text) <= limit else repr(text[:limit]) + f"... ({len(text)} chars)"


def _read_lines(path: Path) -> list[str]:
    """The lines of a text file: UTF-8 with or without a byte-order mark (as Windows
    editors write it), undecodable bytes replaced, split at LF, CRLF or CR only."""
    text = path.read_text(encoding="utf-8-sig", errors="replace")
    lines = _LINE_END_RE.split(text)
    if lines and lines[-1] == "":
        lines.pop()  # the final line end ends the last line; it does not start another
    return lines


def _task_list(tasks: str | Iterable[str]) -> tuple[str, ...]:
    if isinstance(tasks, str):
        return TASKS if tasks == "all" else (_check_task(tasks),)
    out = tuple(dict.fromkeys(tasks))  # a task named twice is loaded once
    for t in out:
        _check_task(t)
    return out


class _Problem(Exception):
    """Internal: a format problem at ``line`` (or the whole file when None)."""

    def __init__(self, line: int | None, reason: str) -> None:
        super().__init__(reason)
        self.line = line
        self.reason = reason


class _Reporter:
    """Collects skipped files, or raises at the first one in strict mode; and the kinematics
    files no meta file lists (``unlisted``) and the clipped transcription segments
    (``clipped``), which are no problem of the data."""

    def __init__(self, strict: bool) -> None:
        self.strict = strict
        self.skipped: list[SkippedFile] = []
        self.unlisted: list[Path] = []
        self.clipped: list[ClippedSegment] = []

    def __call__(self, path: Path, line: int | None, reason: str, then: str = "") -> None:
        """Report ``reason`` at ``path`` (and ``line``); ``then``: what loading does about
        it, told only where loading goes on (not in strict mode)."""
        if self.strict:
            raise JigsawsFormatError(path, line, reason)
        entry = SkippedFile(path, line, f"{reason}; {then}" if then else reason)
        # stacklevel: warn -> _Reporter.__call__ -> _load_task -> load_jigsaws -> caller.
        warnings.warn(str(entry), JigsawsWarning, stacklevel=4)
        self.skipped.append(entry)


@dataclass(frozen=True)
class _MetaEntry:
    line: int
    skill: str
    grs: float
    items: tuple[float, ...]


def _meta_problem(parts: list[str], task: str, entries: dict[str, _MetaEntry]) -> str | None:
    """Why a split meta line is malformed, or None when it is a valid entry (a line equal to
    its trial's earlier entry included: ``_read_meta`` reports it as a repeat)."""
    name = parts[0]
    try:
        name_task = parse_trial_name(name)[0]
    except ValueError:
        name_task = None
    if name_task != task:
        return f"first field {_shown(name)} is not a {task} trial name"
    if len(parts) != 3 + N_GRS_ITEMS:
        return (
            f"expected {3 + N_GRS_ITEMS} fields (trial, skill, GRS, {N_GRS_ITEMS} GRS items),"
            f" got {len(parts)}"
        )
    if parts[1] not in SKILLS:
        return f"skill must be one of {', '.join(SKILLS)}, got {_shown(parts[1])}"
    for tok in parts[2:]:
        if not _number(tok):
            return f"score {_shown(tok)} is not a finite number"
    low, high = GRS_RANGE
    if not low <= float(parts[2]) <= high:
        return f"GRS {_shown(parts[2])} is outside its scale ({low:g} to {high:g})"
    low, high = GRS_ITEM_RANGE
    for k, tok in enumerate(parts[3:], start=1):
        if not low <= float(tok) <= high:
            return f"GRS item {k} {_shown(tok)} is outside its scale ({low:g} to {high:g})"
    return None


def _number(tok: str) -> bool:
    """True when ``tok`` is a finite number written as ``_NUMBER_RE`` reads it."""
    return _NUMBER_RE.fullmatch(tok) is not None and bool(np.isfinite(float(tok)))


def _read_meta(
    path: Path, task: str, report: _Reporter
) -> tuple[dict[str, _MetaEntry], dict[str, int]]:
    """Valid entries by trial name, and the line of each malformed entry whose name is readable."""
    entries: dict[str, _MetaEntry] = {}
    bad: dict[str, int] = {}
    for i, line in enumerate(_read_lines(path), start=1):
        parts = line.split()
        if not parts:
            continue  # blank lines occur in the distributed files
        name = parts[0]
        reason = _meta_problem(parts, task, entries)
        entry = None
        if reason is None:
            scores = [float(x) for x in parts[2:]]
            entry = _MetaEntry(i, parts[1], scores[0], tuple(scores[1:]))
        if entry is not None and (name in entries or name in bad):
            first = entries.get(name)
            line_1 = first.line if first is not None else bad[name]
            if first is not None and (first.skill, first.grs, first.items) == (
                entry.skill,
                entry.grs,
                entry.items,
            ):  # a repeat of the same entry: reported, the entry kept
                report(path, i, f"repeated entry for {name} (first at line {line_1})")
                continue
            # Two entries that disagree: neither can be trusted.
            entries.pop(name, None)
            bad.setdefault(name, line_1)
            reason = f"entry for {name} disagrees with line {line_1}"
        if reason is not None:
            if _TRIAL_RE.fullmatch(name) and name not in entries:
                bad.setdefault(name, i)
            report(path, i, reason)
            continue
        assert entry is not None
        entries[name] = entry
    return entries, bad


def _read_kinematics(path: Path) -> np.ndarray:
    """``float64 [T, 76]`` from one kinematics file; raises ``_Problem`` on any irregularity."""
    lines = _read_lines(path)
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise _Problem(None, "empty file")
    tokens: list[str] = []
    for i, line in enumerate(lines, start=1):
        parts = line.split()
        if len(parts) != N_COLUMNS:
            reason = f"expected {N_COLUMNS} columns, got {len(parts)}"
            if i == len(lines) and 0 < len(parts) < N_COLUMNS:
                reason += " (truncated final row)"
            raise _Problem(i, reason)
        tokens.extend(parts)
    try:
        # One vectorised conversion; the slow per-token search below only runs on failure.
        values = np.array(tokens, dtype=np.float64)
    except ValueError as exc:
        for k, tok in enumerate(tokens):
            try:
                np.float64(tok)
            except ValueError:
                raise _Problem(
                    k // N_COLUMNS + 1,
                    f"non-numeric value {_shown(tok)} in column {k % N_COLUMNS + 1}",
                ) from None
        # numpy refused the whole but no token alone: still the file's fault, not a crash.
        raise _Problem(None, f"non-numeric values ({exc})") from None  # pragma: no cover
    finite = np.isfinite(values)
    if not finite.all():
        k = int(np.flatnonzero(~finite)[0])
        raise _Problem(
            k // N_COLUMNS + 1,
            f"non-finite value {_shown(tokens[k])} in column {k % N_COLUMNS + 1}",
        )
    huge = np.abs(values) > MAX_ABS_KINEMATICS
    if huge.any():
        k = int(np.flatnonzero(huge)[0])
        raise _Problem(
            k // N_COLUMNS + 1,
            f"value {_shown(tokens[k])} in column {k % N_COLUMNS + 1} is past "
            f"{MAX_ABS_KINEMATICS:g} in magnitude",
        )
    if _NOT_NUMERIC_RE.search("".join(tokens)):  # numpy reads "1_000" and "١٢" too
        k = next(k for k, tok in enumerate(tokens) if _NUMBER_RE.fullmatch(tok) is None)
        raise _Problem(
            k // N_COLUMNS + 1,
            f"non-numeric value {_shown(tokens[k])} in column {k % N_COLUMNS + 1}",
        )
    return values.reshape(-1, N_COLUMNS)


def _read_transcription(path: Path, n_frames: int) -> tuple[np.ndarray, list[ClippedSegment]]:
    """``int64 [n_frames]`` gesture labels (0 = unlabelled) and the segments clipped to the
    last frame (one that starts within the frames and ends past them); raises
    ``_Problem``."""
    labels = np.zeros(n_frames, dtype=np.int64)
    clipped: list[ClippedSegment] = []
    n_segments = 0
    for i, line in enumerate(_read_lines(path), 1):
        parts = line.split()
        if not parts:
            continue
        g = _GESTURE_RE.fullmatch(parts[-1]) if len(parts) == 3 else None
        frames = g is not None and all(_FRAME_RE.fullmatch(p) for p in parts[:2])
        if g is None or not frames:
            raise _Problem(i, f"expected 'start end G<k>', got {_shown(line.strip())}")
        start, end, k = int(parts[0]), int(parts[1]), int(g[1])
        if not 1 <= k <= N_GESTURES:
            raise _Problem(i, f"gesture {_shown(parts[-1])} is not one of G1-G{N_GESTURES}")
        if start > end:
            raise _Problem(i, f"segment {start}-{end} is reversed (its start is after its end)")
        if not 1 <= start <= n_frames:
            raise _Problem(i, f"segment {start}-{end} is outside frames 1-{n_frames}")
        if end > n_frames:  # annotated a little past the recording: the frames that exist
            clipped.append(ClippedSegment(path, i, start, end, n_frames))
        if labels[start - 1 : end].any():
            raise _Problem(i, f"segment {start}-{end} overlaps an earlier segment")
        labels[start - 1 : end] = k
        n_segments += 1
    if n_segments == 0:
        raise _Problem(None, "empty file")
    return labels, clipped


def _require_folder(path: Path, role: str) -> None:
    """Raise ``FileNotFoundError`` unless ``path`` is a folder, in one line naming ``path``,
    what is there instead (nothing, a file) and ``role``, what the release layout keeps
    there: the loader is called from scripts and CLIs alike, so it cannot name the flag
    that gave the path, but it can say what was expected at it."""
    if path.is_dir():
        return
    if path.is_file():
        found = f"{path} is a file, not a folder"
    elif path.exists():
        found = f"{path} is not a folder"
    else:
        found = f"no folder {path}"
    raise FileNotFoundError(f"{found} ({role})")


_ROOT_ROLE = "the JIGSAWS root, which holds one folder per task"
_TASK_ROLE = "the task's folder in the JIGSAWS release layout"
_KINEMATICS_ROLE = "the task's kinematics files in the JIGSAWS release layout"


def _load_task(root: Path, task: str, report: _Reporter, unrated: bool = False) -> list[Trial]:
    task_dir = root / task
    _require_folder(task_dir, _TASK_ROLE)
    kin_dir = task_dir / "kinematics" / "AllGestures"
    _require_folder(kin_dir, _KINEMATICS_ROLE)
    meta_path = task_dir / meta_file(task)
    if unrated and not meta_path.exists():
        meta, bad_meta = {}, {}  # new recordings, none rated
    elif not meta_path.is_file():
        what = "is not a file" if meta_path.exists() else "not found"
        raise FileNotFoundError(f"JIGSAWS meta file {what}: {meta_path}")
    else:
        meta, bad_meta = _read_meta(meta_path, task, report)
        if not unrated and not any(line.strip() for line in _read_lines(meta_path)):
            # Named as an empty kinematics file is: else every trial is merely unlisted
            # and the task loads nothing with no file to blame.
            report(meta_path, None, "empty file", f"it lists no {task} trial, so none loads")
    trials: list[Trial] = []
    seen: set[str] = set()
    # The dataset's names are case-exact; a name that differs only in case is named as such.
    listed = {n.casefold(): n for n in (*meta, *bad_meta)}
    miscased: dict[str, str] = {}
    for path in sorted(p for p in kin_dir.iterdir() if p.suffix.lower() == ".txt"):
        name = path.stem
        try:
            name_task, subject, number = parse_trial_name(name)
        except ValueError:
            name_task = None
        if name_task != task or path.suffix != ".txt":
            reason = f"file name is not of the form {task}_<Subject><3-digit trial>.txt"
            if name.casefold() in listed:
                reason += f" (its case differs from {listed[name.casefold()]}.txt)"
                miscased[name.casefold()] = path.name
            report(path, None, reason)
            continue
        seen.add(name)
        entry = meta.get(name)
        if entry is None and name not in bad_meta and not unrated:
            report.unlisted.append(path)  # not a trial of the dataset (module docstring)
            continue
        if entry is None and name in bad_meta:
            reason = f"its entry in {meta_path.name} (line {bad_meta[name]}) is malformed"
            report(path, None, reason)
            continue
        try:
            kin = _read_kinematics(path)
        except _Problem as p:
            if entry is None and p.reason == "empty file":
                # Unrated: the release's empty dropped recording is no trial, and no error
                # (nor under strict), as it was without unrated=True.
                report.unlisted.append(path)
            elif entry is None:  # a recording to score that cannot be read: said, not hidden
                report(path, p.line, p.reason, "recording not scored")
            else:
                report(path, p.line, p.reason)
            continue
        gestures = np.zeros(kin.shape[0], dtype=np.int64)
        transcribed = False
        t_path = task_dir / "transcriptions" / path.name
        if t_path.is_file():
            try:
                gestures, clipped = _read_transcription(t_path, kin.shape[0])
                transcribed = True
                report.clipped += clipped
            except _Problem as p:
                report(t_path, p.line, p.reason, "trial loaded with every frame unlabelled")
        elif t_path.exists():  # a folder where the file would be: named, not taken as none
            report(t_path, None, "not a file", "trial loaded with every frame unlabelled")
        trials.append(
            Trial(
                name=name,
                task=task,
                subject=subject,
                trial=number,
                skill=None if entry is None else entry.skill,
                grs=math.nan if entry is None else entry.grs,
                grs_items=(math.nan,) * N_GRS_ITEMS if entry is None else entry.items,
                kinematics=kin,
                gestures=gestures,
                transcribed=transcribed,
            )
        )
    for name, entry in meta.items():
        if name not in seen:
            reason = (
                f"listed in {meta_path.name} line {entry.line} but the kinematics file is missing"
            )
            if name.casefold() in miscased:
                reason += f" ({miscased[name.casefold()]} differs in case)"
            report(kin_dir / f"{name}.txt", None, reason)
    return trials


def load_jigsaws(
    root: str | Path,
    tasks: str | Iterable[str] = "all",
    strict: bool = False,
    unrated: bool = False,
) -> JigsawsDataset:
    """Load JIGSAWS trials from ``root`` (the folder holding the task folders).

    ``tasks`` is ``"all"``, one task name or several. In the default mode irregular files are
    skipped with a ``JigsawsWarning`` and listed in ``skipped``; ``strict=True`` raises
    ``JigsawsFormatError`` instead (see the module docstring for the rules). Kinematics
    files that the meta file does not list are no trials and no error: ``unlisted``. With
    ``unrated=True`` (scoring new recordings: ``vrirl jigsaws score``) they are trials
    with ``skill`` None and NaN GRS instead, and a task folder needs no meta file.
    Trials come out per task in ``tasks`` order, sorted by name within a task.
    """
    root = Path(root)
    _require_folder(root, _ROOT_ROLE)
    report = _Reporter(strict)
    trials: list[Trial] = []
    for task in _task_list(tasks):
        trials.extend(_load_task(root, task, report, unrated))
    return JigsawsDataset(
        root, trials, skipped=report.skipped, unlisted=report.unlisted, clipped=report.clipped
    )
