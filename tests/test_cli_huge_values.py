"""Values too large for what they size or scale (a learning rate past float32, a peers' grid
of one cell or of 10^5, a synthetic scale of 1e20): each was a traceback or a message naming
no argument; each is now one line naming its flag, exit status 2, before anything runs."""

from __future__ import annotations

import importlib.util
from typing import Any

import pytest
import torch

from test_cli import _write_user_files
from test_fuzz_settings import run_cli
from vrirl.cli import main
from vrirl.envs.grid import ObjectGrid
from vrirl.fit import fit_irl, fit_rl
from vrirl.fit.loop import OPTIMIZERS
from vrirl.vr import VRModel

GRID = "--dims 2 --size 4 --objects 2 --steps 2 --eval-every 1 --hidden 4 --quiet --device cpu"
SWEEP = "--dims 2 --size 4 --objects 2 --steps 2 --eval-every 1 --values 3 --seeds 1 --quiet"
SWEEP += " --device cpu"
DEMOS = "--trajectories 20 --length 3"  # IRL's alone: RL refuses them
LR_LINE = (
    "error: argument --lr: expected a learning rate of at most 3.403e+38 (float32's largest "
    "number), got 1e+39\n"
)
F32_MAX = float(torch.finfo(torch.float32).max)
HAS_PEERS = all(
    importlib.util.find_spec(m) is not None for m in ("imitation", "seals")
)  # the MCE IRL peer's extra, vrirl[peers]


@pytest.mark.parametrize(
    ("command", "flags"),
    [
        ("grid", f"{GRID} {DEMOS} --optimizer sgd"),
        ("grid", f"{GRID} --mode rl --optimizer sgd"),
        ("grid", f"{GRID} {DEMOS} --optimizer lbfgs"),
        ("grid", f"{GRID} {DEMOS} --optimizer kfac"),
        ("grid", f"{GRID} --mode rl --optimizer gn"),
        ("sweep", f"{SWEEP} {DEMOS} --optimizer sgd"),
    ],
)
def test_a_learning_rate_past_float32_is_refused_by_its_flag(tmp_path, command, flags):
    """SGD's step could not convert 1e39 to float32: a RuntimeError traceback (1e38 gave the
    proper "fit diverged" line); kfac and gn ran on, their steps clipped."""
    argv = [command, *flags.split(), "--lr", "1e39", "--out", str(tmp_path / "r")]
    code, err = run_cli(main, argv)
    assert (code, err) == (2, f"vrirl {command}: {LR_LINE}")


def test_fit_refuses_a_learning_rate_past_float32(tmp_path):
    mdp_file, demo_file = _write_user_files(tmp_path)
    argv = ["fit", "--mdp", str(mdp_file), "--demos", str(demo_file), "--optimizer", "sgd"]
    argv += ["--steps", "2", "--lr", "1e39", "--quiet", "--device", "cpu"]
    code, err = run_cli(main, [*argv, "--out", str(tmp_path / "fit")])
    assert (code, err) == (2, f"vrirl fit: {LR_LINE}")


@pytest.fixture(scope="module")
def tiny_grid() -> tuple[ObjectGrid, torch.Tensor, torch.Tensor]:
    grid = ObjectGrid(dims=2, size=4, n_objects=2, seed=0)
    s, a = grid.sample_demos(20, 3, beta=3.0, seed=0)
    return grid, s, a


@pytest.mark.parametrize("optimizer", OPTIMIZERS)
def test_every_optimiser_is_refused_a_rate_past_float32_and_takes_float32s_largest(
    tiny_grid, optimizer
):
    """The one check where every fit's optimiser is built: gn is RL's alone, kfac IRL's."""
    grid, s, a = tiny_grid

    def fit(lr: float) -> Any:
        model = VRModel(grid.mdp, hidden=(4,), device="cpu", seed=0)
        if optimizer == "gn":
            return fit_rl(model, grid.reward, steps=1, lr=lr, optimizer=optimizer)
        return fit_irl(model, s, a, beta=3.0, steps=1, lr=lr, optimizer=optimizer)

    with pytest.raises(ValueError, match=r"^lr: expected a learning rate of at most 3.403e\+38"):
        fit(1e39)
    try:  # the largest float32 is a rate like any other: it may diverge, not overflow
        fit(F32_MAX)
    except FloatingPointError:
        pass


def test_bench_refuses_a_peers_grid_of_one_cell(tmp_path):
    """ObjectGrid refused size 1 after the parts before the peers ran: a traceback."""
    argv = ["bench", "--tiny", "--parts", "peers", "--peer-size", "1"]
    code, err = run_cli(main, [*argv, "--out", str(tmp_path / "b")])
    want = "vrirl bench: error: argument --peer-size: expected at least 2 cells, got '1'\n"
    assert (code, err) == (2, want)


