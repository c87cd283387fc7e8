"""The first release's home of the continuous fit; its names now live by layer.

The continuous models and their Q* are in ``vrirl.dynamics``; the fit over state vectors
(``fit_irl_continuous``, ``nll_backward``) in ``vrirl.fit.continuous``. Every name is
re-exported here so that code written against ``vrirl.continuous`` keeps working.
"""

from __future__ import annotations

from vrirl.dynamics import (
    DEFAULT_MAX_MEMORY_MB,
    AffineModel,
    ChunkPlan,
    StepModel,
    as_state_tensor,
    continuous_q,
    factored_nll,
    factored_q,
    iter_q,
    log_prob_actions,
    materialised_q,
    memory_plan,
)
from vrirl.fit.continuous import _split, fit_irl_continuous, nll_backward  # noqa: F401

MemoryPlan = ChunkPlan
"""The first release's name of ``ChunkPlan`` (distinct from ``vrirl.memory.MemoryPlan``)."""

__all__ = [
    "DEFAULT_MAX_MEMORY_MB",
    "AffineModel",
    "ChunkPlan",
    "MemoryPlan",
    "StepModel",
    "as_state_tensor",
    "continuous_q",
    "factored_nll",
    "factored_q",
    "fit_irl_continuous",
    "iter_q",
    "log_prob_actions",
    "materialised_q",
    "memory_plan",
    "nll_backward",
]
