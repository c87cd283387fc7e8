"""``--tensorboard DIR``: a training subcommand's history rows as TensorBoard scalars."""

from __future__ import annotations

import json

import pytest

from vrirl.cli import main

event_accumulator = pytest.importorskip(
    "tensorboard.backend.event_processing.event_accumulator", reason="the tensorboard extra"
)

GRID = "--dims 2 --size 5 --objects 3 --trajectories 200 --length 5 --eval-every 10"


def _scalars(log_dir) -> dict[str, list[tuple[int, float]]]:
    acc = event_accumulator.EventAccumulator(str(log_dir))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_grid_logs_every_history_row(tmp_path):
    out, logs = tmp_path / "run", tmp_path / "tb"
    argv = ["grid", *GRID.split(), "--steps", "30", "--quiet", "--device", "cpu"]
    assert main([*argv, "--out", str(out), "--tensorboard", str(logs)]) == 0
    history = json.loads((out / "history.json").read_text())
    rows = history if isinstance(history, list) else history["history"]
    scalars = _scalars(logs)
    assert {"loss", "holdout_loss", "pearson", "seconds", "seconds_per_step"} <= set(scalars)
    assert [s for s, _ in scalars["loss"]] == [r["step"] for r in rows]
    assert [v for _, v in scalars["pearson"]] == pytest.approx([r["pearson"] for r in rows])
    assert len(scalars["seconds_per_step"]) == len(rows) - 1


def test_rl_logs_the_q_error_and_level(tmp_path):
    logs = tmp_path / "tb"
    grid = GRID.replace(" --trajectories 200 --length 5", "")  # RL takes no demonstrations
    argv = ["grid", "--mode", "rl", *grid.split(), "--steps", "20", "--quiet", "--device", "cpu"]
    argv += ["--optimizer", "adam"]  # the annealed level (gn's is the hard max throughout)
    assert main([*argv, "--out", str(tmp_path / "run"), "--tensorboard", str(logs)]) == 0
    assert {"loss", "q_error", "k"} <= set(_scalars(logs))


def test_a_log_dir_that_is_a_file_is_refused_naming_the_flag(tmp_path, capsys):
    taken = tmp_path / "taken"
    taken.write_text("the user's file\n")
    argv = ["grid", *GRID.split(), "--steps", "5", "--quiet", "--out", str(tmp_path / "run")]
    for log_dir, message in ((taken, "not a folder"), (taken / "sub", "Not a directory")):
        assert main([*argv, "--tensorboard", str(log_dir)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"--tensorboard {log_dir}: {message}" in err, err
    assert taken.read_text() == "the user's file\n"
