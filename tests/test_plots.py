"""The report figures: what they draw, read back from the figure objects."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vrirl.metrics import pearson, spearman
from vrirl.plots import (
    curve_panels,
    curves_with_bands,
    gestures_figure,
    grs_figure,
    intention_scatter,
    intention_selection_figure,
    learning_curve,
    model_error_figure,
    reward_scatter,
    roofline_figure,
    scaling_figure,
    time_to_accuracy_figure,
    transfer_figure,
)


def _points(ax) -> np.ndarray:
    return np.asarray(ax.collections[0].get_offsets())


def test_reward_scatter_aligns_the_recovered_reward_and_titles_its_pearson():
    x = np.linspace(-1.0, 1.0, 50)
    fig = reward_scatter(x, 3.0 - 2.0 * x)  # a flipped, shifted, scaled copy
    ax = fig.axes[0]
    np.testing.assert_allclose(_points(ax)[:, 1], x, atol=1e-12)
    assert ax.get_title() == "Pearson -1.000, 50 states"
    y = np.random.default_rng(0).normal(size=50) + x
    assert reward_scatter(x, y).axes[0].get_title() == f"Pearson {pearson(x, y):.3f}, 50 states"


def test_a_constant_recovered_reward_is_drawn_at_the_mean_with_pearson_undefined():
    # [0.1] * 7 has a round-off spread of ~1e-17 in np.std, which fitted a line through it.
    x = np.arange(7.0)
    ax = reward_scatter(x, np.full(7, 0.1)).axes[0]
    np.testing.assert_array_equal(_points(ax)[:, 1], np.full(7, 3.0))
    assert ax.get_title() == "Pearson undefined (constant recovered reward), 7 states"
    ax = intention_scatter(x[None], np.full((1, 7), 0.1), [0], [math.nan]).axes[0]
    np.testing.assert_array_equal(_points(ax)[:, 1], np.full(7, 3.0))


def test_learning_curve_labels_a_narrow_log_axis_in_plain_numbers_and_keeps_the_legend_off():
    history = [
        {"step": s, "loss": 2.2 - 0.8 * s / 300, "holdout_loss": 2.25 - 0.8 * s / 300,
         "pearson": s / 300}
        for s in range(0, 301, 50)
    ]  # fmt: skip
    fig = learning_curve(history, right="pearson")
    fig.draw_without_rendering()
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    labels = [t.get_text() for t in ax.get_yticklabels(minor=True) + ax.get_yticklabels()]
    shown = [float(t) for t in labels if t]  # "1.6", not "$\\mathdefault{1.6\\times10^{0}}$"
    assert {1.6, 2.0} <= set(shown)
    assert ax.get_legend() is None and len(fig.legends) == 1
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert texts == ["training loss (before the step's update)", "holdout loss", "pearson"]
    assert [line.get_linestyle() for line in ax.get_lines()] == ["-", "--"]


def test_grs_figure_titles_the_rank_correlation_the_report_holds():
    rng = np.random.default_rng(0)
    grs = rng.integers(8, 30, size=12).astype(float)
    nll = 4.0 - 0.03 * grs + 0.1 * rng.normal(size=12)
    rows = [{"skill": "NIE"[i % 3], "grs": grs[i], "nll": nll[i]} for i in range(12)]
    rows.append({"skill": "E", "grs": 20.0, "nll": float("nan")})  # a trial without frames
    # The report's correlation is of -NLL with GRS over the finite rows (jigsaws_metrics);
    # the figure draws NLL, so its title holds the same number with the sign drawn.
    from vrirl.experiments.jigsaws_metrics import safe_spearman

    report = safe_spearman(-np.array([r["nll"] for r in rows]), np.array([r["grs"] for r in rows]))
    ax = grs_figure("Suturing", rows).axes[0]
    assert ax.get_title() == f"Suturing: score vs GRS (Spearman {-report:.2f}, 12 trials)"
    assert report > 0.5 and report == pytest.approx(-spearman(grs, nll))


def test_a_recovered_reward_with_nan_is_drawn_where_it_is_finite():
    x = np.arange(6.0)
    y = np.array([0.0, 2.0, np.nan, 6.0, 8.0, 10.0])  # 2 x where finite
    ax = reward_scatter(x, y).axes[0]
    pts = _points(ax)[:, 1]
    np.testing.assert_allclose(pts[[0, 1, 3, 4, 5]], x[[0, 1, 3, 4, 5]], atol=1e-12)
    assert np.isnan(pts[2])
    assert ax.get_title() == "Pearson undefined (non-finite reward values), 6 states"
    ax = reward_scatter(x, np.full(6, np.nan)).axes[0]
    assert np.isnan(_points(ax)[:, 1]).all()


# ---------------------------------------------------------------- audit of the figures
def _overlapping(labels) -> list[tuple[str, str]]:
    """The pairs of drawn, non-empty tick labels whose boxes overlap (after a draw)."""
    shown = [t for t in labels if t.get_visible() and t.get_text()]
    boxes = [t.get_window_extent() for t in shown]
    return [
        (shown[i].get_text(), shown[j].get_text())
        for i in range(len(shown))
        for j in range(i + 1, len(shown))
        if boxes[i].overlaps(boxes[j])
    ]


def _in_view(ax, axis: str) -> list:
    """``axis``'s major and minor tick labels whose ticks lie inside the view."""
    lo, hi = sorted(ax.get_xlim() if axis == "x" else ax.get_ylim())
    along = 0 if axis == "x" else 1
    ticks = getattr(ax, f"{axis}axis")
    every = ticks.get_ticklabels(minor=True) + ticks.get_ticklabels()
    return [t for t in every if lo <= t.get_position()[along] <= hi]


