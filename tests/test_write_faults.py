"""A full disk, a read-only report directory, two runs on one --out, a diverging fit.

Each is one line on stderr and exit status 2, and what was on disk before stays intact.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from vrirl.cli import main
from vrirl.cli.errors import CliError
from vrirl.cli.report_dir import (
    LOCK_NAME,
    claim_out,
    release_out,
)
from vrirl.report import WriteError, atomic_group, atomic_remove, atomic_write_text

GRID = [
    "grid",
    "--dims=2",
    "--size=4",
    "--objects=2",
    "--trajectories=30",
    "--length=4",
    "--steps=20",
    "--eval-every=5",
    "--checkpoint-every=10",
    "--hidden=8",
    "--threads=1",
    "--quiet",
]


@pytest.fixture(autouse=True)
def _keep_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def _snapshot(out: Path) -> dict[Path, bytes]:
    return {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}


class FullDisk:
    """``os.fdopen`` whose files take ``free`` bytes in all, then raise ENOSPC."""

    def __init__(self, free: int) -> None:
        self.free, self.real = free, os.fdopen

    def __call__(self, fd: int, *args, **kwargs):
        fh, disk = self.real(fd, *args, **kwargs), self

        class File:
            def __enter__(self):
                return self

            def __exit__(self, *exc):
                fh.close()

            def write(self, data: bytes) -> int:
                if len(data) > disk.free:
                    fh.write(bytes(data)[: disk.free])
                    disk.free = 0
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                disk.free -= len(data)
                return fh.write(data)

            def __getattr__(self, name):
                return getattr(fh, name)

        return File()


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("grid") / "run"
    assert main([*GRID, f"--out={out}"]) == 0
    return out


# The report's files in the order a run writes them (the model, then write_report's).
REPORT = ["model.pt", "arrays.npz", "reward_scatter.png", "learning_curve.png", "history.json"]


# The disk fills inside each file of the report in turn: the bytes free are those of the
# files written before it, plus one.
@pytest.mark.parametrize(
    "full_at",
    [
        "model.pt",
        pytest.param("arrays.npz", marks=pytest.mark.slow),
        pytest.param("reward_scatter.png", marks=pytest.mark.slow),
        "learning_curve.png",
        pytest.param("history.json", marks=pytest.mark.slow),
        "metrics.json",
    ],
)
def test_a_full_disk_is_one_line_and_leaves_the_previous_report(
    finished, tmp_path, monkeypatch, capsys, full_at
):
    out = tmp_path / "run"
    out.mkdir()
    for path, data in _snapshot(finished).items():
        (out / path).write_bytes(data)
    before = _snapshot(out)
    order = [*REPORT, "metrics.json"]
    free = sum(len(before[Path(n)]) for n in order[: order.index(full_at)]) + 1
    capsys.readouterr()
    with monkeypatch.context() as m:
        m.setattr(os, "fdopen", FullDisk(free))
        code = main(["grid", f"--resume={out}", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert err == f"vrirl grid: error: {out / full_at}: cannot write (No space left on device)\n"
    assert _snapshot(out) == before  # every file as it was, no temporary, no lock


def test_a_full_disk_during_a_checkpoint_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    out = tmp_path / "run"
    real = os.fdopen
    calls = {"n": 0}

    def fdopen(fd, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:  # config.json, the step-10 checkpoint, then this: step 20's
            return FullDisk(100)(fd, *args, **kwargs)
        return real(fd, *args, **kwargs)

    monkeypatch.setattr(os, "fdopen", fdopen)
    assert main([*GRID, "--steps=30", f"--out={out}"]) == 2
    monkeypatch.undo()
    from vrirl.checkpoint import load_checkpoint

    assert load_checkpoint(out / "checkpoint.pt")["step"] == 10
    assert main(["grid", f"--resume={out}", "--quiet"]) == 0


def test_a_group_of_writes_is_all_or_nothing(tmp_path, monkeypatch):
    atomic_write_text(tmp_path / "a.txt", "old a\n")
    atomic_write_text(tmp_path / "b.txt", "old b\n")
    monkeypatch.setattr(os, "fdopen", FullDisk(8))
    with pytest.raises(WriteError) as info, atomic_group():
        atomic_write_text(tmp_path / "a.txt", "new a\n")
        atomic_write_text(tmp_path / "b.txt", "new b\n")
    monkeypatch.undo()
    assert info.value.errno == errno.ENOSPC and info.value.path == tmp_path / "b.txt"
    assert str(info.value) == f"{tmp_path / 'b.txt'}: cannot write (No space left on device)"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]
    assert (tmp_path / "a.txt").read_text() == "old a\n"


def test_a_rename_that_fails_puts_the_group_back(tmp_path):
    # Every file is written; then the third rename fails (its destination is a directory):
    # the two renamed before it are put back, a new file is removed, nothing is left over.
    atomic_write_text(tmp_path / "a.txt", "old a\n")
    atomic_write_text(tmp_path / "c.txt", "old c\n")
    (tmp_path / "d.txt").mkdir()
    atomic_write_text(tmp_path / "e.txt", "old e\n")
    with pytest.raises(WriteError) as info, atomic_group():
        atomic_remove(tmp_path / "e.txt")  # a removal waits for the group's renames
        atomic_write_text(tmp_path / "a.txt", "new a\n")
        atomic_write_text(tmp_path / "b.txt", "new b\n")
        atomic_write_text(tmp_path / "d.txt", "new d\n")
        atomic_write_text(tmp_path / "c.txt", "new c\n")
    assert info.value.path == tmp_path / "d.txt"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "c.txt", "d.txt", "e.txt"]
    assert (tmp_path / "a.txt").read_text() == "old a\n"
    assert (tmp_path / "c.txt").read_text() == "old c\n"
    with atomic_group():  # and a group that succeeds leaves no second name behind
        atomic_remove(tmp_path / "e.txt")
        assert (tmp_path / "e.txt").is_file()  # until the group ends
        atomic_write_text(tmp_path / "a.txt", "new a\n")
        atomic_remove(tmp_path / "a.txt")  # the group writes it too: it stays
        atomic_remove(tmp_path / "d.txt")  # a folder: left, and the group is not failed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "c.txt", "d.txt"]
    assert (tmp_path / "a.txt").read_text() == "new a\n"


@pytest.mark.parametrize("name", ["SIGINT", "SIGTERM"])
def test_a_signal_between_a_groups_renames_waits_for_the_last(tmp_path, monkeypatch, name):
    """A SIGINT after the first rename stopped the group there: the folder held the new
    a.txt beside the old b.txt and c.txt, two runs' files. SIGTERM (what kill, timeout and
    schedulers send) was not held at all. The group now completes, then the signal is
    answered: Ctrl-C's ``KeyboardInterrupt``, or the console script's ``Terminated``."""
    import signal

    from vrirl.interrupts import Terminated, terminate_as_interrupt

    sig = getattr(signal, name)
    for stem in ("a", "b", "c"):
        atomic_write_text(tmp_path / f"{stem}.txt", f"old {stem}\n")
    real = os.replace
    renames = []

    def replace(src, dst):
        real(src, dst)
        renames.append(dst)
        if len(renames) == 1:
            signal.raise_signal(sig)  # between two renames

    monkeypatch.setattr(os, "replace", replace)
    inherited = signal.getsignal(sig)
    # Python's own Ctrl-C handler, whatever this process was started with (a job started
    # in the background of a script starts with SIGINT ignored); the console's SIGTERM's.
    if sig == signal.SIGINT:
        signal.signal(sig, signal.default_int_handler)
    else:
        terminate_as_interrupt()
    try:
        expected = KeyboardInterrupt if sig == signal.SIGINT else Terminated
        with pytest.raises(expected), atomic_group():
            for stem in ("a", "b", "c"):
                atomic_write_text(tmp_path / f"{stem}.txt", f"new {stem}\n")
        if sig == signal.SIGINT:
            assert signal.getsignal(sig) is signal.default_int_handler
    finally:
        signal.signal(sig, inherited)
    monkeypatch.undo()
    assert len(renames) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt", "c.txt"]
    assert {(tmp_path / f"{n}.txt").read_text() for n in "abc"} == {f"new {n}\n" for n in "abc"}


def test_a_second_sigterm_does_not_cut_the_first_ones_clean_up_short() -> None:
    # Schedulers send several: the handler, left in place, raised again inside the clean-up
    # (a finally, an exit handler), with a traceback and status 1.
    import signal

    from vrirl.interrupts import Terminated, terminate_as_interrupt

    inherited = signal.getsignal(signal.SIGTERM)
    terminate_as_interrupt()
    try:
        with pytest.raises(Terminated):
            signal.raise_signal(signal.SIGTERM)
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
        signal.raise_signal(signal.SIGTERM)  # ignored: the first one's clean-up goes on
    finally:
        signal.signal(signal.SIGTERM, inherited)


def test_a_sigterm_during_training_ends_it_as_ctrl_c_does_and_it_resumes(tmp_path):
    """Status 143 and one line, no temporaries and no lock left; --resume continues."""
    import signal
    import time

    out = tmp_path / "run"
    argv = [sys.executable, "-m", "vrirl", "grid", "--dims", "2", "--size", "5"]
    argv += ["--objects", "2", "--trajectories", "200", "--steps", "1500", "--holdout", "0"]
    argv += ["--threads", "1", "--eval-every", "10", "--checkpoint-every", "10", "--quiet"]
    argv += ["--out", str(out)]
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (out / "checkpoint.pt").is_file():
        time.sleep(0.05)
    assert proc.poll() is None
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert err.strip().splitlines() == ["vrirl grid: terminated"]
    left = sorted(p.name for p in out.iterdir())
    assert not [n for n in left if n.endswith(".tmp") or n == ".vrirl.lock"], left
    assert "checkpoint.pt" in left and "config.json" in left and "metrics.json" not in left
    resumed = [sys.executable, "-m", "vrirl", "grid", f"--resume={out}", "--quiet"]
    done = subprocess.run(resumed, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert json.loads((out / "metrics.json").read_text())["steps"] == 1500


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_a_read_only_report_directory_is_one_line(finished, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    for path, data in _snapshot(finished).items():
        (out / path).write_bytes(data)
    before = _snapshot(out)
    out.chmod(0o555)
    try:
        capsys.readouterr()
        assert main(["grid", f"--resume={out}", "--quiet"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"--out {out}: directory is not writable" in err
    finally:
        out.chmod(0o755)
    assert _snapshot(out) == before


def test_a_read_only_file_system_write_is_one_line(tmp_path, monkeypatch, capsys):
    """What a read-only mount gives (EROFS) where chmod cannot take the right away."""

    def mkstemp(*args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr("tempfile.mkstemp", mkstemp)
    assert main([*GRID, f"--out={tmp_path / 'run'}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert f"{tmp_path / 'run' / 'config.json'}: cannot write (Read-only file system)" in err


# Another vrirl run holding the lock, as claim_out takes it (flock, then its pid), in a
# process of its own: flock is per open file, and a plain Python process starts at once.
HOLDER = """
import fcntl, os, sys
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)
fcntl.flock(fd, fcntl.LOCK_EX)
os.write(fd, b"%d\\n" % os.getpid())
print("held", flush=True)
sys.stdin.read()
"""


def test_a_second_run_on_the_same_out_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(out / LOCK_NAME)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline() == "held\n"
        capsys.readouterr()
        assert main([*GRID, f"--out={out}"]) == 2
        err = capsys.readouterr().err
        assert err == (
            f"vrirl grid: error: --out {out}: another vrirl run (process {holder.pid}) is "
            f"writing to this directory (lock file {out / LOCK_NAME})\n"
        )
        assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]  # nothing written
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)
        holder.stdout.close()
    try:  # its process gone, the lock is free
        assert claim_out(out) == out / LOCK_NAME
    finally:
        release_out()
    assert not (out / LOCK_NAME).exists()


def test_a_stale_lock_of_a_dead_process_is_taken_over(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        text=True,
        capture_output=True,
        check=True,
    )
    (out / LOCK_NAME).write_text(dead.stdout)  # as a SIGKILLed run leaves it
    (out / ".metrics.json.abcd1234.tmp").write_bytes(b"{torn")  # and its temporary
    try:
        assert claim_out(out) == out / LOCK_NAME
        assert (out / LOCK_NAME).read_text() == f"{os.getpid()}\n"
        assert not (out / ".metrics.json.abcd1234.tmp").exists()
        assert claim_out(out) == out / LOCK_NAME  # this process already holds it
    finally:
        release_out()
    assert not (out / LOCK_NAME).exists()


def test_a_run_in_a_parent_folder_leaves_a_nested_runs_temporaries(tmp_path):
    """Claiming --out P deleted every temporary below P, a live run's in P/inner among
    them: its checkpoint's rename then failed ("cannot write")."""
    out, inner = tmp_path / "parent", tmp_path / "parent" / "inner"
    (inner / "models").mkdir(parents=True)
    (inner / LOCK_NAME).write_text("12345\n")  # another run's folder, live or not
    live = inner / ".checkpoint.pt.abcd1234.tmp"
    deeper = inner / "models" / ".model.pt.abcd1234.tmp"
    (out / "models").mkdir()
    own = out / "models" / ".model_0.pt.abcd1234.tmp"  # this folder's own, a killed writer's
    for tmp in (live, deeper, own):
        tmp.write_bytes(b"half")
    try:
        claim_out(out)
    finally:
        release_out()
    assert live.exists() and deeper.exists()
    assert not own.exists()


