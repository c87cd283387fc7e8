"""Reader and writer for the JIGSAWS surgical-skill dataset, in the layout it is distributed in.

Layout under ``root``::

    <Task>/kinematics/AllGestures/<Task>_<Subject><Trial>.txt   76 columns, one row per frame
    <Task>/meta_file_<Task>.txt                                  trial, skill, GRS, 6 GRS items
    <Task>/transcriptions/<Task>_<Subject><Trial>.txt            "start end G<k>", 1-based
    Experimental_setup/<Task>/{Balanced,unBalanced}/<Setup>/{SuperTrialOut,UserOut}/
        <k>_Out/itr_1/{Train,Test}.txt                           optional cross-validation folds

Kinematics rows are sampled at ``FRAME_RATE`` = 30 Hz and hold four manipulators in the order
``MANIPULATORS`` (MTML, MTMR, PSML, PSMR), 19 columns each: position xyz (m), rotation matrix
(9, row-major), linear velocity (m/s), angular velocity (rad/s) and gripper angle (rad).
``columns`` turns manipulator and field names into column indices.

API:

- ``load_jigsaws(root, tasks="all", strict=False, unrated=False) -> JigsawsDataset`` with
  ``trials``
  (``Trial``: kinematics ``float64 [T, 76]``, per-frame gesture labels ``int [T]``, skill, GRS)
  and ``skipped`` (``SkippedFile``: path, line or None, reason).
- ``folds(root_or_dataset, task, scheme="SuperTrialOut") -> list[Fold]`` and
  ``folds_from_names(names, scheme)``.
- ``write_jigsaws(root, trials, experimental_setup=True)`` writes the same layout back.

Rules for irregular files: what edited copies, partial downloads and other recorders'
exports bring. The release itself is regular in its rows, fields, meta lines and
transcriptions; its irregularities are kinematics files without a meta entry (17 of 120,
one of them empty) and a setup fold that tests no trial. In the default mode the
offending file is skipped, a ``JigsawsWarning`` is issued and a ``SkippedFile`` is appended to
``JigsawsDataset.skipped``; with ``strict=True`` the first one raises ``JigsawsFormatError``
whose message names the file and line, e.g. ``Knot_Tying_B001.txt line 812: expected 76
columns, got 40``. Nothing is dropped without one of the two.

- Every text file is read as UTF-8, with or without a byte-order mark (undecodable bytes
  become U+FFFD, so a field holding one is non-numeric); lines end in LF, CRLF or CR, and
  the line numbers in messages count those, as an editor does.
- Kinematics file that is empty (or only blank lines): skipped, ``"empty file"``.
- Kinematics row with a column count other than 76: the whole file is skipped. A short final
  row means the file was truncated; its rows are not trusted either, because a cut file can
  also be out of step with its transcription, so the trial is skipped rather than shortened.
  Trailing blank lines are allowed; a blank line between rows is a row with 0 columns.
- Non-numeric or non-finite (nan, inf) field, or one past ``MAX_ABS_KINEMATICS`` (10⁶) in
  magnitude: the whole file is skipped, naming the column.
  A number is ASCII digits with an optional sign, point and exponent (Python's ``float``
  also reads ``1_000`` and other scripts' digits; the files never hold them).
- Kinematics file with no meta entry at all: not a trial of the dataset. The meta file is
  the list of the usable trials: the distributed release holds 40 kinematics files per
  task where its meta files list 39, 36 and 28 (the rest are dropped recordings, one of
  them an empty file), so such a file is neither read, warned about nor refused under
  ``strict``; it is listed in ``JigsawsDataset.unlisted``. With ``unrated=True`` (new
  recordings to score) such a file is a trial: one that cannot be read is reported,
  ``"recording not scored"``, and an empty one stays unlisted.
- Kinematics file whose meta entry is malformed: skipped, since skill and GRS are unknown.
- Malformed meta line (field count other than 9, unknown skill, non-numeric score, a GRS
  outside 6-30 or an item outside 1-5, a second entry for a trial that disagrees with its
  first): the line is reported against
  the meta file; its trial then has no meta entry. A repeat of the same entry is reported
  and the entry kept.
  Blank lines are ignored. Fields are split on whitespace, so runs of tabs are fine.
- Meta file that is empty (or only blank lines): reported, ``"empty file"``, as an empty
  kinematics file is; it lists no trial, so none of its task loads. (Not with
  ``unrated=True``, where a task needs no meta file.)
- Meta entry whose kinematics file does not exist: reported against the missing path.
- Transcription segment that starts within the kinematics' frames but ends past the last
  one (annotations a few frames longer than the recording): the segment is clipped to the
  last frame and listed in ``JigsawsDataset.clipped`` (``ClippedSegment``); no frame that
  exists loses its label, so it is neither warned about nor refused under ``strict``.
- Transcription that is malformed, overlapping, reversed (a start after its end), names a
  gesture outside G1-G15, or starts past the last frame: the transcription file is
  reported and the trial still loads, with every frame unlabelled and
  ``Trial.transcribed`` False. A missing transcription (some trials have none) is not an
  error: the trial loads unlabelled with ``transcribed`` False and nothing is reported.
- Missing root, task folder, kinematics folder or meta file, or a file where one of the
  folders should be: ``FileNotFoundError``, whose one line names the path and what the
  release layout keeps there.
"""

