"""Flags a run would not read, contradictory or repeated choices and zero-amount changes
of ``vrirl sweep``, ``vrirl bench`` and ``vrirl transfer`` are one-line errors (exit 2),
refused before any fit; and a sweep of one seed claims no spread."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from test_fuzz_settings import assert_one_line, run_cli
from vrirl.cli import bench as bench_cli
from vrirl.cli import build_parser, main
from vrirl.cli import sweep as sweep_cli
from vrirl.cli import transfer as transfer_cli
from vrirl.cli.options import from_args
from vrirl.experiments.sweep import SweepResult
from vrirl.experiments.transfer import TransferConfig

TINY_GRID = ["--dims", "2", "--size", "5", "--objects", "3", "--device", "cpu", "--quiet"]
# Short runs, so that a flag accepted (as before these refusals) costs a second, not a fit.
TINY_SWEEP = [*TINY_GRID, "--steps", "1", "--seeds", "1", "--values", "3"]
TINY_TRANSFER = [*TINY_GRID, "--trajectories", "20", "--length", "3", "--hidden", "4"]
TINY_TRANSFER += ["--steps", "2", "--threads", "1"]


def _refused(argv: list[str], tmp_path: Path, *parts: str) -> None:
    code, err = run_cli(main, [*argv, "--out", str(tmp_path / "o")])
    assert code == 2, (argv, err)
    assert_one_line(err, *parts)
    assert not (tmp_path / "o").exists()  # refused before anything ran


# ------------------------------------------------------------------------------- sweep
@pytest.mark.parametrize(
    "extra",
    [
        ["--optimizer", "adam"],
        [],  # adam is the default optimiser
        ["--optimizer", "adam", "--fit-defaults"],
        ["--mode", "rl", "--optimizer", "adam"],
    ],
)
def test_sweep_refuses_batch_size_where_adam_ignores_it(extra: list[str], tmp_path: Path) -> None:
    argv = ["sweep", *TINY_SWEEP, *extra, "--batch-size", "7"]
    _refused(argv, tmp_path, "argument --batch-size:", "sgd")


def test_sweep_reads_batch_size_with_sgd_and_in_a_figure() -> None:
    args = build_parser().parse_args(["sweep", "--optimizer", "sgd", "--batch-size", "7"])
    assert sweep_cli.build_config(args).batch_size == 7
    # A figure's SGD variants read it (their panels say the batch).
    args = build_parser().parse_args(["sweep", "--figure", "4", "--quick", "--batch-size", "7"])
    assert all(s.cfg.batch_size == 7 for s in sweep_cli.build_figure(args))


def _result(finals: list[list[float]], seeds: list[int]) -> SweepResult:
    rows = []
    for i, values in enumerate(finals):
        x = np.asarray(values, dtype=float)
        defined = x[~np.isnan(x)]
        rows.append(
            {
                "label": f"{i + 3} layers",
                "hidden": [10] * (i + 1),
                "final_mean": float(defined.mean()) if defined.size else math.nan,
                "final_std": float(defined.std()) if defined.size else math.nan,
                "best_mean": float(defined.mean()) if defined.size else math.nan,
                "undefined_seeds": int(np.isnan(x).sum()),
            }
        )
    return SweepResult("pearson", np.array([0]), {}, rows, {}, seeds, {})


def test_sweep_summary_of_one_seed_claims_no_spread() -> None:
    (row,) = sweep_cli._summary_rows(_result([[0.8865]], [0]))
    assert row[1] == "final pearson 0.8865, best 0.8865"
    assert "+-" not in row[1]
    (row,) = sweep_cli._summary_rows(_result([[0.8, 0.9]], [0, 1]))
    assert row[1] == "final pearson 0.8500 +- 0.0500, best 0.8500"


def test_sweep_summary_says_undefined_not_nan() -> None:
    rows = sweep_cli._summary_rows(_result([[math.nan, math.nan], [0.5, math.nan]], [0, 1]))
    assert rows[0][1] == "final pearson undefined, best undefined"
    # One seed left: its value, no spread, and how many were undefined.
    assert rows[1][1] == "final pearson 0.5000 (1 of 2 seeds undefined), best 0.5000"
    assert all("nan" not in text for _, text in rows)


def test_sweep_of_one_seed_prints_and_titles_no_band(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import vrirl.plots

    titles: list[str] = []
    real = vrirl.plots.curves_with_bands

    def spy(*args: object, **kwargs: object) -> object:
        titles.append(str(kwargs.get("title")))
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(vrirl.plots, "curves_with_bands", spy)
    grid = [a for a in TINY_GRID if a != "--quiet"]
    argv = ["sweep", "--mode", "rl", *grid, "--steps", "2", "--eval-every", "1"]
    argv += ["--seeds", "1", "--values", "3", "--out", str(tmp_path / "s")]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "3 layers" in out and "+-" not in out
    (title,) = titles
    assert "1 seed," in title or title.endswith("1 seed)"), title
    assert "1 seeds" not in title and "band" not in title


# ------------------------------------------------------------------------------- bench
@pytest.mark.parametrize(
    ("extra", "parts"),
    [
        (["--parts", "compare", "--mce-lrs", "0.1"], ("argument --mce-lrs:", "peers")),
        (["--parts", "compare", "--peer-size", "3"], ("argument --peer-size:", "peers")),
        (["--parts", "compare,scaling", "--mce-steps", "3"], ("argument --mce-steps:", "peers")),
        (["--parts", "roofline", "--vr-steps", "2"], ("argument --vr-steps:", "compare", "peers")),
        (["--parts", "scaling", "--trajectories", "9"], ("argument --trajectories:", "compare")),
        (["--parts", "scaling,roofline", "--deep-steps", "2"], ("argument --deep-steps:",)),
    ],
)
def test_bench_refuses_a_flag_of_a_part_not_run(
    extra: list[str], parts: tuple[str, ...], tmp_path: Path
) -> None:
    _refused(["bench", "--tiny", "--quiet", *extra], tmp_path, *parts)


def test_bench_reads_a_part_flag_where_its_part_runs() -> None:
    line = ["bench", "--tiny", "--parts", "peers", "--mce-lrs", "0.1", "--vr-steps", "2"]
    cfg = bench_cli.build_config(build_parser().parse_args(line))
    assert cfg.mce_lrs == (0.1,) and cfg.vr_steps == 2
    cfg = bench_cli.build_config(build_parser().parse_args(["bench", "--tiny", "--vr-steps", "2"]))
    assert cfg.vr_steps == 2  # the default parts run compare


def test_bench_refuses_the_million_state_fit_in_the_tiny_smoke_test(tmp_path: Path) -> None:
    _refused(["bench", "--tiny", "--million", "--quiet"], tmp_path, "--million", "--tiny")


@pytest.mark.parametrize("parts", ["compare,compare", "scaling,roofline,scaling"])
def test_bench_refuses_a_part_given_twice(parts: str, tmp_path: Path) -> None:
    name = parts.split(",")[0]
    _refused(
        ["bench", "--tiny", "--quiet", "--parts", parts],
        tmp_path,
        "argument --parts:",
        f"{name} is given twice",
    )


# ---------------------------------------------------------------------------- transfer
@pytest.mark.parametrize(
    ("extra", "parts"),
    [
        (["--baselines", "none", "--baseline-steps", "5"], ("argument --baseline-steps:",)),
        (["--changes", "none", "--added-slip", "0.5"], ("argument --added-slip:", "'slip'")),
        (["--changes", "slip", "--blocked", "0.3"], ("argument --blocked:", "'blocked'")),
        (["--changes", "none,start", "--removed", "0.5"], ("argument --removed:", "'removed'")),
        (["--changes", "slip", "--start-fraction", "0.5"], ("argument --start-fraction:",)),
        (["--changes", "none+slip"], ("argument --changes:", "none+slip")),
        (["--changes", "slip,blocked+none"], ("argument --changes:", "blocked+none")),
        (["--changes", "slip+slip"], ("argument --changes:", "slip+slip", "twice")),
        (["--changes", "slip+blocked,blocked+slip"], ("argument --changes:", "twice")),
        (["--baselines", ""], ("argument --baselines:",)),
        (["--baselines", " "], ("argument --baselines:",)),
        (["--changes", "blocked", "--blocked", "0"], ("argument --blocked:", "'blocked'")),
        (["--changes", "slip+blocked", "--added-slip", "0"], ("argument --added-slip:",)),
        (["--changes", "none,removed", "--removed", "0"], ("argument --removed:", "'removed'")),
    ],
)
def test_transfer_refuses_unused_contradictory_and_no_op_changes(
    extra: list[str], parts: tuple[str, ...], tmp_path: Path
) -> None:
    _refused(["transfer", *TINY_TRANSFER, *extra], tmp_path, *parts)


@pytest.mark.parametrize(
    "extra",
    [
        ["--changes", "slip", "--added-slip", "0.5"],
        ["--changes", "none,blocked+slip", "--blocked", "0.3", "--added-slip", "0.1"],
        ["--changes", "removed", "--removed", "0.5"],
        ["--changes", "start", "--start-fraction", "0.5"],
        ["--baselines", "maxent", "--baseline-steps", "5"],
    ],
)
def test_transfer_reads_the_amount_of_a_change_asked_for(extra: list[str]) -> None:
    args = build_parser().parse_args(["transfer", *extra])
    transfer_cli._refuse_unused(args, from_args(TransferConfig, args))  # no refusal


def test_transfer_baselines_none_still_means_none() -> None:
    args = build_parser().parse_args(["transfer", "--baselines", "none"])
    assert args.baselines == ()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--changes", "none,removed", "--removed", "0.01"], "--removed 0.01 of the 9 actions"),
        (["--changes", "blocked", "--blocked", "1e-9"], "--blocked 1e-09 of the model's moves"),
    ],
)
def test_transfer_refuses_an_amount_that_rounds_to_no_change(
    extra: list[str], message: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """--removed 0.01 of 9 actions removed none and --blocked 1e-9 blocked no move, and
    each was reported as a change; it is refused before any fit runs."""
    from vrirl.experiments import transfer

    def no_fit(*_args: object, **_kwargs: object) -> None:
        raise AssertionError("a fit ran before the refusal")

    monkeypatch.setattr(transfer, "_fit_vr", no_fit)
    code, err = run_cli(main, ["transfer", *TINY_TRANSFER, *extra, "--out", str(tmp_path / "o")])
    assert code == 2, err
    assert_one_line(err, message, "rounds to none", "would leave the source as it is")
