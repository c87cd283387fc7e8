"""Transition models: the sparse tabular MDP and the continuous-model protocol.

A tabular model stores, for each modelled state ``s`` and action ``a``, ``K`` successor rows
and their probabilities (index order ``[state, action, successor]``). Successors index the
rows of ``features``; rows ``0..S-1`` are the modelled states, so a *partial* model, whose
successors may reach states that have features but no transitions of their own, shares the
format of a full one (``N == S``). No dense ``S x A x S`` array is ever built.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

__all__ = ["AffineDynamics", "ContinuousModel", "TabularMDP", "as_tensor"]

PROB_TOL = 1e-5


def as_tensor(x: Any, dtype: torch.dtype, name: str) -> torch.Tensor:
    """Convert a numpy array, tensor or nested sequence to a tensor of ``dtype``.

    Raises ``TypeError`` naming ``name`` when the value is not array-like.
    """
    if isinstance(x, torch.Tensor):
        return x.detach().to(dtype)
    try:
        arr = np.asarray(x)
    except Exception as exc:  # pragma: no cover - numpy raises many kinds
        raise TypeError(f"{name}: expected an array, got {type(x).__name__}") from exc
    if arr.dtype == object:
        raise TypeError(f"{name}: expected a numeric array, got dtype object")
    return torch.as_tensor(arr).to(dtype)


def _first_index(mask: torch.Tensor) -> tuple[int, ...]:
    """The first index (in row-major order) where ``mask`` is true."""
    flat = int(torch.nonzero(mask.reshape(-1))[0, 0])
    return tuple(int(i) for i in np.unravel_index(flat, tuple(mask.shape)))


@dataclass(frozen=True, eq=False)
class TabularMDP:
    """A sparse tabular MDP with state features (validated, immutable).

    Attributes:
        successors: int64 ``[S, A, K]``, row indices into ``features`` in ``[0, N)``.
            Zero-probability padding that points past the S modelled states is stored as
            row 0 (it carries no weight), so gathers over ``[S]`` values stay in range.
        probs: float32 ``[S, A, K]``, ``P(successors[s, a, k] | s, a)``; each ``[s, a]`` row
            sums to 1 (padding entries have probability 0).
        features: float32 ``[N, d]`` with ``N >= S``: row ``i`` describes state ``i``.
        gamma: discount factor in ``[0, 1)``.

    The constructor accepts numpy arrays or tensors and raises ``ValueError`` naming the
    problem and the first offending index.
    """

    successors: torch.Tensor
    probs: torch.Tensor
    features: torch.Tensor
    gamma: float
    _is_full: bool = field(init=False, repr=False, default=False)

    def __post_init__(self) -> None:
        succ = as_tensor(self.successors, torch.int64, "successors")
        probs = as_tensor(self.probs, torch.float32, "probs")
        feats = as_tensor(self.features, torch.float32, "features")
        if feats.ndim == 1:
            feats = feats[:, None]
        if succ.ndim == 2:  # deterministic shorthand [S, A]
            succ = succ[..., None]
        if probs.ndim == 2:
            probs = probs[..., None]
        if succ.ndim != 3:
            raise ValueError(f"successors: expected shape [S, A, K], got {tuple(succ.shape)}")
        if probs.shape != succ.shape:
            raise ValueError(
                f"probs: expected the shape of successors {tuple(succ.shape)}, "
                f"got {tuple(probs.shape)}"
            )
        if feats.ndim != 2:
            raise ValueError(f"features: expected shape [N, d], got {tuple(feats.shape)}")
        n_states, n_rows = succ.shape[0], feats.shape[0]
        if n_states == 0 or succ.shape[1] == 0 or succ.shape[2] == 0:
            raise ValueError(f"successors: empty shape {tuple(succ.shape)}")
        if n_rows < n_states:
            raise ValueError(
                f"features: need at least S={n_states} rows (one per modelled state), got {n_rows}"
            )
        bad = (succ < 0) | (succ >= n_rows)
        if bool(bad.any()):
            idx = _first_index(bad)
            raise ValueError(
                f"successors{list(idx)} = {int(succ[idx])} is outside [0, {n_rows}) "
                "(the rows of features)"
            )
        bad = ~torch.isfinite(probs) | (probs < 0)
        if bool(bad.any()):
            idx = _first_index(bad)
            raise ValueError(f"probs{list(idx)} = {float(probs[idx])} is negative or not finite")
        sums = probs.sum(-1, dtype=torch.float64)  # float64 sums without a float64 copy
        bad = (sums - 1.0).abs_() > PROB_TOL
        if bool(bad.any()):
            idx = _first_index(bad)
            raise ValueError(
                f"probs{list(idx)} sums to {float(sums[idx]):.6g}, expected 1 "
                f"(tolerance {PROB_TOL:g})"
            )
        bad = ~torch.isfinite(feats)
        if bool(bad.any()):
            idx = _first_index(bad)
            raise ValueError(f"features{list(idx)} = {float(feats[idx])} is not finite")
        gamma = float(self.gamma)
        if not (0.0 <= gamma < 1.0):
            raise ValueError(f"gamma: expected a value in [0, 1), got {self.gamma!r}")
        # Zero-probability padding may point at any row; it is redirected to row 0 once,
        # here, so that every gather over the S modelled states of a full model stays in
        # range (eq. 6 reads nothing there: its weight is 0). A copy only when needed.
        stray = (probs <= 0) & (succ >= n_states)
        if bool(stray.any()):
            succ = succ.masked_fill(stray, 0)
        del stray
        object.__setattr__(self, "successors", succ.contiguous())
        object.__setattr__(self, "probs", probs.contiguous())
        object.__setattr__(self, "features", feats.contiguous())
        object.__setattr__(self, "gamma", gamma)
        # A successor with zero probability may point anywhere; only reachable rows count.
        # (Elementwise masks, not succ[probs > 0], whose int64 indices cost 24 bytes an entry.)
        full = bool(((succ < n_states) | (probs <= 0)).all())
        object.__setattr__(self, "_is_full", full)

    # ----------------------------------------------------------------------------- shapes
    @property
    def n_states(self) -> int:
        """S, the number of modelled states (rows with transitions)."""
        return int(self.successors.shape[0])

    @property
    def n_actions(self) -> int:
        """A, the number of actions."""
        return int(self.successors.shape[1])

    @property
    def n_successors(self) -> int:
        """K, the successor slots per (state, action)."""
        return int(self.successors.shape[2])

    @property
    def n_rows(self) -> int:
        """N, the number of feature rows (N >= S)."""
        return int(self.features.shape[0])

    @property
    def n_features(self) -> int:
        """d, the feature dimension."""
        return int(self.features.shape[1])

    @property
    def is_full(self) -> bool:
        """True when every reachable successor is a modelled state (needed by solvers)."""
        return self._is_full

    @property
    def device(self) -> torch.device:
        """The device the tensors live on."""
        return self.successors.device

    def to(self, device: torch.device | str) -> TabularMDP:
        """A copy of the MDP with its tensors on ``device`` (self if already there)."""
        device = torch.device(device)
        if self.device == device:
            return self
        return TabularMDP(
            successors=self.successors.to(device),
            probs=self.probs.to(device),
            features=self.features.to(device),
            gamma=self.gamma,
        )

    def require_full(self, what: str) -> None:
        """Raise ``ValueError`` if the model is partial; ``what`` names the caller."""
        if not self.is_full:
            raise ValueError(
                f"{what} needs a full model: some successors reach feature rows >= S="
                f"{self.n_states} that have no transitions (a partial model)"
            )

    # ----------------------------------------------------------------------- constructors
    @classmethod
    def from_dense(cls, transitions: Any, features: Any, gamma: float) -> TabularMDP:
        """Build from a dense ``[S, A, S]`` array ``P(s' | s, a)`` (small problems only).

        K is the largest number of nonzero successors of any (s, a); shorter rows are
        padded with successor 0 at probability 0.
        """
        p = as_tensor(transitions, torch.float64, "transitions")
        if p.ndim != 3 or p.shape[0] != p.shape[2]:
            raise ValueError(f"transitions: expected shape [S, A, S], got {tuple(p.shape)}")
        nnz = (p != 0).sum(-1)
        k = max(int(nnz.max()), 1)
        # Sort each row's probabilities descending: the nonzeros come first.
        vals, idx = torch.sort(p, dim=-1, descending=True, stable=True)
        succ = idx[..., :k].clone()
        probs = vals[..., :k].clone()
        succ[probs == 0] = 0
        return cls(successors=succ, probs=probs, features=features, gamma=gamma)

    @classmethod
    def from_scipy(cls, transitions: Sequence[Any], features: Any, gamma: float) -> TabularMDP:
        """Build from one scipy.sparse ``[S, S]`` matrix per action, ``P_a[s, s']``."""
        import scipy.sparse as sp  # an optional converter: 0.15 s of import for every user

        mats = [sp.csr_matrix(m) for m in transitions]
        if not mats:
            raise ValueError("transitions: expected one sparse matrix per action, got none")
        n_states = mats[0].shape[0]
        for a, m in enumerate(mats):
            if m.shape != (n_states, n_states):
                raise ValueError(
                    f"transitions[{a}]: expected shape ({n_states}, {n_states}), got {m.shape}"
                )
            m.eliminate_zeros()
            m.sort_indices()
        k = max(max(int(np.diff(m.indptr).max(initial=0)) for m in mats), 1)
        succ = np.zeros((n_states, len(mats), k), dtype=np.int64)
        probs = np.zeros((n_states, len(mats), k), dtype=np.float64)
        for a, m in enumerate(mats):
            counts = np.diff(m.indptr)
            rows = np.repeat(np.arange(n_states), counts)
            slot = np.arange(m.nnz) - np.repeat(m.indptr[:-1], counts)
            succ[rows, a, slot] = m.indices
            probs[rows, a, slot] = m.data
        return cls(successors=succ, probs=probs, features=features, gamma=gamma)

    def to_dense(self) -> torch.Tensor:
        """The dense float64 ``[S, A, N]`` transition array — for tests on tiny MDPs only."""
        dense = torch.zeros(self.n_states, self.n_actions, self.n_rows, dtype=torch.float64)
        dense.scatter_add_(-1, self.successors.cpu(), self.probs.cpu().double())
        return dense

    def to_npz(self, path: str) -> None:
        """Save the arrays as an ``.npz`` file readable by ``vrirl fit --mdp``."""
        np.savez(
            path,
            successors=self.successors.cpu().numpy(),
            probs=self.probs.cpu().numpy(),
            features=self.features.cpu().numpy(),
            gamma=np.float64(self.gamma),
        )


@runtime_checkable
class ContinuousModel(Protocol):
    """A known continuous-state transition model.

    ``step(x)`` maps state vectors ``x`` float ``[B, d]`` to successor vectors
    ``[B, A, K, d]`` and their probabilities ``[B, A, K]`` (K = 1 for deterministic
    physics).

    Optional members, each read in one place: ``feature_mean``/``feature_std`` (``[d]``,
    f's input standardisation; ``vrirl.transitions``), ``to(device)`` (a copy on the
    device), ``max_memory_mb`` and ``n_successors`` (the chunk plan's bound and K;
    ``vrirl.dynamics.memory_plan``). A model that is also ``AffineDynamics`` gets the
    factored first layer.
    """

    n_actions: int
    state_dim: int
    gamma: float

    def step(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Successors ``[B, A, K, d]`` and probabilities ``[B, A, K]`` of states ``[B, d]``."""
        ...


@runtime_checkable
class AffineDynamics(ContinuousModel, Protocol):
    """A continuous model whose dynamics are affine in the action, ``x' = g(x) + G u_a``
    (K = 1): the first layer of f is then applied to ``g(x)`` and ``G u_a`` apart."""

    def drift(self, x: torch.Tensor) -> torch.Tensor:
        """``g(x)``: where each state goes with a zero action, ``[B, d]``."""
        ...

    def offsets(self) -> torch.Tensor:
        """``G u_a`` for every action, ``[A, d]``."""
        ...
