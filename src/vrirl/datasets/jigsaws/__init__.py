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

from vrirl.datasets.jigsaws.folds import (
    folds,
    folds_from_names,
)
from vrirl.datasets.jigsaws.format import (
    COLUMNS_PER_MANIPULATOR,
    FIELDS,
    FRAME_RATE,
    GRS_ITEM_RANGE,
    GRS_RANGE,
    MANIPULATORS,
    MAX_ABS_KINEMATICS,
    N_COLUMNS,
    N_GESTURES,
    N_GRS_ITEMS,
    SCHEMES,
    SKILL_BY_SUBJECT,
    SKILLS,
    SUBJECTS,
    TASKS,
    ClippedSegment,
    Fold,
    JigsawsDataset,
    JigsawsFormatError,
    JigsawsWarning,
    SkippedFile,
    Trial,
    columns,
    meta_file,
    parse_trial_name,
)
from vrirl.datasets.jigsaws.read import (
    load_jigsaws,
)
from vrirl.datasets.jigsaws.write import (
    write_jigsaws,
)

__all__ = [
    "COLUMNS_PER_MANIPULATOR",
    "FIELDS",
    "FRAME_RATE",
    "GRS_ITEM_RANGE",
    "GRS_RANGE",
    "MANIPULATORS",
    "MAX_ABS_KINEMATICS",
    "N_COLUMNS",
    "N_GESTURES",
    "N_GRS_ITEMS",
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
