"""The record a fit returns: its history and how it ended."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

__all__ = ["FitResult"]


@dataclass
class FitResult:
    """What a fit did.

    Attributes:
        history: one dict per evaluation (every ``eval_every`` steps and the last step),
            with at least ``step``, ``loss`` and ``seconds`` (wall time since the fit
            started), plus ``holdout_loss`` where a held-out set exists and whatever the
            user's ``eval_fn(model)`` returned. Row ``k``'s ``loss`` is the training loss
            that update ``k``'s own gradient was taken at, i.e. at the parameters after
            ``k - 1`` updates (every optimiser alike; for L-BFGS its line search's starting
            point): it comes with the step at no cost. ``holdout_loss`` and ``eval_fn``'s
            entries are of the parameters after update ``k``; row 0 (the start) is of the
            initial parameters throughout.
        steps: optimiser updates taken.
        seconds: wall time of the whole fit.
        stopped_early: True when the held-out criterion ended the fit before ``steps``.
        best_step: the step whose parameters the model holds at the end.
        motion: the motion model the fit used (IRL fits; with a learned b, its fitted
            value, e.g. ``result.motion.beta``); None where a fit has none.
        optimizer: the optimiser that took the steps (``"adam"``, ``"gn"``, ...; a
            default resolved, e.g. ``fit_rl``'s ``"gn"`` or, under ``chunk_rows``,
            ``"adam"``); None where no training loop ran.
    """

    history: list[dict[str, Any]] = field(default_factory=list)
    steps: int = 0
    seconds: float = 0.0
    stopped_early: bool = False
    best_step: int = 0
    motion: Any = None
    optimizer: str | None = None

    def record(
        self,
        row: dict[str, Any],
        model: Any = None,
        eval_fn: Callable[[Any], dict[str, Any]] | None = None,
        callback: Callable[[dict[str, Any]], None] | None = None,
    ) -> dict[str, Any]:
        """Append a history row: ``eval_fn(model)`` merged in (without autograd), then
        ``callback(row)``; every fit records its rows this one way."""
        if eval_fn is not None:
            with torch.no_grad():
                row.update(eval_fn(model))
        self.history.append(row)
        if callback is not None:
            callback(row)
        return row

    def column(self, key: str) -> list[Any]:
        """The values of ``key`` over the history (rows without it are skipped)."""
        return [row[key] for row in self.history if key in row]
