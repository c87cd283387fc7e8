"""The one question ``VRModel`` asks its transition model: Q* for these states, given f.

``Transitions`` is the contract (a Protocol, so a user's class that has these members
plugs in wherever the built-in ones do); ``TabularTransitions`` answers it for a
``TabularMDP`` by the sparse eq.-6 gather, ``ContinuousTransitions`` for a continuous model
(``vrirl.dynamics``) by memory-bounded chunks of state vectors. ``transitions_for`` is the
one place that looks at what kind of model it was given.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import torch
from torch import nn

from vrirl.dynamics import continuous_q, state_vectors
from vrirl.equations import expect
from vrirl.mdp import ContinuousModel, TabularMDP, index_tensor

__all__ = [
    "ContinuousTransitions",
    "TabularTransitions",
    "Transitions",
    "terminal_of",
    "transitions_for",
]


@runtime_checkable
class Transitions(Protocol):
    """A known transition model as ``VRModel`` uses it.

    Attributes:
        mdp: the underlying model (a ``TabularMDP``, a continuous model, a user's object).
        is_tabular: True when states are indices into enumerated states.
        gamma: the discount factor.
    """

    mdp: Any
    is_tabular: bool
    gamma: float

    def inputs(self) -> tuple[int, torch.Tensor | None, torch.Tensor | None]:
        """f's input dimension d and its standardisation ``mean [d]``, ``std [d]`` (or None)."""
        ...

    def states(self, states: Any) -> torch.Tensor | None:
        """User input as checked states on the model's device (None: every state)."""
        ...

    def f(self, net: nn.Module, inputs: Any = None) -> torch.Tensor:
        """f on inputs: feature rows (tabular; None for all ``[N]``) or state vectors."""
        ...

    def f_at(self, net: nn.Module, states: torch.Tensor | None) -> torch.Tensor:
        """f at checked ``states`` -> ``[B]`` (eq. 5; r = f - gamma V reads it)."""
        ...

    def q(self, model: Any, states: torch.Tensor | None) -> torch.Tensor:
        """Eq. 6 for checked ``states``: ``Q*(s, a) = E[f(s') | s, a]`` -> ``[B, A]``.

        ``model`` is the asking ``VRModel``: its ``f`` (or, for a fused kernel, its
        network ``f_net``) is the f of the question.
        """
        ...

    def to(self, device: torch.device) -> Transitions:
        """The same model with its tensors on ``device``."""
        ...

    def payload(self) -> dict[str, Any] | None:
        """What ``VRModel.save`` stores of the model (arrays), or None if it is code."""
        ...


def terminal_of(transitions: Any, states: torch.Tensor | None) -> torch.Tensor | None:
    """The terminal mask bool ``[B]`` of checked ``states`` (None: all), or None when the
    model has none. ``terminal_at(states)`` is an optional member of ``Transitions`` (a
    plug-in without it has no terminal states), answered by ``TabularTransitions`` from
    ``TabularMDP.terminal``."""
    at = getattr(transitions, "terminal_at", None)
    return None if at is None else at(states)


class TabularTransitions:
    """A ``TabularMDP`` behind the ``Transitions`` contract (the sparse gather of eq. 6)."""

    is_tabular = True

    def __init__(self, mdp: TabularMDP) -> None:
        self.mdp = mdp

    @property
    def gamma(self) -> float:
        return self.mdp.gamma

    def inputs(self) -> tuple[int, torch.Tensor | None, torch.Tensor | None]:
        feats = self.mdp.features
        std = feats.std(0, unbiased=False).cpu() if feats.shape[0] > 1 else None
        return int(feats.shape[1]), feats.mean(0).cpu(), std

    def states(self, states: Any) -> torch.Tensor | None:
        if states is None:
            return None
        mdp = self.mdp
        return index_tensor(states, mdp.n_states, "states", "S").to(mdp.successors.device)

    def f(self, net: nn.Module, inputs: Any = None) -> torch.Tensor:
        feats = self.mdp.features
        if inputs is None:
            return net(feats)
        rows = index_tensor(inputs, feats.shape[0], "rows", "N").to(feats.device)
        return self._f_rows(net, rows)

    def _f_rows(self, net: nn.Module, rows: torch.Tensor) -> torch.Tensor:
        """f on feature rows already known to be in range (no check: no host sync)."""
        return net(self.mdp.features.index_select(0, rows))

    def f_at(self, net: nn.Module, states: torch.Tensor | None) -> torch.Tensor:
        return self.f(net, torch.arange(self.mdp.n_states) if states is None else states)

    def q(self, model: Any, states: torch.Tensor | None) -> torch.Tensor:
        mdp, s = self.mdp, states
        succ = mdp.successors if s is None else mdp.successors.index_select(0, s)
        probs = mdp.probs if s is None else mdp.probs.index_select(0, s)
        if s is not None and 2 * succ.numel() < mdp.n_rows:
            # Few states: evaluate f only on the rows their successors reach.
            rows, inverse = torch.unique(succ, return_inverse=True)
            return expect(self._f_rows(model.f_net, rows), inverse, probs)
        # One pass of f over every row, then a gather: O(S A K + net(N)).
        return expect(model.f(), succ, probs)

    def to(self, device: torch.device) -> TabularTransitions:
        return TabularTransitions(self.mdp.to(device))

    def payload(self) -> dict[str, Any]:
        return self.mdp.arrays()

    def terminal_at(self, states: torch.Tensor | None) -> torch.Tensor | None:
        """``TabularMDP.terminal`` of ``states`` (None: all S), or None without a mask."""
        mask = self.mdp.terminal
        if mask is None or states is None:
            return mask
        return mask.index_select(0, states)


class ContinuousTransitions:
    """A continuous model (``ContinuousModel``: ``step``, and optionally ``drift`` and
    ``offsets`` for affine dynamics) behind the ``Transitions`` contract.

    Optional members of the model read here: ``feature_mean`` and ``feature_std`` (f's
    input standardisation, ``[d]``) and ``to(device)``; ``vrirl.dynamics.memory_plan``
    reads ``max_memory_mb`` and ``n_successors``.
    """

    is_tabular = False

    def __init__(self, mdp: ContinuousModel, device: torch.device | None = None) -> None:
        self.mdp, self.device = mdp, torch.device("cpu") if device is None else device

    @property
    def gamma(self) -> float:
        return self.mdp.gamma

    def inputs(self) -> tuple[int, torch.Tensor | None, torch.Tensor | None]:
        mdp = self.mdp
        mean, std = getattr(mdp, "feature_mean", None), getattr(mdp, "feature_std", None)
        return int(mdp.state_dim), mean, std

    def states(self, states: Any) -> torch.Tensor:
        return state_vectors(states, int(self.mdp.state_dim), self.device)

    def f(self, net: nn.Module, inputs: Any = None) -> torch.Tensor:
        return net(self.states(inputs))

    def f_at(self, net: nn.Module, states: torch.Tensor | None) -> torch.Tensor:
        return net(states)

    def q(self, model: Any, states: torch.Tensor | None) -> torch.Tensor:
        return continuous_q(model, states)

    def to(self, device: torch.device) -> ContinuousTransitions:
        mdp = self.mdp.to(device) if callable(getattr(self.mdp, "to", None)) else self.mdp
        return ContinuousTransitions(mdp, torch.device(device))

    def payload(self) -> None:
        return None  # the dynamics are code, not arrays


def transitions_for(mdp: Any) -> Transitions:
    """The ``Transitions`` for a model: itself when it already is one (a plug-in), else
    the built-in adapter for a ``TabularMDP`` or a ``ContinuousModel``."""
    if isinstance(mdp, TabularMDP):
        return TabularTransitions(mdp)
    if isinstance(mdp, Transitions):
        return mdp
    if isinstance(mdp, ContinuousModel):
        return ContinuousTransitions(mdp)
    raise TypeError(
        f"mdp: expected a TabularMDP, a ContinuousModel or a Transitions, got {type(mdp).__name__}"
    )
