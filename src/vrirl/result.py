"""The record a fit returns: its history and how it ended."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["FitResult"]


@dataclass
class FitResult:
    """What a fit did.

    Attributes:
        history: one dict per evaluation (every ``eval_every`` steps and the last step),
            with at least ``step``, ``loss`` and ``seconds`` (wall time since the fit
            started), plus ``holdout_loss`` where a held-out set exists and whatever the
            user's ``eval_fn(model)`` returned.
        steps: optimiser updates taken.
        seconds: wall time of the whole fit.
        stopped_early: True when the held-out criterion ended the fit before ``steps``.
        best_step: the step whose parameters the model holds at the end.
    """

    history: list[dict[str, Any]] = field(default_factory=list)
    steps: int = 0
    seconds: float = 0.0
    stopped_early: bool = False
    best_step: int = 0

    def column(self, key: str) -> list[Any]:
        """The values of ``key`` over the history (rows without it are skipped)."""
        return [row[key] for row in self.history if key in row]
