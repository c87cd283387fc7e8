"""Transition models: the sparse tabular MDP and the continuous-model protocol.

A tabular model stores, for each modelled state ``s`` and action ``a``, ``K`` successor rows
and their probabilities (index order ``[state, action, successor]``). Successors index the
rows of ``features``; rows ``0..S-1`` are the modelled states, so a *partial* model, whose
successors may reach states that have features but no transitions of their own, shares the
format of a full one (``N == S``). No dense ``S x A x S`` array is ever built.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from vrirl.checks import fraction

__all__ = [
    "AffineDynamics",
    "ContinuousModel",
    "TabularMDP",
    "as_tensor",
    "check_distributions",
    "index_tensor",
    "require_finite",
]

PROB_TOL = 1e-5
# Entries per block of the constructor's checks. Each check builds elementwise masks; in
# blocks they cost a few times 16 MiB, not a few times S*A*K bytes (2.5 GiB at 10^7 states).
CHECK_BLOCK = 1 << 24


def index_tensor(x: Any, n: int, name: str, size: str = "") -> torch.Tensor:
    """Indices into ``n`` things as ``int64 [M]`` (a scalar is one index): ``as_tensor``'s
    conversion and checks, then one dimension and the range ``[0, n)``. Raises
    ``ValueError`` naming ``name`` for an array of two or more dimensions (a ``[n, L]``
    trajectory array is no list of indices) or an index outside the range (``size``, e.g.
    ``"S"``, names ``n`` in the message); negative indices never wrap."""
    t = as_tensor(x, torch.int64, name)
    if t.ndim > 1:
        raise ValueError(f"{name}: expected a 1-D array of indices, got shape {tuple(t.shape)}")
    t = t.reshape(-1)
    if t.numel() and (int(t.min()) < 0 or int(t.max()) >= n):
        bound = f"{size}={n}" if size else str(n)
        raise ValueError(
            f"{name}: indices must lie in [0, {bound}), got range [{int(t.min())}, {int(t.max())}]"
        )
    return t


def require_finite(x: torch.Tensor, name: str) -> torch.Tensor:
    """``x`` itself; raises ``ValueError`` naming ``name`` when it holds NaN or inf (one
    device synchronisation)."""
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name}: contains non-finite values")
    return x


def as_tensor(x: Any, dtype: torch.dtype, name: str) -> torch.Tensor:
    """Convert a numpy array, tensor or nested sequence to a tensor of ``dtype``.

    Raises ``TypeError`` naming ``name`` when the value is not an array of real numbers
    (or, for an integer ``dtype``, is boolean), and ``ValueError`` naming the first
    offending index when a value does not survive the conversion: a fraction, infinity
    or NaN where an integer index is expected, or a number beyond ``dtype``'s range.
    """
    if isinstance(x, torch.Tensor):
        t = x.detach()
        if t.is_meta:  # shapes without data: every check below would fail inside torch
            raise ValueError(f"{name}: a tensor on the 'meta' device holds no values")
    else:
        try:
            arr = np.asarray(x)
        except Exception as exc:  # numpy raises many kinds (ragged nesting among them)
            raise TypeError(f"{name}: expected an array, got {type(x).__name__}") from exc
        if arr.dtype.kind not in "biufc":
            raise TypeError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
        if not arr.dtype.isnative:  # e.g. an .npz written on a big-endian machine
            arr = arr.astype(arr.dtype.newbyteorder("="))
        if arr.dtype.kind == "u":
            # torch supports few operations on uint16..uint64, and uint64 beyond int64
            # would wrap to a negative number in the conversion.
            big = arr > np.iinfo(np.int64).max
            if big.any():
                idx = np.unravel_index(int(np.flatnonzero(big)[0]), arr.shape)
                raise ValueError(f"{_at(name, idx)} = {arr[idx]} overflows int64")
            arr = arr.astype(np.int64)
        t = torch.as_tensor(arr)
    if t.is_complex():
        raise TypeError(f"{name}: expected real numbers, got dtype {t.dtype}")
    if dtype.is_floating_point:
        out = t.to(dtype)
        if t.is_floating_point() and torch.finfo(t.dtype).max > torch.finfo(dtype).max:
            # A finite float64 beyond float32's range would otherwise become inf here and
            # be reported as "not finite", a value the caller never passed.
            if bool(torch.isinf(out).any()):
                over = torch.isinf(out) & torch.isfinite(t)
                if bool(over.any()):
                    idx = _first_index(over)
                    raise ValueError(
                        f"{_at(name, idx)} = {float(t[idx]):g} overflows {_dtype_name(dtype)}"
                    )
        return out
    if dtype == torch.bool:  # a mask: booleans, or numbers that are all 0 or 1
        if t.dtype != torch.bool and not bool(((t == 0) | (t == 1)).all()):
            raise ValueError(f"{name}: expected a boolean mask (or 0/1 values)")
        return t.to(torch.bool)
    if t.dtype == torch.bool:
        raise TypeError(f"{name}: expected integer indices, got dtype bool")
    if t.is_floating_point():
        # Indices stored as floats are accepted when they are whole numbers; a cast would
        # silently truncate 1.7 to 1 and turn inf or 1e30 into an arbitrary integer.
        bad = ~torch.isfinite(t) | (t != t.round()) | (t.abs() >= 2.0**63)
        if bool(bad.any()):
            idx = _first_index(bad)
            raise ValueError(f"{_at(name, idx)} = {float(t[idx])!r} is not an integer index")
    return t.to(dtype)


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


def _at(name: str, idx: tuple[int, ...]) -> str:
    """``name[i, j]`` for an element of an array (``name`` alone for a 0-d one)."""
    return f"{name}{[int(i) for i in idx]}" if idx else name


def _first_index(mask: torch.Tensor, row0: int = 0) -> tuple[int, ...]:
    """The first index (in row-major order) where ``mask`` is true.

    ``row0``: the first row of the block ``mask`` was computed on (added to index 0).
    """
    flat = int(torch.nonzero(mask.reshape(-1))[0, 0])
    idx = [int(i) for i in np.unravel_index(flat, tuple(mask.shape))]
    if idx:
        idx[0] += row0
    return tuple(idx)


def _row_blocks(*ts: torch.Tensor) -> Iterator[tuple[int, tuple[torch.Tensor, ...]]]:
    """``(first row, (t[rows] for t in ts))`` over dim 0, about ``CHECK_BLOCK`` entries each.

    The tensors share their leading dimension; a 0-d or 1-d tensor is one block (its checks
    reduce over its last dimension).
    """
    t = ts[0]
    if t.ndim < 2 or t.shape[0] == 0:
        yield 0, ts
        return
    step = max(1, CHECK_BLOCK // max(1, t[0].numel()))
    for lo in range(0, t.shape[0], step):
        yield lo, tuple(x[lo : lo + step] for x in ts)


def _first_where(test: Callable[..., torch.Tensor], *ts: torch.Tensor) -> tuple[int, ...] | None:
    """The first index (row-major) where the elementwise ``test(*blocks)`` holds, or None.

    Evaluated block by block over the rows of ``ts`` (``_row_blocks``), so that its masks
    cost ``CHECK_BLOCK`` bytes, not the tensors' size.
    """
    for lo, blocks in _row_blocks(*ts):
        mask = test(*blocks)
        if bool(mask.any()):
            return _first_index(mask, lo)
    return None


def check_distributions(p: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` unless every ``p[..., :]`` row is a probability distribution.

    The message names ``name``, the first offending entry (negative, NaN or inf) or the
    first row whose sum is off 1 by more than ``PROB_TOL``.
    """
    idx = _first_where(lambda b: ~torch.isfinite(b) | (b < 0), p)
    if idx is not None:
        raise ValueError(f"{_at(name, idx)} = {float(p[idx])} is negative or not finite")

    def off_one(block: torch.Tensor) -> torch.Tensor:
        # float64 sums without a float64 copy
        return (block.sum(-1, dtype=torch.float64) - 1.0).abs_() > PROB_TOL

    idx = _first_where(off_one, p)
    if idx is not None:
        total = float(p[idx].sum(dtype=torch.float64))
        raise ValueError(
            f"{_at(name, idx)} sums to {total:.6g}, expected 1 (tolerance {PROB_TOL:g})"
        )


