"""Checkpoints: a killed run resumes to the uninterrupted result; bad files are refused."""

from __future__ import annotations

import json
import math
import os
import pickle
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from conftest import random_mdp
from interrupt import Stop, interrupt_at, params
from vrirl import TabularMDP, VRModel, fit_irl, fit_rl
from vrirl.checkpoint import (
    CheckpointError,
    _hash_sum,
    load_checkpoint,
    mdp_fingerprint,
    pairs_fingerprint,
    rng_states,
    set_rng_states,
)
from vrirl.cli import main
from vrirl.envs import ObjectGrid


@pytest.fixture(autouse=True)
def _keep_threads():
    # The CLI applies --threads to the whole process; put it back after each test.
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def _grid_problem(seed: int = 0):
    grid = ObjectGrid(dims=2, size=6, n_objects=3, slip=0.1, seed=seed)
    s, a = grid.sample_demos(200, 5, beta=3.0, seed=0)
    return grid, s, a


IRL = dict(beta=3.0, steps=40, eval_every=5, holdout=0.2, batch_size=64, patience=100)


def test_irl_resume_mid_run_is_bitwise_the_uninterrupted_fit(tmp_path):
    grid, s, a = _grid_problem()
    ref = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=2)
    ref_res = fit_irl(ref, s, a, **IRL)
    path = tmp_path / "ckpt.pt"
    model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=2)
    with pytest.raises(Stop):  # stops after the checkpoint of step 20, before step 25's
        fit_irl(model, s, a, checkpoint=path, checkpoint_every=10, callback=interrupt_at(25), **IRL)
    assert load_checkpoint(path)["step"] == 20
    fresh = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=2)
    res = fit_irl(fresh, s, a, checkpoint=path, checkpoint_every=10, resume=True, **IRL)
    assert torch.equal(params(fresh), params(ref))
    assert [r["loss"] for r in res.history] == [r["loss"] for r in ref_res.history]
    assert (res.steps, res.best_step) == (ref_res.steps, ref_res.best_step)
    # A finished run resumes to its result without training.
    again = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=2)
    with torch.no_grad():
        next(again.parameters()).add_(1.0)  # whatever it holds is replaced
    done = fit_irl(again, s, a, checkpoint=path, resume=True, **IRL)
    assert torch.equal(params(again), params(ref)) and done.steps == ref_res.steps


def test_rl_resume_mid_run_is_bitwise_the_uninterrupted_fit(tmp_path):
    grid, _, _ = _grid_problem()
    kwargs = dict(steps=30, eval_every=5, k="anneal")
    ref = VRModel(grid.mdp, hidden=(8,), device="cpu")
    fit_rl(ref, grid.reward, **kwargs)
    path = tmp_path / "rl.pt"
    model = VRModel(grid.mdp, hidden=(8,), device="cpu")
    with pytest.raises(Stop):
        fit_rl(model, grid.reward, checkpoint=path, callback=interrupt_at(15), **kwargs)
    fresh = VRModel(grid.mdp, hidden=(8,), device="cpu")
    fit_rl(fresh, grid.reward, checkpoint=path, resume=True, **kwargs)
    assert torch.equal(params(fresh), params(ref))


def test_rng_states_round_trip():
    gen = torch.Generator().manual_seed(3)
    saved = rng_states(gen)
    draws = (torch.rand(3), np.random.rand(3), random.random(), torch.rand(2, generator=gen))  # noqa: NPY002
    set_rng_states(saved, gen)
    again = (torch.rand(3), np.random.rand(3), random.random(), torch.rand(2, generator=gen))  # noqa: NPY002
    assert torch.equal(draws[0], again[0]) and np.array_equal(draws[1], again[1])
    assert draws[2] == again[2] and torch.equal(draws[3], again[3])


