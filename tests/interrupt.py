"""Helpers for the resume tests: a fit's parameters as one vector, and a callback that
interrupts a fit at a given step (as a kill would, between two history rows)."""

from __future__ import annotations

import torch

from vrirl import VRModel


def params(model: VRModel) -> torch.Tensor:
    """Every parameter of ``model``, flattened and concatenated ``[P]``."""
    return torch.cat([p.detach().reshape(-1) for p in model.parameters()])


class Stop(Exception):
    """Raised by ``interrupt_at``'s callback."""


def interrupt_at(step: int):
    """A fit callback that raises ``Stop`` at the history row of ``step``."""

    def callback(row):
        if row["step"] == step:
            raise Stop

    return callback