from __future__ import annotations

import hashlib
import math
import re
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import IO

import numpy as np

from vrirl.report import atomic_group, atomic_write, atomic_write_text

__all__ = [
    "FIELDS",
    "FRAME_RATE",
    "MANIPULATORS",
    "N_COLUMNS",
    "SCHEMES",
    "SKILLS",
    "SKILL_BY_SUBJECT",
    "SUBJECTS",
    "TASKS",
    "ClippedSegment",
    "Fold",
    "JigsawsDataset",
    "JigsawsFormatError",
    "JigsawsWarning",
    "SkippedFile",
    "Trial",
    "columns",
    "folds",
    "folds_from_names",
    "load_jigsaws",
    "meta_file",
    "parse_trial_name",
    "write_jigsaws",
]

TASKS: tuple[str, ...] = ("Knot_Tying", "Needle_Passing", "Suturing")
MANIPULATORS: tuple[str, ...] = ("MTML", "MTMR", "PSML", "PSMR")
FIELDS: dict[str, slice] = {
    "pos": slice(0, 3),
    "rot": slice(3, 12),
    "vel": slice(12, 15),
    "ang_vel": slice(15, 18),
    "gripper": slice(18, 19),
}
COLUMNS_PER_MANIPULATOR = 19
N_COLUMNS = COLUMNS_PER_MANIPULATOR * len(MANIPULATORS)
FRAME_RATE = 30.0
SUBJECTS: tuple[str, ...] = ("B", "C", "D", "E", "F", "G", "H", "I")
SKILLS: tuple[str, ...] = ("N", "I", "E")
# The usual grouping by hours of robotic surgery; the meta files carry each trial's own
# self-reported level, which is what ``Trial.skill`` holds.
SKILL_BY_SUBJECT: dict[str, str] = {
    "D": "E",
    "E": "E",
    "C": "I",
    "F": "I",
    "B": "N",
    "G": "N",
    "H": "N",
    "I": "N",
}
SCHEMES: tuple[str, ...] = ("SuperTrialOut", "UserOut")
N_GRS_ITEMS = 6
GRS_ITEM_RANGE = (1.0, 5.0)
"""The scale of each of the six GRS items (modified OSATS: 1 to 5)."""
GRS_RANGE = (N_GRS_ITEMS * GRS_ITEM_RANGE[0], N_GRS_ITEMS * GRS_ITEM_RANGE[1])
"""The GRS total's scale, 6 to 30: the items' sum."""
MAX_ABS_KINEMATICS = 1e6
"""The largest magnitude a kinematics field may hold. The fields are positions (m),
rotation-matrix entries, velocities (m/s, rad/s) and gripper angles (rad): a value past
this is a corrupt file, and its square (a speed) would overflow the state features."""
N_GESTURES = 15
"""The dataset's gesture vocabulary is G1 to G15."""

