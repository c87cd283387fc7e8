"""Fuzzing the JIGSAWS reader with generated kinematics, meta and transcription files.

Each example writes a one-task tree: a good trial (B001) and a generated one (C001), whose
files are valid in some way (number formats, separators, CRLF or CR line ends, a
byte-order mark, trailing blank lines) or broken in exactly one known way. The contract:

- a valid file loads, with exactly the numbers written;
- a broken one is skipped with a ``JigsawsWarning`` and listed in ``skipped`` with its
  file, line and reason, and the good trial still loads;
- with ``strict=True`` the first problem raises ``JigsawsFormatError`` naming the file
  and line, and ``vrirl jigsaws evaluate --strict`` prints that one line and exits 2.
"""

from __future__ import annotations

import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from test_fuzz_settings import SCALES, assert_one_line, fuzz, run_cli
from vrirl.cli import main
from vrirl.datasets.jigsaws import N_COLUMNS, JigsawsFormatError, JigsawsWarning, load_jigsaws

TASK = "Knot_Tying"
GOOD, FUZZED = "Knot_Tying_B001", "Knot_Tying_C001"
META_LINE = "{name}\t\t{skill}\t{grs}\t\t\t2\t2\t2\t2\t3\t2"


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


# Tokens without whitespace or line ends (str.split and the line splitter would cut them),
# surrogates (not encodable) or a byte-order mark (stripped at the start of a file).
_TOKEN_CHARS = st.characters(
    exclude_categories=("Zs", "Zl", "Zp", "Cs"), exclude_characters="\ufeff\r\n"
).filter(lambda c: not c.isspace())
GARBAGE = st.text(_TOKEN_CHARS, min_size=1, max_size=8).filter(lambda t: not _is_float(t))
NOT_FINITE = st.sampled_from(["nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e999", "-1e400"])
FORMATS = ["{:.6f}", "{:.8e}", "{!r}", "{:g}", "{:+.3E}"]


@dataclass
class Problem:
    """One expected entry of ``skipped``: the file (``kin``, ``meta`` or ``transcription``
    of the generated trial), the line (None: the whole file) and a part of the reason."""

    file: str
    line: int | None
    reason: str


@dataclass
class Case:
    """A generated trial's files, and what loading them must give."""

    rows: list[list[str]]  # the kinematics tokens as written, one list per row
    kin: bytes
    meta: list[str]
    transcription: bytes | None
    meta_end: str = "\n"
    problems: list[Problem] = field(default_factory=list)  # in the order they are found
    loads: bool = True  # whether the generated trial loads
    transcribed: bool = False  # whether it loads with its gesture labels


@st.composite
def kinematics(draw: st.DrawFn) -> tuple[list[list[str]], bytes, Problem | None]:
    """Kinematics file bytes (valid, or with one problem) and the tokens written."""
    n_rows = draw(st.integers(1, 5))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    fmt = draw(st.sampled_from(FORMATS))
    rows = [[fmt.format(float(x)) for x in row] for row in rng.uniform(-1, 1, (n_rows, N_COLUMNS))]
    sep = draw(st.sampled_from([" ", "   ", "\t", " \t "]))
    end = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    bom = draw(st.booleans())
    problem: Problem | None = None
    lines = [sep.join(r) + draw(st.sampled_from(["", " ", "\t"])) for r in rows]
    kind = draw(st.sampled_from(KIN_MUTATIONS))
    i = draw(st.integers(0, n_rows - 1))  # the row at fault, 0-based
    j = draw(st.integers(0, N_COLUMNS - 1))
    if kind == "wrong column count":
        if draw(st.booleans()):
            del rows[i][j]
        else:
            rows[i].insert(j, fmt.format(0.5))
        lines[i] = sep.join(rows[i])
        problem = Problem("kin", i + 1, f"expected {N_COLUMNS} columns, got {len(rows[i])}")
    elif kind == "blank line between rows":
        lines.insert(i, "")
        problem = Problem("kin", i + 1, f"expected {N_COLUMNS} columns, got 0")
    elif kind == "non-numeric field":
        rows[i][j] = draw(GARBAGE)
        lines[i] = sep.join(rows[i])
        problem = Problem("kin", i + 1, f"non-numeric value {rows[i][j]!r} in column {j + 1}")
    elif kind == "undecodable bytes":
        rows[i][j] = "\ufffd"  # what the reader sees of the byte written below
        lines[i] = sep.join(rows[i])
        problem = Problem("kin", i + 1, f"non-numeric value {chr(0xFFFD)!r} in column {j + 1}")
    elif kind == "not finite":
        rows[i][j] = draw(NOT_FINITE)
        lines[i] = sep.join(rows[i])
        problem = Problem("kin", i + 1, f"non-finite value {rows[i][j]!r} in column {j + 1}")
    elif kind == "trailing garbage":
        junk = draw(st.lists(GARBAGE | st.just("\x00\x00\x00"), min_size=1, max_size=5))
        lines.append(sep.join(junk))
        problem = Problem("kin", n_rows + 1, f"expected {N_COLUMNS} columns, got {len(junk)}")
    elif kind == "truncated":
        # Cut inside the last row; a cut inside its final number would leave 76 fields
        # that parse, which no reader can tell from a complete row.
        keep = draw(st.integers(1, N_COLUMNS - 2))
        partial = rows[-1][keep][: draw(st.integers(0, len(rows[-1][keep]) - 1))]
        rows[-1] = rows[-1][:keep] + ([partial] if partial else [])
        lines[-1] = sep.join(rows[-1])
        end_of_file = draw(st.booleans())  # cut files rarely end with a line end
        text = end.join(lines) + (end if end_of_file else "")
        reason = f"expected {N_COLUMNS} columns, got {len(rows[-1])} (truncated final row)"
        return rows, _encode(text, bom), Problem("kin", n_rows, reason)
    elif kind == "empty":
        text = draw(st.sampled_from(["", "\n", "\r\n\r\n", "   \n\t\n"]))
        return [], _encode(text, bom), Problem("kin", None, "empty file")
    text = end.join(lines) + end * draw(st.integers(0, 3))
    data = _encode(text, bom)
    if kind == "undecodable bytes":
        data = data.replace("\ufffd".encode(), b"\xff", 1)
    return rows, data, problem


