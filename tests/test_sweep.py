"""The paper's network sweeps: configurations, the SGD loops and a tiny sweep end to end."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from vrirl import VRModel
from vrirl.envs.grid import ObjectGrid
from vrirl.experiments.sweep import (
    DEPTHS,
    FIGURE_BUDGET,
    FIGURES,
    MOVING_LR,
    PAPER_LR,
    PROBE_SEED,
    QUICK_FIGURE_BUDGET,
    WIDTHS,
    FigureSweep,
    SweepConfig,
    SweepResult,
    capacity_trend,
    configurations,
    depth_hidden,
    figure_metrics,
    figure_sweeps,
    figure_table,
    lr_probe,
    markdown_table,
    n_parameters,
    quick_config,
    run_sweep,
    run_sweeps,
    sgd_irl,
    sgd_rl,
    summarise,
    width_hidden,
)
from vrirl.fit import RL_STEPS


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
        ({"values": (3, 4, 3)}, "values: 3 is given twice"),
        ({"lr": -1.0}, "lr"),
        ({"optimizer": "sgd", "fit_defaults": True}, "fit_defaults"),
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


def test_figures_have_three_variants_on_one_problem() -> None:
    assert FIGURES == {
        2: ("rl", "depth"),
        3: ("rl", "width"),
        4: ("irl", "depth"),
        5: ("irl", "width"),
    }
    for figure, (mode, vary) in FIGURES.items():
        sweeps = figure_sweeps(figure, seeds=3)
        assert [s.name for s in sweeps] == ["sgd-paper-lr", "sgd", "defaults"]
        paper, moving, defaults = (s.cfg for s in sweeps)
        assert {(c.mode, c.vary) for c in (paper, moving, defaults)} == {(mode, vary)}
        assert (paper.optimizer, paper.lr, paper.batch_size) == ("sgd", PAPER_LR, 50)
        assert (moving.optimizer, moving.lr) == ("sgd", MOVING_LR[mode])
        assert paper.steps == moving.steps == FIGURE_BUDGET.sgd_steps
        points = len(range(0, paper.resolved_steps() + 1, paper.resolved_eval_every()))
        assert 30 <= points <= 61
        assert defaults.optimizer == "adam" and defaults.fit_defaults and defaults.lr is None
        assert (paper.dims, paper.size, 3**paper.dims, paper.trajectories) == (4, 10, 81, 200_000)
        assert len({c.problem() for c in (paper, moving, defaults)}) == 1
        assert "1e-05" in sweeps[0].title
    quick = figure_sweeps(4, quick=True)
    assert quick[0].cfg.dims == 3 and quick[0].cfg.steps == QUICK_FIGURE_BUDGET.sgd_steps
    with pytest.raises(ValueError, match="lr"):
        figure_sweeps(2, lr=0.5)
    with pytest.raises(ValueError, match="figure"):
        figure_sweeps(6)


def test_fit_defaults_caps_the_fits_own_iterations() -> None:
    cfg = SweepConfig(mode="rl", fit_defaults=True)
    default = RL_STEPS  # fit_rl's own for Adam, the optimiser the sweep runs
    assert cfg.fit_steps() is None and cfg.resolved_steps() == default
    assert SweepConfig(mode="rl", fit_defaults=True, steps=10**9).fit_steps() == default
    assert SweepConfig(mode="irl", fit_defaults=True, steps=7).fit_steps() == 7
    with pytest.raises(ValueError, match="fit_defaults"):
        SweepConfig(optimizer="sgd", fit_defaults=True).validate()


def test_run_sweeps_shares_the_grid_and_equals_separate_sweeps() -> None:
    a, b = _tiny(seeds=1, values=(3,)), _tiny(seeds=1, values=(4,), optimizer="sgd")
    both = run_sweeps([a, b])
    np.testing.assert_allclose(both[0].curves["3 layers"], run_sweep(a).curves["3 layers"])
    np.testing.assert_allclose(both[1].curves["4 layers"], run_sweep(b).curves["4 layers"])
    with pytest.raises(ValueError, match="share"):
        run_sweeps([a, _tiny(seeds=1, size=4)])


@pytest.mark.parametrize("mode", ["irl", "rl"])
def test_fit_defaults_sweep_records_what_the_fit_records(mode: str) -> None:
    cfg = _tiny(mode=mode, fit_defaults=True, steps=6, eval_every=None)
    result = run_sweep(cfg)
    assert result.steps[0] == 0 and result.steps[-1] <= 6
    for row in result.rows:
        assert 1 <= row["iterations_mean"] <= 6 and math.isfinite(row["final_mean"])
    assert "iterations run" in markdown_table(result, cfg)
    # Each seed's fitted model is recorded, and the figures draw every seed at every step.
    for label in result.curves:
        assert result.finals[label].shape == (cfg.seeds,)
        assert not np.isnan(result.plotted_curves()[label]).any()


def test_capacity_trend_signs_the_metric() -> None:
    def result(metric: str, finals: list[float]) -> SweepResult:
        rows = [
            {"label": f"c{i}", "final_mean": f, "parameters": 10 * (i + 1)}
            for i, f in enumerate(finals)
        ]
        return SweepResult(metric, np.array([0]), {}, rows, {}, [0])

    up = capacity_trend(result("pearson", [0.5, 0.6, 0.8]))
    assert up["improves"] and up["spearman"] == pytest.approx(1.0)
    assert up["gain"] == pytest.approx(0.3)
    down = capacity_trend(result("q_error", [0.5, 0.6, 0.8]))
    assert not down["improves"] and down["spearman"] == pytest.approx(-1.0)
    assert down["verdict"] == "worsens"
    assert capacity_trend(result("q_error", [0.5, 0.2, 0.1]))["improves"]
    flat = capacity_trend(result("pearson", [0.5, 0.7, 0.4, 0.6]))
    assert flat["verdict"] == "no clear trend" and not flat["improves"]
    # --values 50,10: the rows come largest first; the trend ranks them by capacity.
    typed = result("q_error", [0.0202, 0.0164])  # c1: more parameters, lower error
    typed.rows.reverse()  # typed largest first
    t = capacity_trend(typed)
    assert (t["smallest"], t["largest"]) == ("c0", "c1")
    assert t["verdict"] == "improves" and t["gain"] == pytest.approx(0.0202 - 0.0164)
    # Fits that never leave their starting values have not learned, whatever their order
    # (SGD at 1e-5: the initial networks' spread read as an improvement).
    still = result("pearson", [0.0, 0.25])
    still.steps = np.array([0, 100, 200])
    still.curves = {"c0": np.full((2, 3), 0.0), "c1": np.array([[0.25] * 3, [0.2502] * 3])}
    assert capacity_trend(still)["verdict"] == "no learning"
    still.curves["c1"][0, 2] = 0.3  # one fit moved
    assert capacity_trend(still)["verdict"] == "improves"


def test_figure_report_and_lr_probe_on_a_tiny_grid() -> None:
    tiny = dict(dims=2, size=5, n_objects=3, decay=1.0, trajectories=200, length=5)
    sweeps = figure_sweeps(4, quick=True, seeds=2, values=(3,), device="cpu", **tiny)
    sweeps = [FigureSweep(s.name, s.title, replace(s.cfg, steps=4)) for s in sweeps]
    results = run_sweeps([s.cfg for s in sweeps])
    metrics = figure_metrics(4, sweeps, results, 1.0)
    assert metrics["figure"] == 4 and metrics["metric"] == "pearson"
    assert set(metrics["variants"]) == {"sgd-paper-lr", "sgd", "defaults"}
    for variant in metrics["variants"].values():
        assert {"title", "table", "curves", "steps", "config", "trend"} <= set(variant)
    table = figure_table(4, sweeps, results)
    assert table.startswith("# Figure 4") and table.count("## ") == 3
    assert "Capacity: final Pearson" in table
    probe = lr_probe("rl", lrs=(1e-5, 0.1), steps=5, device="cpu", **tiny)
    assert probe["chosen"] in (1e-5, 0.1) and set(probe["final"]) == {"1e-05", "0.1"}
    # The probe's fits are none of the figures': its seed is outside every figure's seeds.
    reported = {s.cfg.seed + i for s in sweeps for i in range(s.cfg.seeds)}
    assert probe["config"]["seed"] == PROBE_SEED and PROBE_SEED not in reported
    assert PROBE_SEED not in {s.cfg.seed + i for s in figure_sweeps(4) for i in range(s.cfg.seeds)}
    assert len(probe["final"]["0.1"]) == 4  # two depths and two widths


def test_a_configuration_without_any_defined_metric_summarises_to_nan_silently() -> None:
    # A network so deep that f is constant: Pearson r is undefined at every step. The row's
    # statistics are NaN (null in the report), without numpy's warnings (errors here).
    steps = np.arange(3)
    curves = np.full((2, 3), np.nan)
    row = summarise("100 layers", (10,) * 98, 2, steps, curves, [1.0, 1.0], "pearson", 2)
    assert all(math.isnan(row[k]) for k in ("final_mean", "final_std", "best_mean"))
    assert row["steps_to_threshold"] is None and row["seeds_reaching"] == 0
    mixed = np.array([[np.nan, 0.5, 0.7], [np.nan, np.nan, np.nan]])
    row = summarise("d", (10,), 2, steps, mixed, [1.0, 1.0], "pearson", 2)
    assert row["final_mean"] == 0.7 and row["best_mean"] == 0.7
    assert row["undefined_seeds"] == 1


def test_the_table_says_why_a_configuration_has_no_metric() -> None:
    # Rows whose fitted reward is constant are counted and explained beside the table,
    # not left as a bare "nan".
    steps = np.arange(3)
    dead = summarise("100 layers", (10,) * 98, 2, steps, np.full((2, 3), np.nan), [1.0] * 2,
                     "pearson", 2)  # fmt: skip
    mixed = np.array([[np.nan, 0.5, 0.7], [np.nan, np.nan, np.nan]])
    half = summarise("4 layers", (10, 10), 2, steps, mixed, [1.0] * 2, "pearson", 2)
    fine = summarise("3 layers", (10,), 2, steps, np.full((2, 3), 0.95), [1.0] * 2, "pearson", 2)
    assert (dead["undefined_seeds"], half["undefined_seeds"], fine["undefined_seeds"]) == (2, 1, 0)
    result = SweepResult("pearson", steps, {}, [fine, half, dead], {}, [0, 1])
    table = markdown_table(result, SweepConfig(vary="depth"))
    rows = {line.split(" | ")[0][2:]: line for line in table.splitlines() if line.startswith("| ")}
    assert "| undefined | undefined |" in rows["100 layers"]
    # One seed of two has a value: no spread to report (it claimed +- 0.0000).
    assert "| 0.7000 * | 0.7000 |" in rows["4 layers"]
    assert "| 0.9500 +- 0.0000 | 0.9500 |" in rows["3 layers"]  # two equal seeds
    one = markdown_table(
        SweepResult("pearson", steps, {}, [fine], {}, [0]), SweepConfig(vary="depth")
    )
    assert "one seed, no spread" in one and "+-" not in one.split("| 3 layers")[1]
    assert "undefined" not in rows["3 layers"] and "*" not in rows["3 layers"]
    assert (
        "undefined for the fitted models of 4 layers (1 of 2), 100 layers (2 of 2) seeds" in table
    )
    assert "nan" not in table
    # The best column was read with the true reward: the table says so.
    assert "best Pearson: the mean over seeds of each fit's best Pearson" in table


def test_the_figures_keep_every_seed_after_an_early_stop():
    nan = float("nan")
    curves = np.array([[0.1, nan, 0.5, nan, nan], [0.2, 0.3, 0.4, 0.6, 0.7]])
    steps = np.array([0, 30, 50, 100, 150])
    # Seed 0 stopped early after step 50; its fitted model (the best held-out step's)
    # measures 0.45. Step 30 was recorded by seed 1 alone.
    result = SweepResult(
        "pearson", steps, {"w": curves}, [], {}, [0, 1], {"w": np.array([0.45, 0.7])}
    )
    plotted = result.plotted_curves()["w"]
    np.testing.assert_allclose(plotted[0], [0.1, 0.1, 0.5, 0.45, 0.45])
    np.testing.assert_allclose(plotted[1], curves[1])
    # The mean after the stop is over both seeds, not seed 1's alone (0.6, 0.7).
    np.testing.assert_allclose(plotted.mean(0)[3:], [0.525, 0.575])
    assert np.isnan(result.curves["w"][0, 3])  # the saved curves keep their gaps
    # Without recorded finals, the gaps between points are still filled and the tail left.
    bare = SweepResult("pearson", steps, {"w": curves}, [], {}, [0, 1]).plotted_curves()["w"]
    assert bare[0, 1] == 0.1 and np.isnan(bare[0, 3])


@pytest.mark.parametrize("quick", [False, True])
@pytest.mark.parametrize("figure", [2, 3, 4, 5])
def test_a_figures_defaults_panel_names_the_iterations_its_fits_may_run(figure, quick):
    """Figs. 4-5 said "at most 1500 iterations" (the cap) where fit_irl's default, under
    the cap, let its fits run 1000."""
    from vrirl.experiments.sweep import figure_sweeps

    (defaults,) = [s for s in figure_sweeps(figure, quick=quick) if s.name == "defaults"]
    assert f"at most {defaults.cfg.resolved_steps()} iterations)" in defaults.title
