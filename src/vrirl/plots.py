"""Plots: arrays in, ``matplotlib.figure.Figure`` out (no pyplot state, no ``show``)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import LogFormatterSciNotation, MaxNLocator

from vrirl.datasets.jigsaws import SKILLS
from vrirl.metrics import pearson, spearman

__all__ = [
    "SKILL_NAMES",
    "alarm_figure",
    "bench_figures",
    "curve_panels",
    "curves_figure",
    "curves_with_bands",
    "em_figure",
    "gestures_figure",
    "grs_figure",
    "intention_scatter",
    "intention_selection_figure",
    "learning_curve",
    "model_cost_figure",
    "model_error_figure",
    "rationality_figure",
    "reward_scatter",
    "roofline_figure",
    "scaling_figure",
    "time_to_accuracy_figure",
    "transfer_figure",
]

SKILL_NAMES = {"N": "novice", "I": "intermediate", "E": "expert"}
_SKILL_COLOURS = {"N": "tab:red", "I": "tab:orange", "E": "tab:blue"}


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().double().numpy() if hasattr(x, "detach") else np.asarray(x, float)


def _number(x: float | None) -> float:
    """``x`` as a float, None (not reported, undefined) as NaN: drawn as nothing."""
    return math.nan if x is None else float(x)


def _aligned(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``y [n]`` mapped onto ``x [n]`` by the least-squares line ``slope y + icpt`` over the
    pairs finite in both: a recovered reward is only defined up to shift and scale (a
    constant ``x`` or ``y``: ``x``'s mean, exactly; a non-finite ``y`` stays NaN, undrawn)."""
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 2 or y[ok].min() == y[ok].max() or x[ok].min() == x[ok].max():
        centre = float(np.mean(x[ok])) if ok.any() else 0.0
        return np.where(np.isfinite(y), centre, np.nan)
    slope, icpt = np.polyfit(y[ok], x[ok], 1)
    return slope * y + icpt


def _aligned_scatter(ax: Any, x: np.ndarray, y: np.ndarray) -> None:
    """``y`` affinely aligned to ``x`` (``_aligned``) against ``x``, with the identity line;
    the markers shrink and fade as the points grow many, so 100 states and 10^6 both read."""
    y_al = _aligned(x, y)
    size = float(np.clip(3000.0 / max(x.size, 1), 1.0, 25.0))
    ax.scatter(x, y_al, s=size, alpha=0.8 if x.size <= 500 else 0.35, edgecolors="none")
    both = np.concatenate([x, y_al])
    both = both[np.isfinite(both)]
    # Drawn only where it has a length: at a single spot (a constant true reward) it
    # would be an invisible line that the legend still lists.
    if both.size and both.min() < both.max():
        lo, hi = float(both.min()), float(both.max())
        ax.plot([lo, hi], [lo, hi], color="k", lw=1, ls="--", label="identity")
    ax.set_xlabel("true reward")
    ax.grid(alpha=0.3)


def _pearson_text(x: np.ndarray, y: np.ndarray, r: float) -> str:
    """``"Pearson 0.123"`` for the Pearson ``r`` of true ``x`` and recovered ``y``, or, where
    ``r`` is NaN, why it is undefined (``vrirl.metrics.pearson``'s cases), not ``"nan"``."""
    if math.isfinite(r):
        return f"Pearson {r:.3f}"
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        why = "non-finite reward values"
    elif x.size and x.min() == x.max():
        why = "constant true reward"
    elif y.size and y.min() == y.max():
        why = "constant recovered reward"
    else:
        why = "no pairs"
    return f"Pearson undefined ({why})"


def reward_scatter(true_r: Any, recovered_r: Any, title: str = "") -> Figure:
    """True vs recovered reward ``[S]``, the recovered one affinely aligned to the true one
    (it is only defined up to shift and scale), with the identity line and Pearson r."""
    x, y = _np(true_r).reshape(-1), _np(recovered_r).reshape(-1)
    fig = Figure(figsize=(5, 5), layout="constrained")
    ax = fig.add_subplot()
    _aligned_scatter(ax, x, y)
    ax.set_ylabel("recovered reward (affinely aligned)")
    ax.set_title(title or f"{_pearson_text(x, y, pearson(x, y))}, {x.size} states")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper left")
    return fig


