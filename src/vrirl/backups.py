"""Backups: the operator that turns action values into a state value, ``v = backup(q)``.

The seed's eq. 7 uses the hard max; MaxEnt IRL uses log-sum-exp; Bellman Gradient
Iteration uses the generalized softmax ``(1/k) log sum exp(k q)``, which tends to the max
as ``k -> inf``. All three follow one protocol: ``backup(q, dim=-1) -> v``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch

__all__ = ["Backup", "GeneralizedSoftmax", "LogSumExp", "Max", "at_level", "get_backup"]


@runtime_checkable
class Backup(Protocol):
    """``v = backup(q, dim)``: reduce action values ``q [..., A]`` to values ``[...]``."""

    def __call__(self, q: torch.Tensor, dim: int = -1) -> torch.Tensor: ...


@dataclass(frozen=True)
class Max:
    """The hard max of eq. 7: ``v = max_a q``. Its gradient flows to the argmax only."""

    def __call__(self, q: torch.Tensor, dim: int = -1) -> torch.Tensor:
        return q.amax(dim=dim)


@dataclass(frozen=True)
class LogSumExp:
    """The MaxEnt (soft) backup: ``v = log sum_a exp(q)``."""

    def __call__(self, q: torch.Tensor, dim: int = -1) -> torch.Tensor:
        return torch.logsumexp(q, dim=dim)


@dataclass(frozen=True)
class GeneralizedSoftmax:
    """Bellman Gradient Iteration's smooth max: ``v = (1/k) log sum_a exp(k q)``.

    It over-estimates the max by at most ``log(A) / k`` and tends to it as ``k -> inf``.
    """

    k: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.k) and self.k > 0):
            raise ValueError(f"k: expected a finite positive level, got {self.k!r}")

    def __call__(self, q: torch.Tensor, dim: int = -1) -> torch.Tensor:
        return torch.logsumexp(q * self.k, dim=dim) / self.k


def at_level(level: float | None) -> Backup:
    """The smooth max of level ``level`` (``GeneralizedSoftmax``), or the hard max for
    ``None``: the backups Algorithm 1 anneals through."""
    return Max() if level is None else GeneralizedSoftmax(level)


_NAMES = {"max": Max, "logsumexp": LogSumExp}


def get_backup(spec: str | Backup) -> Backup:
    """A backup from ``"max"``, ``"logsumexp"`` or any object following the protocol."""
    if isinstance(spec, str):
        try:
            return _NAMES[spec.lower()]()
        except KeyError:
            raise ValueError(
                f"backup: expected 'max', 'logsumexp' or a Backup, got {spec!r}"
            ) from None
    if not callable(spec):
        raise ValueError(f"backup: expected 'max', 'logsumexp' or a Backup, got {spec!r}")
    return spec
