"""A fit's figures: the true against the recovered reward, learning curves, and curves
over seeds with their bands (``vrirl grid``, ``vrirl fit``, ``vrirl sweep``)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from vrirl.metrics import pearson
from vrirl.plots._style import (
    PlainLogFormatter,
    aligned_fit,
    aligned_scatter,
    as_numpy,
    pearson_text,
)


def reward_scatter(true_r: Any, recovered_r: Any, title: str = "", terminal: Any = None) -> Figure:
    """True vs recovered reward ``[S]``, the recovered one affinely aligned to the true one
    (it is only defined up to shift and scale), with the identity line and Pearson r.

    ``terminal`` (bool ``[S]``, ``TabularMDP.terminal``): with terminal states among
    others, the gap between their rewards and the rest's is the fit's arbitrary constant
    (``vrirl.metrics``), so the alignment and the title's Pearson are the other states'
    (``pearson_nonterminal``), and the terminal states are drawn apart, aligned alike."""
    x, y = as_numpy(true_r).reshape(-1), as_numpy(recovered_r).reshape(-1)
    fig = Figure(figsize=(5, 5), layout="constrained")
    ax = fig.add_subplot()
    ends = None if terminal is None else as_numpy(terminal).reshape(-1).astype(bool)
    if ends is not None and 0 < ends.sum() < ends.size:
        inner = ~ends
        aligned_scatter(ax, x[inner], y[inner])
        fit = aligned_fit(x[inner], y[inner])
        ax.scatter(x[ends], fit(y[ends]), marker="x", color="tab:red", s=30,
                   label=f"terminal ({int(ends.sum())})")  # fmt: skip
        r_in = pearson(x[inner], y[inner])
        what = f"{pearson_text(x[inner], y[inner], r_in)} over {int(inner.sum())} non-terminal"
        what += f" states ({pearson(x, y):.3f} over all {x.size})"
        ax.set_ylabel("recovered reward (aligned on the non-terminal states)")
        ax.set_title(title or what, fontsize=9)
        ax.legend(loc="upper left")
        return fig
    aligned_scatter(ax, x, y)
    ax.set_ylabel("recovered reward (affinely aligned)")
    ax.set_title(title or f"{pearson_text(x, y, pearson(x, y))}, {x.size} states")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper left")
    return fig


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
    best_step: int | None = None,
) -> Figure:
    """Loss columns of a fit's history vs step, and optionally a metric on a right axis.

    The legend sits below the axes, where no curve runs; the held-out loss is dashed, so
    that the training loss under it shows, and curves of few points carry markers. A
    column without a number in any row is left out. ``best_step``: the step whose
    parameters the fit returned (``FitResult.best_step``), marked by a dotted vertical
    line where it is not the last row's: the report's metrics are that step's, not the
    curves' ends."""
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
        ax.yaxis.set_major_formatter(PlainLogFormatter())
        ax.yaxis.set_minor_formatter(PlainLogFormatter(labelOnlyBase=False))
    last = max((h["step"] for h in history), default=None)
    if best_step is not None and last is not None and best_step != last:
        ax.axvline(
            best_step, color="0.35", ls=":", lw=1.2, label=f"returned model (step {best_step})"
        )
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
        fig.legend(
            lines, labels, loc="outside lower center", ncols=min(len(lines), 3), frameon=False
        )
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return fig


def _bands(ax: Any, x: Any, curves: dict[str, Any]) -> None:
    """One line per label on ``ax``: the mean over seeds of ``curves[label] [n_seeds, T]``
    with a min-max band, against ``x [T]``; points where no seed has a value (after an
    early stop, say) are left out, and a label with no value at all is listed as undefined
    (it has no line to show)."""
    xs = as_numpy(x)
    for label, c in curves.items():
        arr = np.atleast_2d(as_numpy(c))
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