class _PlainLogFormatter(LogFormatterSciNotation):
    """Log-axis tick labels as plain numbers (``1.5``, not ``1.5 x 10^0``), on the ticks
    matplotlib's own log formatter labels (minor ones only across a narrow range)."""

    def __call__(self, x: float, pos: int | None = None) -> str:
        return f"{x:.3g}" if super().__call__(x, pos) else ""


_FEW_POINTS = 10
"""A curve of at most this many points is drawn with markers: lines alone hide points
that coincide (a Gauss-Newton fit's two rows, say)."""

_CURVE_MARKERS = ("o", "x", "d")
"""``learning_curve``'s markers, one per line in turn, so that equal values all show."""


def _finite_rows(history: Sequence[dict[str, Any]], key: str) -> tuple[list[Any], list[float]]:
    """The steps and values of ``key`` over the history rows where it is a number (not
    missing, None or NaN: a metric undefined in every row, such as the Pearson of a
    constant true reward, gives no rows, so no curve, axis or legend entry)."""
    rows = [(h["step"], float(h[key])) for h in history if h.get(key) is not None]
    rows = [(s, v) for s, v in rows if not math.isnan(v)]
    return [s for s, _ in rows], [v for _, v in rows]


def _curve_label(key: str) -> str:
    """A history column's legend label; the training loss says when it was taken, as it
    differs from the other columns (``vrirl.result.FitResult.history``)."""
    if key == "loss":
        return "training loss (before the step's update)"
    return key.replace("_", " ")


def learning_curve(
    history: Sequence[dict[str, Any]],
    keys: Sequence[str] = ("loss", "holdout_loss"),
    right: str | None = None,
    title: str = "",
) -> Figure:
    """Loss columns of a fit's history vs step, and optionally a metric on a right axis.

    The legend sits below the axes, where no curve runs; the held-out loss is dashed, so
    that the training loss under it shows, and curves of few points carry markers. A
    column without a number in any row is left out."""
    fig = Figure(figsize=(7, 4.4), layout="constrained")
    ax = fig.add_subplot()
    markers = itertools.cycle(_CURVE_MARKERS)
    drawn: list[float] = []
    for key in keys:
        s, v = _finite_rows(history, key)
        if s:
            ls = "--" if "holdout" in key else "-"
            marker = next(markers) if len(s) <= _FEW_POINTS else None
            ax.plot(s, v, label=_curve_label(key), ls=ls, marker=marker, ms=5, mfc="none")
            drawn += v
    ax.set_xlabel("gradient step")
    ax.set_ylabel("loss")
    if drawn and min(drawn) > 0:
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(_PlainLogFormatter())
        ax.yaxis.set_minor_formatter(_PlainLogFormatter(labelOnlyBase=False))
    lines, labels = ax.get_legend_handles_labels()
    if right is not None:
        s, v = _finite_rows(history, right)
        if s:
            ax2 = ax.twinx()
            marker = next(markers) if len(s) <= _FEW_POINTS else None
            (line,) = ax2.plot(s, v, color="tab:red", label=right, marker=marker, ms=5)
            ax2.set_ylabel(right)
            lines.append(line)
            labels.append(right)
    if lines:
        fig.legend(lines, labels, loc="outside lower center", ncols=len(lines), frameon=False)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return fig


def _bands(ax: Any, x: Any, curves: dict[str, Any]) -> None:
    """One line per label on ``ax``: the mean over seeds of ``curves[label] [n_seeds, T]``
    with a min-max band, against ``x [T]``; points where no seed has a value (after an
    early stop, say) are left out, and a label with no value at all is listed as undefined
    (it has no line to show)."""
    xs = _np(x)
    for label, c in curves.items():
        arr = np.atleast_2d(_np(c))
        some = np.isfinite(arr).any(0)
        arr, at = arr[:, some], xs[some]
        shown = label if some.any() else f"{label} (undefined: no finite value)"
        (line,) = ax.plot(at, np.nanmean(arr, axis=0), label=shown)
        if arr.shape[0] > 1:
            ax.fill_between(
                at, np.nanmin(arr, 0), np.nanmax(arr, 0), alpha=0.2, color=line.get_color()
            )
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")


def curves_with_bands(
    x: Any,
    curves: dict[str, Any],
    xlabel: str,
    ylabel: str,
    title: str = "",
    log_y: bool = False,
) -> Figure:
    """One line per label: the mean over seeds of ``curves[label] [n_seeds, T]`` with a
    min-max band, against ``x [T]``."""
    fig = Figure(figsize=(7, 4.5))
    ax = fig.add_subplot()
    _bands(ax, x, curves)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if log_y:
        ax.set_yscale("log")
    ax.set_title(title)
    return fig


