"""JIGSAWS reader and writer: hand-written files in the distributed format, and round trips."""

from __future__ import annotations

import dataclasses
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from vrirl.datasets.jigsaws import (
    N_COLUMNS,
    SUBJECTS,
    Fold,
    JigsawsDataset,
    JigsawsFormatError,
    JigsawsWarning,
    Trial,
    columns,
    folds,
    folds_from_names,
    load_jigsaws,
    parse_trial_name,
    write_jigsaws,
)

TASK = "Knot_Tying"


def _kin_values(n_rows: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.2, 0.2, size=(n_rows, N_COLUMNS))


def _kin_text(values: np.ndarray) -> str:
    # The distributed files: fixed-point numbers separated by runs of spaces.
    return "".join("   ".join(f"{x:.6f}" for x in row) + "\n" for row in values)


class Tree:
    """Builds a tiny JIGSAWS tree by hand, one file at a time."""

    def __init__(self, root: Path, task: str = TASK) -> None:
        self.root = root
        self.task = task
        self.task_dir = root / task
        self.kin_dir = self.task_dir / "kinematics" / "AllGestures"
        self.tr_dir = self.task_dir / "transcriptions"
        self.kin_dir.mkdir(parents=True)
        self.tr_dir.mkdir(parents=True)
        self.meta: list[str] = []
        self.values: dict[str, np.ndarray] = {}

    def kin(self, name: str, text: str) -> Path:
        path = self.kin_dir / f"{name}.txt"
        path.write_text(text)
        return path

    def good(self, name: str, n_rows: int = 8, seed: int = 0) -> np.ndarray:
        values = np.round(_kin_values(n_rows, seed), 6)
        self.values[name] = values
        self.kin(name, _kin_text(values))
        return values

    def meta_line(self, line: str) -> None:
        self.meta.append(line)

    def entry(self, name: str, skill: str = "N", grs: int = 13) -> None:
        # Runs of tabs with empty fields between them, as in the distributed meta files.
        self.meta_line(f"{name}\t\t{skill}\t{grs}\t\t\t2\t2\t2\t2\t3\t2")

    def transcription(self, name: str, text: str) -> None:
        (self.tr_dir / f"{name}.txt").write_text(text)

    def finish(self) -> Path:
        (self.task_dir / f"meta_file_{self.task}.txt").write_text("\n".join(self.meta) + "\n\n")
        return self.root


@pytest.fixture
def messy(tmp_path: Path) -> Tree:
    """One task with every irregularity the distributed dataset has, plus good trials."""
    t = Tree(tmp_path)
    t.good("Knot_Tying_B001", n_rows=10, seed=1)
    t.entry("Knot_Tying_B001")
    t.transcription("Knot_Tying_B001", "2 4 G1 \n5 8 G12 \n\n")
    t.good("Knot_Tying_C001", n_rows=6, seed=2)  # no transcription at all
    t.entry("Knot_Tying_C001", skill="I", grs=20)
    t.meta_line("")  # blank line inside the meta file
    t.kin("Knot_Tying_D001", "")  # empty, but listed in the meta file
    t.entry("Knot_Tying_D001", skill="E", grs=25)
    t.good("Knot_Tying_E001", seed=3)  # no meta entry: a recording the dataset dropped
    values = _kin_values(6, 4)
    truncated = _kin_text(values[:5]) + "   ".join(f"{x:.6f}" for x in values[5, :40]) + "\n"
    t.kin("Knot_Tying_F001", truncated)
    t.entry("Knot_Tying_F001")
    rows = _kin_text(_kin_values(5, 5)).splitlines()
    fields = rows[2].split()
    fields[16] = "abc"
    rows[2] = "   ".join(fields)
    t.kin("Knot_Tying_G001", "\n".join(rows) + "\n")
    t.entry("Knot_Tying_G001")
    t.good("Knot_Tying_H001", seed=6)
    t.meta_line("Knot_Tying_H001\t\tX\t13\t\t\t2\t2\t2\t2\t3\t2")  # unknown skill
    t.good("Knot_Tying_I001", n_rows=5, seed=7)
    t.entry("Knot_Tying_I001")
    t.transcription("Knot_Tying_I001", "1 3 G1\n6 9 G5\n")  # starts past the last frame
    t.entry("Knot_Tying_B002")  # listed, but no kinematics file
    t.finish()
    return t


