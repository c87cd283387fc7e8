"""The `vrirl grid` and `vrirl fit` subcommands on tiny budgets, and their error paths."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import write_grid_files
from test_fuzz_settings import assert_one_line, run_cli
from vrirl.cli import main

TINY = [
    "--dims",
    "2",
    "--size",
    "5",
    "--objects",
    "3",
    "--trajectories",
    "300",
    "--length",
    "5",
    "--steps",
    "40",
    "--eval-every",
    "10",
    "--quiet",
    "--device",
    "cpu",
]


def test_grid_irl_writes_the_report(tmp_path):
    out = tmp_path / "run"
    assert main(["grid", *TINY, "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for key in (
        "pearson",
        "spearman",
        "evd",
        "nll",
        "steps",
        "fit_seconds",
        "total_seconds",
        "seed",
        "config",
    ):
        assert key in metrics, key
    assert metrics["config"]["dims"] == 2 and metrics["seed"] == 0
    with np.load(out / "arrays.npz") as arrays:
        assert set(arrays.files) >= {"r", "v", "q", "policy", "true_r"}
        assert arrays["q"].shape == (25, 9)
    for name in ("reward_scatter.png", "learning_curve.png", "model.pt", "history.json"):
        assert (out / name).stat().st_size > 0
    assert not list(out.glob(".*.tmp"))  # atomic writes leave no temporaries


def test_grid_same_seed_same_result(tmp_path):
    runs = []
    for name in ("a", "b"):
        main(["grid", *TINY, "--seed", "3", "--out", str(tmp_path / name)])
        with np.load(tmp_path / name / "arrays.npz") as arrays:
            runs.append(arrays["r"])
    np.testing.assert_array_equal(runs[0], runs[1])


def test_runs_started_within_one_second_keep_their_own_default_reports(tmp_path, monkeypatch):
    """Without --out the report goes to runs/<name>-<stamp>; a second run with the same
    stamp (started within the second the first ended in) takes the next free name rather
    than replace the first's report."""
    import vrirl.cli.common as common

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(common.time, "strftime", lambda fmt, *a: "20261218-130000")
    for seed in ("1", "2", "3"):
        assert main(["grid", *TINY, "--steps", "2", "--seed", seed]) == 0
    runs = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert runs == ["grid-20261218-130000", "grid-20261218-130000-2", "grid-20261218-130000-3"]
    seeds = [json.loads((tmp_path / "runs" / r / "metrics.json").read_text())["seed"] for r in runs]
    assert seeds == [1, 2, 3]


def test_grid_rl_reports_q_error(tmp_path, capsys):
    out = tmp_path / "rl"
    argv = [
        "grid",
        "--mode",
        "rl",
        "--dims",
        "2",
        "--size",
        "4",
        "--objects",
        "2",
        "--steps",
        "50",
        "--device",
        "cpu",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"q_error", "q_error_soft", "pearson"} <= set(metrics)
    assert "q_error (vs max VI)" in capsys.readouterr().out


def test_grid_rl_says_when_a_sharded_run_fits_with_another_optimiser(tmp_path, capsys):
    # Gauss-Newton, the default, runs in one process without --chunk-rows; a chunked or
    # torchrun run falls back to Adam, another fit, and says so in one line.
    argv = ["grid", "--mode", "rl", "--dims", "2", "--size", "4", "--objects", "2"]
    argv += ["--steps", "5", "--device", "cpu", "--quiet"]
    assert main([*argv, "--out", str(tmp_path / "a"), "--chunk-rows", "7"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "vrirl grid: warning: --mode rl with --chunk-rows fits with adam, not gn (which runs "
        "in one process without --chunk-rows): another optimiser, with its own step count, "
        "so another fit than one process's"
    ]
    assert json.loads((tmp_path / "a" / "metrics.json").read_text())["optimizer"] == "adam"
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--dims", "0"], "argument --dims: expected a positive integer, got '0'"),
        (["--beta", "nan"], "argument --beta: expected a finite number, got 'nan'"),
        (["--slip", "1.5"], "argument --slip: expected a number in [0, 1), got '1.5'"),
        (["--hidden", "64,-1"], "argument --hidden"),
        (["--size", "1"], "--size: expected at least 2 cells"),
        (["--seed", "99999999999999999999"], "argument --seed: expected an integer from 0 to"),
        (["--threads", "100000"], "argument --threads: expected at most"),
        (["--out", ""], "argument --out: expected a path, got ''"),
        # An option of the other mode would be silently ignored: refused by name.
        (["--k", "5"], "argument --k: only for --mode rl; --mode irl does not use it"),
        (["--mode", "rl", "--trajectories", "50"], "argument --trajectories: only for --mode irl"),
        (["--mode", "rl", "--holdout", "0.2"], "argument --holdout: only for --mode irl"),
        (["--mode", "rl", "--beta", "2"], "argument --beta: only for --mode irl"),
        # Legal, but value iteration would take hours: refused before any work.
        (
            ["--gamma", "0.99999", "--dims", "1", "--size", "2"],
            "argument --gamma: 0.99999 is too close to 1",
        ),
    ],
)
def test_grid_bad_arguments_give_one_line_and_status_2(args, fragment):
    # In this process (a fresh interpreter per case costs seconds of imports);
    # test_a_bad_argument_in_a_real_process_gives_one_line_and_status_2 runs the same path
    # through the installed entry point.
    code, err = run_cli(main, ["grid", *args, "--quiet"])
    assert code == 2
    assert_one_line(err, fragment)
    assert "Traceback" not in err