def _legend_covers_no_axes(fig, legend) -> bool:
    box = legend.get_window_extent()
    return not any(box.overlaps(ax.get_window_extent()) for ax in fig.axes)


def test_model_error_labels_its_visit_bins_without_overlap():
    visits = np.concatenate([[0], 2 ** np.arange(13)])  # 0, 1, 2-3, ..., 4096-8191
    fig = model_error_figure(np.linspace(0.5, 0.0, visits.size), visits)
    fig.draw_without_rendering()
    ax = fig.axes[0]
    texts = [t.get_text() for t in ax.get_xticklabels()]
    assert texts[:4] == ["0", "1", "2-3", "4-7"] and texts[-1] == "4096-8191"
    assert _overlapping(ax.get_xticklabels()) == []


def test_model_error_of_an_exact_model_starts_its_axis_at_zero():
    # Total variation is never negative: an exact model's zero bars sit on the axis.
    fig = model_error_figure(np.zeros((4, 2)), np.array([[0, 1], [2, 5], [9, 20], [3, 3]]))
    fig.draw_without_rendering()
    bottom, top = fig.axes[0].get_ylim()
    assert bottom == 0.0 and top > 0.0


def _trace(seconds, pearsons, cpu=None) -> dict:
    tr = {"seconds": seconds, "pearson": pearsons}
    if cpu is not None:
        tr["cpu_seconds"] = cpu
    return tr


def test_time_to_accuracy_keeps_its_legend_off_the_curves():
    methods = {
        "a": {"method": "A", "trace": _trace([0.01, 0.1, 1.0], [0.2, 0.6, 0.95], [0.02, 0.2, 2])},
        "b": {"method": "B", "trace": _trace([0.02, 0.5, 3.0], [0.1, 0.3, 0.9], [0.04, 1, 6])},
    }
    fig = time_to_accuracy_figure(methods, ceiling=0.97)
    fig.draw_without_rendering()
    assert len(fig.axes) == 2 and all(ax.get_legend() is None for ax in fig.axes)
    assert len(fig.legends) == 1 and _legend_covers_no_axes(fig, fig.legends[0])
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert texts == ["A", "B", "best linear reward (least squares)", "dashed: best so far"]


def test_time_to_accuracy_draws_only_times_that_happened():
    # Row 0 (the start) took no fit time: a log axis cannot show it, and clamping it to
    # 1e-4 s drew a flat segment that no fit ran; each curve starts at its first real time.
    trace = _trace([0.0, 0.05, 0.2], [0.7, 0.4, 0.9])
    fig = time_to_accuracy_figure({"a": {"method": "A", "trace": trace}}, ceiling=1.0)
    current, best = fig.axes[0].get_lines()[:2]
    np.testing.assert_array_equal(current.get_xdata(), [0.05, 0.2])
    np.testing.assert_array_equal(current.get_ydata(), [0.4, 0.9])
    np.testing.assert_array_equal(best.get_xdata(), [0.05, 0.2])
    np.testing.assert_array_equal(best.get_ydata(), [0.7, 0.9])  # the start's 0.7 counts


