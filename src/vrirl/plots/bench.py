"""``vrirl bench``'s figures: time to accuracy, cost per step against size, the roofline."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from vrirl.plots._style import (
    PlainLogFormatter,
)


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
        # Minor labels where no decade shows, in plain numbers: "3x10^-4" and "4x10^-4"
        # ran together over a narrow range (a --tiny run's), as on _step_cost_axes.
        ax.xaxis.set_minor_formatter(
            PlainLogFormatter(labelOnlyBase=False, minor_thresholds=(0, 0.4))
        )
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
        axis.set_minor_formatter(PlainLogFormatter(labelOnlyBase=False, minor_thresholds=(0, 0.4)))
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
