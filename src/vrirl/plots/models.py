"""A learned transition model's figures: its error against the data behind it, and the
cost of not knowing the model."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from vrirl.plots._style import (
    as_numpy,
)


def model_error_figure(tv: Any, visits: Any) -> Figure:
    """A learned transition model's error against the data behind it: the total variation
    ``tv [S, A]`` from the true model, averaged per visit bin (``visits [S, A]``: 0, 1, 2-3,
    4-7, ...), with the share of (s, a) pairs in each bin."""
    t, n = as_numpy(tv).reshape(-1), as_numpy(visits).reshape(-1)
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
    tvs: list[float] = []
    names = list(dict.fromkeys(r["model"] for r in rows))
    for i, name in enumerate(names):
        pts = sorted((r["trajectories"], r) for r in rows if r["model"] == name)
        xs = [p[0] for p in pts]
        # Later lines thinner and dashed: a learned model as good as the known one drew
        # exactly over it and hid it.
        style = {"lw": 2.2 - 0.6 * min(i, 2), "ls": "-" if i == 0 else (0, (4, 2 + i))}
        left.plot(xs, [p[1]["pearson"] for p in pts], marker="o", label=name, **style)
        if all("tv_weighted" in p[1] for p in pts):
            right.plot(xs, [p[1]["tv_weighted"] for p in pts], marker="o", label=f"{name}, visits")
            right.plot(
                xs, [p[1]["tv_mean"] for p in pts], marker="x", ls="--", label=f"{name}, all"
            )
            tvs += [p[1][k] for p in pts for k in ("tv_weighted", "tv_mean")]
    left.set_xscale("log")
    left.set_xlabel("demonstrated trajectories")
    left.set_ylabel("reward Pearson")
    left.set_title("IRL with the known and with learned models")
    left.legend()
    right.set_xscale("log")
    # A log axis where every error is positive; an exact learned model (TV 0, a
    # deterministic grid) would leave a log panel empty under a legend of its lines.
    if tvs and min(tvs) > 0:
        right.set_yscale("log")
    elif tvs and max(tvs) == 0:
        right.set_ylim(-0.05, 1.0)
        right.text(0.5, 0.5, "every learned model is exact (TV 0)", ha="center",
                   transform=right.transAxes)  # fmt: skip
    right.set_xlabel("demonstrated trajectories")
    right.set_ylabel("mean total variation to the true model")
    right.set_title("learned model's error (weighted by visits, and over all (s, a))")
    if right.get_legend_handles_labels()[0]:
        right.legend(fontsize=8)
    fig.tight_layout()
    return fig
