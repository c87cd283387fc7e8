"""`vrirl grid --intentions K`: a mixture of VR functions on a tiny grid, and its errors."""

from __future__ import annotations

import json

import pytest

from test_fuzz_settings import assert_one_line, run_cli
from vrirl.cli import main

TINY = [
    "--dims",
    "2",
    "--size",
    "6",
    "--objects",
    "2",
    "--trajectories",
    "300",
    "--length",
    "6",
    "--hidden",
    "8",
    "--steps",
    "60",
    "--em-steps",
    "20",
    "--em-iterations",
    "2",
    "--eval-every",
    "20",
    "--quiet",
    "--device",
    "cpu",
]


def test_grid_intentions_writes_the_mixture_report(tmp_path):
    out = tmp_path / "run"
    assert main(["grid", *TINY, "--intentions", "2", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["intentions"] == metrics["fit_intentions"] == 2
    assert len(metrics["intention_pearson"]) == len(metrics["mixing_weights"]) == 2
    assert sorted(metrics["intention_match"]) == [0, 1]
    assert metrics["true_mixing_weights"] == pytest.approx([2 / 3, 1 / 3], abs=0.01)
    assert -1.0 <= metrics["assignment_ari"] <= 1.0
    assert sum(metrics["mixing_weights"]) == pytest.approx(1.0)
    assert len(metrics["em_log_likelihood"]) == metrics["em_iterations"]
    for name in ("intention_scatter.png", "em.png", "model_0.pt", "model_1.pt", "arrays.npz"):
        assert (out / name).is_file(), name


def test_the_smallest_intention_pearson_counts_every_true_intention(tmp_path):
    """min_intention_pearson was the minimum over the matched fitted intentions, so a fit of
    fewer intentions than true ones dropped the unrecovered ones and scored better."""

    for k_fit in (1, 2):
        out = tmp_path / f"k{k_fit}"
        argv = ["grid", *TINY, "--intentions", "2", "--fit-intentions", str(k_fit)]
        assert main([*argv, "--out", str(out)]) == 0
        m = json.loads((out / "metrics.json").read_text())
        by_true = m["true_intention_pearson"]
        assert len(by_true) == 2
        for i, j in enumerate(m["intention_match"]):
            if j is not None:
                assert by_true[j] == m["intention_pearson"][i]
        if k_fit == 1:
            # NaN: null in the JSON, as every undefined figure is.
            assert by_true.count(None) == 1 and m["min_intention_pearson"] is None
        else:
            assert None not in by_true and m["min_intention_pearson"] == min(by_true)


def test_grid_fit_intentions_auto_reports_the_choice(tmp_path):
    out = tmp_path / "auto"
    argv = ["grid", *TINY, "--intentions", "2", "--fit-intentions", "auto"]
    assert main([*argv, "--max-intentions", "2", "--out", str(out)]) == 0
    sel = json.loads((out / "metrics.json").read_text())["intention_selection"]
    assert sel["k"] == [1, 2] and sel["chosen"] in (1, 2) and len(sel["heldout_ll"]) == 2
    assert (out / "intention_selection.png").is_file()


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--intentions", "3", "--intention-split", "0.5,0.5"], "--intention-split: expected 3"),
        (["--intention-split", "0.5,0.6"], "argument --intention-split: expected"),
        (["--fit-intentions", "0"], "argument --fit-intentions: expected a positive integer"),
        (["--intentions", "2", "--mode", "rl"], "only for --mode irl"),
        (["--intentions", "2", "--checkpoint-every", "5"], "after every EM iteration"),
        (["--intentions", "2", "--tensorboard", "tb"], "--tensorboard: not supported"),
        # Flags this run would not read: refused by name, as another mode's are.
        # (TINY's own --em-* flags, without --intentions; the first of them is named.)
        ([], "only with several intentions (--intentions K > 1 or --fit-intentions)"),
        (["--intentions", "2", "--max-intentions", "3"], "only with --fit-intentions auto"),
        (["--model-alpha", "1"], "argument --model-alpha: only with --learn-model"),
        (["--model-fallback", "stay"], "argument --model-fallback: only with --learn-model"),
        # Too few trajectories to give each intention one: refused, not raised silently.
        (["--intentions", "2", "--trajectories", "1"], "2 intentions need at least as many"),
        (
            ["--intentions", "2", "--trajectories", "2", "--intention-split", "0.99,0.01"],
            "gives intention 2 no trajectory",
        ),
        # Flags a mixture would ignore: refused, naming what made the run a mixture.
        (["--intentions", "2", "--optimizer", "lbfgs"], "--optimizer lbfgs: not supported"),
        (["--intentions", "2", "--max-memory", "1e-6"], "(--intentions 2)"),
        (["--fit-intentions", "2", "--learn-model"], "(--fit-intentions 2)"),
        # auto scores each K on held-out trajectories: it needs two.
        (
            ["--fit-intentions", "auto", "--trajectories", "1"],
            "argument --trajectories: --fit-intentions 'auto' scores each K on held-out",
        ),
    ],
)
def test_grid_intention_errors_give_one_line_and_status_2(args, fragment, tmp_path, monkeypatch):
    # In this process: test_cli.py runs one bad argument through a real one.
    monkeypatch.chdir(tmp_path)  # a relative path (--tensorboard tb) lands here
    code, err = run_cli(main, ["grid", *TINY, *args, "--out", str(tmp_path / "x")])
    assert code == 2
    assert_one_line(err, fragment)


def test_a_mixture_report_replaces_the_folders_models_all_or_nothing(tmp_path, capsys):
    """The models were saved outside the report's group: a report that failed to write
    left new models beside the old report; a rerun with fewer intentions left the old
    model_2.pt. The failed run's EM state and options (checkpoint.pt, config.json) are
    its own, as a fit's are: --resume writes its report."""
    out = tmp_path / "run"
    assert main(["grid", *TINY, "--intentions", "3", "--out", str(out)]) == 0
    assert (out / "model_2.pt").is_file()
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    (out / "em.png").unlink()
    (out / "em.png").mkdir()  # the report's write of em.png fails
    capsys.readouterr()
    assert main(["grid", *TINY, "--intentions", "2", "--seed", "3", "--out", str(out)]) == 2
    assert "em.png: cannot write" in capsys.readouterr().err
    after = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    own = ("em.png", "checkpoint.pt", "config.json")
    assert {k: v for k, v in after.items() if k not in own} == {
        k: v for k, v in before.items() if k not in own
    }
    assert json.loads((out / "config.json").read_text())["options"]["seed"] == 3
    (out / "em.png").rmdir()
    assert main(["grid", "--resume", str(out), "--quiet"]) == 0
    assert json.loads((out / "metrics.json").read_text())["seed"] == 3
    assert not (out / "model_2.pt").exists()
    assert main(["grid", *TINY, "--intentions", "2", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.glob("model*.pt")) == ["model_0.pt", "model_1.pt"]
    assert json.loads((out / "config.json").read_text())["options"]["intentions"] == 2


def test_an_intention_split_without_several_intentions_is_refused(tmp_path):
    args = ["--dims", "2", "--size", "4", "--objects", "2", "--trajectories", "20"]
    args += ["--intention-split", "0.5,0.5", "--quiet", "--out", str(tmp_path / "x")]
    code, err = run_cli(main, ["grid", *args])
    assert code == 2
    assert_one_line(err, "argument --intention-split: only with several intentions")
