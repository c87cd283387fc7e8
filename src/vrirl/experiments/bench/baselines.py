"""The tuned baseline of the comparison: Deep MaxEnt IRL with a fixed reward temperature."""

from __future__ import annotations

from typing import Any

import torch

from vrirl.baselines.maxent import DeepMaxEntIRL
from vrirl.mdp import TabularMDP

__all__ = ["ScaledDeepMaxEnt", "ScaledDeepMaxEntIRL"]


class ScaledDeepMaxEntIRL(DeepMaxEntIRL):
    """Deep MaxEnt IRL with a fixed temperature on its reward: ``r(s) = scale * MLP(phi(s))``.

    MaxEnt's soft policy has temperature 1 (``pi = exp(Q - V)``), while the demonstrator
    acts by ``softmax(beta Q*)``; to match it the network must output a reward about
    ``beta`` times the true one. ``scale = beta`` puts that factor outside the network, so
    its initial output scale and Adam's step sizes suit the problem; ``scale = 1`` leaves
    the network to learn it. Everything else is ``DeepMaxEntIRL``.
    """

    def __init__(self, mdp: TabularMDP, *, scale: float = 1.0, **kwargs: Any) -> None:
        super().__init__(mdp, **kwargs)
        self.scale = float(scale)

    def reward(self, states: Any = None) -> torch.Tensor:
        """``scale`` times ``DeepMaxEntIRL.reward``: ``[S]`` (or ``states``' shape)."""
        return self.scale * super().reward(states)


ScaledDeepMaxEnt = ScaledDeepMaxEntIRL
