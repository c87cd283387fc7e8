"""The seed paper's network sweeps on the object grid (its Figs. 2-5).

One grid (and, for IRL, one set of demonstrations) per seed; on it, one VR function per
network configuration, fitted from the same start conditions, with the metric recorded
against gradient iterations:

- ``mode="rl"`` (Algorithm 1, Figs. 2-3): the mean relative Q error against value
  iteration, ``mean |Q - Q_VI| / mean |Q_VI|``, where ``Q`` is eq. 6 on the fitted f.
- ``mode="irl"`` (Algorithm 2, Figs. 4-5): the Pearson correlation of the recovered reward
  (eq. 8) with the true one; Pearson, because f and so r are identifiable only up to shift
  and scale.

Configurations (``VRModel(hidden=...)`` builds input -> hidden... -> 1):

- ``vary="depth"``: 3 to 8 layers counting input and output, each hidden layer ``width``
  wide: ``hidden = (width,) * (depth - 2)``.
- ``vary="width"``: the paper's shape input -> common hidden layer -> varied layer ->
  output, ``hidden = (width, w)`` for ``w`` in 10..50.

Two optimisers: ``"adam"`` runs the library's own fits (``fit_irl`` full-batch on pair
counts, ``fit_rl`` with its preconditioned direction), the faster default; ``"sgd"`` is
the paper's plain minibatch stochastic gradient descent (batches of ``batch_size = 50``
demonstrated pairs for IRL, 50 states for RL), implemented here on the model's public
``q()`` and ``f()``. With ``fit_defaults`` the adam sweep calls ``fit_irl``/``fit_rl``
with their own defaults (hold-out early stopping included), so it follows the library.

The paper's figures (``FIGURES``; ``figure_sweeps``) each run three variants of one sweep
on the same grids and demonstrations (``run_sweeps``): SGD at the paper's learning rate
``PAPER_LR``, SGD at the learning rate that moves (``MOVING_LR``, from ``lr_probe``), and
the library's defaults.

The package's modules: ``config`` (``SweepConfig``, the configurations), ``run``
(``run_sweeps``, ``SweepResult``), ``table`` (``markdown_table``, ``capacity_trend``) and
``figures`` (the paper's figures, ``lr_probe``).
"""

from __future__ import annotations

from vrirl.experiments.sweep.config import (
    DEPTHS,
    MODE_ONLY,
    WIDTHS,
    SweepConfig,
    configurations,
    depth_hidden,
    n_parameters,
    quick_config,
    width_hidden,
)
from vrirl.experiments.sweep.figures import (
    FIGURE_BUDGET,
    FIGURES,
    MOVING_LR,
    PAPER_LR,
    PROBE_LRS,
    PROBE_SEED,
    QUICK_FIGURE_BUDGET,
    FigureBudget,
    FigureSweep,
    figure_metrics,
    figure_sweeps,
    figure_table,
    figure_title,
    lr_probe,
)
from vrirl.experiments.sweep.run import SweepResult, run_sweep, run_sweeps, summarise
from vrirl.experiments.sweep.table import capacity_trend, markdown_table
from vrirl.fit.sgd import PAPER_BATCH, SGD_LR, sgd_irl, sgd_rl

__all__ = [
    "DEPTHS",
    "FIGURES",
    "FIGURE_BUDGET",
    "MODE_ONLY",
    "MOVING_LR",
    "PAPER_BATCH",
    "PAPER_LR",
    "PROBE_LRS",
    "PROBE_SEED",
    "QUICK_FIGURE_BUDGET",
    "SGD_LR",
    "WIDTHS",
    "FigureBudget",
    "FigureSweep",
    "SweepConfig",
    "SweepResult",
    "capacity_trend",
    "configurations",
    "depth_hidden",
    "figure_metrics",
    "figure_sweeps",
    "figure_table",
    "figure_title",
    "lr_probe",
    "markdown_table",
    "n_parameters",
    "quick_config",
    "run_sweep",
    "run_sweeps",
    "sgd_irl",
    "sgd_rl",
    "summarise",
    "width_hidden",
]