def _load(root: Path, **kw) -> tuple[JigsawsDataset, list[str]]:
    with pytest.warns(JigsawsWarning) as record:
        data = load_jigsaws(root, **kw)
    return data, [str(w.message) for w in record]


def test_messy_tree_loads_exactly_the_good_trials(messy: Tree) -> None:
    data, _ = _load(messy.root, tasks=TASK)
    assert data.names == ("Knot_Tying_B001", "Knot_Tying_C001", "Knot_Tying_I001")
    for trial in data:
        np.testing.assert_array_equal(trial.kinematics, messy.values[trial.name])
    b001 = data.trial("Knot_Tying_B001")
    assert (b001.skill, b001.grs, b001.grs_items) == ("N", 13.0, (2.0, 2.0, 2.0, 2.0, 3.0, 2.0))
    assert data.trial("Knot_Tying_C001").skill == "I"


def test_messy_tree_reports_every_skipped_file_with_its_reason(messy: Tree) -> None:
    data, messages = _load(messy.root, tasks=TASK)
    meta = messy.task_dir / "meta_file_Knot_Tying.txt"
    kin = messy.kin_dir
    expected = [
        (meta, 7, "skill must be one of N, I, E, got 'X'"),
        (kin / "Knot_Tying_D001.txt", None, "empty file"),
        (kin / "Knot_Tying_F001.txt", 6, "expected 76 columns, got 40 (truncated final row)"),
        (kin / "Knot_Tying_G001.txt", 3, "non-numeric value 'abc' in column 17"),
        (kin / "Knot_Tying_H001.txt", None, "its entry in meta_file_Knot_Tying.txt (line 7) is"),
        (
            messy.tr_dir / "Knot_Tying_I001.txt",
            2,
            "segment 6-9 is outside frames 1-5; trial loaded with every frame unlabelled",
        ),
        (kin / "Knot_Tying_B002.txt", None, "listed in meta_file_Knot_Tying.txt line 9 but"),
    ]
    got = [(s.path, s.line, s.reason) for s in data.skipped]
    assert len(got) == len(expected)
    assert data.unlisted == [kin / "Knot_Tying_E001.txt"]  # no meta entry: no trial
    for (path, line, reason), (e_path, e_line, e_reason) in zip(got, expected, strict=True):
        assert (path, line) == (e_path, e_line)
        assert reason.startswith(e_reason)
    # One warning per skipped file, carrying the same text a report would show.
    assert messages == [str(s) for s in data.skipped]
    assert "Knot_Tying_F001.txt line 6: expected 76 columns, got 40" in messages[2]


def test_gestures_are_per_frame_from_one_based_inclusive_ranges(messy: Tree) -> None:
    data, _ = _load(messy.root, tasks=TASK)
    b001 = data.trial("Knot_Tying_B001")
    np.testing.assert_array_equal(b001.gestures, [0, 1, 1, 1, 12, 12, 12, 12, 0, 0])
    assert b001.segments() == [(2, 4, 1), (5, 8, 12)]
    assert b001.transcribed
    for name in ("Knot_Tying_C001", "Knot_Tying_I001"):
        trial = data.trial(name)
        assert not trial.transcribed
        assert not trial.gestures.any() and trial.gestures.shape == (trial.n_frames,)


