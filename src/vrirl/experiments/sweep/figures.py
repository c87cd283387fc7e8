"""The seed paper's Figures 2-5: each figure's three variants of one sweep
(``figure_sweeps``), their summary, tables and titles, and the probe that chose the SGD
rate that moves (``lr_probe``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from vrirl.experiments.sweep.config import Row, SweepConfig, quick_config
from vrirl.experiments.sweep.run import SweepResult, run_sweeps
from vrirl.experiments.sweep.table import _trend_text, capacity_trend, markdown_table
from vrirl.fit.sgd import PAPER_BATCH

PAPER_LR = 1e-5
"""The seed's SGD learning rate."""
PROBE_LRS: tuple[float, ...] = (1e-5, 1e-4, 1e-3, 1e-2, 0.1, 0.3, 1.0)
"""Learning rates that ``lr_probe`` tries."""
PROBE_SEED = 1000
"""The seed of ``lr_probe``'s grid, demonstrations and initialisations: outside the seeds
the figures report (``--seed`` 0 and the next ``--seeds - 1``), so that no reported fit is
one that chose its own learning rate."""
MOVING_LR: dict[str, float] = {"rl": 0.3, "irl": 0.1}
"""The SGD learning rate that moves within a figure's iterations, per mode: the winner of
``lr_probe`` over ``PROBE_LRS`` on the paper's grid (networks of 3 and 8 layers of width
10, and widths 10 and 50 after a common layer of 10; 4000 updates of batch 50; the best
mean final metric over the four among the rates with no non-finite run). These rates won
on seed 0, which is also the figures' first seed: RL mean final Q error 0.974 at 1e-5,
0.851 at 1e-2, 0.580 at 0.1, **0.532 at 0.3**, 0.539 at 1; IRL mean final Pearson 0.034
at 1e-5, 0.648 at 1e-2, **0.749 at 0.1**, 0.671 at 0.3, 0.116 at 1. On ``PROBE_SEED``,
which no figure reports, the probe picks 1 for RL (0.5388, against 0.5395 at 0.3) and 0.3
for IRL (0.6792, against 0.6730 at 0.1): the same two rates at the top, within 0.007 of
each other. The committed figures were run at the rates here, which stay.
``python benchmarks/sweep_paper.py --probe-lr`` reruns the probe into
``benchmarks/results/sweep-lr-probe/``. (``SGD_LR`` stays the single sweep's default.)"""
FIGURES: dict[int, tuple[str, str]] = {
    2: ("rl", "depth"),
    3: ("rl", "width"),
    4: ("irl", "depth"),
    5: ("irl", "width"),
}
"""The seed's Figures 2-5 as ``(mode, vary)``."""


@dataclass(frozen=True)
class FigureBudget:
    """Iterations of one figure's fits (the same for every configuration and seed)."""

    sgd_steps: int
    """SGD updates per fit, in both SGD variants."""
    irl_cap: int | None
    """Cap on fit_irl's own default iterations (None: the default as fit.py has it; a
    cap above that default leaves it: the fits run ``min(cap, default)``)."""
    rl_cap: int | None
    """Cap on fit_rl's own default iterations (None: the default as fit.py has it)."""
    points: int
    """Recorded points per SGD curve and per curve of vrirl's RL defaults (each one a metric
    evaluation on the whole grid). fit_irl keeps its own eval_every: it also paces its
    early stopping."""


FIGURE_BUDGET = FigureBudget(sgd_steps=4000, irl_cap=1500, rl_cap=1000, points=50)
"""The paper's grid, all four figures in under an hour on two cores.

Timed with ``python benchmarks/sweep_paper.py --time`` (one thread, 200 iterations of the
smallest and largest network per variant, on a machine shared with other work): SGD
1.4-2.3 ms an update, fit_irl 11-12 ms and fit_rl 21-24 ms an iteration, curve
evaluations included. Hence about 12 min for Fig. 2, 10 for Fig. 3, 9 for Fig. 4 and 7
for Fig. 5: 38 minutes for the set (66 fits per variant, 198 in all). fit_rl's own
default (8000 iterations at 44 Neumann terms) alone would take about 95 minutes on
Figs. 2-3, so it is capped; at 1000 and 1500 iterations it ends at the same Q error
(0.037 / 0.032 for 3 layers, 0.210 / 0.209 for 6, seed 0). fit_irl's hold-out stop
ended the one full default fit timed (5 layers, seed 0) at 2350 iterations, Pearson 0.90;
the cap kept its curve to 1500. fit_irl's default is now 1000 iterations, under the cap,
so the IRL figures' defaults run 1000 (their panels say so)."""
QUICK_FIGURE_BUDGET = FigureBudget(sgd_steps=400, irl_cap=200, rl_cap=200, points=20)
"""``--quick``: the quick grid, all four figures in about 95 s (33, 22, 23 and 16 s)."""


