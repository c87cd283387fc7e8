"""What every figure shares: the skill colours and names, arrays as numpy, a recovered
reward aligned to the true one, Pearson in words, plain log-axis labels."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from matplotlib.ticker import LogFormatterSciNotation

SKILL_NAMES = {"N": "novice", "I": "intermediate", "E": "expert"}
SKILL_COLOURS = {"N": "tab:red", "I": "tab:orange", "E": "tab:blue"}


def as_numpy(x: Any) -> np.ndarray:
    """A tensor (any device, any float dtype) or array-like as a float64 numpy array."""
    return x.detach().cpu().double().numpy() if hasattr(x, "detach") else np.asarray(x, float)


def number_or_nan(x: float | None) -> float:
    """``x`` as a float, None (not reported, undefined) as NaN: drawn as nothing."""
    return math.nan if x is None else float(x)


def aligned_fit(x: np.ndarray, y: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """The least-squares line ``slope y + icpt`` onto ``x [n]`` over the pairs finite in both,
    as a map of recovered values: a recovered reward is only defined up to shift and scale
    (a constant ``x`` or ``y``: ``x``'s mean, exactly; a non-finite value stays NaN)."""
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 2 or y[ok].min() == y[ok].max() or x[ok].min() == x[ok].max():
        centre = float(np.mean(x[ok])) if ok.any() else 0.0
        return lambda v: np.where(np.isfinite(v), centre, np.nan)
    slope, icpt = np.polyfit(y[ok], x[ok], 1)
    return lambda v: slope * v + icpt


def aligned(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``y [n]`` mapped onto ``x [n]`` by ``aligned_fit``."""
    return aligned_fit(x, y)(y)


def aligned_scatter(ax: Any, x: np.ndarray, y: np.ndarray) -> None:
    """``y`` affinely aligned to ``x`` (``aligned``) against ``x``, with the identity line;
    the markers shrink and fade as the points grow many, so 100 states and 10^6 both read."""
    y_al = aligned(x, y)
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


def pearson_text(x: np.ndarray, y: np.ndarray, r: float) -> str:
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


class PlainLogFormatter(LogFormatterSciNotation):
    """Log-axis tick labels as plain numbers (``1.5``, not ``1.5 x 10^0``), on the ticks
    matplotlib's own log formatter labels (minor ones only across a narrow range)."""

    def __call__(self, x: float, pos: int | None = None) -> str:
        return f"{x:.3g}" if super().__call__(x, pos) else ""