def _single_problem_tree(root: Path, problem: str) -> Path:
    t = Tree(root)
    t.good("Knot_Tying_B001")
    t.entry("Knot_Tying_B001")
    if problem == "truncated":
        values = _kin_values(811, 1)
        text = _kin_text(values) + "   ".join(f"{x:.6f}" for x in values[0, :40]) + "\n"
        t.kin("Knot_Tying_C001", text)
        t.entry("Knot_Tying_C001")
    elif problem == "non-numeric":
        t.kin("Knot_Tying_C001", _one_field(4, row=3, column=75, value="nan"))
        t.entry("Knot_Tying_C001")
    elif problem == "empty":
        t.kin("Knot_Tying_C001", "\n\n")
        t.entry("Knot_Tying_C001")
    elif problem == "bad-meta":
        t.good("Knot_Tying_C001")
        t.meta_line("Knot_Tying_C001\t\tI\t20\t\t\t2\t2\t2")
    elif problem == "bad-transcription":
        t.good("Knot_Tying_C001")
        t.entry("Knot_Tying_C001")
        t.transcription("Knot_Tying_C001", "1 4 G1\n3 6 G2\n")
    elif problem == "unknown-gesture":
        t.good("Knot_Tying_C001")
        t.entry("Knot_Tying_C001")
        t.transcription("Knot_Tying_C001", "1 4 G1\n5 6 G16\n")
    elif problem == "transcription-folder":  # where the file would be: named, not taken as none
        t.good("Knot_Tying_C001")
        t.entry("Knot_Tying_C001")
        (t.tr_dir / "Knot_Tying_C001.txt").mkdir()
    elif problem == "huge":  # finite, but its square overflows: a corrupt file
        t.kin("Knot_Tying_C001", _one_field(6, row=4, column=38, value="1e300"))
        t.entry("Knot_Tying_C001")
    elif problem in ("grs", "grs-item"):
        t.good("Knot_Tying_C001")
        scores = "999\t\t\t2\t2\t2\t2\t3\t2" if problem == "grs" else "20\t\t\t2\t9\t2\t2\t3\t2"
        t.meta_line(f"Knot_Tying_C001\t\tI\t{scores}")
    elif problem == "non-ascii-number":
        t.kin("Knot_Tying_C001", _one_field(6, row=4, column=2, value="1_000"))
        t.entry("Knot_Tying_C001")
    return t.finish()


def test_recordings_the_meta_file_does_not_list_are_no_trials_and_no_error(
    tmp_path: Path,
) -> None:
    """As in the distributed release (40 kinematics files per task, 39, 36 and 28 listed;
    one surplus file empty): a file the meta file does not list is not read, not warned
    about and not refused under ``strict``; ``unlisted`` names it."""
    t = Tree(tmp_path)
    t.good("Knot_Tying_B001")
    t.entry("Knot_Tying_B001")
    t.good("Knot_Tying_C001")  # recorded, then dropped from the meta file
    t.kin("Knot_Tying_H002", "")  # the release's empty Knot_Tying_H002.txt
    root = t.finish()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for strict in (False, True):
            data = load_jigsaws(root, tasks=TASK, strict=strict)
            assert data.names == ("Knot_Tying_B001",) and data.skipped == []
            names = ["Knot_Tying_C001.txt", "Knot_Tying_H002.txt"]
            assert data.unlisted == [t.kin_dir / n for n in names]


def test_a_task_named_twice_is_loaded_once(tmp_path: Path) -> None:
    t = Tree(tmp_path)
    t.good("Knot_Tying_B001")
    t.entry("Knot_Tying_B001")
    data = load_jigsaws(t.finish(), tasks=[TASK, TASK])
    assert data.names == ("Knot_Tying_B001",)


def _one_field(n_rows: int, row: int, column: int, value: str) -> str:
    """A kinematics file of ``n_rows`` rows with field ``[row, column]`` (0-based) ``value``."""
    rows = _kin_text(_kin_values(n_rows, 1)).splitlines()
    fields = rows[row].split()
    fields[column] = value
    rows[row] = "   ".join(fields)
    return "\n".join(rows) + "\n"