def test_learning_curve_leaves_out_a_metric_that_is_nan_throughout():
    history = [
        {"step": s, "loss": 1.0 / (s + 1), "holdout_loss": math.nan, "pearson": math.nan}
        for s in range(20)
    ]  # a constant true reward: Pearson undefined in every row, no held-out set
    fig = learning_curve(history, right="pearson")
    assert len(fig.axes) == 1  # no empty right axis labelled "pearson"
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert texts == ["training loss (before the step's update)"]
    assert len(fig.axes[0].get_lines()) == 1


def test_reward_scatter_of_a_constant_true_reward_says_why_pearson_is_undefined():
    ax = reward_scatter(np.full(5, 2.0), np.arange(5.0)).axes[0]
    assert ax.get_title() == "Pearson undefined (constant true reward), 5 states"
    # All points sit at one spot, so no identity line is drawn, and none is listed.
    assert len(ax.get_lines()) == 0 and ax.get_legend() is None


def test_learning_curve_marks_few_points_and_says_when_the_training_loss_is_taken():
    history = [  # a Gauss-Newton fit: two rows
        {"step": 0, "loss": 2.0, "holdout_loss": 2.0, "pearson": 0.1},
        {"step": 1, "loss": 2.0, "holdout_loss": 0.5, "pearson": 0.9},
    ]
    fig = learning_curve(history, right="pearson")
    lines = fig.axes[0].get_lines() + fig.axes[1].get_lines()
    assert len(lines) == 3 and all(line.get_marker() not in ("None", "", None) for line in lines)
    assert len({line.get_marker() for line in lines[:2]}) == 2  # equal values stay visible
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert texts == ["training loss (before the step's update)", "holdout loss", "pearson"]
    many = [{"step": s, "loss": 1.0 / (s + 1)} for s in range(50)]
    assert learning_curve(many).axes[0].get_lines()[0].get_marker() in ("None", "")


def test_transfer_figure_says_why_a_change_has_no_bars():
    changes = {
        "slip": {"normalised": {"vr_irl": 0.8, "bc": 0.5}},
        "remove_actions": {"normalised": {"vr_irl": None, "bc": math.nan}},
    }
    ax = transfer_figure(changes).axes[0]
    notes = [t for t in ax.texts if "undefined" in t.get_text()]
    assert len(notes) == 1 and notes[0].get_text() == "undefined:\noptimal = uniform"
    assert notes[0].get_position()[0] == 1.0  # at the second group, which is in view
    assert ax.get_xlim()[0] < 1.0 < ax.get_xlim()[1]


def test_curves_with_an_all_nan_configuration_are_marked_undefined():
    steps = np.arange(4.0)
    curves = {"width 10": np.ones((2, 4)), "width 50": np.full((2, 4), np.nan)}
    for fig in (
        curves_with_bands(steps, curves, "step", "pearson"),
        curve_panels([steps], [curves], ["adam"], "step", "pearson"),
    ):
        ax = fig.axes[0]
        texts = [t.get_text() for t in ax.get_legend().get_texts()]
        assert texts == ["width 10", "width 50 (undefined: no finite value)"]


def test_intention_selection_keeps_its_legend_off_the_error_bars():
    fig = intention_selection_figure([1, 2, 3], [-50.0, -40.0, -39.8], [0.5, 3.0, 0.4], 2)
    fig.draw_without_rendering()
    assert fig.axes[0].get_legend() is None and len(fig.legends) == 1
    assert _legend_covers_no_axes(fig, fig.legends[0])
    assert [t.get_text() for t in fig.legends[0].get_texts()] == [
        "chosen K = 2",
        "2 SE of the difference from the best K",
    ]


def test_intention_selection_marks_the_ks_ruled_out_as_not_distinct():
    fig = intention_selection_figure(
        [1, 2, 3, 4], [-50.0, -40.0, -39.5, -39.4], [0.5, 3.0, 0.4, 0.4], 2,
        distinct=[True, True, False, False],
    )  # fmt: skip
    ax = fig.axes[0]
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    bars = "2 SE of the difference from the best K"
    assert texts == ["chosen K = 2", "not distinct (duplicate rewards)", bars]
    hollow = [c for c in ax.collections if c.get_label() == "not distinct (duplicate rewards)"]
    assert len(hollow) == 1
    np.testing.assert_array_equal(hollow[0].get_offsets(), [[3, -39.5], [4, -39.4]])
    assert hollow[0].get_facecolor().size == 0 or hollow[0].get_facecolor()[0][3] == 0.0