def _discount(value: Any) -> float:
    """``gamma`` as a float in ``[0, 1)``: a real number, or an array holding exactly one."""
    if isinstance(value, np.ndarray | torch.Tensor):
        if int(np.prod(value.shape)) != 1:
            raise ValueError(
                f"gamma: expected a value in [0, 1), got an array of shape {tuple(value.shape)}"
            )
        value = value.reshape(-1)[0].item()
    # bool and str convert to float, but neither is a discount factor someone meant.
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise TypeError(f"gamma: expected a value in [0, 1), got {value!r}")
    return fraction(value, "gamma", "value")


@dataclass(frozen=True, eq=False)
class TabularMDP:
    """A sparse tabular MDP with state features (validated, immutable).

    Attributes:
        successors: int64 ``[S, A, K]``, row indices into ``features`` in ``[0, N)``
            (given as ``[S, A]``: deterministic, K = 1, and ``probs`` then ``[S, A]`` or
            ``[S, A, 1]``). Zero-probability padding that points past the S modelled
            states is stored as row 0 (it carries no weight), so gathers over ``[S]``
            values stay in range.
        probs: float32 ``[S, A, K]``, ``P(successors[s, a, k] | s, a)``; each ``[s, a]`` row
            sums to 1 (padding entries have probability 0).
        features: float32 ``[N, d]`` with ``N >= S``: row ``i`` describes state ``i``
            (given as ``[N]``: one feature, ``[N, 1]``).
        gamma: discount factor in ``[0, 1)``.
        terminal: bool ``[S]`` or None (no terminal states): arriving in a terminal state
            ends the episode, so nothing is received after it, ``V = 0`` there and
            ``f = r`` (``vrirl.equations``' module docstring has the equations). A
            terminal state's own transitions are kept (they are never followed); None and
            a mask of all False give the same results, bit for bit.

    The constructor accepts numpy arrays or tensors and raises ``ValueError`` naming the
    problem and the first offending index.
    """

    successors: torch.Tensor
    probs: torch.Tensor
    features: torch.Tensor
    gamma: float
    terminal: torch.Tensor | None = None
    _is_full: bool = field(init=False, repr=False, default=False)

    def __post_init__(self) -> None:
        succ = as_tensor(self.successors, torch.int64, "successors")
        probs = as_tensor(self.probs, torch.float32, "probs")
        feats = as_tensor(self.features, torch.float32, "features")
        if feats.ndim == 1:
            feats = feats[:, None]
        shorthand = succ.ndim == 2  # deterministic [S, A]
        if shorthand:
            succ = succ[..., None]
        if probs.ndim == 2:
            probs = probs[..., None]
        if succ.ndim != 3:
            raise ValueError(f"successors: expected shape [S, A, K], got {tuple(succ.shape)}")
        if probs.shape != succ.shape:
            read = " (successors [S, A], read as K = 1)" if shorthand else ""
            raise ValueError(
                f"probs: expected the shape of successors {tuple(succ.shape)}{read}, "
                f"got {tuple(probs.shape)}"
            )
        if feats.ndim != 2:
            raise ValueError(f"features: expected shape [N, d], got {tuple(feats.shape)}")
        n_states, n_rows = succ.shape[0], feats.shape[0]
        if n_states == 0 or succ.shape[1] == 0 or succ.shape[2] == 0:
            raise ValueError(f"successors: empty shape {tuple(succ.shape)}")
        if feats.shape[1] == 0:
            raise ValueError(
                f"features: expected at least one column, got shape {tuple(feats.shape)}"
            )
        if n_rows < n_states:
            raise ValueError(
                f"features: need at least S={n_states} rows (one per modelled state), got {n_rows}"
            )
        idx = _first_where(lambda b: (b < 0) | (b >= n_rows), succ)
        if idx is not None:
            raise ValueError(
                f"successors{list(idx)} = {int(succ[idx])} is outside [0, {n_rows}) "
                "(the rows of features)"
            )
        check_distributions(probs, "probs")
        bad = ~torch.isfinite(feats)
        if bool(bad.any()):
            idx = _first_index(bad)
            raise ValueError(f"features{list(idx)} = {float(feats[idx])} is not finite")
        gamma = _discount(self.gamma)
        terminal = terminal_mask(self.terminal, n_states, succ.device)

        # Zero-probability padding may point at any row; it is redirected to row 0 once,
        # here, so that every gather over the S modelled states of a full model stays in
        # range (eq. 6 reads nothing there: its weight is 0). A copy only when needed.
        def stray(s: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
            return (p <= 0) & (s >= n_states)

        if _first_where(stray, succ, probs) is not None:
            succ = succ.clone()
            for _, (s_block, p_block) in _row_blocks(succ, probs):
                s_block.masked_fill_(stray(s_block, p_block), 0)
        object.__setattr__(self, "successors", succ.contiguous())
        object.__setattr__(self, "probs", probs.contiguous())
        object.__setattr__(self, "features", feats.contiguous())
        object.__setattr__(self, "gamma", gamma)
        object.__setattr__(self, "terminal", terminal)
        # A successor with zero probability may point anywhere; only reachable rows count.
        # (Elementwise masks, not succ[probs > 0], whose int64 indices cost 24 bytes an entry.)
        full = _first_where(lambda s, p: (s >= n_states) & (p > 0), succ, probs) is None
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
            terminal=None if self.terminal is None else self.terminal.to(device),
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
    def from_dense(
        cls, transitions: Any, features: Any, gamma: float, terminal: Any = None
    ) -> TabularMDP:
        """Build from a dense ``[S, A, S]`` array ``P(s' | s, a)`` (small problems only).

        ``terminal``: bool ``[S]`` or None, as the constructor's.

        K is the largest number of nonzero successors of any (s, a); shorter rows are
        padded with successor 0 at probability 0. Errors name ``transitions[s, a, s']``
        (or the row ``transitions[s, a]``), the array the caller passed.
        """
        p = as_tensor(transitions, torch.float64, "transitions")
        if p.ndim != 3 or p.shape[0] != p.shape[2]:
            raise ValueError(f"transitions: expected shape [S, A, S], got {tuple(p.shape)}")
        if p.numel() == 0:
            raise ValueError(f"transitions: empty shape {tuple(p.shape)}")
        # Checked here, not by the constructor: its messages would name the compressed
        # successor slots, which the caller never saw.
        check_distributions(p, "transitions")
        nnz = (p != 0).sum(-1)
        k = max(int(nnz.max()), 1)
        # Sort each row's probabilities descending: the nonzeros come first.
        vals, idx = torch.sort(p, dim=-1, descending=True, stable=True)
        succ = idx[..., :k].clone()
        probs = vals[..., :k].clone()
        succ[probs == 0] = 0
        return cls(successors=succ, probs=probs, features=features, gamma=gamma, terminal=terminal)

    @classmethod
    def from_scipy(
        cls, transitions: Sequence[Any], features: Any, gamma: float, terminal: Any = None
    ) -> TabularMDP:
        """Build from one scipy.sparse ``[S, S]`` matrix per action, ``P_a[s, s']``.

        The matrices are copied, never modified. Errors name ``transitions[a]`` and the
        entry ``[s, s']`` or row ``s`` at fault. ``terminal``: bool ``[S]`` or None, as
        the constructor's.
        """
        import scipy.sparse as sp  # an optional converter: 0.15 s of import for every user

        if sp.issparse(transitions) or isinstance(transitions, str | bytes):
            raise TypeError(
                "transitions: expected a sequence of sparse [S, S] matrices (one per action), "
                f"got a single {type(transitions).__name__}"
            )
        try:
            items = list(transitions)
        except TypeError:
            raise TypeError(
                "transitions: expected a sequence of sparse [S, S] matrices (one per action), "
                f"got {type(transitions).__name__}"
            ) from None
        if not items:
            raise ValueError("transitions: expected one sparse matrix per action, got none")
        mats = [_csr(sp, m, f"transitions[{a}]") for a, m in enumerate(items)]
        n_states = mats[0].shape[0]
        for a, m in enumerate(mats):
            if m.shape != (n_states, n_states):
                raise ValueError(
                    f"transitions[{a}]: expected shape ({n_states}, {n_states}), got {m.shape}"
                )
            if n_states == 0:
                raise ValueError(f"transitions[{a}]: empty shape {m.shape}")
            _check_sparse_rows(m, f"transitions[{a}]")
        k = max(max(int(np.diff(m.indptr).max(initial=0)) for m in mats), 1)
        succ = np.zeros((n_states, len(mats), k), dtype=np.int64)
        probs = np.zeros((n_states, len(mats), k), dtype=np.float64)
        for a, m in enumerate(mats):
            counts = np.diff(m.indptr)
            rows = np.repeat(np.arange(n_states), counts)
            slot = np.arange(m.nnz) - np.repeat(m.indptr[:-1], counts)
            succ[rows, a, slot] = m.indices
            probs[rows, a, slot] = m.data
        return cls(successors=succ, probs=probs, features=features, gamma=gamma, terminal=terminal)

    def to_dense(self) -> torch.Tensor:
        """The dense float64 ``[S, A, N]`` transition array — for tests on tiny MDPs only."""
        dense = torch.zeros(self.n_states, self.n_actions, self.n_rows, dtype=torch.float64)
        dense.scatter_add_(-1, self.successors.cpu(), self.probs.cpu().double())
        return dense

    def probability(self, states: Any, actions: Any, next_states: Any) -> torch.Tensor:
        """``P(s' | s, a)`` of each move: int ``states``, ``actions``, ``next_states [T]``
        -> float32 ``[T]``, the sum of ``probs[s, a, k]`` over the slots ``k`` whose
        successor is ``s'`` (a successor may fill several slots). Raises ``ValueError``
        for lengths that differ or an index out of range (``index_tensor``)."""
        s, a, s_next = (
            index_tensor(x, n, name, size).to(self.device)
            for x, n, name, size in (
                (states, self.n_states, "states", "S"),
                (actions, self.n_actions, "actions", "A"),
                (next_states, self.n_rows, "next_states", "N"),
            )
        )
        if not (s.shape == a.shape == s_next.shape):
            raise ValueError(
                f"states, actions, next_states: expected equal lengths, got {len(s)}, "
                f"{len(a)}, {len(s_next)}"
            )
        hit = self.successors[s, a] == s_next[:, None]
        return (self.probs[s, a] * hit).sum(-1)

    def arrays(self) -> dict[str, Any]:
        """The constructor's arguments as CPU tensors and a float (``terminal`` only when
        the model has a mask): ``TabularMDP(**mdp.arrays())`` rebuilds it."""
        out: dict[str, Any] = {
            "successors": self.successors.cpu(),
            "probs": self.probs.cpu(),
            "features": self.features.cpu(),
            "gamma": self.gamma,
        }
        if self.terminal is not None:
            out["terminal"] = self.terminal.cpu()
        return out

    def to_npz(self, path: str) -> None:
        """Save the arrays as an ``.npz`` file readable by ``vrirl fit --mdp`` (with a
        ``terminal`` array when the model has a mask)."""
        arrays = {k: v.numpy() for k, v in self.arrays().items() if k != "gamma"}
        np.savez(path, **arrays, gamma=np.float64(self.gamma))


def terminal_mask(value: Any, n_states: int, device: torch.device) -> torch.Tensor | None:
    """The ``terminal`` mask as a contiguous bool ``[S]`` tensor on ``device`` (or None).

    ``ValueError`` names ``terminal`` where its shape is not ``[S]``.
    """
    if value is None:
        return None
    mask = as_tensor(value, torch.bool, "terminal")
    if tuple(mask.shape) != (n_states,):
        raise ValueError(f"terminal: expected shape [S={n_states}], got {tuple(mask.shape)}")
    return mask.to(device).contiguous()


def _csr(sp: Any, m: Any, name: str) -> Any:
    """A float64 CSR copy of one action's matrix, duplicates summed and zeros removed.

    A copy, because ``sum_duplicates`` and ``eliminate_zeros`` work in place and would
    otherwise rewrite the caller's matrix (a CSR input shares its arrays with the result).
    """
    try:
        # scipy reads a 1-D array as one row; that is never one action's [S, S] matrix.
        if not sp.issparse(m) and np.ndim(m) != 2:
            raise ValueError(f"got {np.ndim(m)} dimensions")
        out = sp.csr_matrix(m, copy=True)
    except (TypeError, ValueError) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise TypeError(f"{name}: expected a 2-D sparse matrix or array ({reason})") from None
    if out.dtype.kind not in "biuf":
        raise TypeError(f"{name}: expected real probabilities, got dtype {out.dtype}")
    out = out.astype(np.float64, copy=False)
    out.sum_duplicates()
    out.eliminate_zeros()
    out.sort_indices()
    return out


def _check_sparse_rows(m: Any, name: str) -> None:
    """Raise ``ValueError`` naming ``name[s, s']`` or row ``s`` unless every row of the CSR
    matrix ``m`` is a probability distribution (entries finite and >= 0, sum 1)."""
    bad = ~np.isfinite(m.data) | (m.data < 0)
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        row = int(np.searchsorted(m.indptr, j, side="right")) - 1
        raise ValueError(
            f"{name}[{row}, {int(m.indices[j])}] = {float(m.data[j])} is negative or not finite"
        )
    sums = np.asarray(m.sum(axis=1), dtype=np.float64).reshape(-1)
    bad = np.abs(sums - 1.0) > PROB_TOL
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{name} row {row} sums to {float(sums[row]):.6g}, expected 1 (tolerance {PROB_TOL:g})"
        )


@runtime_checkable
class ContinuousModel(Protocol):
    """A known continuous-state transition model.

    ``step(x)`` maps state vectors ``x`` float ``[B, d]`` to successor vectors
    ``[B, A, K, d]`` and their probabilities ``[B, A, K]`` (K = 1 for deterministic
    physics).

    Optional members: ``feature_mean``/``feature_std`` (``[d]``, f's input
    standardisation; ``vrirl.transitions``), ``to(device)`` (a copy on the device),
    ``max_memory_mb`` and ``n_successors`` (the chunk plan's bound and K, read by
    ``vrirl.dynamics.memory_plan``; undeclared, K is read off the step at the first frame
    planned for). A model that is also ``AffineDynamics`` gets the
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