@pytest.mark.parametrize(
    ("problem", "message", "n_skipped"),
    [
        ("truncated", "Knot_Tying_C001.txt line 812: expected 76 columns, got 40", 1),
        ("non-numeric", "Knot_Tying_C001.txt line 4: non-finite value 'nan' in column 76", 1),
        ("empty", "Knot_Tying_C001.txt: empty file", 1),
        # The malformed line, then the kinematics file it leaves without an entry.
        ("bad-meta", "meta_file_Knot_Tying.txt line 2: expected 9 fields", 2),
        ("bad-transcription", "Knot_Tying_C001.txt line 2: segment 3-6 overlaps", 1),
        ("unknown-gesture", "Knot_Tying_C001.txt line 2: gesture 'G16' is not one of G1-G15", 1),
        ("non-ascii-number", "Knot_Tying_C001.txt line 5: non-numeric value '1_000'", 1),
        ("transcription-folder", "transcriptions/Knot_Tying_C001.txt: not a file", 1),
        ("huge", "Knot_Tying_C001.txt line 5: value '1e300' in column 39 is past 1e+06", 1),
        ("grs", "meta_file_Knot_Tying.txt line 2: GRS '999' is outside its scale (6 to 30)", 2),
        (
            "grs-item",
            "meta_file_Knot_Tying.txt line 2: GRS item 2 '9' is outside its scale (1 to 5)",
            2,
        ),
    ],
)
def test_strict_mode_raises_naming_file_and_line(
    tmp_path: Path, problem: str, message: str, n_skipped: int
) -> None:
    root = _single_problem_tree(tmp_path, problem)
    with pytest.raises(JigsawsFormatError, match=re.escape(message)) as info:
        load_jigsaws(root, tasks=TASK, strict=True)
    assert isinstance(info.value, ValueError)
    assert "loaded" not in str(info.value)  # strict mode loads nothing further
    # The default mode keeps the good trial and lists exactly the one problem.
    data, messages = _load(root, tasks=TASK)
    assert len(data.skipped) == n_skipped and len(messages) == n_skipped
    assert message in messages[0]
    loads = problem in ("bad-transcription", "unknown-gesture", "transcription-folder")
    expected = ["Knot_Tying_B001"] + (["Knot_Tying_C001"] if loads else [])
    assert list(data.names) == expected


def test_missing_root_or_task_folder(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path / "nowhere"))):
        load_jigsaws(tmp_path / "nowhere")
    tree = Tree(tmp_path)  # one trial: an empty meta file would be reported first
    tree.good("Knot_Tying_B001")
    tree.entry("Knot_Tying_B001")
    root = tree.finish()
    with pytest.raises(FileNotFoundError, match=re.escape(str(root / "Needle_Passing"))):
        load_jigsaws(root)  # "all" needs every task folder
    assert len(load_jigsaws(root, tasks=TASK, strict=True)) == 1
    meta = root / TASK / f"meta_file_{TASK}.txt"
    meta.unlink()
    with pytest.raises(FileNotFoundError, match=f"meta file not found: {re.escape(str(meta))}"):
        load_jigsaws(root, tasks=TASK)
    meta.mkdir()
    with pytest.raises(FileNotFoundError, match=f"meta file is not a file: {re.escape(str(meta))}"):
        load_jigsaws(root, tasks=TASK)
    with pytest.raises(ValueError, match="task"):
        load_jigsaws(root, tasks="Juggling")


def test_columns_select_the_right_indices() -> None:
    default = columns()
    assert default.shape == (38,)
    np.testing.assert_array_equal(default, np.arange(38, 76))
    np.testing.assert_array_equal(columns("MTML", "gripper"), [18])
    np.testing.assert_array_equal(columns(("PSMR",), ("pos",)), [57, 58, 59])
    np.testing.assert_array_equal(columns("MTMR", ("vel", "pos")), [31, 32, 33, 19, 20, 21])
    with pytest.raises(ValueError, match="manipulator"):
        columns("ECM")
    with pytest.raises(ValueError, match="field"):
        columns("PSML", "acc")


