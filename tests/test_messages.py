"""The words of the errors a user meets first: a float flag given something that is no
number (or past the largest float), and a JIGSAWS tree that is laid out wrongly.

Each message is one line naming the flag (or the file, and the line where there is one),
and on the command line exits with status 2 and no traceback.
"""

from __future__ import annotations

import math
import shutil
import warnings
from pathlib import Path

import pytest

from test_fuzz_settings import assert_one_line, run_cli
from vrirl import config
from vrirl.cli import main
from vrirl.datasets.jigsaws import JigsawsFormatError, JigsawsWarning, load_jigsaws, meta_file
from vrirl.datasets.synthetic import write_synthetic_jigsaws

TASK = "Suturing"
NOT_NUMBERS = ["", " ", "abc", "1,1", "0x10"]
"""Words ``float`` refuses, in its own words, unless the parsers word it themselves."""


# ----------------------------------------------------------------------- float flags
@pytest.mark.parametrize("word", NOT_NUMBERS)
@pytest.mark.parametrize(
    "parse",
    [config.finite_float, config.positive_float, config.fraction, config.open_fraction],
)
def test_a_float_parser_says_it_expected_a_number(parse, word: str) -> None:
    with pytest.raises(ValueError, match=r"^expected a number$"):
        parse(word)


@pytest.mark.parametrize("word", NOT_NUMBERS)
@pytest.mark.parametrize("flag", ["--gamma", "--beta", "--decay", "--slip", "--holdout"])
def test_a_float_flag_given_no_number_names_the_flag_and_the_word(flag: str, word: str) -> None:
    code, err = run_cli(main, ["grid", flag, word])
    assert code == 2
    assert_one_line(err, f"argument {flag}: expected a number, got {word!r}")
    assert "could not convert" not in err and "Traceback" not in err


@pytest.mark.parametrize("word", ["1e309", "-1e400", " 1e999 "])
def test_a_literal_past_the_largest_float_is_refused_by_every_float_parser(word: str) -> None:
    parsers = [config.finite_float, config.positive_float, config.softmax_level, config.prior_mass]
    for parse in parsers:
        with pytest.raises(ValueError, match=r"magnitude at most 1\.8e\+308"):
            parse(word)


def test_k_refuses_an_overflowing_literal_on_the_command_line(tmp_path: Path) -> None:
    # A tiny problem and its own --out: a --k that were taken must not run a long fit.
    tiny = ["--dims", "1", "--size", "3", "--steps", "1", "--out", str(tmp_path / "out")]
    code, err = run_cli(main, ["grid", "--mode", "rl", "--k", "1e309", "--quiet", *tiny])
    assert code == 2
    assert_one_line(err, "argument --k: expected a number of magnitude at most", "'1e309'")


@pytest.mark.parametrize("word", ["inf", "Infinity", "+inf", " INF "])
def test_k_still_takes_infinity_spelled_out_as_the_hard_max(word: str) -> None:
    assert config.softmax_level(word) == math.inf
    assert config.softmax_level("anneal") == "anneal"
    assert config.softmax_level("1e308") == 1e308


@pytest.mark.parametrize("word", ["-inf", "0", "nan", "abc", ""])
def test_k_keeps_its_own_words_for_a_level_it_refuses(word: str) -> None:
    with pytest.raises(ValueError, match=r"^expected a positive number or 'anneal'$"):
        config.softmax_level(word)


