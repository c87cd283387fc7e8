"""``vrirl jigsaws``' figures: learning curves by skill, alarms in a trial, NLL against
GRS, the rationality by skill, the gestures."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from vrirl.datasets.jigsaws import SKILLS
from vrirl.metrics import spearman
from vrirl.plots._style import (
    SKILL_COLOURS,
    SKILL_NAMES,
)


def curves_figure(task: str, curves: dict[str, Any]) -> Figure:
    """NLL per frame by skill level vs training epoch (the seed paper's Figures 7-9).

    ``curves`` holds ``epoch [T]``, ``nll_<skill> [T]`` for the skills present and
    ``baseline_nll_<skill>`` (a float, drawn dotted where finite) and ``final_nll_<skill>``
    (the final models' NLL, the tables', a diamond after the last epoch where present):
    the leave-one-supertrial-out models on their held-out supertrials. Where it also holds
    ``UserOut`` (the same keys, leave-one-user-out models on their held-out operators) that
    is a second panel, in which no operator is scored by a model that saw the operator's
    own trials.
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
    fig.suptitle("dotted: state-free baseline; diamond: the final models' NLL (the tables')",
                 fontsize=9)  # fmt: skip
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
            color=SKILL_COLOURS[skill],
            label=SKILL_NAMES[skill],
        )
        base = curves.get(f"baseline_{key}")
        if base is not None and math.isfinite(base):
            ax.axhline(base, color=SKILL_COLOURS[skill], ls=":", lw=1)
        final = curves.get(f"final_{key}")
        if final is not None and math.isfinite(final) and curves["epoch"]:
            # The table's value: after the last evaluation the fit may still change the
            # model (b re-fit on a hold-out, the best epoch restored, per-gesture heads).
            ax.plot([curves["epoch"][-1]], [final], marker="D", ms=6, mfc="none",
                    color=SKILL_COLOURS[skill], ls="none")  # fmt: skip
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
                color=SKILL_COLOURS[skill],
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
        ax.scatter(x, v, s=14, color=SKILL_COLOURS[skill], zorder=3)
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
            color=SKILL_COLOURS[skill],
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