def _make_trials(task: str, subjects: str = "BCDEFGHI", n_trials: int = 5) -> list[Trial]:
    rng = np.random.default_rng(0)
    trials = []
    for s in subjects:
        for k in range(1, n_trials + 1):
            n = int(rng.integers(20, 40))
            gestures = np.zeros(n, dtype=np.int64)
            gestures[2:10] = 1
            gestures[10 : n - 3] = int(rng.integers(2, 16))
            items = tuple(float(x) for x in rng.integers(1, 6, size=6))
            trials.append(
                Trial(
                    name=f"{task}_{s}{k:03d}",
                    task=task,
                    subject=s,
                    trial=k,
                    skill={"D": "E", "E": "E", "C": "I", "F": "I"}.get(s, "N"),
                    grs=sum(items),
                    grs_items=items,
                    kinematics=rng.normal(0.0, 0.05, size=(n, N_COLUMNS)),
                    gestures=gestures,
                )
            )
    return trials


def test_write_then_load_round_trips(tmp_path: Path) -> None:
    trials = _make_trials("Needle_Passing", subjects="BDF", n_trials=2)
    write_jigsaws(tmp_path, trials)
    meta = (tmp_path / "Needle_Passing" / "meta_file_Needle_Passing.txt").read_text()
    assert "\t\t" in meta  # tab runs, as distributed
    data = load_jigsaws(tmp_path, tasks="Needle_Passing", strict=True)
    assert data.skipped == []
    assert data.names == tuple(t.name for t in trials)
    for a, b in zip(data, trials, strict=True):
        np.testing.assert_allclose(a.kinematics, b.kinematics, rtol=1e-8, atol=0)
        np.testing.assert_array_equal(a.gestures, b.gestures)
        assert (a.skill, a.grs, a.grs_items, a.subject, a.trial) == (
            b.skill,
            b.grs,
            b.grs_items,
            b.subject,
            b.trial,
        )
        assert a.features().shape == (a.n_frames, 38)
    assert [t.name for t in data.by_skill("E")] == ["Needle_Passing_D001", "Needle_Passing_D002"]
    assert len(data.by_task("Needle_Passing")) == 6 and data.by_task("Suturing") == []
    assert [t.name for t in data.by_subject("F")] == ["Needle_Passing_F001", "Needle_Passing_F002"]
    with pytest.raises(KeyError):
        data.trial("Needle_Passing_B005")