def test_truncated_or_foreign_checkpoints_are_refused_naming_the_file(tmp_path):
    grid, s, a = _grid_problem()
    path = tmp_path / "ckpt.pt"
    fit_irl(VRModel(grid.mdp, hidden=(8,), device="cpu"), s, a, steps=5, checkpoint=path)
    data = path.read_bytes()
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"truncated\.pt: unreadable, truncated or corrupt"):
        fit_irl(VRModel(grid.mdp, device="cpu"), s, a, steps=5, checkpoint=bad, resume=True)
    # A pickle that is not plain data: refused without running it, in one line, without
    # torch's warning (warnings are errors here) or its advice to load it unsafely.
    foreign = tmp_path / "foreign.pt"
    foreign.write_bytes(pickle.dumps({"steps": {1, 2}}, protocol=4))
    with pytest.raises(CheckpointError, match=r"not plain tensors and containers") as info:
        fit_irl(VRModel(grid.mdp, device="cpu"), s, a, steps=5, checkpoint=foreign, resume=True)
    assert "\n" not in str(info.value) and "weights_only" not in str(info.value)
    other, _, _ = _grid_problem(seed=1)  # another grid: other objects, other features
    with pytest.raises(CheckpointError, match=r"ckpt\.pt: saved for a different fit: .*mdp\."):
        model = VRModel(other.mdp, hidden=(8,), device="cpu")
        fit_irl(model, s, a, steps=5, checkpoint=path, resume=True)
    # Other demonstrations: the message says what differs, beside the two hashes.
    with pytest.raises(CheckpointError, match=r"actions_hash: the demonstrated actions differ"):
        model = VRModel(grid.mdp, hidden=(8,), device="cpu")
        fit_irl(model, s, (a + 1) % grid.mdp.n_actions, steps=5, checkpoint=path, resume=True)
    with pytest.raises(CheckpointError, match=r"model\.hidden: saved \[8\], now \[4\]"):
        fit_irl(
            VRModel(grid.mdp, hidden=(4,), device="cpu"),
            s,
            a,
            steps=5,
            checkpoint=path,
            resume=True,
        )
    with pytest.raises(CheckpointError, match=r"lr: saved 0\.05, now 0\.02"):
        model = VRModel(grid.mdp, hidden=(8,), device="cpu")
        fit_irl(model, s, a, steps=5, lr=0.02, checkpoint=path, resume=True)
    with pytest.raises(CheckpointError, match="saved by 'fit_irl', cannot continue 'fit_rl'"):
        fit_rl(
            VRModel(grid.mdp, hidden=(8,), device="cpu"), grid.reward, checkpoint=path, resume=True
        )


GRID_CLI = [
    "grid",
    "--dims=3",
    "--size=6",
    "--objects=3",
    "--trajectories=400",
    "--length=5",
    "--steps=300",
    "--eval-every=20",
    "--checkpoint-every=20",
    "--hidden=16,16",
    "--threads=1",
    "--quiet",
]


def test_sigkilled_grid_run_resumes_to_the_uninterrupted_result(tmp_path):
    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "vrirl.cli", *GRID_CLI, f"--out={killed}"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        while not (killed / "checkpoint.pt").exists():
            assert proc.poll() is None, "the run ended before its first checkpoint"
            assert time.monotonic() < deadline
            time.sleep(0.005)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    step = load_checkpoint(killed / "checkpoint.pt")["step"]
    assert step < 300 and not (killed / "metrics.json").exists()
    whole = tmp_path / "whole"
    assert main([*GRID_CLI, f"--out={whole}"]) == 0
    assert main(["grid", f"--resume={killed}"]) == 0
    got = VRModel.load(killed / "model.pt").state_dict()
    want = VRModel.load(whole / "model.pt").state_dict()
    for key in want:
        torch.testing.assert_close(got[key], want[key], rtol=1e-6, atol=1e-7)
    metrics = json.loads((killed / "metrics.json").read_text())
    assert (
        metrics["resumed"] is True
        and metrics["steps"] == json.loads((whole / "metrics.json").read_text())["steps"]
    )


