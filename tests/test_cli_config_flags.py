"""``vrirl bench`` and ``vrirl jigsaws``: their flags are generated from the configs
(``BenchConfig``, ``SurgicalConfig``, ``JigsawsConfig``), and the presets (``--quick``,
``--tiny``, ``--synthetic``) apply where a flag is not given."""

from __future__ import annotations

import argparse
import dataclasses
import inspect

import pytest

from vrirl.cli import build_parser
from vrirl.cli.bench import build_config
from vrirl.cli.jigsaws import _SYNTHETIC, _surgical_config
from vrirl.cli.options import from_args
from vrirl.experiments.bench import BenchConfig, quick_config, tiny_config
from vrirl.experiments.config import GridProblem
from vrirl.experiments.jigsaws import JigsawsConfig
from vrirl.surgical import SurgicalConfig


def _parse(line: str) -> argparse.Namespace:
    return build_parser().parse_args(line.split())


def test_bench_config_shares_the_grid_fields() -> None:
    assert issubclass(BenchConfig, GridProblem)
    own = inspect.get_annotations(BenchConfig)
    assert not {f.name for f in dataclasses.fields(GridProblem)} & set(own)
    # The saved config keys (metrics.json "config") are the field names, in the same order.
    assert list(dataclasses.asdict(BenchConfig()))[:9] == [
        "dims", "size", "n_objects", "decay", "gamma", "trajectories", "length", "beta",
        "target",
    ]  # fmt: skip


@pytest.mark.parametrize(
    ("line", "want"),
    [
        ("bench", BenchConfig(device="cpu")),
        ("bench --seed 3 --vr-steps 7", BenchConfig(seed=3, vr_steps=7, device="cpu")),
        ("bench --quick", quick_config(device="cpu")),
        ("bench --quick --deep-steps 5", quick_config(deep_steps=5, device="cpu")),
        ("bench --tiny --trajectories 9", tiny_config(trajectories=9, device="cpu")),
    ],
)
def test_bench_flags_set_the_config_and_win_over_a_preset(line: str, want: BenchConfig) -> None:
    assert build_config(_parse(f"{line} --device cpu")) == want


def test_jigsaws_model_flags_are_the_surgical_config() -> None:
    args = _parse("jigsaws evaluate --root r --device cpu")
    assert _surgical_config(args) == SurgicalConfig(device="cpu")
    args = _parse(
        "jigsaws evaluate --root r --gamma 0.5 --fields pos,vel,ang_vel --hidden 8 --seed 2"
    )
    assert _surgical_config(args) == SurgicalConfig(
        gamma=0.5, fields=("pos", "vel", "ang_vel"), hidden=(8,), seed=2
    )


def test_synthetic_sets_the_reduced_problem_unless_a_flag_is_given() -> None:
    assert _surgical_config(_parse("jigsaws evaluate --synthetic")) == SurgicalConfig(**_SYNTHETIC)
    args = _parse("jigsaws evaluate --synthetic --epochs 3 --lr 0.5")
    assert _surgical_config(args) == SurgicalConfig(**(_SYNTHETIC | {"epochs": 3, "lr": 0.5}))


def test_jigsaws_evaluation_flags_are_the_jigsaws_config() -> None:
    surgical = SurgicalConfig()
    args = _parse("jigsaws evaluate --root r")
    assert args.schemes == ("SuperTrialOut", "UserOut")  # the default word, parsed
    assert from_args(JigsawsConfig, args, surgical=surgical) == JigsawsConfig(surgical)
    args = _parse("jigsaws evaluate --root r --schemes UserOut --eval-every-epochs 4")
    assert from_args(JigsawsConfig, args, surgical=surgical) == JigsawsConfig(
        surgical, schemes=("UserOut",), eval_every_epochs=4
    )