# ASCII digits only: \d also matches other scripts' digits (and str.isdigit superscripts,
# which int() refuses); bounded lengths keep int() under Python's 4300-digit limit.
_TRIAL_RE = re.compile(
    r"(?P<task>Knot_Tying|Needle_Passing|Suturing)_(?P<subject>[A-Z])(?P<trial>[0-9]{3})"
)
_SEGMENT_RE = re.compile(r"(?P<trial>.+)_(?P<start>[0-9]+)_(?P<end>[0-9]+)(?:\.txt)?")
_GESTURE_RE = re.compile(r"G([0-9]{1,9})")
_FRAME_RE = re.compile(r"[0-9]{1,18}")
_FOLD_RE = re.compile(r"([0-9]{1,9})_Out")
# A decimal number as the dataset writes them: ASCII digits, optional sign, point and
# exponent (float() also takes "1_000", "١٢" and other scripts' digits, and "nan"), and a
# character no such number holds (the quick test over a whole kinematics file).
_NUMBER_RE = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_NOT_NUMERIC_RE = re.compile(r"[^0-9+\-.eE]")
# Line ends as an editor counts them, so that "line k" in a message is the editor's line k
# (str.splitlines also breaks at form feeds, \x1c-\x1e, \x85 and U+2028/2029).
_LINE_END_RE = re.compile(r"\r\n|\r|\n")
# Preferred experimental setup when several are present: the one every setup folder has.
_PREFERRED_SETUP = ("Balanced", "GestureClassification")
# Nine significant digits round-trip any float32 exactly and keep rotations orthonormal to ~1e-8.
_FLOAT_FMT = "%.8e"


class JigsawsWarning(UserWarning):
    """Issued once per file that ``load_jigsaws`` skips in its default (non-strict) mode."""


class JigsawsFormatError(ValueError):
    """A JIGSAWS file breaks the format; ``path``, ``line`` (1-based or None) and ``reason``."""

    def __init__(self, path: str | Path, line: int | None, reason: str) -> None:
        self.path = Path(path)
        self.line = line
        self.reason = reason
        super().__init__(_location(self.path, line) + ": " + reason)


def _location(path: Path, line: int | None) -> str:
    return f"{path}" if line is None else f"{path} line {line}"


@dataclass(frozen=True)
class SkippedFile:
    """A file left out of a loaded dataset: its ``path``, the 1-based ``line`` (None when the
    problem is the whole file) and a human-readable ``reason``."""

    path: Path
    line: int | None
    reason: str

    def __str__(self) -> str:
        return _location(self.path, self.line) + ": " + self.reason

    def as_dict(self) -> dict[str, str | int | None]:
        """``{"path", "line", "reason"}``, JSON-ready (the reports' ``skipped`` rows)."""
        return {"path": str(self.path), "line": self.line, "reason": self.reason}


@dataclass(frozen=True)
class ClippedSegment:
    """A transcription segment ``start``-``end`` (1-based, inclusive) at ``line`` of
    ``path`` that ran past its recording's last frame ``n_frames``: loaded as
    ``start``-``n_frames``."""

    path: Path
    line: int
    start: int
    end: int
    n_frames: int

    def __str__(self) -> str:
        return (
            f"{_location(self.path, self.line)}: segment {self.start}-{self.end} clipped to "
            f"the last frame, {self.n_frames}"
        )

    def as_dict(self) -> dict[str, str | int]:
        """``{"path", "line", "start", "end", "n_frames"}``, JSON-ready."""
        return {"path": str(self.path), "line": self.line, "start": self.start,
                "end": self.end, "n_frames": self.n_frames}  # fmt: skip


def parse_trial_name(name: str) -> tuple[str, str, int]:
    """``"Knot_Tying_B001"`` -> ``("Knot_Tying", "B", 1)``; ``ValueError`` if not of that form."""
    m = _TRIAL_RE.fullmatch(name)
    if m is None:
        raise ValueError(f"not a JIGSAWS trial name (<Task>_<Subject><3-digit trial>): {name!r}")
    return m["task"], m["subject"], int(m["trial"])


