"""The paper's network sweeps: configurations, the SGD loops and a tiny sweep end to end."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vrirl import VRModel
from vrirl.envs.grid import ObjectGrid
from vrirl.experiments.sweep import (
    DEPTHS,
    WIDTHS,
    SweepConfig,
    configurations,
    depth_hidden,
    markdown_table,
    n_parameters,
    quick_config,
    run_sweep,
    sgd_irl,
    sgd_rl,
    width_hidden,
)


def test_depths_are_three_to_eight_layers_counting_input_and_output() -> None:
    assert DEPTHS == (3, 4, 5, 6, 7, 8)
    expected = {3: (10,), 4: (10, 10), 5: (10,) * 3, 6: (10,) * 4, 7: (10,) * 5, 8: (10,) * 6}
    for depth, hidden in expected.items():
        assert depth_hidden(depth, 10) == hidden
        assert len(depth_hidden(depth, 10)) + 2 == depth
    assert depth_hidden(2, 10) == ()  # input -> output: the linear f


def test_widths_use_the_papers_shape() -> None:
    assert WIDTHS == (10, 20, 30, 40, 50)
    cfg = SweepConfig(vary="width", width=16)
    assert configurations(cfg) == [(f"width {w}", (16, w)) for w in WIDTHS]
    assert width_hidden(30, 10) == (10, 30)  # input -> common -> varied -> output


def test_default_depth_configurations_and_custom_values() -> None:
    cfg = SweepConfig(vary="depth", width=12)
    assert [h for _, h in configurations(cfg)] == [(12,) * (d - 2) for d in DEPTHS]
    assert configurations(SweepConfig(values=(3, 5)))[1] == ("5 layers", (10, 10, 10))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "bc"}, "mode"),
        ({"vary": "height"}, "vary"),
        ({"optimizer": "lbfgs"}, "optimizer"),
        ({"seeds": 0}, "seeds"),
        ({"values": (1,)}, "depth"),
        ({"lr": -1.0}, "lr"),
    ],
)
def test_bad_configurations_name_the_field(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SweepConfig(**kwargs).validate()


def test_parameter_count_matches_the_model() -> None:
    grid = ObjectGrid(2, 4, 3, seed=0)
    for hidden in [(), (10,), (10, 20), (5, 5, 5)]:
        model = VRModel(grid.mdp, hidden=hidden, device="cpu")
        assert n_parameters(3, hidden) == sum(p.numel() for p in model.parameters())


def _tiny(**kw: object) -> SweepConfig:
    base = dict(
        dims=2,
        size=5,
        n_objects=3,
        decay=1.0,
        trajectories=300,
        length=5,
        steps=6,
        eval_every=2,
        seeds=2,
        values=(3, 4),
        device="cpu",
    )
    base.update(kw)
    return SweepConfig(**base)


@pytest.mark.parametrize(
    ("mode", "optimizer"), [("irl", "adam"), ("rl", "adam"), ("irl", "sgd"), ("rl", "sgd")]
)
def test_tiny_sweep_end_to_end(mode: str, optimizer: str) -> None:
    cfg = _tiny(mode=mode, optimizer=optimizer)
    seen: list[int] = []
    result = run_sweep(cfg, on_row=lambda run, row: seen.append(run))
    metric = "pearson" if mode == "irl" else "q_error"
    assert result.metric == metric
    np.testing.assert_array_equal(result.steps, [0, 2, 4, 6])
    assert set(result.curves) == {"3 layers", "4 layers"}
    for curve in result.curves.values():
        assert curve.shape == (2, 4)
        assert np.isfinite(curve).all()
    assert sorted(set(seen)) == [0, 1, 2, 3]  # 2 seeds x 2 configurations
    assert result.seeds == [0, 1]
    metrics = result.metrics(cfg, 1.0)
    for key in (
        "mode",
        "vary",
        "optimizer",
        "metric",
        "seeds",
        "steps",
        "table",
        "curves",
        "config",
        "total_seconds",
    ):
        assert key in metrics
    row = metrics["table"][1]
    assert row["hidden"] == [10, 10] and row["layers"] == 4
    for key in (
        "final_mean",
        "final_std",
        "best_mean",
        "steps_to_threshold",
        "seconds_per_step",
        "parameters",
    ):
        assert key in row
    table = markdown_table(result, cfg)
    assert "| 3 layers | (10,) |" in table and "| 4 layers | (10, 10) |" in table


def test_same_seed_gives_the_same_curves() -> None:
    a = run_sweep(_tiny(seeds=1, values=(3,)))
    b = run_sweep(_tiny(seeds=1, values=(3,)))
    np.testing.assert_allclose(a.curves["3 layers"], b.curves["3 layers"])


def test_sgd_irl_raises_the_likelihood() -> None:
    grid = ObjectGrid(2, 5, 3, decay=1.0, seed=0)
    states, actions = grid.sample_demos(400, 6, 5.0, seed=0)
    model = VRModel(grid.mdp, hidden=(16,), device="cpu", seed=0)

    def nll() -> float:
        with torch.no_grad():
            logp = torch.log_softmax(5.0 * model.q(), -1)
        return float(-logp[states[:, :-1], actions].mean())

    before = nll()
    result = sgd_irl(model, states, actions, beta=5.0, steps=150, lr=0.05, eval_every=50)
    assert nll() < before
    assert [h["step"] for h in result.history] == [0, 50, 100, 150]


def test_sgd_rl_lowers_the_squared_error() -> None:
    grid = ObjectGrid(2, 5, 3, decay=1.0, seed=0)
    model = VRModel(grid.mdp, hidden=(16,), device="cpu", seed=0)
    result = sgd_rl(model, grid.reward, steps=200, k=10.0, lr=0.05, batch_size=10, eval_every=100)
    losses = result.column("loss")
    assert losses[-1] < losses[0]
    assert all(h["k"] == 10.0 for h in result.history)
    result = sgd_rl(model, grid.reward, steps=4, k="anneal", eval_every=2)
    assert math.isinf(result.history[-1]["k"])  # the anneal ends with the hard max


def test_quick_config_is_small() -> None:
    cfg = quick_config(mode="rl")
    assert cfg.size**cfg.dims <= 1000 and cfg.resolved_steps() <= 500 and cfg.seeds >= 3
