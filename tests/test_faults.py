"""Fault injection: ``vrirl`` SIGKILLed at named points, then resumed.

Each kill point (``tests/faults.py``: inside a checkpoint write, inside each report file's
write, between two renames of a report, between optimiser steps, inside k-means, inside a
JIGSAWS fold, inside a finished fold's write) is hit deterministically in a real process.
After the kill every file in the report directory is complete (the old version or the
new one: only temporaries can be torn), and ``--resume`` either gives the uninterrupted
run's result or refuses on one line naming the file that is missing. The default run
tests a sample of the points; ``-m slow`` tests every one.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from vrirl.checkpoint import FORMAT, load_checkpoint
from vrirl.cli import main
from vrirl.cli.report_dir import LOCK_NAME
from vrirl.datasets.synthetic import write_synthetic_jigsaws
from vrirl.report import _TMP_NAME

FAULTS = Path(__file__).parent / "faults.py"
PNG_END = b"IEND\xaeB`\x82"
# Keys that time a run, say it was resumed or read the machine's free memory: everything
# else must be equal.
UNTIMED = {
    "seconds",
    "fit_seconds",
    "total_seconds",
    "kmeans_seconds",
    "resumed",
    "resume",
    "memory_plan",
}

GRID = [
    "grid",
    "--dims=2",
    "--size=4",
    "--objects=2",
    "--trajectories=30",
    "--length=4",
    "--steps=30",
    "--eval-every=5",
    "--checkpoint-every=10",
    "--hidden=8",
    "--threads=1",
    "--quiet",
]
JIGSAWS_TINY = (
    "--n-actions 12 --epochs 2 --hidden 8,8 --batch-size 32 --schemes SuperTrialOut --threads 1 "
    "--quiet"
)

slow = pytest.mark.slow
# (kill point, what --resume gives: "same" result, or the refusal's missing file)
GRID_POINTS = [
    (["step", 5], "checkpoint.pt"),  # before the first checkpoint
    (["write", "checkpoint.pt", 2, 0.5], "same"),
    (["write", "metrics.json", 1, 0.5], "same"),
    pytest.param(["write", "config.json", 1, 0.5], "config.json", marks=slow),
    pytest.param(["step", 15], "same", marks=slow),
    pytest.param(["write", "checkpoint.pt", 1, 0.5], "checkpoint.pt", marks=slow),
    pytest.param(["written", "checkpoint.pt", 1], "same", marks=slow),
    pytest.param(["step", 11], "same", marks=slow),
    pytest.param(["step", 30], "same", marks=slow),
    pytest.param(["write", "checkpoint.pt", 3, 0.5], "same", marks=slow),  # the final one
    pytest.param(["write", "checkpoint.pt", 2, 0.01], "same", marks=slow),
    pytest.param(["write", "checkpoint.pt", 2, 0.99], "same", marks=slow),
    pytest.param(["write", "model.pt", 1, 0.5], "same", marks=slow),
    pytest.param(["write", "arrays.npz", 1, 0.5], "same", marks=slow),
    pytest.param(["write", "reward_scatter.png", 1, 0.5], "same", marks=slow),
    pytest.param(["write", "history.json", 1, 0.5], "same", marks=slow),
    pytest.param(["written", "metrics.json", 1], "same", marks=slow),
    pytest.param(["renamed", "arrays.npz", 1], "same", marks=slow),  # report half renamed
    pytest.param(["renamed", "metrics.json", 1], "same", marks=slow),
]
JIGSAWS_POINTS = [
    (["fold", 3], "same"),
    pytest.param(["write", "config.json", 1, 0.5], "config.json", marks=slow),
    pytest.param(["write", "manifest.json", 1, 0.5], "manifest.json", marks=slow),
    # Before its first fold is stored a run has written nothing to continue from (an
    # earlier run's folds in the folder stay as they were until then).
    pytest.param(["kmeans", 1], "folds", marks=slow),
    pytest.param(["kmeans", 4], "same", marks=slow),
    pytest.param(["fold", 1], "folds", marks=slow),
    pytest.param(["fold", 16], "same", marks=slow),  # the last of 16: all experts
    pytest.param(["write", "fold.pt", 2, 0.5], "same", marks=slow),
    pytest.param(["write", "pipeline.pt", 5, 0.5], "same", marks=slow),
    pytest.param(["written", "fold.pt", 10], "same", marks=slow),
    pytest.param(["write", "trials.csv", 1, 0.5], "same", marks=slow),
    pytest.param(["write", "metrics.json", 1, 0.5], "same", marks=slow),
    pytest.param(["renamed", "trials.csv", 1], "same", marks=slow),
]


@pytest.fixture(autouse=True)
def _keep_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


class Zygote:
    """``tests/faults.py`` as a server: one import of vrirl, a fork per killed run."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, str(FAULTS)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )

    def run(self, point: list[Any], argv: list[str], log: Path) -> dict[str, int]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        job = {"point": point, "argv": argv, "log": str(log)}
        self.proc.stdin.write(json.dumps(job) + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def close(self) -> None:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=60)
        self.proc.stdout.close()