KIN_MUTATIONS = [
    "valid",
    "valid",
    "wrong column count",
    "blank line between rows",
    "non-numeric field",
    "undecodable bytes",
    "not finite",
    "trailing garbage",
    "truncated",
    "empty",
]


def _encode(text: str, bom: bool) -> bytes:
    return ("\ufeff" if bom else "").encode() + text.encode("utf-8")


@st.composite
def meta_lines(draw: st.DrawFn) -> tuple[list[str], Problem | None, bool]:
    """The meta file's lines (the good trial first), a problem, and whether the generated
    trial keeps a valid entry."""
    good = META_LINE.format(name=GOOD, skill="E", grs=20)
    fields = META_LINE.format(name=FUZZED, skill="N", grs=13).split("\t")
    kind = draw(
        st.sampled_from(
            [
                "valid",
                "valid",
                "missing field",
                "extra field",
                "skill",
                "score",
                "repeat",
                "disagreement",
            ]
        )
    )
    values = [f for f in fields if f]
    if kind == "missing field":
        del values[draw(st.integers(1, len(values) - 1))]
    elif kind == "extra field":
        values.insert(draw(st.integers(1, len(values))), draw(st.sampled_from(["2", "x", "E"])))
    elif kind == "skill":
        values[1] = draw(st.sampled_from(["X", "n", "e", "EE", "?", "Expert", "0"]))
    elif kind == "score":
        values[draw(st.integers(2, len(values) - 1))] = draw(NOT_FINITE | GARBAGE)
    line = draw(st.sampled_from(["\t\t", "\t", " "])).join(values)
    if kind == "valid":
        return [good, line], None, True
    if kind == "repeat":  # the same entry again: reported, the entry kept
        reason = f"repeated entry for {FUZZED} (first at line 2)"
        return [good, line, line], Problem("meta", 3, reason), True
    if kind == "disagreement":  # another skill or GRS: neither entry stands
        other = META_LINE.format(name=FUZZED, skill="I", grs=draw(st.integers(6, 30)))
        reason = f"entry for {FUZZED} disagrees with line 2"
        return [good, line, other], Problem("meta", 3, reason), False
    reason = {
        "missing field": "expected 9 fields",
        "extra field": "expected 9 fields",
        "skill": "skill must be one of N, I, E",
        "score": "is not a finite number",
    }[kind]
    return [good, line], Problem("meta", 2, reason), False


# Superscript and Arabic-Indic digits (str.isdigit accepts the first, int() only the
# second), wrong field counts, and numbers beyond int()'s 4300-digit limit.
BAD_TRANSCRIPTIONS = [
    "\u00b9 1 G1",
    "\u0661 1 G1",
    "1 1 G\u00b2",
    "1 1",
    "a b G1",
    "1 1 G1 x",
    f"{'9' * 5000} 1 G1",
    f"1 1 G{'9' * 5000}",
]


@st.composite
def transcriptions(draw: st.DrawFn, n_frames: int) -> tuple[bytes | None, Problem | None]:
    kinds = ["none", "valid", "overrun", "malformed", "outside", "overlap", "gesture"]
    kind = draw(st.sampled_from(kinds))
    if kind == "none":
        return None, None
    if kind == "valid":
        return f"1 {n_frames} G{draw(st.integers(1, 15))}\n".encode(), None
    if kind == "overrun":  # ends past the last frame: clipped to it, no problem
        return f"1 {n_frames + draw(st.integers(1, 10**6))} G1\n".encode(), None
    if kind == "outside":  # starts past the last frame
        start = n_frames + draw(st.integers(1, 10**6))
        text = f"{start} {start + draw(st.integers(0, 10))} G1\n"
        return text.encode(), Problem("transcription", 1, "is outside frames")
    if kind == "overlap":
        return b"1 1 G1\n1 1 G2\n", Problem("transcription", 2, "overlaps an earlier segment")
    if kind == "gesture":  # outside the dataset's G1-G15
        k = draw(st.sampled_from([0, 16, 99, 10**8]))
        return f"1 1 G{k}\n".encode(), Problem("transcription", 1, "is not one of G1-G15")
    bad = draw(st.sampled_from(BAD_TRANSCRIPTIONS))
    return (bad + "\n").encode(), Problem("transcription", 1, "expected 'start end G<k>'")