def columns(
    manipulators: str | Sequence[str] = ("PSML", "PSMR"),
    fields: str | Sequence[str] = tuple(FIELDS),
) -> np.ndarray:
    """Indices into the 76 kinematics columns, manipulator-major then in ``fields`` order.

    ``manipulators`` are names from ``MANIPULATORS``, ``fields`` names from ``FIELDS``; the
    defaults give the 38 slave-arm (PSML, PSMR) columns 38..75. Returns ``int64 [n]``.
    """
    manipulators = (manipulators,) if isinstance(manipulators, str) else tuple(manipulators)
    fields = (fields,) if isinstance(fields, str) else tuple(fields)
    out: list[int] = []
    for m in manipulators:
        if m not in MANIPULATORS:
            raise ValueError(f"manipulator: expected one of {MANIPULATORS}, got {m!r}")
        base = MANIPULATORS.index(m) * COLUMNS_PER_MANIPULATOR
        for f in fields:
            if f not in FIELDS:
                raise ValueError(f"field: expected one of {tuple(FIELDS)}, got {f!r}")
            s = FIELDS[f]
            out.extend(range(base + s.start, base + s.stop))
    return np.asarray(out, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class Trial:
    """One JIGSAWS trial.

    ``name`` is ``f"{task}_{subject}{trial:03d}"``; ``skill`` is ``'N'``, ``'I'`` or ``'E'``,
    or None for an unrated recording (one the meta file does not list, loaded to be scored:
    ``load_jigsaws(..., unrated=True)``; its GRS and items are then NaN);
    ``grs`` the global rating score total and ``grs_items`` its six sub-scores.
    ``kinematics`` is ``float64 [T, 76]`` at 30 Hz (see ``columns``; metres, m/s, rad/s, rad);
    ``gestures`` is ``int64 [T]`` with ``k`` for gesture ``G<k>`` and 0 for unlabelled frames.
    ``transcribed`` is False when the trial has no usable transcription (all frames 0).
    """

    name: str
    task: str
    subject: str
    trial: int
    skill: str | None
    grs: float
    grs_items: tuple[float, ...]
    kinematics: np.ndarray
    gestures: np.ndarray
    transcribed: bool = True

    def __post_init__(self) -> None:
        if (self.task, self.subject, self.trial) != parse_trial_name(self.name):
            raise ValueError(
                f"trial {self.name!r} does not match task={self.task!r}, "
                f"subject={self.subject!r}, trial={self.trial!r}"
            )
        if self.skill is not None and self.skill not in SKILLS:
            raise ValueError(f"skill: expected one of {SKILLS} or None, got {self.skill!r}")
        items = tuple(float(x) for x in self.grs_items)
        if len(items) != N_GRS_ITEMS:
            raise ValueError(f"grs_items: expected {N_GRS_ITEMS} scores, got {len(items)}")
        kin = np.asarray(self.kinematics, dtype=np.float64)
        if kin.ndim != 2 or kin.shape[1] != N_COLUMNS:
            raise ValueError(f"kinematics: expected shape [T, {N_COLUMNS}], got {kin.shape}")
        ges = np.asarray(self.gestures, dtype=np.int64)
        if ges.shape != (kin.shape[0],):
            raise ValueError(f"gestures: expected shape [{kin.shape[0]}], got {ges.shape}")
        if (ges < 0).any():
            raise ValueError("gestures: labels must be >= 0 (0 = unlabelled)")
        # Frozen: normalise through object.__setattr__ once, here.
        object.__setattr__(self, "grs", float(self.grs))
        object.__setattr__(self, "grs_items", items)
        object.__setattr__(self, "kinematics", kin)
        object.__setattr__(self, "gestures", ges)

    @property
    def n_frames(self) -> int:
        """Number of frames ``T``."""
        return int(self.kinematics.shape[0])

    @property
    def duration(self) -> float:
        """Trial length in seconds, ``T / FRAME_RATE``."""
        return self.n_frames / FRAME_RATE

    @property
    def recording(self) -> str:
        """SHA-256 of the kinematics (``float64``, little-endian, row-major): which
        recording this is, whatever the file's name. A saved model records its training
        trials' so that scoring knows its own trials by content, not by name."""
        kin = np.ascontiguousarray(self.kinematics, dtype="<f8")
        return hashlib.sha256(kin.tobytes()).hexdigest()

    def features(
        self,
        manipulators: str | Sequence[str] = ("PSML", "PSMR"),
        fields: str | Sequence[str] = tuple(FIELDS),
    ) -> np.ndarray:
        """The selected kinematics columns, ``float64 [T, n]`` (a copy; see ``columns``)."""
        return self.kinematics[:, columns(manipulators, fields)]

    def segments(self) -> list[tuple[int, int, int]]:
        """Runs of equal non-zero labels as ``(start, end, k)``, 1-based inclusive frames."""
        return _segments(self.gestures)


def _segments(gestures: np.ndarray) -> list[tuple[int, int, int]]:
    g = np.asarray(gestures)
    if g.size == 0:
        return []
    change = np.flatnonzero(np.diff(g)) + 1
    starts = np.concatenate(([0], change))
    ends = np.concatenate((change, [g.size]))
    return [(int(s) + 1, int(e), int(g[s])) for s, e in zip(starts, ends, strict=True) if g[s] != 0]


@dataclass(frozen=True)
class Fold:
    """One cross-validation fold: ``name`` (e.g. ``"3_Out"``) and sorted trial names."""

    name: str
    train: tuple[str, ...]
    test: tuple[str, ...]


@dataclass
class JigsawsDataset:
    """Trials loaded from ``root``, the files left out (``skipped``), the kinematics files
    that no meta file lists (``unlisted``: the dataset's own dropped recordings) and the
    transcription segments clipped to their recording's last frame (``clipped``), in load
    order."""

    root: Path
    trials: list[Trial]
    skipped: list[SkippedFile] = field(default_factory=list)
    unlisted: list[Path] = field(default_factory=list)
    clipped: list[ClippedSegment] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.trials)

    def __iter__(self) -> Iterator[Trial]:
        return iter(self.trials)

    @property
    def names(self) -> tuple[str, ...]:
        """Trial names in load order."""
        return tuple(t.name for t in self.trials)

    def trial(self, name: str) -> Trial:
        """The trial called ``name``; ``KeyError`` if it was not loaded."""
        for t in self.trials:
            if t.name == name:
                return t
        raise KeyError(f"trial {name!r} is not in the dataset")

    def by_task(self, task: str) -> list[Trial]:
        """Trials of one task."""
        _check_task(task)
        return [t for t in self.trials if t.task == task]

    def by_skill(self, *skills: str) -> list[Trial]:
        """Trials whose self-reported skill is one of ``skills`` (``'N'``, ``'I'``, ``'E'``)."""
        for s in skills:
            if s not in SKILLS:
                raise ValueError(f"skill: expected one of {SKILLS}, got {s!r}")
        return [t for t in self.trials if t.skill in skills]

    def by_subject(self, *subjects: str) -> list[Trial]:
        """Trials of the given subject letters."""
        return [t for t in self.trials if t.subject in subjects]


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


