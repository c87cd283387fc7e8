"""Plots: arrays in, ``matplotlib.figure.Figure`` out (no pyplot state, no ``show``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

__all__ = ["curve_panels", "curves_with_bands", "learning_curve", "reward_scatter"]


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().double().numpy() if hasattr(x, "detach") else np.asarray(x, float)


def reward_scatter(true_r: Any, recovered_r: Any, title: str = "") -> Figure:
    """True vs recovered reward ``[S]``, with the least-squares line and Pearson r.

    The recovered reward is only defined up to shift and scale, so it is shown affinely
    aligned to the true one.
    """
    x, y = _np(true_r).reshape(-1), _np(recovered_r).reshape(-1)
    slope, icpt = np.polyfit(y, x, 1) if np.std(y) > 0 else (0.0, float(np.mean(x)))
    y_al = slope * y + icpt
    r = float(np.corrcoef(x, y)[0, 1]) if np.std(y) > 0 else float("nan")
    fig = Figure(figsize=(5, 5))
    ax = fig.add_subplot()
    ax.scatter(x, y_al, s=3, alpha=0.35, edgecolors="none")
    lo, hi = float(min(x.min(), y_al.min())), float(max(x.max(), y_al.max()))
    ax.plot([lo, hi], [lo, hi], color="k", lw=1, ls="--", label="identity")
    ax.set_xlabel("true reward")
    ax.set_ylabel("recovered reward (affinely aligned)")
    ax.set_title(title or f"Pearson {r:.3f}, {x.size} states")
    ax.legend(loc="upper left")
    return fig


def learning_curve(
    history: Sequence[dict[str, Any]],
    keys: Sequence[str] = ("loss", "holdout_loss"),
    right: str | None = None,
    title: str = "",
) -> Figure:
    """Loss columns of a fit's history vs step, and optionally a metric on a right axis."""
    fig = Figure(figsize=(7, 4))
    ax = fig.add_subplot()
    for key in keys:
        rows = [(h["step"], h[key]) for h in history if h.get(key) is not None]
        if rows:
            s, v = zip(*rows, strict=True)
            ax.plot(s, v, label=key)
    ax.set_xlabel("gradient step")
    ax.set_ylabel("loss")
    if any(h.get("loss", 1) > 0 for h in history) and all(
        h.get(k, 1) is None or h.get(k, 1) > 0 for h in history for k in keys
    ):
        ax.set_yscale("log")
    lines, labels = ax.get_legend_handles_labels()
    if right is not None:
        rows = [(h["step"], h[right]) for h in history if h.get(right) is not None]
        if rows:
            ax2 = ax.twinx()
            s, v = zip(*rows, strict=True)
            (line,) = ax2.plot(s, v, color="tab:red", label=right)
            ax2.set_ylabel(right)
            lines.append(line)
            labels.append(right)
    ax.legend(lines, labels, loc="best")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return fig


def _bands(ax: Any, x: Any, curves: dict[str, Any]) -> None:
    """One line per label on ``ax``: the mean over seeds of ``curves[label] [n_seeds, T]``
    with a min-max band, against ``x [T]``; points where no seed has a value (after an
    early stop, say) are left out."""
    xs = _np(x)
    for label, c in curves.items():
        arr = np.atleast_2d(_np(c))
        some = np.isfinite(arr).any(0)
        arr, at = arr[:, some], xs[some]
        (line,) = ax.plot(at, np.nanmean(arr, axis=0), label=label)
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