def test_a_lock_that_cannot_be_created_is_one_line(tmp_path, monkeypatch):
    out = tmp_path / "run"
    out.mkdir()
    real = os.open

    def refuse(path, *args, **kwargs):
        if str(path).endswith(LOCK_NAME):
            raise OSError(errno.EACCES, os.strerror(errno.EACCES))
        return real(path, *args, **kwargs)

    monkeypatch.setattr(os, "open", refuse)
    with pytest.raises(CliError, match=r"cannot create \.vrirl\.lock \(Permission denied\)"):
        claim_out(out)


def test_a_diverging_fit_stops_with_the_step_and_quantity(tmp_path, capsys):
    # lr 1e30: the first update sends the parameters to ~1e30 and the second step's loss
    # (or gradient) overflows.
    code = main([*GRID, "--lr=1e30", f"--out={tmp_path / 'run'}"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert "the fit diverged at step " in err and (" loss became" in err or "gradient" in err)


def test_a_diverged_fit_leaves_the_folder_as_its_report(finished, tmp_path, capsys):
    """A fresh run over a finished one that diverged left its own unfinished checkpoint
    and options beside the old report: the next fresh run was refused as "unfinished", and
    --resume (which keeps --lr) diverged again. Its checkpoint goes, and the options are
    the old run's again."""
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.name != "checkpoint.pt"}
    argv = [*GRID, "--lr=1e30", "--checkpoint-every=1", f"--out={out}"]
    assert main(argv) == 2
    assert "the fit diverged at step " in capsys.readouterr().err
    assert not (out / "checkpoint.pt").exists()
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert main([*GRID, f"--out={out}"]) == 0  # not refused as an unfinished run
