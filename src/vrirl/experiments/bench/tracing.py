"""Tracing a fit: Pearson of its reward against fit-only wall time (evaluations subtracted),
and seconds per step read from a fit's history stamps."""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from vrirl.experiments.bench.config import Row
from vrirl.metrics import pearson

__all__ = ["Trace", "Tracer", "step_seconds"]


@dataclass
class Trace:
    """Pearson against fit-only wall time: ``steps [T]``, ``seconds [T]``, ``pearson [T]``."""

    steps: list[int] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    pearson: list[float] = field(default_factory=list)

    def first_time(self, level: float) -> float | None:
        """Fit seconds when Pearson first reaches ``level`` (None if never)."""
        for t, p in zip(self.seconds, self.pearson, strict=True):
            if p is not None and p >= level:
                return t
        return None

    def first_step(self, level: float) -> int | None:
        """Step at which Pearson first reaches ``level`` (None if never)."""
        for s, p in zip(self.steps, self.pearson, strict=True):
            if p is not None and p >= level:
                return s
        return None

    def best(self) -> tuple[float, float, int]:
        """``(best Pearson, fit seconds when first reached, step)``."""
        i = int(np.nanargmax(np.array(self.pearson, dtype=float)))
        return self.pearson[i], self.seconds[i], self.steps[i]

    def as_dict(self) -> Row:
        """The three lists, JSON-ready."""
        return asdict(self)


class Tracer:
    """An ``eval_fn`` + ``callback`` pair that records Pearson and subtracts its own time.

    The fits stamp ``row["seconds"]`` before calling ``eval_fn`` and ``callback``, so the
    fit-only time of row ``i`` is its stamp minus the time spent in rows ``< i``.
    """

    def __init__(self, true_r: torch.Tensor, on_row: Callable[[Row], None] | None = None):
        self.true_r = true_r
        self.on_row = on_row
        self.trace = Trace()
        self.overhead = 0.0
        self._t_eval = 0.0

    def eval_fn(self, model: Any) -> Row:
        """``{"pearson": r}`` of ``model.reward() [S]`` with the true reward; timed."""
        t0 = time.perf_counter()
        p = pearson(model.reward(), self.true_r)
        self._t_eval = time.perf_counter() - t0
        return {"pearson": p}

    def callback(self, row: Row) -> None:
        """Append ``row`` to the trace at its fit-only time, then pass it to ``on_row``."""
        t0 = time.perf_counter()
        self.trace.steps.append(int(row["step"]))
        self.trace.seconds.append(float(row["seconds"]) - self.overhead)
        self.trace.pearson.append(row.get("pearson"))
        if self.on_row is not None:
            self.on_row(row)
        self.overhead += self._t_eval + (time.perf_counter() - t0)


def step_seconds(history: list[Row]) -> float:
    """Median seconds per step from per-step history stamps (first step skipped)."""
    rows = [(h["step"], h["seconds"]) for h in history]
    diffs = [
        (t1 - t0) / (s1 - s0) for (s0, t0), (s1, t1) in itertools.pairwise(rows[1:]) if s1 > s0
    ]
    if not diffs:
        diffs = [(t1 - t0) / max(s1 - s0, 1) for (s0, t0), (s1, t1) in itertools.pairwise(rows)]
    return float(np.median(diffs)) if diffs else math.nan