def curve_panels(
    xs: Sequence[Any],
    panels: Sequence[dict[str, Any]],
    titles: Sequence[str],
    xlabel: str,
    ylabel: str,
    title: str = "",
    log_y: bool = False,
) -> Figure:
    """``curves_with_bands`` side by side, one panel per ``(xs[i], panels[i], titles[i])``,
    sharing the y axis (e.g. one panel per optimiser of a sweep)."""
    fig = Figure(figsize=(5.4 * len(panels), 4.8), layout="constrained")
    axes = fig.subplots(1, len(panels), sharey=True, squeeze=False)[0]
    for ax, x, curves, name in zip(axes, xs, panels, titles, strict=True):
        _bands(ax, x, curves)
        ax.set_title(name, fontsize="medium")
        ax.set_xlabel(xlabel)
        if log_y:
            ax.set_yscale("log")
    axes[0].set_ylabel(ylabel)
    fig.suptitle(title, fontsize="medium")
    return fig


# ------------------------------------------------------------------------ vrirl bench
def time_to_accuracy_figure(
    methods: dict[str, dict[str, Any]],
    ceiling: float,
    title: str = "time to accuracy, same grid and demonstrations",
) -> Figure:
    """Pearson against fit seconds, one line per method, on a log time axis; a second
    panel against fit CPU seconds where the traces carry them.

    ``methods[key]`` holds ``method`` (the label) and ``trace`` with ``seconds [T]``,
    ``pearson [T]`` (None where not evaluated) and optionally ``cpu_seconds [T]``;
    ``ceiling`` is the Pearson of the best linear reward, drawn as a dotted line.

    Each line is a step function (a fit's reward holds from one row until the next), the
    ``current`` reading of ``vrirl.experiments.bench.dominance``; the dashed line of the
    same colour is its best so far, the ``best`` reading. Straight segments between rows
    would show a method whose steps take seconds (MCE IRL) climbing long before its first
    update lands. A row at zero fit seconds (the start) is not drawn, as a log axis has no
    place for it; its Pearson still counts towards the best so far. The legend sits below
    the panels, where it covers no curve.
    """
    clocks = [("seconds", "fit seconds (evaluations subtracted)")]
    if all(row["trace"].get("cpu_seconds") for row in methods.values()):
        clocks.append(("cpu_seconds", "fit CPU seconds (evaluations subtracted)"))
    fig = Figure(figsize=(7 * len(clocks), 4.5), layout="constrained")
    for i, (clock, label) in enumerate(clocks):
        ax = fig.add_subplot(1, len(clocks), i + 1)
        for row in methods.values():
            tr = row["trace"]
            sec = np.array(tr[clock], float)
            p = np.array([math.nan if x is None else x for x in tr["pearson"]], float)
            read = ~np.isnan(p)  # unread rows (a constant reward): the line starts after
            sec, p = sec[read], p[read]
            best = np.maximum.accumulate(p)
            # A log axis has no place for a time <= 0 (the first rows' fit-only time can
            # round to 0): each curve starts at its first real time, not at a made-up one.
            real = sec > 0
            (line,) = ax.plot(sec[real], p[real], drawstyle="steps-post", label=row["method"])
            ax.plot(
                sec[real],
                best[real],
                drawstyle="steps-post",
                ls="--",
                lw=0.8,
                color=line.get_color(),
                alpha=0.6,
            )
        ax.axhline(ceiling, color="k", ls=":", lw=1, label="best linear reward (least squares)")
        ax.plot([], [], color="gray", ls="--", lw=0.8, label="dashed: best so far")
        ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("Pearson (recovered vs true reward)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    # One legend for the panels (they list the same lines), below them: inside, any fixed
    # corner covered some method's curve.
    handles, labels = fig.axes[0].get_legend_handles_labels()
    fig.legend(
        handles, labels, loc="outside lower center", ncols=min(len(handles), 3), fontsize="small"
    )
    return fig


def _step_cost_axes(ax: Any) -> None:
    """Log-log axes of seconds per VR step against S*A*K (scaling and roofline alike).

    Minor ticks are labelled only where no decade is in view (else "3x10^2" and "4x10^2"
    ran together across a decade and a half), and then in plain numbers ("302", not
    "3.02x10^2"), which stay apart even over a narrow range."""
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("S * A * K")
    ax.set_ylabel("seconds per VR step")
    ax.grid(alpha=0.3, which="both")
    for axis in (ax.xaxis, ax.yaxis):
        axis.set_minor_formatter(_PlainLogFormatter(labelOnlyBase=False, minor_thresholds=(0, 0.4)))
    ax.legend(fontsize="small")


def scaling_figure(scaling: dict[str, Any]) -> Figure:
    """Seconds per VR step against S*A*K for the ``states`` and ``actions`` series.

    ``scaling`` is ``vrirl.experiments.bench.scaling``'s result: rows with ``sak`` and
    ``seconds_per_step`` per series, and ``exponent_states`` / ``exponent_actions``. A
    dotted line linear in S*A*K runs through the last point.
    """
    fig = Figure(figsize=(7, 4.5))
    ax = fig.add_subplot()
    for name, marker in (("states", "o"), ("actions", "s")):
        rows = scaling[name]
        if rows:
            x = [r["sak"] for r in rows]
            y = [r["seconds_per_step"] for r in rows]
            label = f"vary {name} (slope {scaling[f'exponent_{name}']:.2f})"
            ax.plot(x, y, marker=marker, label=label)
    every = scaling["states"] + scaling["actions"]
    if every:
        x = np.array([r["sak"] for r in every], float)
        y0 = every[-1]["seconds_per_step"] / every[-1]["sak"]
        xs = np.array([x.min(), x.max()])
        ax.plot(xs, y0 * xs, color="k", ls=":", lw=1, label="linear in S*A*K")
    _step_cost_axes(ax)
    return fig


def roofline_figure(points: Sequence[dict[str, Any]]) -> Figure:
    """Measured seconds per VR step and the roofline time, against S*A*K.

    ``points`` are ``vrirl.experiments.bench.roofline``'s rows (``sak``,
    ``measured_seconds``, ``roofline_seconds``).
    """
    fig = Figure(figsize=(7, 4.5))
    ax = fig.add_subplot()
    x = [p["sak"] for p in points]
    ax.scatter(x, [p["measured_seconds"] for p in points], label="measured step")
    ax.scatter(
        x,
        [p["roofline_seconds"] for p in points],
        marker="_",
        s=200,
        label="roofline (bytes / copy BW, FLOPs / matmul rate)",
    )
    _step_cost_axes(ax)
    return fig


def bench_figures(results: dict[str, Any]) -> dict[str, Figure]:
    """``time_to_accuracy``, ``peers_time_to_accuracy``, ``scaling`` and ``roofline``
    figures of a ``run_bench`` result (those whose parts it holds)."""
    out: dict[str, Figure] = {}
    cmp_ = results.get("compare")
    if cmp_:
        ceiling = cmp_["grid"]["least_squares_linear_pearson"]
        out["time_to_accuracy"] = time_to_accuracy_figure(cmp_["methods"], ceiling)
    pe = results.get("peers")
    if pe:
        g = pe["grid"]
        out["peers_time_to_accuracy"] = time_to_accuracy_figure(
            pe["methods"],
            g["least_squares_linear_pearson"],
            f"peers, {g['dims']}-D grid of {g['size']} cells ({g['n_states']} states)",
        )
    sc = results.get("scaling")
    if sc:
        out["scaling"] = scaling_figure(sc)
    rf = results.get("roofline")
    if rf:
        out["roofline"] = roofline_figure(rf["points"])
    return out


# ---------------------------------------------------------------------- vrirl jigsaws
def curves_figure(task: str, curves: dict[str, Any]) -> Figure:
    """NLL per frame by skill level vs training epoch (the seed paper's Figures 7-9).

    ``curves`` holds ``epoch [T]``, ``nll_<skill> [T]`` for the skills present and
    ``baseline_nll_<skill>`` (a float, drawn dotted where finite): the leave-one-supertrial-
    out models on their held-out supertrials. Where it also holds ``UserOut`` (the same
    keys, leave-one-user-out models on their held-out operators) that is a second panel,
    in which no operator is scored by a model that saw the operator's own trials.
    """
    panels = [("leave one supertrial out", curves)]
    if curves.get("UserOut", {}).get("epoch"):
        panels.append(("leave one user out", curves["UserOut"]))
    fig = Figure(figsize=(6 * len(panels), 4), layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False, sharey=True)[0]
    for ax, (scheme, c) in zip(axes, panels, strict=True):
        _skill_curves(ax, c)
        ax.set_title(f"{task}: held-out NLL, {scheme}", fontsize=10)
    axes[0].set_ylabel("NLL per frame (nats)")
    fig.suptitle("dotted: state-free baseline", fontsize=9)
    return fig


def _skill_curves(ax: Any, curves: dict[str, Any]) -> None:
    """One line per skill level of ``curves`` (``curves_figure``'s keys) on ``ax``."""
    for skill in SKILLS:
        key = f"nll_{skill}"
        if key not in curves:
            continue
        ax.plot(
            curves["epoch"],
            curves[key],
            marker="o",
            ms=3,
            color=_SKILL_COLOURS[skill],
            label=SKILL_NAMES[skill],
        )
        base = curves.get(f"baseline_{key}")
        if base is not None and math.isfinite(base):
            ax.axhline(base, color=_SKILL_COLOURS[skill], ls=":", lw=1)
    ax.set_xlabel("training epoch")
    ax.legend()


def alarm_figure(task: str, trace: dict[str, Any], fps: float) -> Figure:
    """One trial's log P(a|x) over time, the alarm threshold and the alarm frames.

    ``trace`` holds ``logp [T]``, ``alarms`` (bool ``[T]``), ``threshold`` (not drawn if
    not finite), ``trial`` and ``skill``; ``fps`` converts frames to seconds.
    """
    threshold = float(trace["threshold"])
    fig = Figure(figsize=(8, 3.8), layout="constrained")
    ax = fig.add_subplot()
    logp = np.asarray(trace["logp"])
    t = np.arange(logp.size) / fps
    ax.plot(t, logp, lw=0.8, color="tab:gray", label="log P(a|x), expert model")
    alarms = np.asarray(trace["alarms"], dtype=bool)
    ax.scatter(t[alarms], logp[alarms], s=8, color="tab:red", label="alarm", zorder=3)
    if math.isfinite(threshold):
        ax.axhline(threshold, color="tab:red", ls="--", lw=1, label="threshold")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("log-likelihood (nats)")
    trial = str(trace["trial"])
    where = trial if trial.startswith(task) else f"{task}: {trial}"
    ax.set_title(f"alarms in {where} ({SKILL_NAMES[trace['skill']]})")
    # Below the axes: the alarms sit at the bottom of the trace, where a legend would be.
    fig.legend(loc="outside lower center", ncols=3, fontsize=8, frameon=False)
    return fig


def grs_figure(task: str, rows: Sequence[dict[str, Any]]) -> Figure:
    """Per-trial NLL per frame against GRS, coloured by skill level.

    ``rows`` are per-trial dicts with ``skill``, ``grs`` and ``nll``.
    """
    fig = Figure(figsize=(5, 4), layout="constrained")
    ax = fig.add_subplot()
    for skill in SKILLS:
        group = [r for r in rows if r["skill"] == skill]
        if group:
            ax.scatter(
                [r["grs"] for r in group],
                [r["nll"] for r in group],
                s=14,
                color=_SKILL_COLOURS[skill],
                label=SKILL_NAMES[skill],
            )
    ax.set_xlabel("GRS")
    ax.set_ylabel("NLL per frame (nats)")
    grs = np.array([r.get("grs", np.nan) for r in rows], float)
    nll = np.array([r.get("nll", np.nan) for r in rows], float)
    ok = np.isfinite(grs) & np.isfinite(nll)
    rho = spearman(grs[ok], nll[ok]) if ok.sum() >= 3 else math.nan
    ax.set_title(f"{task}: score vs GRS (Spearman {rho:.2f}, {int(ok.sum())} trials)")
    ax.grid(alpha=0.3)
    if rows:
        ax.legend()
    return fig


def rationality_figure(task: str, rows: Sequence[dict[str, Any]]) -> Figure:
    """Per-trial rationality ``beta_hat`` by skill level: a box per level, trials as points.

    ``rows`` are per-trial dicts with ``skill`` and ``beta_hat``; non-finite values (trials
    without frames) are left out. The points are jittered sideways, deterministically, so
    that equal values stay visible.
    """
    fig = Figure(figsize=(5, 4))
    ax = fig.add_subplot()
    rng = np.random.default_rng(0)
    data, positions, labels = [], [], []
    for i, skill in enumerate(SKILLS):
        v = np.array([r.get("beta_hat", np.nan) for r in rows if r["skill"] == skill], float)
        v = v[np.isfinite(v)]
        if v.size == 0:
            continue
        data.append(v)
        positions.append(i)
        labels.append(SKILL_NAMES[skill])
        x = i + rng.uniform(-0.15, 0.15, size=v.size)
        ax.scatter(x, v, s=14, color=_SKILL_COLOURS[skill], zorder=3)
    if data:
        ax.boxplot(data, positions=positions, widths=0.5, showfliers=False)
        ax.set_xticks(positions, labels)
    ax.set_xlabel("skill level")
    ax.set_ylabel(r"$\hat\beta$ (inverse temperature on the experts' Q)")
    ax.set_title(f"{task}: rationality per trial")
    return fig


def gestures_figure(task: str, gestures: dict[str, Any]) -> Figure:
    """Rewards per gesture: what each gesture's reward adds, and its gain over ``pi0``.

    ``gestures`` is a task's ``metrics["gestures"]`` (``vrirl.experiments.
    jigsaws_gestures.gesture_metrics``). Left: per gesture, the held-out NLL per frame of
    the single reward minus that of the gesture's own (nats per frame, > 0: the gesture's
    reward explains its frames better). The held-out frames were scored by the fold
    models: solid, every fold's model had the gesture's own VR function; hatched, none
    had (the shared one scored them); light and dotted, some folds' had, and the bar is
    labelled with how many of the folds (``own_reward_folds`` of ``scored_folds``).
    Right: per gesture and skill level, the gain of the per-gesture model over the
    state-free ``pi0`` (nats per frame).
    """
    names = list(gestures.get("by_gesture", {}))
    entries = [gestures["by_gesture"][n] for n in names]
    x = np.arange(len(names))
    fig = Figure(figsize=(11, 4), layout="constrained")
    left, right = fig.subplots(1, 2)
    for i, e in enumerate(entries):
        own = bool(e.get("own_reward"))
        # Older reports know the all-experts model's heads alone: all or none.
        n, k = e.get("own_reward_folds"), e.get("scored_folds")
        partly = not own and bool(n) and bool(k)
        bar = left.bar(
            x[i],
            e.get("nll_gain_single", np.nan),
            0.6,
            color="tab:green" if own else "#b7e4b7" if partly else "white",
            edgecolor="tab:green",
            hatch=None if own else ".." if partly else "//",
        )
        if k:
            left.bar_label(bar, labels=[f"{n}/{k} folds"], fontsize=7)
    left.axhline(0.0, color="k", lw=0.8)
    left.set_xticks(x, names)
    left.set_ylabel("single-reward NLL - per-gesture NLL (nats/frame)")
    left.set_title(f"{task}: what a reward per gesture adds (held out)", fontsize=10)
    skills = [s for s in SKILLS if any(s in e.get("by_skill", {}) for e in entries)]
    ws = 0.8 / max(len(skills), 1)
    for j, skill in enumerate(skills):
        gains = [e.get("by_skill", {}).get(skill, {}).get("nll_gain", np.nan) for e in entries]
        right.bar(
            x - 0.4 + ws * (j + 0.5),
            gains,
            ws,
            color=_SKILL_COLOURS[skill],
            label=SKILL_NAMES[skill],
        )
    right.axhline(0.0, color="k", lw=0.8)
    right.set_xticks(x, names)
    right.set_ylabel(r"gain over $\pi_0$ (nats per frame)")
    right.set_title(f"{task}: per-gesture gain by skill (held out)", fontsize=10)
    if skills:
        right.legend(fontsize=8)
    return fig


# ------------------------------------------------------------------- several intentions
def intention_scatter(
    true_r: Any, recovered_r: Any, match: Sequence[int | None], pearsons: Sequence[float | None]
) -> Figure:
    """One panel per fitted intention: its recovered reward (affinely aligned) against
    the matched true reward, ``true_r [K_true, S]``, ``recovered_r [K_fit, S]``;
    ``match[i]`` the true intention of fitted ``i`` (None: unmatched, not drawn)."""
    t, r = _np(true_r), _np(recovered_r)
    drawn = [i for i, j in enumerate(match) if j is not None]
    fig = Figure(figsize=(4.2 * max(len(drawn), 1), 4.2), layout="constrained")
    axes = fig.subplots(1, max(len(drawn), 1), squeeze=False)[0]
    for ax, i in zip(axes, drawn, strict=False):
        _aligned_scatter(ax, t[match[i]], r[i])
        pearson_text = _pearson_text(t[match[i]], r[i], _number(pearsons[i]))
        ax.set_title(f"intention {i} vs true {match[i]}: {pearson_text}")
    axes[0].set_ylabel("recovered reward (affinely aligned)")
    return fig


def em_figure(history: Sequence[dict[str, Any]], true_weights: Sequence[float] = ()) -> Figure:
    """EM per iteration: the observed-data log-likelihood (left) and the mixing weights
    (right; dotted lines at ``true_weights``)."""
    fig = Figure(figsize=(10, 4), layout="constrained")
    ax_ll, ax_w = fig.subplots(1, 2)
    it = [row["iteration"] for row in history]
    ax_ll.plot(it, [row["log_likelihood"] for row in history], marker="o")
    ax_ll.set_xlabel("EM iteration")
    ax_ll.set_ylabel("observed-data log-likelihood (nats)")
    ax_ll.grid(alpha=0.3)
    weights = np.array([row["weights"] for row in history], float)
    for k in range(weights.shape[1] if weights.size else 0):
        ax_w.plot(it, weights[:, k], marker="o", label=f"intention {k}")
    for w in true_weights:
        ax_w.axhline(w, color="k", lw=0.8, ls=":")
    ax_w.set_xlabel("EM iteration")
    ax_w.set_ylabel("mixing weight")
    ax_w.set_ylim(0, 1)
    for ax in (ax_ll, ax_w):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax_w.legend(loc="best", fontsize="small")
    ax_w.grid(alpha=0.3)
    return fig


def intention_selection_figure(
    k_values: Sequence[int],
    heldout_ll: Sequence[float],
    heldout_se: Sequence[float],
    chosen: int,
    *,
    distinct: Sequence[bool] | None = None,
) -> Figure:
    """Held-out log-likelihood per trajectory against the number of intentions, with two
    standard errors of each K's difference from the best, and the chosen K marked.

    ``distinct[i]`` (``vrirl.fit.mixture.IntentionSelection.distinct``; None: all) is False
    for a K ruled out because two of its fitted rewards duplicate each other: its marker
    is hollow. The legend sits below the axes, where it covers no error bar."""
    fig = Figure(figsize=(5.5, 4.4), layout="constrained")
    ax = fig.add_subplot()
    k, ll = np.asarray(k_values, float), np.asarray(heldout_ll, float)
    line = ax.errorbar(k, ll, yerr=2 * np.asarray(heldout_se, float), marker="o", ms=7)[0]
    # Behind the error bars (zorder 1), which it would otherwise hide at the chosen K.
    ax.axvline(chosen, color="tab:red", ls="--", zorder=1, label=f"chosen K = {chosen}")
    ruled_out = ~np.asarray(distinct if distinct is not None else [True] * k.size, bool)
    if ruled_out.any():
        # Hollow markers (the filled ones left out there): these K did not compete.
        ax.scatter(
            k[ruled_out],
            ll[ruled_out],
            s=49,
            facecolors="none",
            edgecolors=line.get_color(),
            zorder=3,
            label="not distinct (duplicate rewards)",
        )
        line.set_markevery(list(np.flatnonzero(~ruled_out)))
    ax.set_xlabel("intentions K")
    ax.set_ylabel("held-out log-likelihood (nats / trajectory)")
    ax.set_xticks(list(k_values))
    fig.legend(loc="outside lower center", ncols=2, fontsize="small", frameon=False)
    ax.grid(alpha=0.3)
    return fig


_TRANSFER_LABELS = {
    "vr_irl": "VR-IRL",
    "maxent": "MaxEnt",
    "deep_maxent": "Deep MaxEnt",
    "bc": "behaviour cloning",
    "bc_greedy": "BC, most frequent action",
}


def transfer_figure(changes: dict[str, dict[str, Any]], title: str = "") -> Figure:
    """Normalised return (0 uniform random, 1 optimal) per change of the dynamics, one bar
    per method: ``changes[change]["normalised"][method]`` as ``vrirl transfer`` reports it.

    A change whose values are all None or NaN (the optimal policy's return equals the
    uniform one's, so none is defined) gets a note at its group instead of bars."""
    names = list(changes)
    methods = [m for m in _TRANSFER_LABELS if any(m in changes[c]["normalised"] for c in names)]
    fig = Figure(figsize=(max(7.5, 1.3 * len(names) + 4), 4.5))
    ax = fig.add_subplot()
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(names))
    heights = np.array(
        [[_number(changes[c]["normalised"].get(m)) for c in names] for m in methods], float
    ).reshape(len(methods), len(names))
    for i, m in enumerate(methods):
        ax.bar(
            x + (i - (len(methods) - 1) / 2) * width, heights[i], width, label=_TRANSFER_LABELS[m]
        )
    for j in np.flatnonzero(np.isnan(heights).all(0)) if methods else ():
        # x in data units (the group), y in axes units (mid-height whatever the limits).
        ax.text(
            x[j],
            0.5,
            "undefined:\noptimal = uniform",
            transform=ax.get_xaxis_transform(),
            ha="center",
            va="center",
            fontsize="small",
            color="0.35",
        )
    ax.axhline(1.0, color="k", lw=1, ls="--")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xticks(x, names, rotation=20, ha="right")
    ax.set_xlim(-0.5, len(names) - 0.5)  # every group in view, a group without bars too
    ax.set_ylabel("normalised return (0 random, 1 optimal)")
    ax.set_title(title or "re-planned rewards after a change of the dynamics")
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return fig