@pytest.fixture(scope="module")
def zygote():
    z = Zygote()
    yield z
    z.close()


def complete_files(out: Path) -> tuple[list[Path], list[Path]]:
    """Check every file under ``out`` is whole; return (files, leftover temporaries)."""
    files, temporaries = [], []
    for path in sorted(p for p in out.rglob("*") if p.is_file()):
        if _TMP_NAME.fullmatch(path.name):
            temporaries.append(path)
            continue
        if path.name == LOCK_NAME:  # a killed run's lock: stale, taken over on resume
            continue
        files.append(path)
        data = path.read_bytes()
        if path.suffix == ".json":
            json.loads(data)
        elif path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                for key in z.files:
                    z[key]
        elif path.suffix == ".pt":
            state = torch.load(path, map_location="cpu", weights_only=True)
            if isinstance(state, dict) and state.get("format") == FORMAT:
                load_checkpoint(path)  # its digest too
        elif path.suffix == ".png":
            assert data.startswith(b"\x89PNG") and data.endswith(PNG_END), path
        else:  # .csv, .md
            assert data.decode("utf-8").endswith("\n"), path
    return files, temporaries


def same(a: Any, b: Any, where: str = "") -> None:
    """Equal JSON trees, floats to a relative 1e-6, timing keys (``UNTIMED``) aside."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert set(a) - UNTIMED == set(b) - UNTIMED, where
        for k in set(a) - UNTIMED:
            same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list) and isinstance(b, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            same(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-7), (where, a, b)
    else:
        assert a == b, (where, a, b)


def _json(path: Path, out: Path) -> Any:
    """A report's JSON file, its own directory's name replaced by ``<out>``."""
    return json.loads(path.read_text().replace(str(out), "<out>"))


def same_report(got: Path, want: Path) -> None:
    """``got`` holds the files of ``want``, with the same numbers (``same``)."""
    names = {p.relative_to(want) for p in want.rglob("*") if p.is_file()}
    assert names == {p.relative_to(got) for p in got.rglob("*") if p.is_file()}
    for name in names:
        if name.suffix == ".json":
            same(_json(got / name, got), _json(want / name, want), str(name))
        elif name.suffix == ".npz":
            with np.load(got / name) as g, np.load(want / name) as w:
                assert g.files == w.files
                for key in w.files:
                    np.testing.assert_allclose(g[key], w[key], rtol=1e-6, atol=1e-7)
        elif name.suffix in (".csv", ".md"):
            assert (got / name).read_text() == (want / name).read_text(), name


def kill_and_resume(
    zygote: Zygote, point: list[Any], expect: str, argv: list[str], out: Path, ref: Path
) -> None:
    answer = zygote.run(point, [*argv, f"--out={out}"], out.parent / "log.txt")
    assert answer == {"signal": 9}, (answer, (out.parent / "log.txt").read_text()[-2000:])
    complete_files(out)  # nothing torn; temporaries allowed
    resume = [argv[0], argv[1]] if argv[0] == "jigsaws" else [argv[0]]
    code = main([*resume, f"--resume={out}", "--quiet"])
    if expect != "same":
        assert code == 2
        return
    assert code == 0
    _, temporaries = complete_files(out)
    assert temporaries == [] and not (out / LOCK_NAME).exists()
    same_report(out, ref)


def _reference(tmp_path_factory: Any, name: str, argv: list[str]) -> Path:
    """The uninterrupted run's report folder, that a killed and resumed one must equal."""
    ref = tmp_path_factory.mktemp("ref") / name
    assert main([*argv, f"--out={ref}"]) == 0
    return ref


@pytest.fixture(scope="module")
def grid_ref(tmp_path_factory):
    return _reference(tmp_path_factory, "grid", GRID)


@pytest.mark.parametrize(("point", "expect"), GRID_POINTS)
def test_a_killed_grid_run_resumes_or_names_what_is_missing(
    zygote, grid_ref, tmp_path, capsys, point, expect
):
    kill_and_resume(zygote, point, expect, GRID, tmp_path / "run", grid_ref)
    err = capsys.readouterr().err
    if expect != "same":
        assert err.count("\n") == 1 and f"({expect} is missing)" in err, err


MIXTURE = [
    "grid",
    "--dims=2",
    "--size=5",
    "--objects=2",
    "--trajectories=60",
    "--length=5",
    "--steps=40",
    "--em-steps=10",
    "--em-iterations=3",
    "--em-restarts=2",
    "--eval-every=10",
    "--hidden=8",
    "--intentions=2",
    "--threads=1",
    "--quiet",
]
# The EM state is saved after each of the 3 iterations; the first save may not finish.
MIXTURE_POINTS = [
    (["write", "checkpoint.pt", 2, 0.5], "same"),
    pytest.param(["write", "checkpoint.pt", 1, 0.5], "checkpoint.pt", marks=slow),
    pytest.param(["written", "checkpoint.pt", 3], "same", marks=slow),
    pytest.param(["write", "metrics.json", 1, 0.5], "same", marks=slow),
]