def _check_task(task: str) -> str:
    if task not in TASKS:
        raise ValueError(f"task: expected one of {TASKS}, got {task!r}")
    return task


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


def meta_file(task: str) -> str:
    """The name of ``task``'s meta file (trial, skill, GRS and its items), in its folder."""
    return f"meta_file_{task}.txt"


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


def folds_from_names(names: Iterable[str], scheme: str = "SuperTrialOut") -> list[Fold]:
    """Cross-validation folds derived from trial names (of one task).

    ``"SuperTrialOut"``: fold ``k_Out`` tests on trial number ``k`` of every subject.
    ``"UserOut"``: one fold per subject, numbered as in the distributed setup files
    (B = 1_Out ... I = 8_Out). Folds with an empty test set are left out; folds are in
    numeric order and each trial list is sorted.
    """
    _check_scheme(scheme)
    parsed = {n: parse_trial_name(n) for n in set(names)}
    if scheme == "SuperTrialOut":
        keys = {n: p[2] for n, p in parsed.items()}
    else:
        # Letter position from A, so that B..I give the distributed 1_Out..8_Out numbering.
        keys = {n: ord(p[1]) - ord("A") for n, p in parsed.items()}
    out = []
    for k in sorted(set(keys.values())):
        test = tuple(sorted(n for n, v in keys.items() if v == k))
        train = tuple(sorted(n for n, v in keys.items() if v != k))
        out.append(Fold(name=f"{k}_Out", train=train, test=test))
    return out