@dataclass
class FigureSweep:
    """One variant (a panel) of a figure."""

    name: str
    """Key of the variant in the report: 'sgd-paper-lr', 'sgd' or 'defaults'."""
    title: str
    """Panel title: the optimiser and its learning rate."""
    cfg: SweepConfig
    """The sweep."""


_FIGURE_OWN = ("mode", "vary", "optimizer", "lr", "steps", "eval_every", "fit_defaults")


def figure_sweeps(figure: int, quick: bool = False, **overrides: Any) -> list[FigureSweep]:
    """The three variants of the seed's Figure ``figure`` (2-5, see ``FIGURES``).

    - ``"sgd-paper-lr"``: plain SGD, batch ``PAPER_BATCH``, the paper's ``PAPER_LR``;
    - ``"sgd"``: the same at ``MOVING_LR[mode]``, a rate that moves in these iterations;
    - ``"defaults"``: ``fit_irl``/``fit_rl`` with their own defaults, iterations capped
      by the budget.

    Args:
        figure: 2 (RL, depth), 3 (RL, width), 4 (IRL, depth) or 5 (IRL, width).
        quick: the quick grid and ``QUICK_FIGURE_BUDGET`` instead of the paper's grid and
            ``FIGURE_BUDGET``.
        overrides: other ``SweepConfig`` fields for every variant (grid, seeds, values, ...);
            the fields a figure sets itself (``mode``, ``optimizer``, ``lr``, ...) are refused.

    Returns:
        ``[FigureSweep]`` in panel order; they share one problem, so ``run_sweeps`` builds
        each seed's grid and demonstrations once for all three.
    """
    if figure not in FIGURES:
        raise ValueError(f"figure: expected one of {sorted(FIGURES)}, got {figure!r}")
    own = [name for name in _FIGURE_OWN if name in overrides]
    if own:
        raise ValueError(f"{own[0]}: set by the figure's variants, not by the caller")
    mode, vary = FIGURES[figure]
    budget = QUICK_FIGURE_BUDGET if quick else FIGURE_BUDGET
    make = quick_config if quick else SweepConfig
    sgd = dict(
        optimizer="sgd",
        steps=budget.sgd_steps,
        eval_every=max(1, budget.sgd_steps // budget.points),
    )
    cap = budget.irl_cap if mode == "irl" else budget.rl_cap
    fit = "fit_irl" if mode == "irl" else "fit_rl"
    batch = overrides.get("batch_size", PAPER_BATCH)
    defaults = make(
        mode=mode,
        vary=vary,
        optimizer="adam",
        fit_defaults=True,
        steps=cap,
        eval_every=None if mode == "irl" or cap is None else max(1, cap // budget.points),
        **overrides,
    )
    return [
        FigureSweep(
            "sgd-paper-lr",
            f"SGD, batch {batch}, lr {PAPER_LR:g} (the paper's)",
            make(mode=mode, vary=vary, lr=PAPER_LR, **sgd, **overrides),
        ),
        FigureSweep(
            "sgd",
            # Said in the report itself: the rate was probed with the true reward on seed
            # 0, the figures' first seed (MOVING_LR).
            f"SGD, batch {batch}, lr {MOVING_LR[mode]:g} (moves; probed on seed 0 with "
            "the true reward)",
            make(mode=mode, vary=vary, lr=MOVING_LR[mode], **sgd, **overrides),
        ),
        FigureSweep(
            "defaults",
            # The iterations the fits may run: the cap, or the fit's own default below it
            # (fit_irl's 1 000 under the IRL cap of 1 500).
            f"vrirl defaults (Adam, {fit}, at most {defaults.resolved_steps()} iterations)",
            defaults,
        ),
    ]


def _figure_name(figure: int) -> str:
    mode, vary = FIGURES[figure]
    what = "Q error" if mode == "rl" else "reward Pearson"
    return f"Figure {figure}: {mode.upper()}, {what} vs {vary}"


def figure_metrics(
    figure: int, sweeps: Sequence[FigureSweep], results: Sequence[SweepResult], total: float
) -> Row:
    """A figure's JSON-ready summary: each variant's ``SweepResult.metrics`` (its
    ``total_seconds`` the sum of its fits' wall times) with its title and
    ``capacity_trend``, under ``variants``."""
    mode, vary = FIGURES[figure]
    variants = {}
    for sweep, result in zip(sweeps, results, strict=True):
        fit_seconds = float(sum(sum(v) for v in result.seconds.values()))
        variants[sweep.name] = {
            "title": sweep.title,
            **result.metrics(sweep.cfg, fit_seconds),
            "trend": capacity_trend(result),
        }
    return {
        "figure": figure,
        "mode": mode,
        "vary": vary,
        "metric": results[0].metric,
        "seeds": results[0].seeds,
        "band": "min-max over seeds",
        "variants": variants,
        "total_seconds": total,
    }


def figure_table(figure: int, sweeps: Sequence[FigureSweep], results: Sequence[SweepResult]) -> str:
    """A figure's tables, one section per variant, each with its capacity verdict."""
    parts = [f"# {_figure_name(figure)} (the seed's Fig. {figure})", ""]
    for sweep, result in zip(sweeps, results, strict=True):
        parts.append(markdown_table(result, sweep.cfg, title=f"## {sweep.title}"))
        parts.append(_trend_text(result) + "\n")
    return "\n".join(parts)


def figure_title(figure: int, cfg: SweepConfig, n_seeds: int) -> str:
    """The title of a figure's plot: the figure, the grid and the band."""
    grid = f"{cfg.dims}-D grid of {cfg.size}^{cfg.dims} states, {3**cfg.dims} actions"
    if cfg.mode == "irl":
        grid += f", {cfg.trajectories} trajectories, b = {cfg.beta:g}"
    band = "one seed" if n_seeds == 1 else f"mean of {n_seeds} seeds, min-max band"
    return f"{_figure_name(figure)} - {grid}; {band}"


def lr_probe(
    mode: str,
    lrs: Sequence[float] = PROBE_LRS,
    steps: int = FIGURE_BUDGET.sgd_steps,
    quick: bool = False,
    on_stage: Callable[[str], None] | None = None,
    **overrides: Any,
) -> Row:
    """Which SGD learning rate moves within ``steps`` updates (gives ``MOVING_LR``).

    One seed (``PROBE_SEED``, none of the figures'); the smallest and largest network of
    both sweeps (3 and 8 layers of width 10; widths 10 and 50 after a common layer of 10);
    plain SGD, batch ``PAPER_BATCH``,
    ``steps`` updates at each rate of ``lrs``, all on the same grid (and demonstrations).
    The chosen rate has the best mean final metric (highest Pearson, lowest Q error) over
    the four networks among the rates whose four final metrics are finite.

    Args:
        mode: 'rl' or 'irl'.
        lrs, steps: the rates tried and the updates per fit.
        quick: the quick grid instead of the paper's.
        on_stage: as in ``run_sweeps``.
        overrides: other ``SweepConfig`` fields (``seeds`` defaults to 1 here and ``seed``
            to ``PROBE_SEED``).

    Returns:
        ``{"mode", "steps", "lrs", "final": {lr: {label: metric}}, "mean": {lr: metric},
        "chosen", "rule", "seconds"}`` (learning rates as strings in the dicts).
    """
    make = quick_config if quick else SweepConfig
    base: dict[str, Any] = dict(mode=mode, optimizer="sgd", steps=steps, eval_every=steps)
    base.update({"seeds": 1, "seed": PROBE_SEED, **overrides})
    cfgs = [
        make(**base, vary=vary, values=values, lr=float(lr))
        for lr in lrs
        for vary, values in (("depth", (3, 8)), ("width", (10, 50)))
    ]
    t0 = time.perf_counter()
    results = run_sweeps(cfgs, on_stage=on_stage)
    final: dict[str, dict[str, float]] = {}
    for i, lr in enumerate(lrs):
        pair = results[2 * i : 2 * i + 2]
        final[f"{lr:g}"] = {r["label"]: r["final_mean"] for res in pair for r in res.rows}
    better = max if mode == "irl" else min
    mean = {lr: float(np.mean(list(v.values()))) for lr, v in final.items()}
    ok = [lr for lr, v in final.items() if all(math.isfinite(x) for x in v.values())]
    chosen = float(better(ok, key=lambda lr: mean[lr])) if ok else None
    return {
        "mode": mode,
        "steps": steps,
        "lrs": [float(lr) for lr in lrs],
        "final": final,
        "mean": mean,
        "chosen": chosen,
        "rule": "best mean final metric over the four networks among the rates "
        "whose runs all end finite",
        "config": asdict(cfgs[0]),
        "seconds": time.perf_counter() - t0,
    }