@pytest.mark.parametrize("lo, hi", [(200.0, 6000.0), (300.0, 315.0), (250.0, 420.0)])
def test_step_cost_log_axes_label_their_ticks_without_overlap(lo, hi):
    sak = np.geomspace(lo, hi, 3)
    sc = {
        "states": [{"sak": s, "seconds_per_step": 1e-3 * s / lo} for s in sak],
        "actions": [],
        "exponent_states": 1.0,
        "exponent_actions": 1.0,
    }
    points = [{"sak": s, "measured_seconds": 1e-3, "roofline_seconds": 3e-4} for s in sak]
    for fig in (scaling_figure(sc), roofline_figure(points)):
        fig.draw_without_rendering()
        ax = fig.axes[0]
        labels = _in_view(ax, "x")
        assert any(t.get_text() for t in labels)  # a narrow range still has numbers
        assert _overlapping(labels) == [] and _overlapping(_in_view(ax, "y")) == []


def test_gestures_figure_marks_a_gesture_whose_own_reward_some_folds_lacked():
    # The bars follow the fold models that scored the held-out frames: all of them had the
    # gesture's head (solid), none (hatched), or some (dotted, labelled n/k folds).
    def entry(own: bool, n: int, k: int) -> dict:
        return {
            "own_reward": own,
            "own_reward_all_experts": True,
            "own_reward_folds": n,
            "scored_folds": k,
            "nll_gain_single": 0.01,
            "by_skill": {"E": {"nll_gain": 0.1}},
        }

    gestures = {
        "by_gesture": {"G1": entry(True, 5, 5), "G5": entry(False, 0, 5), "G11": entry(False, 2, 5)}
    }
    fig = gestures_figure("Suturing", gestures)
    left = fig.axes[0]
    bars = left.patches
    assert [b.get_hatch() for b in bars] == [None, "//", ".."]
    assert bars[0].get_facecolor() != bars[2].get_facecolor() != bars[1].get_facecolor()
    labels = [t.get_text() for t in left.texts]
    assert labels == ["5/5 folds", "0/5 folds", "2/5 folds"]


def test_learning_curve_marks_the_step_the_fit_returned():
    """The report's metrics are the best held-out step's (step 80 of 200: Pearson 0.9966),
    but nothing on the curve said so, and its Pearson ended at 0.9944."""
    history = [
        {"step": s, "loss": 1.0 / (1 + s), "pearson": 0.9 + s / 4000} for s in range(0, 201, 20)
    ]
    fig = learning_curve(history, right="pearson", best_step=80)
    ax = fig.axes[0]
    marks = [ln for ln in ax.get_lines() if ln.get_label().startswith("returned model")]
    assert len(marks) == 1 and list(marks[0].get_xdata()) == [80, 80]
    assert any("returned model (step 80)" == t.get_text() for t in fig.legends[0].get_texts())
    for best in (None, 200):  # no mark where the model is the last row's
        ax = learning_curve(history, right="pearson", best_step=best).axes[0]
        assert not [ln for ln in ax.get_lines() if ln.get_label().startswith("returned")]


def test_mixture_figures_name_what_they_draw():
    """An unmatched fitted intention (weight 0.29, Pearson 0.92 with a true one) was left
    out of the scatter without a word; EM's dotted true weights and the selection's error
    bars were in no legend."""
    from vrirl.plots import em_figure

    rng = np.random.default_rng(0)
    t = rng.normal(size=(2, 30))
    r = np.stack([t[0] + 0.1 * rng.normal(size=30), t[0] + 0.3 * rng.normal(size=30), t[1]])
    fig = intention_scatter(t, r, [0, None, 1], [0.99, None, 1.0])
    assert len(fig.axes) == 2
    want = f"intention 1: unmatched (Pearson {pearson(t[0], r[1]):.3f} with true 0)"
    assert fig.get_supxlabel() == want
    rows = [
        {"iteration": i, "log_likelihood": -10.0 + i, "weights": [0.5, 0.3, 0.2]} for i in (1, 2)
    ]
    legend = em_figure(rows, [0.6, 0.4]).axes[1].get_legend()
    assert [t.get_text() for t in legend.get_texts()].count("true weights") == 1
    sel = intention_selection_figure([1, 2, 3], [-10.0, -9.0, -9.1], [0.2, 0.1, 0.15], 2)
    assert "2 SE of the difference from the best K" in [
        t.get_text() for t in sel.legends[0].get_texts()
    ]