@st.composite
def cases(draw: st.DrawFn) -> Case:
    rows, kin, kin_problem = draw(kinematics())
    meta, meta_problem, has_entry = draw(meta_lines())
    meta_end = draw(st.sampled_from(["\n", "\r\n"]))
    meta_bom = draw(st.booleans())
    text, problem = None, None
    if kin_problem is None and rows:
        text, problem = draw(transcriptions(len(rows)))
    # The distributed meta files end with a blank line.
    case = Case(rows, kin, [("\ufeff" if meta_bom else "") + meta[0], *meta[1:], ""], text)
    case.meta_end = meta_end
    # The reader reads the meta file first, then the kinematics, then the transcription.
    if meta_problem is not None:
        case.problems.append(meta_problem)
    if not has_entry:
        case.problems.append(Problem("kin", None, "is malformed"))
        case.loads = False
    elif kin_problem is not None:
        case.problems.append(kin_problem)
        case.loads = False
    elif problem is not None:
        case.problems.append(problem)
    else:
        case.transcribed = text is not None
    return case


def _write(root: Path, case: Case) -> dict[str, Path]:
    task = root / TASK
    kin_dir = task / "kinematics" / "AllGestures"
    kin_dir.mkdir(parents=True)
    (task / "transcriptions").mkdir()
    good = np.round(np.random.default_rng(1).uniform(-1, 1, (3, N_COLUMNS)), 6)
    (kin_dir / f"{GOOD}.txt").write_text("".join("  ".join(map(str, r)) + "\n" for r in good))
    paths = {
        "kin": kin_dir / f"{FUZZED}.txt",
        "meta": task / f"meta_file_{TASK}.txt",
        "transcription": task / "transcriptions" / f"{FUZZED}.txt",
    }
    paths["kin"].write_bytes(case.kin)
    paths["meta"].write_bytes(case.meta_end.join(case.meta).encode())
    if case.transcription is not None:
        paths["transcription"].write_bytes(case.transcription)
    return paths


@SCALES
def test_generated_trials_load_or_are_skipped_and_listed(scale: int) -> None:
    @fuzz(150, scale)
    @given(cases())
    def check(case: Case) -> None:
        with tempfile.TemporaryDirectory() as tmp:
            paths = _write(Path(tmp), case)
            with warnings.catch_warnings(record=True) as record:
                warnings.simplefilter("always")
                data = load_jigsaws(tmp, tasks=TASK)
        assert all(issubclass(w.category, JigsawsWarning) for w in record)
        assert [str(w.message) for w in record] == [str(s) for s in data.skipped]
        got = [(s.path, s.line) for s in data.skipped]
        assert got == [(paths[p.file], p.line) for p in case.problems], data.skipped
        for skipped, problem in zip(data.skipped, case.problems, strict=True):
            assert problem.reason in skipped.reason
            assert_one_line(str(skipped), str(skipped.path))
        assert GOOD in data.names and (FUZZED in data.names) == case.loads
        if case.loads:
            trial = data.trial(FUZZED)
            expected = np.array([[float(t) for t in r] for r in case.rows])
            np.testing.assert_array_equal(trial.kinematics, expected)
            assert trial.transcribed == case.transcribed

    check()


@SCALES
def test_strict_mode_raises_at_the_first_problem_naming_file_and_line(scale: int) -> None:
    @fuzz(100, scale)
    @given(cases())
    def check(case: Case) -> None:
        with tempfile.TemporaryDirectory() as tmp:
            paths = _write(Path(tmp), case)
            if not case.problems:
                assert FUZZED in load_jigsaws(tmp, tasks=TASK, strict=True).names
                return
            first = case.problems[0]
            with pytest.raises(JigsawsFormatError) as info:
                load_jigsaws(tmp, tasks=TASK, strict=True)
        where = f"{paths[first.file]}" + ("" if first.line is None else f" line {first.line}:")
        assert_one_line(str(info.value), where, first.reason)
        assert (info.value.path, info.value.line) == (paths[first.file], first.line)

    check()


@SCALES
def test_vrirl_jigsaws_strict_prints_one_line_and_exits_2(scale: int) -> None:
    @fuzz(15, scale)
    @given(cases().filter(lambda c: bool(c.problems)))
    def check(case: Case) -> None:
        with tempfile.TemporaryDirectory() as tmp:
            paths = _write(Path(tmp) / "root", case)
            argv = ["jigsaws", "evaluate", "--root", str(Path(tmp) / "root"), "--task", TASK]
            code, err = run_cli(main, [*argv, "--strict", "--quiet", "--out", f"{tmp}/out"])
        first = case.problems[0]
        assert code == 2, err
        line = "" if first.line is None else f" line {first.line}"
        assert_one_line(err, f"{paths[first.file]}{line}", first.reason)

    check()