def _check_scheme(scheme: str) -> None:
    if scheme not in SCHEMES:
        raise ValueError(f"scheme: expected one of {SCHEMES}, got {scheme!r}")


def _find_setup_dir(root: Path, task: str, scheme: str) -> Path | None:
    base = root / "Experimental_setup" / task
    preferred = base.joinpath(*_PREFERRED_SETUP, scheme)
    if preferred.is_dir():
        return preferred
    for balance in ("Balanced", "unBalanced"):
        folder = base / balance
        if not folder.is_dir():
            continue
        for setup in sorted(p for p in folder.iterdir() if p.is_dir()):
            if (setup / scheme).is_dir():
                return setup / scheme
    return None


def _read_fold_file(path: Path) -> tuple[str, ...]:
    if not path.is_file():
        raise FileNotFoundError(f"JIGSAWS fold file not found: {path}")
    names: set[str] = set()
    for i, line in enumerate(_read_lines(path), 1):
        parts = line.split()
        if not parts:
            continue
        m = _SEGMENT_RE.fullmatch(parts[0])
        if m is None or _TRIAL_RE.fullmatch(m["trial"]) is None:
            raise JigsawsFormatError(
                path, i, f"expected '<trial>_<start>_<end>.txt G<k>', got {_shown(line.strip())}"
            )
        names.add(m["trial"])
    return tuple(sorted(names))


def _read_setup_folds(scheme_dir: Path) -> list[Fold]:
    numbered = []
    for d in scheme_dir.iterdir():
        m = _FOLD_RE.fullmatch(d.name)
        if d.is_dir() and m is not None:
            numbered.append((int(m[1]), d))
    if not numbered:
        raise JigsawsFormatError(scheme_dir, None, "no <k>_Out fold folders")
    read = [
        Fold(
            name=d.name,
            train=_read_fold_file(d / "itr_1" / "Train.txt"),
            test=_read_fold_file(d / "itr_1" / "Test.txt"),
        )
        for _, d in sorted(numbered)
    ]
    # As in folds_from_names: a fold that tests nothing is no fold (the release's
    # Needle_Passing UserOut/6_Out, an empty Test.txt: user G has no trial of that task).
    return [f for f in read if f.test]


def folds(
    source: str | Path | JigsawsDataset, task: str, scheme: str = "SuperTrialOut"
) -> list[Fold]:
    """Cross-validation folds for ``task`` under ``scheme`` (``"SuperTrialOut"`` or ``"UserOut"``).

    ``source`` is a dataset root or a loaded ``JigsawsDataset`` (its ``root`` is used). When
    ``Experimental_setup/<task>`` has the scheme, folds are read from ``<k>_Out/itr_1/Train.txt``
    and ``Test.txt`` (Balanced/GestureClassification if present, else the first setup that has
    the scheme) and each gesture-segment line is collapsed to its trial name. Those files
    list transcribed trials only, and in the release not every one of them
    (Needle_Passing_H002 is in no fold), so a trial can be in none; a fold with an empty
    test set is left out, as ``folds_from_names`` leaves it. Otherwise folds come from
    ``folds_from_names`` over the dataset's loaded trials of ``task``, or, for a bare
    root, over the kinematics file names.
    """
    _check_task(task)
    _check_scheme(scheme)
    root = source.root if isinstance(source, JigsawsDataset) else Path(source)
    _require_folder(root, _ROOT_ROLE)
    setup_dir = _find_setup_dir(root, task, scheme)
    if setup_dir is not None:
        return _read_setup_folds(setup_dir)
    if isinstance(source, JigsawsDataset):
        names = [t.name for t in source.by_task(task)]
    else:
        kin_dir = root / task / "kinematics" / "AllGestures"
        _require_folder(kin_dir, _KINEMATICS_ROLE)
        names = [
            p.stem
            for p in kin_dir.glob("*.txt")
            if (m := _TRIAL_RE.fullmatch(p.stem)) is not None and m["task"] == task
        ]
    return folds_from_names(names, scheme)