def model_error_figure(tv: Any, visits: Any) -> Figure:
    """A learned transition model's error against the data behind it: the total variation
    ``tv [S, A]`` from the true model, averaged per visit bin (``visits [S, A]``: 0, 1, 2-3,
    4-7, ...), with the share of (s, a) pairs in each bin."""
    t, n = _np(tv).reshape(-1), _np(visits).reshape(-1)
    bins = np.where(n > 0, np.floor(np.log2(np.maximum(n, 1))) + 1, 0).astype(int)
    ids = np.unique(bins)
    labels = ["0" if b == 0 else "1" if b == 1 else f"{2 ** (b - 1)}-{2**b - 1}" for b in ids]
    means = np.array([t[bins == b].mean() for b in ids])
    shares = np.array([(bins == b).mean() for b in ids])
    # Wider with more bins, and the bin labels slanted: side by side they ran together.
    fig = Figure(figsize=(max(7.0, 0.6 * len(ids) + 2.5), 4), layout="constrained")
    ax = fig.add_subplot()
    x = np.arange(len(ids))
    ax.bar(x, means, color="tab:blue", alpha=0.8, label="mean TV")
    ax.set_xticks(x, labels, rotation=45, ha="right", rotation_mode="anchor")
    # TV is never negative: an exact model (TV = 0) gets zero bars on the axis, not an
    # axis centred on 0.
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("visits of (s, a) in the data")
    ax.set_ylabel("total variation to the true P(. | s, a)")
    twin = ax.twinx()
    twin.plot(x, shares, color="tab:orange", marker="o", label="share of (s, a)")
    twin.set_ylabel("share of (s, a) pairs")
    twin.set_ylim(0, 1)
    ax.set_title(f"learned model: mean TV {t.mean():.4f} over {t.size} (s, a)")
    lines = ax.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
    ax.legend(lines, ["mean TV", "share of (s, a)"], loc="upper right")
    return fig


