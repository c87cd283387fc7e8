"""Plots: arrays in, ``matplotlib.figure.Figure`` out (no pyplot state, no ``show``).

One module per report: ``fits`` (a fit's reward scatter and learning curves, sweeps'
bands), ``bench``, ``surgical`` (``vrirl jigsaws``), ``mixture``, ``transfer`` and
``models`` (a learned transition model); ``_style`` holds what they share.
"""

from __future__ import annotations

from vrirl.plots._style import SKILL_NAMES
from vrirl.plots.bench import (
    bench_figures,
    roofline_figure,
    scaling_figure,
    time_to_accuracy_figure,
)
from vrirl.plots.fits import curve_panels, curves_with_bands, learning_curve, reward_scatter
from vrirl.plots.mixture import em_figure, intention_scatter, intention_selection_figure
from vrirl.plots.models import model_cost_figure, model_error_figure
from vrirl.plots.surgical import (
    alarm_figure,
    curves_figure,
    gestures_figure,
    grs_figure,
    rationality_figure,
)
from vrirl.plots.transfer import transfer_figure

__all__ = [
    "SKILL_NAMES",
    "alarm_figure",
    "bench_figures",
    "curve_panels",
    "curves_figure",
    "curves_with_bands",
    "em_figure",
    "gestures_figure",
    "grs_figure",
    "intention_scatter",
    "intention_selection_figure",
    "learning_curve",
    "model_cost_figure",
    "model_error_figure",
    "rationality_figure",
    "reward_scatter",
    "roofline_figure",
    "scaling_figure",
    "time_to_accuracy_figure",
    "transfer_figure",
]
