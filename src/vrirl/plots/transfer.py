"""``vrirl transfer``'s figure: the normalised return per change of the dynamics, per
method."""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.figure import Figure

from vrirl.plots._style import (
    number_or_nan,
)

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
        [[number_or_nan(changes[c]["normalised"].get(m)) for c in names] for m in methods], float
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