def test_a_bad_argument_in_a_real_process_gives_one_line_and_status_2():
    proc = subprocess.run(
        [sys.executable, "-m", "vrirl.cli", "grid", "--dims", "0", "--quiet"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert_one_line(proc.stderr, "argument --dims: expected a positive integer, got '0'")
    assert "Traceback" not in proc.stderr


def _write_user_files(tmp_path):
    return write_grid_files(tmp_path / "mdp.npz", tmp_path / "demos.npz", 5, 3, 4, 300)


def test_fit_on_user_files(tmp_path):
    mdp_file, demo_file = _write_user_files(tmp_path)
    out = tmp_path / "fit"
    argv = [
        "fit",
        "--mdp",
        str(mdp_file),
        "--demos",
        str(demo_file),
        "--beta",
        "3",
        "--steps",
        "30",
        "--quiet",
        "--device",
        "cpu",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"nll", "pearson", "evd", "steps"} <= set(metrics)
    # nll counts every pair (most the fit's own); nll_holdout the trajectories the fit held
    # out, so it is the fit's own held-out loss at the step it kept.
    history = json.loads((out / "history.json").read_text())
    kept = next(row for row in history if row["step"] == metrics["best_step"])
    assert metrics["nll_holdout"] == pytest.approx(kept["holdout_loss"], rel=1e-5)


def test_a_report_into_a_reused_folder_leaves_no_file_of_the_earlier_report(tmp_path):
    mdp_file, demo_file = _write_user_files(tmp_path)
    out = tmp_path / "fit"
    argv = ["fit", "--demos", str(demo_file), "--steps", "5", "--quiet", "--out", str(out)]
    assert main([*argv, "--mdp", str(mdp_file)]) == 0
    listed = json.loads((out / "metrics.json").read_text())["report_files"]
    assert "reward_scatter.png" in listed and (out / "reward_scatter.png").is_file()
    (out / "notes.png").write_bytes(b"the user's own")  # in the folder, in no report
    with np.load(mdp_file) as raw:
        np.savez(tmp_path / "no_truth.npz", **{k: raw[k] for k in raw if k != "true_reward"})
    assert main([*argv, "--mdp", str(tmp_path / "no_truth.npz")]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert "pearson" not in metrics and "reward_scatter.png" not in metrics["report_files"]
    assert not (out / "reward_scatter.png").exists()  # the first run's, of another reward
    assert (out / "notes.png").read_bytes() == b"the user's own"
    assert sorted(p.name for p in out.iterdir() if p.suffix in (".png", ".npz")) == sorted(
        ["notes.png", *(n for n in metrics["report_files"] if n != "history.json")]
    )


def test_demonstrations_with_moves_the_mdp_cannot_make_are_fit_with_one_warning(tmp_path, capsys):
    mdp_file, demo_file = _write_user_files(tmp_path)
    argv = ["fit", "--mdp", str(mdp_file), "--steps", "3", "--quiet"]
    assert main([*argv, "--demos", str(demo_file), "--out", str(tmp_path / "a")]) == 0
    assert "warning" not in capsys.readouterr().err  # sampled from the MDP: every move fits
    moves = json.loads((tmp_path / "a" / "metrics.json").read_text())["demo_moves"]
    assert moves == {"checked": 300 * 5, "zero_probability": 0, "first": None}  # no terminal
    with np.load(demo_file) as raw:
        demos = dict(raw)
    s = demos["states"]  # [300, 6] on a 5 x 5 grid: a move goes to a neighbouring cell
    s[3, 2] = (s[3, 1] + 12) % 25  # two rows and two columns away: from it and to it
    np.savez(tmp_path / "far.npz", **demos)
    assert main([*argv, "--demos", str(tmp_path / "far.npz"), "--out", str(tmp_path / "b")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vrirl fit: warning: --demos ")
    assert "2 of 1500 moves have probability 0" in err[0]
    assert f"trajectory 3, step 1: state {s[3, 1]}, action {demos['actions'][3, 1]}" in err[0]
    moves = json.loads((tmp_path / "b" / "metrics.json").read_text())["demo_moves"]
    assert moves["zero_probability"] == 2 and moves["first"]["next_state"] == int(s[3, 2])


def test_demonstrations_that_act_in_a_terminal_state_are_fit_with_one_warning(tmp_path, capsys):
    """An episode ends on arrival in a terminal state, so no demonstrator acts there: pairs
    that do are counted in the report and named in one warning line (the fit goes on)."""
    mdp_file, demo_file = _write_user_files(tmp_path)
    with np.load(demo_file) as raw:
        s = raw["states"]
    ended = int(s[7, 2])  # a state trajectory 7 acts in at step 2
    with np.load(mdp_file) as raw:
        mdp = dict(raw)
    mdp["terminal"] = np.arange(mdp["features"].shape[0]) == ended
    np.savez(tmp_path / "ends.npz", **mdp)
    argv = ["fit", "--mdp", str(tmp_path / "ends.npz"), "--demos", str(demo_file)]
    assert main([*argv, "--steps", "3", "--quiet", "--out", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    acting = s[:, :-1] == ended
    first = np.argwhere(acting)[0]
    assert len(err) == 1 and err[0].startswith("vrirl fit: warning: --demos ")
    assert f"{int(acting.sum())} pairs act in a terminal state of " in err[0]
    assert f"(the first: trajectory {first[0]}, state {ended}, action " in err[0]
    moves = json.loads((tmp_path / "a" / "metrics.json").read_text())["demo_moves"]
    assert moves["in_terminal_state"] == int(acting.sum()) > 0
    assert moves["first_in_terminal_state"]["trajectory"] == first[0]


def test_fit_on_float16_states_and_a_constant_reward_warns_of_nothing_else(tmp_path, capsys):
    # The tests run with warnings as errors: numpy's cast and divide warnings would fail it;
    # the one line on stderr is vrirl's own about the constant reward.
    mdp_file, demo_file = _write_user_files(tmp_path)
    with np.load(demo_file) as raw:
        demos = dict(raw)
    demos["states"] = demos["states"].astype(np.float16)  # whole numbers, exactly
    np.savez(tmp_path / "d16.npz", **demos)
    with np.load(mdp_file) as raw:
        mdp = dict(raw)
    mdp["true_reward"] = np.ones_like(mdp["true_reward"])
    np.savez(tmp_path / "flat.npz", **mdp)
    argv = ["fit", "--mdp", str(tmp_path / "flat.npz"), "--demos", str(tmp_path / "d16.npz")]
    assert main([*argv, "--steps", "2", "--quiet", "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "true_reward is constant (1 everywhere)" in err, err
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["pearson"] is None  # undefined against a constant reward


def test_fit_bad_files_name_the_file(tmp_path, capsys):
    mdp_file, demo_file = _write_user_files(tmp_path)
    bad = tmp_path / "bad.npz"
    with np.load(mdp_file) as raw:
        data = dict(raw)
    data["probs"] = data["probs"] * 0.5
    np.savez(bad, **data)
    code = main(["fit", "--mdp", str(bad), "--demos", str(demo_file), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "bad.npz" in err[0] and "sums to 0.5" in err[0]
    code = main(["fit", "--mdp", str(tmp_path / "missing.npz"), "--demos", str(demo_file)])
    assert code == 2 and "missing.npz: no such file" in capsys.readouterr().err
    code = main(["fit", "--mdp", str(tmp_path), "--demos", str(demo_file)])
    assert code == 2 and f"--mdp {tmp_path}: a folder, not a file" in capsys.readouterr().err
    np.savez(tmp_path / "d.npz", states=np.array([0, 99]), actions=np.array([0, 0]))
    code = main(
        [
            "fit",
            "--mdp",
            str(mdp_file),
            "--demos",
            str(tmp_path / "d.npz"),
            "--quiet",
            "--out",
            str(tmp_path / "o"),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and "d.npz" in err and "states[1] = 99 is outside" in err
    # An option the fit refuses is named as the option, not blamed on the demonstrations.
    argv = ["fit", "--mdp", str(mdp_file), "--demos", str(demo_file), "--quiet"]
    code = main([*argv, "--optimizer", "lbfgs", "--batch-size", "10", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "argument --batch-size: the lbfgs optimizer fits the full batch" in err[0]
    assert "demos" not in err[0]


def test_a_misspelt_array_is_refused_and_the_users_own_arrays_are_left_alone(tmp_path, capsys):
    """``terminals`` for ``terminal`` fitted a model without terminal states, and
    ``true_rewards`` reported no Pearson, without a word; a weights array was ignored."""
    mdp_file, demo_file = _write_user_files(tmp_path)
    with np.load(mdp_file) as raw:
        mdp = dict(raw)
    with np.load(demo_file) as raw:
        demos = dict(raw)
    n = mdp["successors"].shape[0]
    ones = np.ones(len(demos["states"]))
    cases = [
        ({**mdp, "terminals": np.zeros(n, bool)}, demos, "'terminals' (did you mean 'terminal'?)"),
        ({**mdp, "true_rewards": np.zeros(n)}, demos, "(did you mean 'true_reward'?)"),
        (mdp, {**demos, "action": demos["actions"]}, "'action' (did you mean 'actions'?)"),
        (mdp, {**demos, "weights": ones}, "array 'weights': not read from a file"),
    ]
    for i, (m, d, message) in enumerate(cases):
        np.savez(tmp_path / f"m{i}.npz", **m)
        np.savez(tmp_path / f"d{i}.npz", **d)
        argv = ["fit", "--mdp", str(tmp_path / f"m{i}.npz"), "--demos", str(tmp_path / f"d{i}.npz")]
        assert main([*argv, "--quiet", "--out", str(tmp_path / f"o{i}")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    # An array of the user's own, named like none of the file's, is left alone.
    np.savez(tmp_path / "notes.npz", **mdp, notes=np.arange(3))
    argv = ["fit", "--mdp", str(tmp_path / "notes.npz"), "--demos", str(demo_file), "--steps", "2"]
    assert main([*argv, "--quiet", "--out", str(tmp_path / "ok")]) == 0


@pytest.mark.parametrize("command", ["fit", "grid"])
def test_a_fresh_run_does_not_replace_an_unfinished_runs_checkpoint(tmp_path, capsys, command):
    """Without --resume, a run into a folder whose checkpoint is an unfinished run's
    replaced it, and the steps that run had taken, without a word."""
    from vrirl.checkpoint import load_checkpoint, save_checkpoint

    if command == "fit":
        mdp_file, demo_file = _write_user_files(tmp_path)
        argv = ["fit", "--mdp", str(mdp_file), "--demos", str(demo_file)]
    else:
        argv = ["grid", "--dims", "2", "--size", "4", "--objects", "2", "--trajectories", "50"]
    out = tmp_path / "run"
    argv += ["--steps", "4", "--quiet", "--out", str(out)]
    assert main(argv) == 0
    assert main(argv) == 0  # a finished run's checkpoint: replaced by a fresh run
    ckpt = out / "checkpoint.pt"
    state = load_checkpoint(ckpt)
    save_checkpoint(ckpt, {**state, "done": False, "step": 2})  # as if killed after step 2
    before = ckpt.read_bytes()
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds an unfinished run (stopped after step 2)" in err[0]
    assert f"--resume {out}" in err[0] and ckpt.read_bytes() == before


@pytest.mark.parametrize(
    "other",
    [
        "sweep --mode rl --vary depth --dims 2 --size 4 --objects 2 --steps 2 --seeds 1 "
        "--values 2,3",
        "transfer --dims 2 --size 4 --objects 2 --trajectories 20 --steps 2",
        "bench --tiny",
        "jigsaws synth --scale 0.05",
    ],
)
def test_another_command_does_not_replace_an_unfinished_run(tmp_path, capsys, other):
    """A grid run stopped after step 2, then another command into its folder: that one's
    report replaced the run's config.json, and --resume could continue it no more."""
    from vrirl.checkpoint import load_checkpoint, save_checkpoint

    out = tmp_path / "run"
    argv = ["grid", "--dims", "2", "--size", "4", "--objects", "2", "--trajectories", "50"]
    assert main([*argv, "--steps", "4", "--quiet", "--out", str(out)]) == 0
    ckpt = out / "checkpoint.pt"
    save_checkpoint(ckpt, {**load_checkpoint(ckpt), "done": False, "step": 2})
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    capsys.readouterr()
    assert main([*other.split(), "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds an unfinished run (stopped after step 2)" in err[0], err
    # The command that can continue it, not the refused one (which may have no --resume).
    assert f"continue it with vrirl grid --resume {out}," in err[0]
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    assert main([*argv, "--quiet", "--resume", str(out)]) == 0  # and it still resumes


def test_a_refused_option_is_named_as_the_flag_typed(tmp_path, capsys):
    """The library names what it refuses by its parameter (``batch_size: ...``); every
    subcommand's error names the flag the user typed instead."""
    argv = ["grid", "--dims", "2", "--size", "3", "--objects", "1", "--trajectories", "4"]
    argv += ["--optimizer", "lbfgs", "--batch-size", "8", "--quiet", "--out", str(tmp_path)]
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith("vrirl grid: error: argument --batch-size: the lbfgs optimizer")
    assert "batch_size" not in err[0]
    # A typed flag named later in the message too (as a word of its own: see below).
    argv[argv.index("--batch-size") : argv.index("--batch-size") + 2] = ["--chunk-rows", "3"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        "vrirl grid: error: argument --optimizer: lbfgs runs in a single process without "
        "--chunk-rows or a shard"
    )


def test_grid_rl_reports_the_optimizer_that_ran(tmp_path, capsys):
    # fit_rl's default is gn in one process and adam on a shard (--chunk-rows): the report,
    # the table and the progress bar's length name the one that took the steps.
    argv = "grid --mode rl --dims 2 --size 4 --objects 2 --steps 300 --eval-every 10 --quiet"
    argv = argv.split()
    ran = {}
    for name, more in (("whole", []), ("chunked", ["--chunk-rows", "5"])):
        assert main([*argv, *more, "--out", str(tmp_path / name)]) == 0
        ran[name] = json.loads((tmp_path / name / "metrics.json").read_text())
    # The options record it as well, so that a resume runs it again (test_checkpoint).
    assert ran["whole"]["optimizer"] == "gn" == ran["whole"]["config"]["optimizer"]
    assert ran["chunked"]["optimizer"] == "adam" == ran["chunked"]["config"]["optimizer"]
    assert ran["chunked"]["steps"] == 300 > ran["whole"]["steps"]  # gn stops at its tol
    assert ran["whole"]["q_error"] < 0.02


def test_grid_rl_with_lbfgs_fits_the_least_squares_loss(tmp_path):
    # fit_rl takes L-BFGS only on the least-squares loss; the grid command sets it.
    argv = "grid --mode rl --dims 2 --size 4 --objects 2 --steps 15 --optimizer lbfgs --quiet"
    assert main([*argv.split(), "--out", str(tmp_path / "o")]) == 0
    history = json.loads((tmp_path / "o" / "history.json").read_text())
    assert history[-1]["loss"] < history[0]["loss"]


def test_help_lists_every_option(capsys):
    with pytest.raises(SystemExit):
        main(["grid", "--help"])
    text = capsys.readouterr().out
    for option in ("--seed", "--device", "--out", "--mode", "--dims", "--beta", "--slip"):
        assert option in text


def test_atomic_writes_replace_whole_files_with_ordinary_permissions(tmp_path):
    import os

    from vrirl.report import atomic_write_json

    target = tmp_path / "metrics.json"
    atomic_write_json(target, {"a": 1.0, "b": float("nan")})
    atomic_write_json(target, {"a": 2})
    assert json.loads(target.read_text()) == {"a": 2}
    mask = os.umask(0)
    os.umask(mask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~mask
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_fit_refuses_an_mdp_whose_gamma_its_evd_cannot_solve_before_fitting(tmp_path):
    # The EVD solves the MDP after the fit: a gamma too near 1 for that is refused at once,
    # naming the file, instead of fitting and then iterating for hours.
    mdp_file, demo_file = _write_user_files(tmp_path)
    arrays = dict(np.load(mdp_file))
    arrays["gamma"] = np.array(1 - 1e-7)
    slow = tmp_path / "slow.npz"
    np.savez(slow, **arrays)
    argv = ["fit", "--mdp", str(slow), "--demos", str(demo_file), "--quiet"]
    code, err = run_cli(main, [*argv, "--out", str(tmp_path / "out")])
    assert code == 2
    assert_one_line(err, f"--mdp {slow}: gamma: 0.9999999 is too close to 1: the EVD would need")
    assert not (tmp_path / "out" / "metrics.json").exists()


@pytest.mark.parametrize("which", ["source", "target"])
def test_transfer_refuses_a_gamma_its_returns_cannot_solve_before_fitting(tmp_path, which):
    # The returns are solved after every fit: a source or target gamma too near 1 for that
    # was told after all of them, without naming the file (it read as transfer's --gamma).
    mdp_file, demo_file = _write_user_files(tmp_path)
    arrays = dict(np.load(mdp_file))
    arrays["gamma"] = np.array(1 - 1e-7)
    slow = tmp_path / "slow.npz"
    np.savez(slow, **arrays)
    source = slow if which == "source" else mdp_file
    argv = ["transfer", "--source", str(source), "--demos", str(demo_file), "--quiet"]
    argv += ["--steps", "3", "--baseline-steps", "2", "--out", str(tmp_path / "out")]
    if which == "target":
        argv += ["--target", str(slow), "--changes", "target"]
    code, err = run_cli(main, argv)
    assert code == 2
    assert_one_line(
        err,
        f"--{which} {slow}: gamma: 0.9999999 is too close to 1: the returns' value iteration "
        "would need",
    )
    assert not (tmp_path / "out").exists()


def test_fit_refuses_a_true_reward_of_another_shape_than_s(tmp_path):
    # A [2, 3] array for S = 6 was flattened in C order and scored: with another axis
    # order than the states', every metric compared rewards of other states.
    mdp_file, demo_file = _write_user_files(tmp_path)
    arrays = dict(np.load(mdp_file))
    n = arrays["true_reward"].size
    assert n % 5 == 0
    arrays["true_reward"] = arrays["true_reward"].reshape(5, n // 5)
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    argv = ["fit", "--mdp", str(bad), "--demos", str(demo_file), "--quiet"]
    code, err = run_cli(main, [*argv, "--out", str(tmp_path / "out")])
    assert code == 2
    assert_one_line(
        err,
        f"--mdp {bad}: true_reward: expected shape [S={n}] (or a row or column of it), got "
        f"(5, {n // 5})",
    )


def test_transfer_names_the_source_file_of_a_partial_model(tmp_path):
    mdp_file, demo_file = _write_user_files(tmp_path)
    arrays = dict(np.load(mdp_file))
    arrays["features"] = np.concatenate([arrays["features"], arrays["features"][:1]])
    arrays["successors"][0, 0, 0] = arrays["features"].shape[0] - 1  # an unmodelled row
    partial = tmp_path / "partial.npz"
    np.savez(partial, **arrays)
    argv = ["transfer", "--source", str(partial), "--demos", str(demo_file), "--quiet"]
    code, err = run_cli(main, [*argv, "--steps", "3", "--out", str(tmp_path / "out")])
    assert code == 2
    assert_one_line(err, f"--source {partial}: the source needs a full model")


def test_a_constant_true_reward_is_said_beside_the_null_metrics(tmp_path):
    """A constant true_reward is a legal file, but Pearson and the normalised returns are
    then undefined: they were null in metrics.json and nan in the table, unexplained."""
    from test_fuzz_settings import run_cli
    from vrirl.envs import ObjectGrid

    grid = ObjectGrid(dims=2, size=4, n_objects=2, seed=0)
    s, a = grid.sample_demos(50, 5, 3.0, seed=0)
    arrays = {k: np.asarray(v) for k, v in grid.mdp.arrays().items()}
    mdp, demos = tmp_path / "m.npz", tmp_path / "d.npz"
    np.savez(mdp, **arrays, true_reward=np.full(grid.mdp.n_states, 0.5))
    np.savez(demos, states=np.asarray(s), actions=np.asarray(a))
    files = ["--demos", str(demos), "--steps", "5", "--quiet"]
    code, err = run_cli(main, ["fit", "--mdp", str(mdp), *files, "--out", str(tmp_path / "f")])
    assert code == 0
    assert err == (
        f"vrirl fit: warning: --mdp {mdp}: true_reward is constant (0.5 everywhere): "
        "pearson, spearman and epic are undefined (null in metrics.json)\n"
    )
    assert json.loads((tmp_path / "f" / "metrics.json").read_text())["pearson"] is None
    argv = ["transfer", "--source", str(mdp), *files, "--baseline-steps", "2"]
    code, err = run_cli(main, [*argv, "--changes", "none", "--out", str(tmp_path / "t")])
    assert code == 0 and err.count("\n") == 1
    assert err.startswith(f"vrirl transfer: warning: --source {mdp}: true_reward is constant")
    # A reward that varies is no warning.
    np.savez(mdp, **arrays, true_reward=np.asarray(grid.reward))
    code, err = run_cli(main, ["fit", "--mdp", str(mdp), *files, "--out", str(tmp_path / "f")])
    assert (code, err) == (0, "")


def test_as_flags_spells_parameter_names_but_not_paths_or_prose():
    from vrirl.cli.common import as_flags

    args = argparse.Namespace(
        flags={"mdp": "--mdp", "batch_size": "--batch-size", "steps": "--steps"},
        given_options={"mdp", "batch_size", "steps"},
    )
    said = as_flags(args, "mdp: runs/batch_size/m.npz: batch_size too large for 10 steps")
    assert said == "argument --mdp: runs/batch_size/m.npz: --batch-size too large for 10 steps"
    assert as_flags(args, "mdp: see my_batch_size.txt") == "argument --mdp: see my_batch_size.txt"


@pytest.mark.parametrize("command", [["fit", "--mdp", "m.npz", "--demos", "d.npz"], ["transfer"]])
def test_irl_only_commands_offer_irl_optimizers_alone(command, tmp_path, capsys):
    # gn is fit_rl's: vrirl fit and vrirl transfer fit IRL alone, so their parser refuses it
    # before any work (transfer built its grid and sampled demonstrations first).
    with pytest.raises(SystemExit):
        main([*command, "--help"])
    help_text = capsys.readouterr().out
    assert (
        "{adam,sgd,lbfgs,kfac}" in help_text and "gn" not in help_text.split("--optimizer")[1][:40]
    )
    assert "for rl" not in help_text
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        main([*command, "--optimizer", "gn", "--out", str(out)])
    assert exc.value.code == 2
    assert "argument --optimizer: invalid choice: 'gn'" in capsys.readouterr().err
    assert not out.exists()


def test_a_refused_run_leaves_no_empty_report_folder(tmp_path, capsys):
    # Refusals after the folder was claimed (a memory plan, a gamma too near 1) remove the
    # folders the run created, parents too; a folder the user had stays.
    out = tmp_path / "new" / "run"
    assert main(["grid", "--max-memory", "0.001", "--out", str(out), "--quiet"]) == 2
    assert "--max-memory" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()
    mine = tmp_path / "mine"
    mine.mkdir()
    assert main(["grid", "--gamma", "0.99999", "--out", str(mine), "--quiet"]) == 2
    assert mine.is_dir() and not any(mine.iterdir())
    # Spelled through a folder that does not exist, it is still the user's folder.
    via = tmp_path / "absent" / ".." / "mine"
    assert main(["grid", "--gamma", "0.99999", "--out", str(via), "--quiet"]) == 2
    assert mine.is_dir() and not (tmp_path / "absent").exists()


def test_a_fit_that_never_improved_says_so_and_so_does_one_action(tmp_path, capsys):
    mdp_file, demo_file = _write_user_files(tmp_path)
    argv = ["fit", "--mdp", str(mdp_file), "--demos", str(demo_file), "--eval-every", "5"]
    capsys.readouterr()
    assert main([*argv, "--lr", "1e6", "--quiet", "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "never improved on the starting point" in err[0]
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["best_step"] == 0 and metrics["stopped_early"]
    # A fit that learns, and one too short to pass the tolerance yet, say nothing.
    for steps in ("60", "3"):
        assert main([*argv, "--steps", steps, "--quiet", "--out", str(tmp_path / steps)]) == 0
        assert "never improved" not in capsys.readouterr().err
    # One action: every policy takes it, and the likelihood holds no information.
    with np.load(mdp_file) as raw:
        one = {k: (raw[k][:, :1] if k in ("successors", "probs") else raw[k]) for k in raw}
    np.savez(tmp_path / "one.npz", **one)
    with np.load(demo_file) as raw:
        demos = {"states": raw["states"], "actions": np.where(raw["actions"] < 0, -1, 0)}
    np.savez(tmp_path / "d1.npz", **demos)
    argv = ["fit", "--mdp", str(tmp_path / "one.npz"), "--demos", str(tmp_path / "d1.npz")]
    assert main([*argv, "--quiet", "--out", str(tmp_path / "o1")]) == 0
    err = capsys.readouterr().err  # beside the moves the cut model cannot make
    assert "one.npz: one action, which every policy takes" in err


def test_an_out_that_is_a_file_and_a_demos_folder_of_no_format_are_named(tmp_path, capsys):
    mdp_file, demo_file = _write_user_files(tmp_path)
    argv = ["fit", "--mdp", str(mdp_file), "--quiet"]
    (tmp_path / "taken").write_text("mine\n")
    capsys.readouterr()
    assert main([*argv, "--demos", str(demo_file), "--out", str(tmp_path / "taken")]) == 2
    assert f"--out {tmp_path / 'taken'}: is a file, not a directory" in capsys.readouterr().err
    below = tmp_path / "taken" / "run"
    assert main([*argv, "--demos", str(demo_file), "--out", str(below)]) == 2
    assert "is a file, not a directory" in capsys.readouterr().err
    assert (tmp_path / "taken").read_text() == "mine\n"
    (tmp_path / "empty").mkdir()
    assert main([*argv, "--demos", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "neither an imitation dataset (dataset_info.json) nor" in err[0]


def test_fit_reports_a_soft_models_own_evd(tmp_path):
    """EVD plans the reward with the hard max; a --motion maxent model acts by its own soft
    Q, whose EVD (0.0015 where the hard max's was 0.62 in one run) the report did not give.
    With terminal states the scatter headlined the Pearson over all states, which the
    fit's arbitrary constant moves, not pearson_nonterminal."""
    import torch

    from vrirl import VRModel
    from vrirl.metrics import expected_value_difference

    mdp_file, demo_file = _write_user_files(tmp_path)
    out = tmp_path / "soft"
    argv = ["fit", "--mdp", str(mdp_file), "--demos", str(demo_file), "--motion", "maxent"]
    assert main([*argv, "--steps", "30", "--quiet", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    model = VRModel.load(out / "model.pt")
    with np.load(mdp_file) as raw:
        true_r = raw["true_reward"]
    with torch.no_grad():
        own = expected_value_difference(
            model.mdp, true_r, model.reward().double(), q_recovered=model.q().double()
        )
    assert metrics["evd_own_backup"] == pytest.approx(own, rel=1e-9)
    plain = tmp_path / "plain"
    assert main([*argv[:-2], "--steps", "5", "--quiet", "--out", str(plain)]) == 0
    assert "evd_own_backup" not in json.loads((plain / "metrics.json").read_text())


def test_reward_scatter_with_terminal_states_titles_the_other_states_pearson():
    from vrirl.metrics import pearson
    from vrirl.plots import reward_scatter

    rng = np.random.default_rng(0)
    x = rng.normal(size=25)
    y = 2 * x + 0.1 * rng.normal(size=25)
    ends = np.zeros(25, bool)
    ends[[3, 7]] = True
    y[ends] += 5.0  # the gap the fit's constant sets
    ax = reward_scatter(x, y, terminal=ends).axes[0]
    inner = pearson(x[~ends], y[~ends])
    assert ax.get_title().startswith(f"Pearson {inner:.3f} over 23 non-terminal states")
    assert "terminal (2)" in [t.get_text() for t in ax.get_legend().get_texts()]
    assert reward_scatter(x, y).axes[0].get_title() == f"Pearson {pearson(x, y):.3f}, 25 states"
