"""``vrirl sweep`` and ``vrirl bench`` on tiny budgets: exit status, files, one-line errors."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from vrirl.cli import main
from vrirl.experiments.bench import (
    Trace,
    fitted_exponent,
    least_squares_ceiling,
    vr_step_ops,
)
from vrirl.experiments.sweep import MOVING_LR

IRL_DEMOS = ["--trajectories", "200", "--length", "5"]  # IRL's alone: RL refuses them

TINY_SWEEP = [
    "--dims",
    "2",
    "--size",
    "5",
    "--objects",
    "3",
    "--steps",
    "4",
    "--eval-every",
    "2",
    "--seeds",
    "2",
    "--values",
    "3,4",
    "--device",
    "cpu",
    "--quiet",
]


def _one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "error:" in err, err
    return err


def test_sweep_cli_writes_the_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sweep"
    assert main(["sweep", "--mode", "rl", "--vary", "depth", *TINY_SWEEP, "--out", str(out)]) == 0
    for name in ("metrics.json", "table.md", "curves.png", "arrays.npz"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["mode"] == "rl" and metrics["metric"] == "q_error"
    assert metrics["steps"] == [0, 2, 4]
    assert [r["hidden"] for r in metrics["table"]] == [[10], [10, 10]]
    assert len(metrics["curves"]["3 layers"]) == 2  # seeds
    assert "| 4 layers | (10, 10) |" in (out / "table.md").read_text()


def test_sweep_cli_width_irl_quick(tmp_path: Path) -> None:
    out = tmp_path / "w"
    args = [
        "sweep",
        "--quick",
        "--mode",
        "irl",
        "--vary",
        "width",
        "--optimizer",
        "sgd",
        *TINY_SWEEP,
        *IRL_DEMOS,
        "--values",
        "10,20",
        "--width",
        "6",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert [r["hidden"] for r in metrics["table"]] == [[6, 10], [6, 20]]
    assert metrics["optimizer"] == "sgd" and metrics["metric"] == "pearson"


def test_sweep_cli_figure_quick_writes_one_report_with_three_panels(tmp_path: Path) -> None:
    out = tmp_path / "fig"
    grid = TINY_SWEEP[: TINY_SWEEP.index("--steps")]
    args = ["sweep", "--figure", "3", "--quick", *grid, "--seeds", "2", "--values", "10"]
    assert main([*args, "--device", "cpu", "--quiet", "--out", str(out)]) == 0
    for name in ("metrics.json", "table.md", "curves.png", "arrays.npz"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    assert (metrics["figure"], metrics["mode"], metrics["vary"]) == (3, "rl", "width")
    assert list(metrics["variants"]) == ["sgd-paper-lr", "sgd", "defaults"]
    sgd = metrics["variants"]["sgd"]
    assert sgd["optimizer"] == "sgd" and sgd["config"]["lr"] == MOVING_LR["rl"]
    assert len(sgd["curves"]["width 10"]) == 2  # seeds
    assert metrics["variants"]["defaults"]["config"]["fit_defaults"] is True
    assert (out / "table.md").read_text().count("## ") == 3


def test_sweep_paper_script_refuses_unknown_figures(capsys: pytest.CaptureFixture[str]) -> None:
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "sweep_paper.py"
    spec = importlib.util.spec_from_file_location("sweep_paper", path)
    assert spec is not None and spec.loader is not None
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    assert script.run(["--figure", "9"]) == 2
    _one_line_error(capsys)
    assert script.run(["--figure", "2", "--threads", "0"]) == 2
    _one_line_error(capsys)
    assert script.figure_dir(4, quick=False).name == "sweep-fig4-irl-depth"
    # --help names the script's own flags, then vrirl sweep's.
    with pytest.raises(SystemExit) as info:
        script.run(["--help"])
    assert info.value.code == 0
    shown = capsys.readouterr().out
    assert all(f in shown for f in ("--figure", "--time", "--probe-lr", "--only", "--quick"))
    assert shown.index("--probe-lr") < shown.index("usage: vrirl sweep")


@pytest.mark.parametrize(
    "args",
    [
        ["sweep", "--figure", "2", "--optimizer", "sgd"],
        ["sweep", "--figure", "4", "--steps", "10"],
        ["sweep", "--figure", "7"],
        ["sweep", "--optimizer", "sgd", "--fit-defaults"],
        ["sweep", "--mode", "bc"],
        ["sweep", "--vary", "height"],
        ["sweep", "--seeds", "0"],
        ["sweep", *TINY_SWEEP, "--values", "1"],
        # A repeated value would pool two runs under one label, read as two seeds.
        ["sweep", *TINY_SWEEP, "--values", "3,3"],
        # 'linear' and an empty list read as no values: the whole default sweep ran.
        ["sweep", *TINY_SWEEP, "--values", "linear"],
        ["sweep", *TINY_SWEEP, "--values", ""],
        ["sweep", *TINY_SWEEP, "--size", "1"],
        ["sweep", "--steps", "-3"],
        # A flag of the other mode would be silently ignored: refused by name.
        ["sweep", "--mode", "rl", "--beta", "2"],
        ["sweep", "--mode", "rl", "--trajectories", "50"],
        ["sweep", "--k", "5"],
        ["sweep", "--figure", "2", "--length", "5"],
        ["bench", "--parts", "everything"],
        ["bench", "--quick", "--tiny"],
    ],
)
def test_bad_arguments_exit_2_with_one_line(
    args: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    try:
        code = main([*args, "--out", str(tmp_path / "x")])
    except SystemExit as exc:  # argparse errors
        code = exc.code
    assert code == 2
    _one_line_error(capsys)


def test_bench_cli_tiny(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    assert main(["bench", "--tiny", "--device", "cpu", "--quiet", "--out", str(out)]) == 0
    for name in ("metrics.json", "bench.md", "time_to_accuracy.png", "scaling.png", "roofline.png"):
        assert (out / name).is_file(), name
    res = json.loads((out / "metrics.json").read_text())
    assert set(res["compare"]["methods"]) == {"vr", "deep_maxent", "maxent"}
    for row in res["compare"]["methods"].values():
        for key in (
            "seconds_per_step",
            "seconds_to_target",
            "best_pearson",
            "seconds_to_best",
            "final_pearson",
            "evd",
            "peak_rss_mib",
        ):
            assert key in row, key
        assert row["seconds_per_step"] > 0
    assert "ratio_to_deep_best" in res["compare"]["speedup"]
    assert 0 < res["compare"]["grid"]["least_squares_linear_pearson"] <= 1
    assert len(res["scaling"]["states"]) == 2 and len(res["scaling"]["actions"]) == 2
    assert "exponent_all" in res["scaling"]
    assert res["roofline"]["copy_bytes_per_second"] > 0
    assert all(p["roofline_seconds"] > 0 for p in res["roofline"]["points"])
    text = (out / "bench.md").read_text()
    assert "## Roofline" in text
    # --tiny has no point at 10^4 states: said so, where bench.md printed "nan".
    assert "states series from 10^4 states: n/a (fewer than two points" in text
    assert "nan" not in text.lower().replace("nanosecond", "")


def test_bench_cli_one_part(tmp_path: Path) -> None:
    out = tmp_path / "b"
    assert main(["bench", "--tiny", "--parts", "scaling", "--quiet", "--out", str(out)]) == 0
    res = json.loads((out / "metrics.json").read_text())
    assert "scaling" in res and "compare" not in res and "roofline" not in res


def test_trace_times_and_exponent() -> None:
    tr = Trace(steps=[0, 1, 2, 3], seconds=[0.0, 0.1, 0.2, 0.3], pearson=[0.1, 0.5, 0.95, 0.9])
    assert tr.first_time(0.9) == 0.2 and tr.first_step(0.5) == 1 and tr.first_time(0.99) is None
    assert tr.best() == (0.95, 0.2, 2)
    assert fitted_exponent([1, 10, 100], [2, 20, 200]) == pytest.approx(1.0)


def test_step_cost_model_counts_the_network_and_the_gather() -> None:
    ops = vr_step_ops(100, 9, 1, 100, 4, (8,))
    flops = {name: f for name, f, _ in ops}
    nbytes = {name: b for name, _, b in ops}
    assert flops["linear 0 forward"] == 2 * 100 * 4 * 8
    assert flops["linear 0 backward"] == 2 * 100 * 4 * 8  # no gradient into the input
    assert flops["linear 1 backward"] == 4 * 100 * 8 * 1
    assert nbytes["gather f[successors]"] == 12 * 900 + 4 * 100
    assert "sum_k probs * f" not in flops  # deterministic: no product with probs
    assert "sum_k probs * f" in {n for n, _, _ in vr_step_ops(10, 3, 2, 10, 2, ())}


def test_least_squares_ceiling_of_a_linear_reward_is_one() -> None:
    from vrirl.envs.grid import ObjectGrid

    grid = ObjectGrid(2, 5, 3, seed=0)
    assert 0 < least_squares_ceiling(grid) < 1  # exponential emissions are not linear
    grid._reward = grid.distances @ [1.0, -2.0, 0.5]
    assert least_squares_ceiling(grid) == pytest.approx(1.0)


def test_a_folder_reused_by_another_subcommand_holds_its_report_alone(tmp_path: Path) -> None:
    # A sweep's report (its table.md and curves.png listed in report_files), then a grid's
    # into the same folder, then the sweep's again: each removes the other's files.
    out = tmp_path / "out"
    sweep = ["sweep", *TINY_SWEEP, "--mode", "rl", "--values", "3", "--quiet", "--out", str(out)]
    grid = ["grid", "--dims", "2", "--size", "3", "--objects", "1", "--trajectories", "20"]
    grid += ["--steps", "3", "--quiet", "--out", str(out)]
    assert main(sweep) == 0
    first = json.loads((out / "metrics.json").read_text())["report_files"]
    assert {"table.md", "curves.png"} <= set(first)
    assert main(grid) == 0
    assert not (out / "table.md").exists() and not (out / "curves.png").exists()
    assert (out / "learning_curve.png").is_file()
    assert main(sweep) == 0
    assert (out / "table.md").is_file() and not (out / "learning_curve.png").exists()


@pytest.mark.parametrize(
    ("args", "said"),
    [
        (["sweep", "--values", "linear"], "argument --values: expected comma-separated distinct"),
        (["sweep", "--values", "3,,4"], "got '3,,4'"),
        (["grid", "--hidden", "64,,64"], "positive widths (or 'linear'), got '64,,64'"),
    ],
)
def test_a_list_of_integers_that_is_not_one_is_named_in_the_flags_words(
    args: list[str], said: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as info:
        main(args)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert said in err and "int()" not in err, err


def test_a_diverging_configuration_is_a_row_of_the_tuning_table_not_the_end() -> None:
    # One rate too high (MCE IRL's, say) raised out of the whole benchmark: every part
    # measured so far was lost, and no report was written.
    import math

    import torch

    from vrirl.experiments.bench.time_to_accuracy import tune
    from vrirl.experiments.bench.tracing import Trace
    from vrirl.fit.loop import DivergenceError

    def diverges():
        raise DivergenceError(1, "loss", math.inf)

    def fits(best: float):
        trace = Trace(steps=[0, 1], seconds=[0.0, 0.5], pearson=[0.1, best], cpu_seconds=[0, 1])
        return lambda: ({"method": "m", "config": {"lr": best}}, torch.zeros(2), trace)

    labels = ["a", "b", "c"]
    best, table, every = tune([fits(0.5), diverges, fits(0.7)], 0.6, lambda _: None, labels)
    assert best[0]["config"] == {"lr": 0.7} and best[0]["best_pearson"] == 0.7
    assert every[1] is None and every[0][0]["best_pearson"] == 0.5
    assert table[1] == {
        "method": "b",
        "config": {},
        "diverged": str(DivergenceError(1, "loss", math.inf)),
    }
    assert [row.get("seconds_to_target") for row in table] == [None, None, 0.5]
    with pytest.raises(DivergenceError):  # every one: nothing to choose
        tune([diverges, diverges], 0.6, lambda _: None, ["a", "b"])


def test_dominance_is_also_judged_with_each_fits_set_up_on_its_clock() -> None:
    # The ratios count set-ups (ratio_with_setup); the verdict "at least as accurate at
    # every budget" did not: VR-IRL's pair counting (0.12 s) could hide its first steps.
    from vrirl.experiments.bench.time_to_accuracy import _versus
    from vrirl.experiments.bench.tracing import Trace

    vr = Trace(steps=[0, 1, 2], seconds=[0.0, 0.1, 0.2], pearson=[0.0, 0.9, 0.95])
    vr.cpu_seconds = list(vr.seconds)
    peer = Trace(steps=[0, 1, 2], seconds=[0.0, 0.3, 0.6], pearson=[0.0, 0.5, 0.6])
    peer.cpu_seconds = list(peer.seconds)
    fits = {
        "vr": ({"method": "VR-IRL", "fit_call_seconds": 0.7}, None, vr),  # 0.5 s set-up
        "p": ({"method": "P", "fit_call_seconds": 0.6}, None, peer),  # none
    }
    v = _versus(fits)["p"]
    assert v["dominance"]["current"]["holds"] and v["dominance"]["best"]["holds"]
    late = v["dominance_with_setup"]["current"]
    # From 0.5 s, when VR-IRL's loop starts, the peer's 0.5 of 0.3 s stands against its 0.
    assert not late["holds"] and late["worst_margin"] == pytest.approx(-0.5)
    assert late["worst_at_seconds"] == pytest.approx(0.5) and late["violations"] == 1
    assert v["vr_setup_seconds"] == pytest.approx(0.5)