def test_a_failed_write_leaves_the_previous_dataset(tmp_path: Path, monkeypatch) -> None:
    """The writes are one atomic group: a disk that fills half-way through a new dataset
    leaves every file of the old one byte for byte, and no temporary."""
    import os

    write_jigsaws(tmp_path, _make_trials("Suturing", subjects="BD", n_trials=2))
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    real, calls = os.fdopen, {"n": 0}

    def fdopen(fd, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:  # the third file: two kinematics files are already written
            os.close(fd)
            raise OSError(28, "No space left on device")
        return real(fd, *args, **kwargs)

    monkeypatch.setattr(os, "fdopen", fdopen)
    changed = _make_trials("Suturing", subjects="BD", n_trials=2)
    for t in changed:
        t.kinematics[:] += 1.0
    with pytest.raises(OSError, match="cannot write"):
        write_jigsaws(tmp_path, changed)
    monkeypatch.undo()
    assert calls["n"] == 3
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before


@pytest.mark.parametrize("scheme", ["SuperTrialOut", "UserOut"])
def test_folds_from_names_equal_folds_read_from_written_setup(tmp_path: Path, scheme: str) -> None:
    trials = _make_trials(TASK)
    write_jigsaws(tmp_path / "with", trials, experimental_setup=True)
    write_jigsaws(tmp_path / "without", trials, experimental_setup=False)
    assert (tmp_path / "with" / "Experimental_setup").is_dir()
    assert not (tmp_path / "without" / "Experimental_setup").exists()
    from_files = folds(tmp_path / "with", TASK, scheme)
    derived = folds_from_names([t.name for t in trials], scheme)
    assert from_files == derived
    assert folds(tmp_path / "without", TASK, scheme) == derived
    dataset = load_jigsaws(tmp_path / "without", tasks=TASK, strict=True)
    assert folds(dataset, TASK, scheme) == derived

    names = {t.name for t in trials}
    assert len(derived) == (5 if scheme == "SuperTrialOut" else 8)
    tested = [n for f in derived for n in f.test]
    assert sorted(tested) == sorted(names)  # every trial is tested exactly once
    for f in derived:
        assert set(f.train) | set(f.test) == names and not set(f.train) & set(f.test)
        parsed = [parse_trial_name(n) for n in f.test]
        if scheme == "SuperTrialOut":
            assert {p[2] for p in parsed} == {int(f.name.split("_")[0])}
            assert len(f.test) == 8
        else:
            assert {p[1] for p in parsed} == {SUBJECTS[int(f.name.split("_")[0]) - 1]}
            assert len(f.test) == 5


def _write_fold(path: Path, test: list[str], train: list[str]) -> None:
    path.mkdir(parents=True)
    for fname, names in (("Test.txt", test), ("Train.txt", train)):
        lines = [f"{n}_000041_000170.txt   G1\n{n}_000171_000300.txt   G12\n" for n in names]
        (path / fname).write_text("".join(lines))


def test_folds_prefer_balanced_gesture_classification_else_any_setup(tmp_path: Path) -> None:
    root = Tree(tmp_path).finish()
    setup = root / "Experimental_setup" / TASK
    other = setup / "unBalanced" / "GestureRecognition" / "UserOut"
    _write_fold(other / "2_Out" / "itr_1", ["Knot_Tying_C001"], ["Knot_Tying_B001"])
    _write_fold(other / "1_Out" / "itr_1", ["Knot_Tying_B001"], ["Knot_Tying_C001"])
    assert folds(root, TASK, "UserOut") == [
        Fold("1_Out", ("Knot_Tying_C001",), ("Knot_Tying_B001",)),
        Fold("2_Out", ("Knot_Tying_B001",), ("Knot_Tying_C001",)),
    ]
    preferred = setup / "Balanced" / "GestureClassification" / "UserOut"
    _write_fold(preferred / "1_Out" / "itr_1", ["Knot_Tying_D001"], ["Knot_Tying_E001"])
    assert folds(root, TASK, "UserOut") == [
        Fold("1_Out", ("Knot_Tying_E001",), ("Knot_Tying_D001",))
    ]
    # A fold folder whose Test.txt lists nothing, as the release's Needle_Passing
    # UserOut/6_Out (user G has no trial there), is no fold: folds_from_names has none.
    _write_fold(preferred / "6_Out" / "itr_1", [], ["Knot_Tying_D001", "Knot_Tying_E001"])
    assert [f.name for f in folds(root, TASK, "UserOut")] == ["1_Out"]
    # No SuperTrialOut files anywhere: derived from the trials loading finds (here none:
    # the meta file is empty, and loading says so).
    with pytest.warns(JigsawsWarning, match="lists no Knot_Tying trial"):
        assert folds(root, TASK, "SuperTrialOut") == []
    with pytest.raises(ValueError, match="scheme"):
        folds(root, TASK, "LeaveOneOut")


def test_malformed_fold_file_raises(tmp_path: Path) -> None:
    root = Tree(tmp_path).finish()
    d = root / "Experimental_setup" / TASK / "Balanced" / "GestureClassification"
    _write_fold(d / "SuperTrialOut" / "1_Out" / "itr_1", ["Knot_Tying_B001"], [])
    (d / "SuperTrialOut" / "1_Out" / "itr_1" / "Train.txt").write_text("\ngarbage G1\n")
    with pytest.raises(JigsawsFormatError, match=r"Train.txt line 2"):
        folds(root, TASK)


def test_trial_validates_its_fields() -> None:
    good = _make_trials(TASK, subjects="B", n_trials=1)[0]
    kw = {k: getattr(good, k) for k in good.__dataclass_fields__}
    with pytest.raises(ValueError, match="kinematics"):
        Trial(**{**kw, "kinematics": np.zeros((5, 75))})
    with pytest.raises(ValueError, match="gestures"):
        Trial(**{**kw, "gestures": np.zeros(3, dtype=int)})
    with pytest.raises(ValueError, match="does not match"):
        Trial(**{**kw, "subject": "C"})
    with pytest.raises(ValueError, match="skill"):
        Trial(**{**kw, "skill": "X"})
    # A NaN velocity would be read as action 0 (the nearest-centroid argmin), silently.
    for bad in (np.nan, np.inf):
        kin = good.kinematics.copy()
        kin[2, 13] = bad
        with pytest.raises(ValueError, match=r"Knot_Tying_B001' frame 2 column 13 is not finite"):
            Trial(**{**kw, "kinematics": kin})
    assert good.kinematics.dtype == np.float64 and good.duration == good.n_frames / 30.0


def test_malformed_meta_lines_are_reported_line_by_line(tmp_path: Path) -> None:
    t = Tree(tmp_path)
    t.good("Knot_Tying_B001")
    t.entry("Knot_Tying_B001")
    t.entry("Knot_Tying_B001")  # the same entry again: reported, kept
    t.good("Knot_Tying_C001")
    t.meta_line("Knot_Tying_C001\tI\tabc\t2\t2\t2\t2\t3\t2")
    t.meta_line("Suturing_B001\tN\t13\t2\t2\t2\t2\t3\t2")
    t.good("Knot_Tying_D001")
    t.entry("Knot_Tying_D001", skill="I")
    t.entry("Knot_Tying_D001", skill="E")  # disagrees: neither stands
    root = t.finish()
    data, _ = _load(root, tasks=[TASK])
    assert data.names == ("Knot_Tying_B001",) and data.trial("Knot_Tying_B001").grs == 13.0
    assert [(s.line, s.reason) for s in data.skipped] == [
        (2, "repeated entry for Knot_Tying_B001 (first at line 1)"),
        (3, "score 'abc' is not a finite number"),
        (4, "first field 'Suturing_B001' is not a Knot_Tying trial name"),
        (6, "entry for Knot_Tying_D001 disagrees with line 5"),
        (None, "its entry in meta_file_Knot_Tying.txt (line 3) is malformed"),
        (None, "its entry in meta_file_Knot_Tying.txt (line 5) is malformed"),
    ]


def test_a_file_name_that_differs_in_case_is_named_as_such(tmp_path: Path) -> None:
    t = Tree(tmp_path)
    t.good("Knot_Tying_B001")
    t.entry("Knot_Tying_B001")
    t.good("Knot_Tying_C001")
    t.entry("Knot_Tying_C001")
    t.good("knot_tying_d001")
    t.entry("Knot_Tying_D001")
    root = t.finish()
    kin = root / TASK / "kinematics" / "AllGestures"
    (kin / "Knot_Tying_C001.txt").rename(kin / "Knot_Tying_C001.TXT")
    data, _ = _load(root, tasks=[TASK])
    assert data.names == ("Knot_Tying_B001",)
    reasons = {s.path.name: s.reason for s in data.skipped}
    assert "its case differs from Knot_Tying_C001.txt" in reasons["Knot_Tying_C001.TXT"]
    assert "its case differs from Knot_Tying_D001.txt" in reasons["knot_tying_d001.txt"]
    assert reasons["Knot_Tying_C001.txt"].endswith("(Knot_Tying_C001.TXT differs in case)")
    assert reasons["Knot_Tying_D001.txt"].endswith("(knot_tying_d001.txt differs in case)")


def test_unrated_trials_round_trip_as_recordings_without_a_meta_line(tmp_path: Path) -> None:
    rated = _make_trials(TASK, subjects="B", n_trials=2)
    new = dataclasses.replace(rated[1], skill=None, grs=np.nan, grs_items=(np.nan,) * 6)
    write_jigsaws(tmp_path, [rated[0], new], experimental_setup=False)
    meta = (tmp_path / TASK / f"meta_file_{TASK}.txt").read_text()
    assert rated[0].name in meta and new.name not in meta and "None" not in meta
    plain = load_jigsaws(tmp_path, tasks=TASK, strict=True)
    assert [t.name for t in plain.trials] == [rated[0].name]
    assert [p.stem for p in plain.unlisted] == [new.name]
    both = load_jigsaws(tmp_path, tasks=TASK, strict=True, unrated=True)
    got = {t.name: t for t in both.trials}
    assert got[rated[0].name].skill == rated[0].skill
    back = got[new.name]
    assert back.skill is None and np.isnan(back.grs) and np.isnan(back.grs_items).all()
    np.testing.assert_allclose(back.kinematics, new.kinematics, rtol=1e-7)
    with pytest.raises(ValueError, match="skill: expected one of"):
        dataclasses.replace(new, skill="X")


def test_an_unreadable_unlisted_recording_is_no_error_with_unrated(tmp_path: Path) -> None:
    # The release holds an empty unlisted file; strict refuses only the listed trials'.
    trials = _make_trials(TASK, subjects="B", n_trials=2)
    write_jigsaws(tmp_path, trials, experimental_setup=False)
    empty = tmp_path / TASK / "kinematics" / "AllGestures" / f"{TASK}_H002.txt"
    empty.write_text("")
    for unrated in (False, True):
        data = load_jigsaws(tmp_path, tasks=TASK, strict=True, unrated=unrated)
        assert data.unlisted == [empty] and len(data.trials) == 2 and not data.skipped


@pytest.mark.parametrize("scheme", ["SuperTrialOut", "UserOut"])
def test_folds_hold_the_trials_loading_finds(tmp_path: Path, scheme: str) -> None:
    """folds(dataset) read the setup files and never matched them against the loaded
    trials: a truncated file the loader skipped was still a test trial (ds.trial raised
    KeyError). folds(root) without setup files counted every kinematics file, a recording
    the meta file does not list (no trial, says the loader) included."""
    trials = _make_trials(TASK, subjects="BCD", n_trials=2)
    write_jigsaws(tmp_path / "with", trials, experimental_setup=True)
    write_jigsaws(tmp_path / "without", trials, experimental_setup=False)
    for root in (tmp_path / "with", tmp_path / "without"):
        kin = root / TASK / "kinematics" / "AllGestures"
        lines = (kin / "Knot_Tying_C002.txt").read_text().splitlines()
        (kin / "Knot_Tying_C002.txt").write_text("\n".join([*lines[:-1], "1.0 2.0"]) + "\n")
        (kin / "Knot_Tying_H002.txt").write_text("")  # a dropped recording, in no meta line
    for root in (tmp_path / "with", tmp_path / "without"):
        with pytest.warns(JigsawsWarning, match="Knot_Tying_C002"):
            dataset = load_jigsaws(root, tasks=TASK)
        loaded = {t.name for t in dataset.trials}
        assert "Knot_Tying_C002" not in loaded and "Knot_Tying_H002" not in loaded
        got = folds(dataset, TASK, scheme)
        assert got == folds_from_names(sorted(loaded), scheme)
        for fold in got:
            assert all(dataset.trial(n) for n in fold.test + fold.train)
    with pytest.warns(JigsawsWarning, match="Knot_Tying_C002"):
        bare = folds(tmp_path / "without", TASK, scheme)
    assert bare == folds_from_names(sorted(loaded), scheme)