# -------------------------------------------------------------------- JIGSAWS loader
@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small synthetic Suturing tree, written once; tests damage copies of it."""
    root = tmp_path_factory.mktemp("jigsaws") / "root"
    write_synthetic_jigsaws(root, scale=0.05, seed=1, tasks=[TASK])
    return root


@pytest.fixture
def root(pristine: Path, tmp_path: Path) -> Path:
    """A copy of ``pristine`` this test may damage."""
    return Path(shutil.copytree(pristine, tmp_path / "root"))


def _evaluate(root: Path, *flags: str) -> tuple[int, str]:
    """``vrirl jigsaws evaluate`` on ``root``'s Suturing: (status, stderr); a loading
    error ends it before any fitting."""
    out = root.parent / "out"
    return run_cli(main, ["jigsaws", "evaluate", "--root", str(root), "--task", TASK,
                          "--out", str(out), "--quiet", *flags])  # fmt: skip


def test_a_task_path_that_is_a_file_is_said_to_be_a_file(root: Path) -> None:
    task_dir = root / TASK
    shutil.rmtree(task_dir)
    task_dir.write_text("not a folder\n")
    with pytest.raises(FileNotFoundError) as exc:
        load_jigsaws(root, tasks=TASK)
    assert_one_line(str(exc.value), f"{task_dir} is a file, not a folder")
    assert "not found" not in str(exc.value)
    code, err = _evaluate(root)
    assert code == 2
    assert_one_line(err, f"{task_dir} is a file, not a folder")


def test_a_missing_task_folder_says_what_was_expected_there(root: Path) -> None:
    task_dir = root / "Knot_Tying"
    with pytest.raises(FileNotFoundError) as exc:
        load_jigsaws(root, tasks="Knot_Tying")
    assert_one_line(str(exc.value), f"no folder {task_dir} (", "JIGSAWS release layout")
    (root / TASK / "kinematics" / "AllGestures").rename(root / TASK / "kinematics" / "gone")
    with pytest.raises(FileNotFoundError) as exc:
        load_jigsaws(root, tasks=TASK)
    assert_one_line(str(exc.value), f"no folder {root / TASK / 'kinematics' / 'AllGestures'} (")


@pytest.fixture
def empty_meta(root: Path) -> Path:
    """``root`` with an empty meta file (blank lines only, as a cut download leaves)."""
    path = root / TASK / meta_file(TASK)
    path.write_text("\n\n")
    return path


def test_an_empty_meta_file_is_named_under_strict(root: Path, empty_meta: Path) -> None:
    with pytest.raises(JigsawsFormatError) as exc:
        load_jigsaws(root, tasks=TASK, strict=True)
    assert exc.value.path == empty_meta and exc.value.line is None
    assert_one_line(str(exc.value), f"{empty_meta}: empty file")
    code, err = _evaluate(root, "--strict")
    assert code == 2
    assert_one_line(err, f"{empty_meta}: empty file")


def test_an_empty_meta_file_is_warned_about_and_skipped(root: Path, empty_meta: Path) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        data = load_jigsaws(root, tasks=TASK)
    assert len(data) == 0
    [skipped] = data.skipped
    assert skipped.path == empty_meta and skipped.line is None
    assert skipped.reason.startswith("empty file")
    [warning] = [w for w in caught if issubclass(w.category, JigsawsWarning)]
    assert_one_line(str(warning.message), f"{empty_meta}: empty file")


def test_an_empty_meta_file_is_no_problem_when_scoring_unrated_recordings(
    root: Path, empty_meta: Path
) -> None:
    # unrated=True needs no meta file at all, so an empty one is none either.
    data = load_jigsaws(root, tasks=TASK, strict=True, unrated=True)
    assert len(data) == 40 and not data.skipped
    assert all(t.skill is None for t in data)


def _reverse_a_segment(root: Path) -> tuple[Path, int, str]:
    """Rewrite Suturing_B001's transcription with its second segment's frames swapped:
    (file, line, the swapped segment as ``start-end``)."""
    path = root / TASK / "transcriptions" / f"{TASK}_B001.txt"
    lines = path.read_text().splitlines()
    start, end, gesture = lines[1].split()
    lines[1] = f"{end} {start} {gesture}"
    path.write_text("\n".join(lines) + "\n")
    return path, 2, f"{end}-{start}"


def test_a_reversed_segment_is_said_to_be_reversed(root: Path) -> None:
    path, line, segment = _reverse_a_segment(root)
    with pytest.raises(JigsawsFormatError) as exc:
        load_jigsaws(root, tasks=TASK, strict=True)
    assert (exc.value.path, exc.value.line) == (path, line)
    message = str(exc.value)
    assert_one_line(message, f"{path} line {line}: segment {segment} is reversed")
    assert "outside" not in message
    code, err = _evaluate(root, "--strict")
    assert code == 2
    assert_one_line(err, f"{path} line {line}: segment {segment} is reversed")
    # The default mode loads the trial unlabelled, as for any bad transcription.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", JigsawsWarning)
        data = load_jigsaws(root, tasks=TASK)
    [skipped] = data.skipped
    assert (skipped.path, skipped.line) == (path, line)
    assert skipped.reason.startswith(f"segment {segment} is reversed")
    assert not data.trial(f"{TASK}_B001").transcribed


def test_a_segment_past_the_last_frame_is_clipped_to_it_and_listed(root: Path) -> None:
    """A transcription one frame longer than its recording lost every label of the trial
    (and --strict refused the data set); the frames that exist keep their labels."""
    kin = root / TASK / "kinematics" / "AllGestures" / f"{TASK}_B001.txt"
    path = root / TASK / "transcriptions" / f"{TASK}_B001.txt"
    n_frames = len(kin.read_text().splitlines())
    lines = path.read_text().splitlines()
    start, _, gesture = lines[-1].split()
    lines[-1] = f"{start} {n_frames + 2} {gesture}"
    path.write_text("\n".join(lines) + "\n")
    before = load_jigsaws(root, tasks=TASK)  # the default mode: the same, with no warning
    data = load_jigsaws(root, tasks=TASK, strict=True)
    trial = data.trial(f"{TASK}_B001")
    assert trial.transcribed and trial.gestures.shape == (n_frames,)
    assert trial.segments()[-1] == (int(start), n_frames, int(gesture[1:]))
    assert trial.gestures[int(start) - 1 :].tolist() == [int(gesture[1:])] * (
        n_frames - int(start) + 1
    )
    [clipped] = data.clipped
    assert (clipped.path, clipped.line, clipped.end, clipped.n_frames) == (
        path,
        len(lines),
        n_frames + 2,
        n_frames,
    )
    assert before.clipped == data.clipped and not data.skipped
    # A segment that starts past the last frame is still refused.
    lines[-1] = f"{n_frames + 1} {n_frames + 3} {gesture}"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(JigsawsFormatError, match="is outside frames"):
        load_jigsaws(root, tasks=TASK, strict=True)


def test_scoring_names_a_new_recording_it_cannot_read(root: Path) -> None:
    """With unrated=True (jigsaws score) a malformed recording that no meta file lists was
    filed as unlisted and left out with no word, even under --strict."""
    meta = root / TASK / meta_file(TASK)
    name = f"{TASK}_C001"
    meta.write_text("".join(line + "\n" for line in meta.read_text().splitlines()
                            if not line.startswith(name)))  # fmt: skip
    kin = root / TASK / "kinematics" / "AllGestures" / f"{name}.txt"
    rows = kin.read_text().splitlines()
    rows[4] = " ".join(["nan", *rows[4].split()[1:]])
    kin.write_text("\n".join(rows) + "\n")
    with pytest.raises(JigsawsFormatError) as exc:
        load_jigsaws(root, tasks=TASK, strict=True, unrated=True)
    assert (exc.value.path, exc.value.line) == (kin, 5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", JigsawsWarning)
        data = load_jigsaws(root, tasks=TASK, unrated=True)
    [skipped] = data.skipped
    assert skipped.path == kin and skipped.reason.endswith("recording not scored")
    assert name not in data.names and kin not in data.unlisted
    # An empty recording no meta file lists stays the release's dropped recording.
    kin.write_text("")
    data = load_jigsaws(root, tasks=TASK, strict=True, unrated=True)
    assert kin in data.unlisted and not data.skipped