def test_resume_refuses_conflicting_options_with_one_line(tmp_path, capsys):
    out = tmp_path / "run"
    small = [*GRID_CLI[:6], "--steps=10", "--eval-every=5", "--hidden=8", "--quiet"]
    small[2] = "--size=4"
    assert main([*small, f"--out={out}"]) == 0
    capsys.readouterr()
    assert main(["grid", f"--resume={out}", "--size=5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "--resume" in err and "--size 5 conflicts with the saved run's --size 4" in err
    assert main(["grid", f"--resume={out}", "--lr=0.01"]) == 2  # the run took lr's default
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert (
        "--lr 0.01 conflicts with the saved run's default (it gave no --lr: resume without it)"
        in err
    )
    assert main(["grid", f"--resume={out}", "--size=4", "--threads=1", "--quiet"]) == 0
    # The same folder spelled another way (absolute against relative) is no conflict.
    rel = os.path.relpath(out)
    assert main(["grid", f"--resume={rel}", f"--out={out.resolve()}", "--quiet"]) == 0
    assert main(["grid", f"--resume={out}", f"--out={tmp_path}", "--quiet"]) == 2
    assert "names another directory" in capsys.readouterr().err
    assert main(["grid", f"--resume={tmp_path / 'nothing'}"]) == 2
    assert "no run to continue (no such folder)" in capsys.readouterr().err
    # The folder is named first: it was "--out X names another directory" before.
    assert main(["grid", f"--resume={tmp_path / 'nothing'}", f"--out={out}"]) == 2
    assert "no run to continue (no such folder)" in capsys.readouterr().err
    (tmp_path / "a_file").write_text("")
    assert main(["grid", f"--resume={tmp_path / 'a_file'}"]) == 2
    assert "no run to continue (a file, not a run's folder)" in capsys.readouterr().err
    assert main(["fit", f"--resume={out}"]) == 2
    assert "the saved run is 'vrirl grid'" in capsys.readouterr().err


def test_an_rl_run_resumes_with_the_optimizer_that_ran(tmp_path, capsys):
    # The default optimiser depends on the sharding (gn in one process, adam on a shard):
    # resumed with --chunk-rows, the run was refused as "saved for a different fit" naming
    # settings the user never gave. Its options now record gn, refused there by name.
    out = tmp_path / "rl"
    small = ["grid", "--dims=3", "--size=4", "--mode=rl", "--steps=6", "--eval-every=3"]
    assert main([*small, "--hidden=8", "--quiet", f"--out={out}"]) == 0
    saved = json.loads((out / "config.json").read_text())
    assert json.dumps(saved).count('"gn"') == 1
    capsys.readouterr()
    assert main(["grid", f"--resume={out}", "--chunk-rows=7", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "optimizer: gn runs in one process" in err, err
    assert "different fit" not in err
    assert main(["grid", f"--resume={out}", "--quiet"]) == 0


def test_a_run_refused_for_its_options_leaves_the_folders_run_resumable(tmp_path, capsys):
    out = tmp_path / "run"
    small = [*GRID_CLI[:6], "--steps=10", "--eval-every=5", "--hidden=8", "--quiet"]
    small[2] = "--size=4"
    assert main([*small, f"--out={out}", "--checkpoint-every=5"]) == 0
    saved = (out / "config.json").read_bytes()
    # Refused by the fit itself (not by the parser), after the options were read.
    assert main([*small, f"--out={out}", "--optimizer=gn"]) == 2
    assert main(["fit", "--mdp=x.npz", "--demos=y.npz", f"--out={out}", "--quiet"]) == 2
    capsys.readouterr()
    assert (out / "config.json").read_bytes() == saved
    assert main(["grid", f"--resume={out}", "--quiet"]) == 0


def test_a_run_resumes_with_an_option_whose_value_is_of_another_kind_than_its_default(
    tmp_path, capsys
):
    # --model-alpha defaults to the word 'auto' and takes a number too: the saved 2.5 is
    # read back through the flag's parser, not refused for not being a string.
    out = tmp_path / "run"
    small = [*GRID_CLI[:6], "--steps=10", "--eval-every=5", "--hidden=8", "--quiet"]
    argv = [*small, "--learn-model", "--model-alpha=2.5", f"--out={out}", "--checkpoint-every=5"]
    assert main(argv) == 0
    assert json.loads((out / "config.json").read_text())["options"]["model_alpha"] == 2.5
    capsys.readouterr()
    assert main(["grid", f"--resume={out}", "--quiet"]) == 0, capsys.readouterr().err


def test_a_hand_edited_saved_config_is_refused_in_one_line(tmp_path, capsys):
    out = tmp_path / "run"
    small = [*GRID_CLI[:6], "--steps=10", "--eval-every=5", "--hidden=8", "--quiet"]
    small[2] = "--size=4"
    assert main([*small, f"--out={out}", "--checkpoint-every=5"]) == 0
    saved = json.loads((out / "config.json").read_text())
    for edit, message in (
        ({"options": [1]}, "config.json is unreadable (options: expected an object"),
        (
            {"options": {**saved["options"], "hidden": "abc"}},
            "json: --hidden: expected comma-separated positive widths",
        ),
        (
            {"options": {**saved["options"], "size": "x"}},
            "json: --size: expected a positive integer",
        ),
        ({"options": {**saved["options"], "size": True}}, "json: --size: expected a value, got"),
        ({"options": {**saved["options"], "steps": False}}, "--steps: expected a value, got"),
        ({"options": {**saved["options"], "learn_model": 1}}, "--learn-model: expected true or"),
        # Values of the right kind are held to the checks a typed value meets.
        ({"options": {**saved["options"], "steps": -3}}, "json: --steps: expected a positive"),
        ({"options": {**saved["options"], "beta": math.nan}}, "json: --beta: expected a finite"),
        ({"options": {**saved["options"], "hidden": [0]}}, "json: --hidden: expected comma-"),
        ({"options": {**saved["options"], "mode": "xyz"}}, "json: --mode: invalid choice 'xyz'"),
        ({"options": {**saved["options"], "device": "tpu"}}, "--device: invalid choice 'tpu'"),
        ({"options": {**saved["options"], "threads": 10**6}}, "--threads: expected at most"),
    ):
        (out / "config.json").write_text(json.dumps({**saved, **edit}))
        capsys.readouterr()
        assert main(["grid", f"--resume={out}", "--quiet"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, err


def test_fingerprints_see_any_change_and_add_up_over_parts():
    _, s, a = _grid_problem()
    mdp = random_mdp(n_states=200, n_actions=3, k=3, d=4)  # 1 800 successor slots
    base = mdp_fingerprint(mdp)
    assert base == mdp_fingerprint(mdp)
    # Two successors 1009 entries apart swapped: the old weights repeated every 1009.
    succ = mdp.successors.clone().reshape(-1)
    i = int(torch.nonzero(succ[:-1009] != succ[1009:])[0, 0])
    j = i + 1009
    succ[i], succ[j] = succ[j].clone(), succ[i].clone()
    swapped = TabularMDP(succ.reshape(mdp.successors.shape), mdp.probs, mdp.features, mdp.gamma)
    assert mdp_fingerprint(swapped)["successors_hash"] != base["successors_hash"]
    # A change below float32's resolution of a sum: one feature's last bit.
    feats = mdp.features.clone()
    feats[3, 1] = torch.nextafter(feats[3, 1], torch.tensor(math.inf))
    nudged = TabularMDP(mdp.successors, mdp.probs, feats, mdp.gamma)
    assert mdp_fingerprint(nudged)["features_hash"] != base["features_hash"]
    # Parts hashed at their offsets add up to the whole, exactly (the sharded fingerprint).
    x = torch.randn(1000)
    assert _hash_sum(x) == (_hash_sum(x[:333]) + _hash_sum(x[333:], 333)) % 2**64
    assert pairs_fingerprint(s, a) != pairs_fingerprint(s, a.flip(0))


def test_resume_refuses_a_folder_whose_report_another_subcommand_wrote_since(tmp_path, capsys):
    """A sweep's report written into a grid's folder was silently replaced by the grid's
    when the grid resumed (its curves and table removed)."""
    out = tmp_path / "run"
    small = [*GRID_CLI[:6], "--steps=10", "--eval-every=5", "--hidden=8", "--quiet"]
    small[2] = "--size=4"
    assert main([*small, f"--out={out}", "--checkpoint-every=5"]) == 0
    assert json.loads((out / "metrics.json").read_text())["command"] == "vrirl grid"
    assert main([*small, f"--out={out}", "--resume", str(out)]) == 0  # its own report: fine
    sweep = ["sweep", *small[1:6], "--steps=5", "--seeds=1", "--values=2", "--quiet"]
    assert main([*sweep, f"--out={out}"]) == 0
    before = (out / "metrics.json").read_bytes()
    capsys.readouterr()
    assert main(["grid", f"--resume={out}", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "written by 'vrirl sweep' after this run" in err
    assert (out / "metrics.json").read_bytes() == before and (out / "table.md").is_file()
    # A report written before the run is the folder's past: the run resumes over it.
    (out / "checkpoint.pt").touch()
    assert main(["grid", f"--resume={out}", "--quiet"]) == 0