def _fmt_score(x: float) -> str:
    x = float(x)
    return str(int(x)) if x.is_integer() else repr(x)


def write_jigsaws(
    root: str | Path, trials: Iterable[Trial], experimental_setup: bool = True
) -> None:
    """Write ``trials`` under ``root`` in the distributed layout (see the module docstring).

    Per task: one kinematics file per trial (``%.8e``, space separated), the meta file (fields
    separated by runs of tabs, as in the distributed files), a transcription per transcribed
    trial, and with ``experimental_setup`` the Balanced/GestureClassification SuperTrialOut and
    UserOut folds from ``folds_from_names``, one line per gesture segment. Existing files of the
    same name are overwritten, all of them atomically as one group (``vrirl.report``); the meta
    file holds only the trials given here, so write a dataset in one call. An unrated trial
    (``skill`` None) gets its files and no meta line: it reads back as unlisted (or, with
    ``load_jigsaws(..., unrated=True)``, unrated).
    """
    root = Path(root)
    by_task: dict[str, list[Trial]] = {}
    for t in trials:
        by_task.setdefault(_check_task(t.task), []).append(t)
    # One atomic group: an interrupted or failed write leaves the previous files, never a
    # dataset half old and half new (or a torn kinematics file the reader would skip).
    with atomic_group():
        for task, group in by_task.items():
            _write_task(root, task, group, experimental_setup)


def _write_task(root: Path, task: str, group: list[Trial], experimental_setup: bool) -> None:
    """``write_jigsaws`` for one task's trials."""
    group = sorted(group, key=lambda t: t.name)
    names = [t.name for t in group]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate trial names in {task}")
    task_dir = root / task
    kin_dir = task_dir / "kinematics" / "AllGestures"
    tr_dir = task_dir / "transcriptions"
    meta_lines = []
    for t in group:
        atomic_write(kin_dir / f"{t.name}.txt", partial(_write_kinematics, t.kinematics))
        if t.transcribed:
            lines = [f"{s} {e} G{k} \n" for s, e, k in t.segments()]
            atomic_write_text(tr_dir / f"{t.name}.txt", "".join(lines))
        if t.skill is None:  # unrated: a recording the meta file does not list
            continue
        # Tab runs with empty fields between them, like the distributed meta files.
        items = "\t".join(_fmt_score(x) for x in t.grs_items)
        meta_lines.append(f"{t.name}\t\t{t.skill}\t\t{_fmt_score(t.grs)}\t\t\t{items}\n")
    atomic_write_text(task_dir / meta_file(task), "".join(meta_lines) + "\n")
    if experimental_setup:
        _write_setup(root / "Experimental_setup" / task, group)


def _write_kinematics(kinematics: np.ndarray, fh: IO[bytes]) -> None:
    """One trial's kinematics rows, ``%.8e`` separated by three spaces (the distributed
    files' layout); an empty trial is an empty file."""
    if kinematics.shape[0]:
        np.savetxt(fh, kinematics, fmt=_FLOAT_FMT, delimiter="   ")


def _write_setup(base: Path, group: list[Trial]) -> None:
    by_name = {t.name: t for t in group}

    def segment_lines(names: tuple[str, ...]) -> str:
        return "".join(
            f"{n}_{s:06d}_{e:06d}.txt           G{k}\n"
            for n in names
            for s, e, k in by_name[n].segments()
        )

    for scheme in SCHEMES:
        for fold in folds_from_names(by_name, scheme):
            d = base.joinpath(*_PREFERRED_SETUP, scheme, fold.name, "itr_1")
            d.mkdir(parents=True, exist_ok=True)
            atomic_write_text(d / "Train.txt", segment_lines(fold.train))
            atomic_write_text(d / "Test.txt", segment_lines(fold.test))