def test_bench_refuses_a_peers_grid_too_large_before_any_part_runs(tmp_path, monkeypatch):
    """peers() raised its ValueError, uncaught, after the comparison's minutes."""
    import vrirl.experiments.bench.run as bench_run

    def no_part(*_args: Any, **_kwargs: Any) -> None:
        raise AssertionError("a part ran before the peers' grid was checked")

    monkeypatch.setattr(bench_run, "compare", no_part)
    argv = ["bench", "--tiny", "--parts", "compare,peers", "--peer-size", "100000"]
    code, err = run_cli(main, [*argv, "--out", str(tmp_path / "b")])
    want = (
        "vrirl bench: error: argument --peer-size: a 2-D grid of 100000 cells needs "
        "6705522553995.3 GiB for MCE IRL's dense model, over peer_gib = 8\n"
    )
    assert (code, err) == (2, want)


@pytest.mark.parametrize("rate", ["1e300", "1e38"])
def test_bench_refuses_an_mce_rate_whose_first_adam_step_overflows(tmp_path, rate):
    """torch's Adam could not convert lr / (1 - 0.9) to float32: a RuntimeError traceback."""
    argv = ["bench", "--tiny", "--parts", "peers", "--mce-lrs", f"0.1,{rate}"]
    code, err = run_cli(main, [*argv, "--out", str(tmp_path / "b")])
    want = (
        "vrirl bench: error: argument --mce-lrs: expected learning rates of at most 3.4e+37 "
        f"(Adam's first step, lr / (1 - 0.9), must be a float32 number), got '0.1,{rate}'\n"
    )
    assert (code, err) == (2, want)


def test_mce_irls_largest_rate_takes_a_step_of_torchs_adam():
    from vrirl.experiments.bench.config import MCE_LR_MAX

    p = torch.nn.Parameter(torch.zeros(2))
    p.grad = torch.ones(2)
    torch.optim.Adam([p], lr=MCE_LR_MAX).step()  # no RuntimeError
    assert MCE_LR_MAX * 10 <= F32_MAX


@pytest.mark.skipif(not HAS_PEERS, reason='needs pip install "vrirl[peers]"')
def test_a_diverging_mce_irl_fit_is_the_fit_diverged_line(tmp_path):
    """The reward went inf and Pearson refused it: "reward: contains non-finite values"."""
    argv = ["bench", "--tiny", "--parts", "peers", "--mce-lrs", "1e20", "--device", "cpu"]
    code, err = run_cli(main, [*argv, "--quiet", "--out", str(tmp_path / "b")])
    want = (
        "vrirl bench: error: the fit diverged at step 1: the MCE IRL reward became -inf (try "
        "a smaller learning rate or inverse temperature, or rescale the rewards or features)\n"
    )
    assert (code, err) == (2, want)


class _Stop(Exception):
    """Raised by the stand-in of the 10^6-state fit once it has its arguments."""


def test_bench_million_gets_the_runs_seed_and_device(tmp_path, monkeypatch):
    """Only threads reached the 10^6-state fit: --seed and --device were ignored."""
    import vrirl.experiments.bench as bench

    seen: dict[str, Any] = {}

    def million(**kwargs: Any) -> None:
        seen.update(kwargs)
        raise _Stop

    monkeypatch.setattr(bench, "run_bench", lambda *_a, **_k: {"machine": {}})
    monkeypatch.setattr(bench, "million_in_subprocess", million)
    argv = ["bench", "--million", "--parts", "roofline", "--seed", "9", "--device", "cpu"]
    with pytest.raises(_Stop):
        main([*argv, "--threads", "1", "--quiet", "--out", str(tmp_path / "b")])
    assert seen == {"threads": 1, "seed": 9, "device": "cpu"}


def test_the_million_state_fit_runs_on_its_seed_and_device():
    """million() built its model on the CPU whatever the run's --device."""
    from vrirl.experiments.bench import million

    kwargs: dict[str, Any] = dict(side=4, dims=2, trajectories=30, length=3, steps=2)
    kwargs.update(hidden=(4,), eval_every=1, device="cpu")
    a, b, c = (million(**kwargs, seed=seed) for seed in (3, 3, 4))
    assert (a["seed"], a["device"]) == (3, "cpu")
    assert a["trace"]["pearson"] == b["trace"]["pearson"] != c["trace"]["pearson"]


def test_jigsaws_synth_names_a_scale_too_large(tmp_path):
    """numpy's "Maximum allowed dimension exceeded" was the whole message."""
    argv = ["jigsaws", "synth", "--scale", "1e20", "--out", str(tmp_path / "s")]
    code, err = run_cli(main, argv)
    want = (
        "vrirl jigsaws synth: error: argument --scale: expected a positive number of at most "
        "1000 (about 0.4 GB of frames per unit of scale and task), got 1e+20\n"
    )
    assert (code, err) == (2, want)


def test_jigsaws_evaluate_synthetic_names_a_scale_too_large(tmp_path):
    """A traceback: evaluate --synthetic does not catch the generator's ValueError."""
    argv = ["jigsaws", "evaluate", "--synthetic", "--scale", "1e300", "--task", "Knot_Tying"]
    code, err = run_cli(main, [*argv, "--quiet", "--out", str(tmp_path / "e")])
    want = (
        "vrirl jigsaws evaluate: error: argument --scale: expected a positive number of at "
        "most 1000 (about 0.4 GB of frames per unit of scale and task), got 1e+300\n"
    )
    assert (code, err) == (2, want)
