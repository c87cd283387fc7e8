"""Motion models: the demonstrator's action distribution given action values.

``Boltzmann(beta)`` is the seed's eq. 9, ``P(a|s) = exp(b Q(s,a)) / sum_a' exp(b Q(s,a'))``.
``MaxEnt`` is ``P(a|s) = exp(Q(s,a) - V(s))`` with ``V = logsumexp Q``: the same likelihood
at ``b = 1``, but it reads the reward out with the LogSumExp backup.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch

from vrirl.backups import Backup, GeneralizedSoftmax, LogSumExp
from vrirl.equations import boltzmann_log_prob

__all__ = ["Boltzmann", "MaxEnt", "MotionModel", "get_motion"]


@runtime_checkable
class MotionModel(Protocol):
    """The demonstrator's action model: ``log P(a | s)`` from action values ``q [..., A]``.

    ``backup`` is the backup the model implies for reading r out (eq. 8), or None to keep
    the ``VRModel``'s own. Any object with these two members works wherever a motion name
    does (``fit_irl(motion=...)``).

    Optional: ``softmax_beta``, a float b when ``log_prob(q)`` is exactly
    ``log_softmax(b q)`` (eq. 9); the continuous fit then uses its fused, memory-bounded
    kernel (``vrirl.dynamics.factored_nll``) instead of materialising Q.
    """

    def log_prob(self, q: torch.Tensor) -> torch.Tensor: ...

    @property
    def backup(self) -> Backup | None: ...


def _check_beta(beta: float) -> float:
    beta = float(beta)
    if not (math.isfinite(beta) and beta > 0):
        raise ValueError(f"beta: expected a finite positive number, got {beta!r}")
    return beta


@dataclass(frozen=True)
class _Softmax:
    """``log P(a|s) = log_softmax_a(b q(s, a))`` (eq. 9) at a checked temperature b."""

    beta: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "beta", _check_beta(self.beta))

    def log_prob(self, q: torch.Tensor) -> torch.Tensor:
        """``[..., A]`` log-probabilities of each action."""
        return boltzmann_log_prob(q, self.beta)

    @property
    def softmax_beta(self) -> float:
        """b: ``log_prob`` is ``log_softmax(b q)`` (eq. 9)."""
        return self.beta


@dataclass(frozen=True)
class Boltzmann(_Softmax):
    """Eq. 9: ``log P(a|s) = b q(s,a) - log sum_a' exp(b q(s,a'))``; ``beta`` is the seed's b."""

    @property
    def backup(self) -> Backup | None:
        """The backup this model implies for reading out r, or None to keep the model's."""
        return None


@dataclass(frozen=True)
class MaxEnt(_Softmax):
    """MaxEnt IRL's ``log P(a|s) = b (Q - V)`` with ``V = (1/b) logsumexp(b Q)``.

    With ``beta = 1`` (the usual MaxEnt) ``V`` is the LogSumExp backup; other temperatures
    use the generalized softmax at level ``b`` so that ``V`` stays the policy's own value.
    The likelihood is Boltzmann's; only the read-out of r differs.
    """

    @property
    def backup(self) -> Backup:
        """The soft backup that defines V (and so r = f - gamma V) under this model."""
        return LogSumExp() if self.beta == 1.0 else GeneralizedSoftmax(self.beta)


def get_motion(spec: str | MotionModel, beta: float = 1.0) -> MotionModel:
    """A motion model from ``"boltzmann"`` or ``"maxent"`` at inverse temperature ``beta``,
    or ``spec`` itself when it already is one (its own temperature then counts)."""
    if isinstance(spec, str):
        name = spec.lower()
        if name == "boltzmann":
            return Boltzmann(beta)
        if name == "maxent":
            return MaxEnt(beta)
    elif isinstance(spec, MotionModel):
        return spec
    raise ValueError(
        f"motion: expected 'boltzmann' or 'maxent' or a MotionModel (log_prob and backup), "
        f"got {spec!r}"
    )
