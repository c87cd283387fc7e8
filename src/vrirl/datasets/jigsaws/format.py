"""The JIGSAWS release's format: tasks, subjects, skills, kinematics columns, trial names,
and the records a load returns (``Trial``, ``Fold``, ``JigsawsDataset``, what was skipped
or clipped); ``vrirl.datasets.jigsaws`` says how irregular files are treated."""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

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


def _check_task(task: str) -> str:
    if task not in TASKS:
        raise ValueError(f"task: expected one of {TASKS}, got {task!r}")
    return task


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
        bad = np.argwhere(~np.isfinite(kin))
        if bad.size:
            # A NaN state or acceleration has no nearest action (argmin reads it as action
            # 0), so no trial holds one; the loader skips such a recording.
            row, col = (int(i) for i in bad[0])
            raise ValueError(
                f"kinematics: trial {self.name!r} frame {row} column {col} is not finite "
                f"({kin[row, col]!r})"
            )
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


def meta_file(task: str) -> str:
    """The name of ``task``'s meta file (trial, skill, GRS and its items), in its folder."""
    return f"meta_file_{task}.txt"
