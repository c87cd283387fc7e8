"""A sweep's table (``markdown_table``) and its verdict on capacity (``capacity_trend``)."""

from __future__ import annotations

import math

import numpy as np

from vrirl.experiments.sweep.config import Row, SweepConfig
from vrirl.experiments.sweep.run import SweepResult, _threshold
from vrirl.metrics import spearman


def markdown_table(result: SweepResult, cfg: SweepConfig, title: str | None = None) -> str:
    """The per-configuration table as GitHub markdown (``title``: its first line)."""
    name = "Pearson" if result.metric == "pearson" else "Q error"
    thr = _threshold(result.metric)
    op = ">=" if result.metric == "pearson" else "<="
    head = title or f"# vrirl sweep: {cfg.mode.upper()}, varying {cfg.vary} ({cfg.optimizer})"
    iters = f"{int(result.steps[-1])} iterations"
    if cfg.fit_defaults:
        iters = f"at most {iters} (the fits' own defaults and stopping rule)"
    run_col = cfg.fit_defaults
    lines = [
        head,
        "",
        f"Grid: {cfg.dims} dims x {cfg.size} cells, {cfg.n_objects} objects, "
        f"decay {cfg.decay:g}, gamma {cfg.gamma:g}"
        + (
            f"; {cfg.trajectories} trajectories of length {cfg.length}, beta {cfg.beta:g}"
            if cfg.mode == "irl"
            else ""
        )
        + f". Seeds {result.seeds}; {iters}; "
        + (
            "one seed, no spread."
            if len(result.seeds) == 1
            else "mean +- population std (ddof 0) over seeds."
        ),
        "",
        f"| configuration | hidden | parameters | final {name} | best {name} "
        f"| iterations to {name} {op} {thr:g} | ms / iteration |"
        + (" iterations run |" if run_col else ""),
        "|---|---|---:|---:|---:|---:|---:|" + ("---:|" if run_col else ""),
    ]
    undefined = []
    for row in result.rows:
        reach = row["steps_to_threshold"]
        reach_txt = "never" if reach is None else f"{reach:.0f} ({row['seeds_reaching']} seeds)"
        final = f"{row['final_mean']:.4f}"
        if len(result.seeds) - row.get("undefined_seeds", 0) > 1:  # a spread to report
            final += f" +- {row['final_std']:.4f}"
        if row.get("undefined_seeds"):
            undefined.append(f"{row['label']} ({row['undefined_seeds']} of {len(result.seeds)})")
            final = "undefined" if math.isnan(row["final_mean"]) else final + " *"
        best = "undefined" if math.isnan(row["best_mean"]) else f"{row['best_mean']:.4f}"
        lines.append(
            f"| {row['label']} | {tuple(row['hidden'])} | {row['parameters']} "
            f"| {final} | {best} | {reach_txt} | {1000 * row['seconds_per_step']:.2f} |"
            + (f" {row['iterations_mean']:.0f} |" if run_col else "")
        )
    if undefined:
        why = (
            ": their reward is the same in every state (f no longer varies, as in a network "
            "too deep for its gradients to reach the first layers), so it has no correlation"
            if result.metric == "pearson"
            else " (NaN)"
        )
        lines += [
            "",
            f"{name} is undefined for the fitted models of {', '.join(undefined)} seeds{why}; "
            "* marks a mean over the other seeds.",
        ]
    lines += [
        "",
        f"best {name}: the mean over seeds of each fit's best {name} over its recorded "
        f"iterations, read with the true {'reward' if result.metric == 'pearson' else 'Q'}: "
        "a fit cannot stop there by itself (its final value is what it returns).",
    ]
    return "\n".join(lines) + "\n"


_TREND = 0.7
"""|Spearman| from which ``capacity_trend`` calls a trend."""

_STILL = 1e-3
"""A fit whose metric never leaves its starting value by more than this has not learned."""


def _moved(result: SweepResult) -> bool:
    """Whether any fit's metric left its step-0 value by more than ``_STILL`` (True where
    the curves do not say: no step-0 point recorded)."""
    if not result.curves or len(result.steps) < 2 or int(result.steps[0]) != 0:
        return True
    for curve in result.curves.values():
        c = np.atleast_2d(np.asarray(curve, dtype=float))
        excursion = np.abs(c - c[:, :1])
        if np.isfinite(excursion).any() and np.nanmax(excursion) > _STILL:
            return True
    return False


def capacity_trend(result: SweepResult) -> Row:
    """Whether the final metric improves with capacity, configuration by configuration.

    Returns:
        ``smallest``/``largest`` (labels) with their mean final metric, ``gain`` (the
        largest's improvement over the smallest: Pearson up, or Q error down, so positive
        is better), ``spearman`` (rank correlation of the configurations' order, growing
        depth or width, with the improvement of their mean final metric; 1 is monotone
        better), ``verdict``: ``"improves"`` (``spearman >= 0.7`` and ``gain > 0``),
        ``"worsens"`` (``spearman <= -0.7`` and ``gain < 0``), ``"no clear trend"``, or
        ``"no learning"`` where no fit's metric left its step-0 value by more than
        ``_STILL`` (the configurations' differences are then their initialisations'), and
        ``improves`` (the verdict is ``"improves"``). The configurations are ranked by
        their parameter count, whatever the order ``values`` gave them in.
    """
    rows = sorted(result.rows, key=lambda r: r["parameters"])  # stable: ties keep their order
    sign = 1.0 if result.metric == "pearson" else -1.0
    finals = np.array([sign * r["final_mean"] for r in rows])
    rho = spearman(np.arange(len(rows)), finals) if len(rows) > 1 else math.nan
    gain = float(finals[-1] - finals[0])
    verdict = "no clear trend"
    if not _moved(result):
        verdict = "no learning"
    elif rho >= _TREND and gain > 0:
        verdict = "improves"
    elif rho <= -_TREND and gain < 0:
        verdict = "worsens"
    return {
        "smallest": rows[0]["label"],
        "largest": rows[-1]["label"],
        "final_smallest": rows[0]["final_mean"],
        "final_largest": rows[-1]["final_mean"],
        "gain": gain,
        "spearman": rho,
        "verdict": verdict,
        "improves": verdict == "improves",
    }


def _trend_text(result: SweepResult) -> str:
    t = capacity_trend(result)
    name = "Pearson" if result.metric == "pearson" else "Q error"
    verdict = t["verdict"]
    if verdict in ("improves", "worsens"):
        verdict += " with capacity"
    elif verdict == "no learning":
        verdict += f" (no fit's {name} left its starting value by more than {_STILL:g})"
    return (
        f"Capacity: final {name} {t['final_smallest']:.4f} ({t['smallest']}) -> "
        f"{t['final_largest']:.4f} ({t['largest']}), Spearman {t['spearman']:.2f} over the "
        f"configurations by parameter count (sign: better with capacity): {verdict}."
    )
