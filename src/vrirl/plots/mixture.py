"""The mixture's figures: each intention against its true one, EM's progress, the
choice of the number of intentions (``vrirl grid --fit-intentions``)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from vrirl.metrics import pearson
from vrirl.plots._style import (
    aligned_scatter,
    as_numpy,
    number_or_nan,
    pearson_text,
)


def intention_scatter(
    true_r: Any, recovered_r: Any, match: Sequence[int | None], pearsons: Sequence[float | None]
) -> Figure:
    """One panel per fitted intention: its recovered reward (affinely aligned) against
    the matched true reward, ``true_r [K_true, S]``, ``recovered_r [K_fit, S]``;
    ``match[i]`` the true intention of fitted ``i`` (None: unmatched, not drawn, but named
    under the panels with its best Pearson with a true reward: with more intentions fitted
    than true, it is often a near-duplicate of a matched one)."""
    t, r = as_numpy(true_r), as_numpy(recovered_r)
    drawn = [i for i, j in enumerate(match) if j is not None]
    unmatched = [i for i, j in enumerate(match) if j is None]
    fig = Figure(figsize=(4.2 * max(len(drawn), 1), 4.2), layout="constrained")
    axes = fig.subplots(1, max(len(drawn), 1), squeeze=False)[0]
    for ax, i in zip(axes, drawn, strict=False):
        aligned_scatter(ax, t[match[i]], r[i])
        title_pearson = pearson_text(t[match[i]], r[i], number_or_nan(pearsons[i]))
        ax.set_title(f"intention {i} vs true {match[i]}: {title_pearson}")
    axes[0].set_ylabel("recovered reward (affinely aligned)")
    if unmatched:
        notes = []
        for i in unmatched:
            corr = [pearson(t[j], r[i]) for j in range(len(t))]
            best = max(range(len(t)), key=lambda j: corr[j] if math.isfinite(corr[j]) else -2.0)
            notes.append(f"intention {i}: unmatched (Pearson {corr[best]:.3f} with true {best})")
        fig.supxlabel("; ".join(notes), fontsize=9)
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
    for j, w in enumerate(true_weights):
        label = "true weights" if j == 0 else None  # one legend entry for the dotted lines
        ax_w.axhline(w, color="k", lw=0.8, ls=":", label=label)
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
    bars = ax.errorbar(k, ll, yerr=2 * np.asarray(heldout_se, float), marker="o", ms=7,
                       label="2 SE of the difference from the best K")  # fmt: skip
    line = bars[0]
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