@pytest.fixture(scope="module")
def mixture_ref(tmp_path_factory):
    return _reference(tmp_path_factory, "mixture", MIXTURE)


@pytest.mark.parametrize(("point", "expect"), MIXTURE_POINTS)
def test_a_killed_mixture_resumes_from_its_last_em_iteration(
    zygote, mixture_ref, tmp_path, capsys, point, expect
):
    """Several intentions saved no EM state: a killed mixture started again. Its report
    after --resume is the uninterrupted run's; a fresh run over it is refused."""
    out = tmp_path / "run"
    if expect == "same" and point[0] == "write" and point[1] == "checkpoint.pt":
        zygote.run(point, [*MIXTURE, f"--out={out}"], out.parent / "log0.txt")
        assert main([*MIXTURE, f"--out={out}"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "stopped after EM iteration 1" in err, err
        shutil.rmtree(out)
    kill_and_resume(zygote, point, expect, MIXTURE, out, mixture_ref)
    err = capsys.readouterr().err
    if expect != "same":
        assert err.count("\n") == 1 and f"({expect} is missing)" in err, err


@pytest.fixture(scope="module")
def jigsaws_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("jigsaws") / "data"
    write_synthetic_jigsaws(root, scale=0.05, seed=1, tasks=["Suturing"])
    return root


@pytest.fixture(scope="module")
def jigsaws_ref(jigsaws_root, tmp_path_factory):
    ref = tmp_path_factory.mktemp("ref") / "jigsaws"
    argv = ["jigsaws", "evaluate", f"--root={jigsaws_root}", "--task=Suturing"]
    assert main([*argv, *JIGSAWS_TINY.split(), f"--out={ref}"]) == 0
    return ref


@pytest.mark.parametrize(("point", "expect"), JIGSAWS_POINTS)
def test_a_killed_jigsaws_evaluation_resumes_from_its_finished_folds(
    zygote, jigsaws_root, jigsaws_ref, tmp_path, capsys, point, expect
):
    argv = ["jigsaws", "evaluate", f"--root={jigsaws_root}", "--task=Suturing"]
    argv += JIGSAWS_TINY.split()
    out = tmp_path / "run"
    kill_and_resume(zygote, point, expect, argv, out, jigsaws_ref)
    err = capsys.readouterr().err
    if expect != "same":
        assert err.count("\n") == 1 and f"({expect} is missing)" in err, err
        return
    for task in ("Suturing",):
        got = torch.load(out / "models" / task / "model.pt", weights_only=True)["state_dict"]
        want = torch.load(jigsaws_ref / "models" / task / "model.pt", weights_only=True)
        for key, value in want["state_dict"].items():
            torch.testing.assert_close(got[key], value, rtol=1e-6, atol=1e-7)


def test_a_resume_on_changed_data_is_refused_naming_the_difference(
    jigsaws_root, jigsaws_ref, tmp_path, capsys
):
    root, out = tmp_path / "data", tmp_path / "run"
    shutil.copytree(jigsaws_root, root)
    shutil.copytree(jigsaws_ref, out)
    kin = sorted((root / "Suturing" / "kinematics" / "AllGestures").glob("*.txt"))[0]
    rows = kin.read_text().splitlines()
    rows[0] = " ".join(["1.0", *rows[0].split()[1:]])  # one number of one trial changed
    kin.write_text("\n".join(rows) + "\n")
    config = json.loads((out / "config.json").read_text())
    config["options"]["root"] = str(root)
    (out / "config.json").write_text(json.dumps(config))
    capsys.readouterr()
    assert main(["jigsaws", "evaluate", f"--resume={out}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert (
        f"--resume {out}: {out / 'folds'}: the finished folds are of other settings or data: "
        in err
    )
    assert "data_sha256: saved '" in err, err


def test_a_fresh_run_killed_before_its_first_checkpoint_leaves_the_old_options(
    zygote, grid_ref, tmp_path
):
    """A fresh run (another seed) over a finished one's folder replaces config.json at
    its start; killed outright before its first checkpoint, it left the old run's
    checkpoint beside its own options, and --resume was refused as "a different fit".
    The next command puts the old options back, so the old run resumes."""
    out = tmp_path / "run"
    shutil.copytree(grid_ref, out)
    old = (out / "config.json").read_bytes()
    answer = zygote.run(["step", 5], [*GRID, "--seed=9", f"--out={out}"], tmp_path / "log.txt")
    assert answer == {"signal": 9}
    assert (out / "config.json").read_bytes() != old  # the killed run's options
    assert main(["grid", f"--resume={out}", "--quiet"]) == 0
    assert (out / "config.json").read_bytes() == old
    assert not (out / ".config.previous.json").exists()
    # The old run's report again (its config.json names the folder it was copied from).
    same(_json(out / "metrics.json", out), _json(grid_ref / "metrics.json", grid_ref), "metrics")