def model_cost_figure(rows: Sequence[dict[str, Any]]) -> Figure:
    """The cost of not knowing the model: reward Pearson against the number of
    demonstrated trajectories, one line per model (``rows``: ``trajectories``, ``model``,
    ``pearson`` and, for a learned model, ``tv_weighted``), with the learned models' TV."""
    fig = Figure(figsize=(11, 4))
    left, right = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for name in dict.fromkeys(r["model"] for r in rows):
        pts = sorted((r["trajectories"], r) for r in rows if r["model"] == name)
        xs = [p[0] for p in pts]
        left.plot(xs, [p[1]["pearson"] for p in pts], marker="o", label=name)
        if all("tv_weighted" in p[1] for p in pts):
            right.plot(xs, [p[1]["tv_weighted"] for p in pts], marker="o", label=f"{name}, visits")
            right.plot(
                xs, [p[1]["tv_mean"] for p in pts], marker="x", ls="--", label=f"{name}, all"
            )
    left.set_xscale("log")
    left.set_xlabel("demonstrated trajectories")
    left.set_ylabel("reward Pearson")
    left.set_title("IRL with the known and with learned models")
    left.legend()
    right.set_xscale("log")
    right.set_yscale("log")
    right.set_xlabel("demonstrated trajectories")
    right.set_ylabel("mean total variation to the true model")
    right.set_title("learned model's error (weighted by visits, and over all (s, a))")
    if right.get_legend_handles_labels()[0]:
        right.legend(fontsize=8)
    fig.tight_layout()
    return fig
