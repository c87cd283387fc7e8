"""Demonstrations: turning (state, action) data into pairs, splits and counts."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vrirl.checks import fraction, seed_number

__all__ = [
    "PAD",
    "DemoMoves",
    "DemoPairs",
    "as_pairs",
    "check_entries",
    "demo_moves",
    "holdout_mask",
    "is_trajectory_list",
    "pair_counts",
    "split_holdout",
]


@dataclass(frozen=True)
class DemoPairs:
    """Flat demonstrated pairs: ``states [M]``, ``actions [M]``, ``group [M]``, and
    optionally ``weight [M]``.

    ``group`` is the trajectory (row) each pair came from, so that a hold-out split keeps
    whole trajectories apart; flat input gives one group per pair. ``weight`` (float32,
    None for all ones) weighs each pair in the likelihood: a mixture's M-step gives each
    trajectory's pairs its responsibility under one intention. ``n_groups``: how many
    trajectories the pairs were read from (``as_pairs``; a trajectory without pairs
    counts), None where unknown.
    """

    states: torch.Tensor
    actions: torch.Tensor
    group: torch.Tensor
    weight: torch.Tensor | None = None
    n_groups: int | None = None

    def __len__(self) -> int:
        return int(self.states.shape[0])

    @property
    def total(self) -> float:
        """The pairs' total weight: ``len(self)`` when unweighted (eq. 11's ``M``)."""
        return len(self) if self.weight is None else float(self.weight.sum())

    def take(self, mask: torch.Tensor) -> DemoPairs:
        """The pairs where ``mask [M]`` is true."""
        w = None if self.weight is None else self.weight[mask]
        return DemoPairs(self.states[mask], self.actions[mask], self.group[mask], w, self.n_groups)

    def to(self, device: torch.device | str) -> DemoPairs:
        """The pairs on ``device``."""
        w = None if self.weight is None else self.weight.to(device)
        moved = (self.states.to(device), self.actions.to(device), self.group.to(device))
        return DemoPairs(*moved, w, self.n_groups)

    def weighted(self, weights: Any) -> DemoPairs:
        """These pairs with each trajectory weighted: ``weights [G]`` finite and
        non-negative, one per group (trajectory, or pair for flat input), indexed by
        ``group``, multiplied into the pairs' own ``weight`` where they have one (a
        mixture's responsibilities on weighted demonstrations); ``ValueError`` naming
        ``weights`` otherwise."""
        if isinstance(weights, torch.Tensor):
            w = weights.detach().to("cpu", torch.float32).reshape(-1)
        else:
            try:
                w = torch.as_tensor(np.asarray(weights, dtype=np.float64), dtype=torch.float32)
            except (TypeError, ValueError):
                raise ValueError(f"weights: expected numbers, got {weights!r}") from None
            w = w.reshape(-1)
        # The count where as_pairs knew it; else at least one per group id seen.
        known = self.n_groups is not None
        n_groups = self.n_groups if known else (int(self.group.max()) + 1 if len(self) else 0)
        if w.numel() < n_groups or (known and w.numel() != n_groups):
            raise ValueError(f"weights: expected one per trajectory ({n_groups}), got {w.numel()}")
        if not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
            raise ValueError("weights: expected finite non-negative numbers")
        w = w.to(self.group.device).index_select(0, self.group)
        if self.weight is not None:
            w = w * self.weight.to(w.device)
        if not float(w.sum()) > 0:
            raise ValueError("weights: every demonstrated pair has weight 0")
        return DemoPairs(self.states, self.actions, self.group, w, self.n_groups)


def _int_array(x: Any, name: str) -> np.ndarray:
    """``x`` as int64 indices; ``ValueError`` naming ``name`` for anything that is not.

    Floats are accepted when every value is a whole number within int64 (a cast would
    truncate 1.7 to 1, and turn inf or 1e30 into an arbitrary integer).
    """
    if isinstance(x, torch.Tensor):
        if x.is_meta:  # shapes without data
            raise ValueError(f"{name}: a tensor on the 'meta' device holds no values")
        t = x.detach().cpu()
        # numpy has no bfloat16: floats go through float64, which holds them exactly.
        arr = (t.double() if t.is_floating_point() else t).numpy()
    else:
        try:
            arr = np.asarray(x)
        except ValueError:  # ragged nesting: numpy refuses an inhomogeneous shape
            raise ValueError(
                f"{name}: expected an array of integer indices, got sequences of different "
                "lengths (pass variable-length trajectories as a list of 1-D arrays, or padded "
                "with -1)"
            ) from None
    if arr.size == 0 and arr.dtype.kind in "biuf":
        return arr.astype(np.int64)  # no indices (an empty list is float64 to numpy)
    if arr.dtype.kind == "u" and arr.size and arr.max() > np.iinfo(np.int64).max:
        bad = np.flatnonzero(arr.reshape(-1) > np.iinfo(np.int64).max)
        raise ValueError(
            f"{name}: value {arr.reshape(-1)[bad[0]]} at flat index {int(bad[0])} overflows int64"
        )
    if arr.dtype.kind not in "iu":
        if arr.dtype.kind == "f" and arr.size and np.all(np.isfinite(arr)):
            if np.all(arr == np.round(arr)):
                # In float64: 2^63 overflows a float16 array's own dtype.
                big = np.flatnonzero(np.abs(arr.reshape(-1).astype(np.float64)) >= 2.0**63)
                if big.size:
                    raise ValueError(
                        f"{name}: value {arr.reshape(-1)[big[0]]:g} at flat index "
                        f"{int(big[0])} overflows int64"
                    )
                return arr.astype(np.int64)
        raise ValueError(f"{name}: expected integer indices, got dtype {arr.dtype}")
    return arr.astype(np.int64)


PAD = -1
"""The padding value after the end of a shorter trajectory in ``[n, L]`` arrays."""


def is_trajectory_list(x: Any) -> bool:
    """True for a list or tuple of per-trajectory 1-D arrays (not a flat list of indices)."""
    if not isinstance(x, list | tuple) or not x:
        return False
    return all(
        isinstance(t, np.ndarray | torch.Tensor | list | tuple) and np.ndim(t) == 1 for t in x
    )


def _per_trajectory(states: Any, actions: Any) -> bool:
    """Whether ``states`` is a list of per-trajectory arrays; but equal-length lists beside
    an array are an array written as lists (the same pairs either way)."""
    rectangular = is_trajectory_list(states) and len({len(t) for t in states}) == 1
    return is_trajectory_list(states) and not (
        rectangular and not isinstance(actions, list | tuple)
    )


def _from_trajectory_list(
    states: Any, actions: Any, n_states: int, n_actions: int, n_rows: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat pairs and their trajectory ids from per-trajectory arrays: ``states[i]`` of
    length ``L_i`` or ``L_i + 1`` with ``actions[i]`` of length ``L_i``, every entry in
    range (``check_entries``; a final state, the ``L_i + 1``-th, in ``[0, n_rows)``)."""
    if not is_trajectory_list(actions) or len(actions) != len(states):
        raise ValueError(
            f"actions: expected a list of {len(states)} per-trajectory arrays, like states"
        )
    s_parts, a_parts, g_parts = [], [], []
    for i, (s_i, a_i) in enumerate(zip(states, actions, strict=True)):
        # An empty list has dtype float64 in numpy: read it as no indices.
        s_i = _int_array(s_i, f"states[{i}]") if len(s_i) else np.zeros(0, np.int64)
        a_i = _int_array(a_i, f"actions[{i}]") if len(a_i) else np.zeros(0, np.int64)
        final = None
        if s_i.shape[0] == a_i.shape[0] + 1:
            final = np.arange(s_i.shape[0]) == a_i.shape[0]
        check_entries(s_i, n_states, f"states[{i}]", final=final, n_final=n_rows)
        check_entries(a_i, n_actions, f"actions[{i}]")
        if s_i.shape[0] == a_i.shape[0] + 1:
            s_i = s_i[:-1]
        elif s_i.shape[0] != a_i.shape[0]:
            raise ValueError(
                f"states[{i}] has {s_i.shape[0]} entries and actions[{i}] {a_i.shape[0]}: "
                "expected L + 1 states (or L) for L actions"
            )
        s_parts.append(s_i)
        a_parts.append(a_i)
        g_parts.append(np.full(a_i.shape[0], i, dtype=np.int64))
    return np.concatenate(s_parts), np.concatenate(a_parts), np.concatenate(g_parts)


def _unpad(s: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pairs of ``[n, L]`` arrays before each row's padding ``-1``, with row ids."""
    pad = a == PAD
    # A pair after the padding began shows as a padded step followed by a pair (the first
    # such step of a row is where its first late pair is); one pass, no running count.
    bad = np.argwhere(pad[:, :-1] & ~pad[:, 1:])
    if bad.size:
        i, t = int(bad[0][0]), int(bad[0][1]) + 1
        raise ValueError(
            f"actions[{i}, {t}] = {int(a[i, t])} follows the padding -1: padding goes "
            "after the end of a trajectory"
        )
    bad = np.argwhere(~pad & (s == PAD))
    if bad.size:
        i, t = (int(v) for v in bad[0])
        raise ValueError(
            f"states[{i}, {t}] is the padding -1 but actions[{i}, {t}] = {int(a[i, t])} is not"
        )
    rows = np.broadcast_to(np.arange(s.shape[0])[:, None], s.shape)
    keep = ~pad
    return s[keep], a[keep], rows[keep]


def check_entries(
    arr: Any,
    n: int,
    name: str,
    padded: bool = False,
    final: np.ndarray | None = None,
    n_final: int | None = None,
) -> None:
    """``ValueError`` at the first entry of ``arr`` outside ``[0, n)``, indexed as the
    caller gave it (``actions[3, 1]``, not its place among the pairs left after the
    padding), the padding ``-1`` of a padded ``[n, L]`` array excepted. Every entry
    counts: a trajectory's final state too, which no pair reads; the entries ``final``
    (bool, ``arr``'s shape) marks, trajectories' final states, are checked against
    ``[0, n_final)`` instead (a partial model's feature rows, where a trajectory may end
    without a transition of its own). ``arr``: an int array or tensor of any shape."""
    arr = arr.cpu().numpy() if isinstance(arr, torch.Tensor) else np.asarray(arr)
    limit: Any = n if final is None or n_final is None else np.where(final, n_final, n)
    bad = (arr < 0) | (arr >= limit)
    if padded:
        bad &= arr != PAD
    where = np.argwhere(bad)
    if where.size:
        idx = tuple(int(v) for v in where[0])
        at = "][".join(str(i) for i in idx) if name.endswith("]") else ", ".join(map(str, idx))
        bound = limit if isinstance(limit, int) else int(limit[idx])
        raise ValueError(f"{name}[{at}] = {int(arr[idx])} is outside [0, {bound})")


def as_pairs(
    states: Any, actions: Any, n_states: int, n_actions: int, n_rows: int | None = None
) -> DemoPairs:
    """Demonstrated pairs from equal-shape arrays or from trajectories.

    Args:
        states: int ``[M]`` or ``[n, L]`` (same shape as ``actions``), or trajectories
            ``[n, L+1]`` whose pairs are ``states[:, :-1]`` with ``actions``; in ``[n, L]``
            and ``[n, L+1]`` arrays, trajectories shorter than ``L`` end with ``-1``
            padding (in ``actions``, and in ``states`` from the same step or the one after).
            Or a list of per-trajectory int arrays, ``[L_i + 1]`` or ``[L_i]`` each, of
            any lengths.
        actions: int ``[M]`` or ``[n, L]``; or a list of ``[L_i]`` arrays with such states.
        n_states, n_actions: S and A, for range checks.
        n_rows: the range of a trajectory's final state, which no pair reads: a partial
            model's ``N`` feature rows (``TabularMDP.n_rows``), among which a trajectory
            can end in a state without transitions; None (default) is ``n_states``.

    Each trajectory (row, or list entry) is one group for the hold-out split.

    ``states`` may also be ``DemoPairs`` already (``actions`` None): they are range-checked
    and returned as they are.

    Raises ``ValueError`` naming the argument, the shape or the first bad index.
    """
    if isinstance(states, DemoPairs):
        if actions is not None:
            raise ValueError("actions: expected None when states are DemoPairs")
        if len(states) == 0:
            raise ValueError("states: no demonstrated pairs")
        check_entries(states.states, n_states, "states")
        check_entries(states.actions, n_actions, "actions")
        return states
    n_rows = n_states if n_rows is None else n_rows
    if _per_trajectory(states, actions):
        s, a, group = _from_trajectory_list(states, actions, n_states, n_actions, n_rows)
        n_groups = len(states)
    else:
        s = _int_array(states, "states")
        a = _int_array(actions, "actions")
        final = None
        if n_rows > n_states and s.ndim == 2 and a.ndim == 2 and s.shape[1] == a.shape[1] + 1:
            # Each row's final state: after its last action (before the padding).
            final = np.zeros(s.shape, dtype=bool)
            final[np.arange(s.shape[0]), (a != PAD).sum(axis=1)] = True
        check_entries(s, n_states, "states", padded=s.ndim == 2, final=final, n_final=n_rows)
        check_entries(a, n_actions, "actions", padded=a.ndim == 2)
        if s.shape == a.shape:
            pass
        elif (
            s.ndim == 2
            and a.ndim == 2
            and s.shape[0] == a.shape[0]
            and s.shape[1] == a.shape[1] + 1
        ):
            s = s[:, :-1]
        else:
            raise ValueError(
                f"states {s.shape} and actions {a.shape}: expected equal shapes, or "
                "trajectories states [n, L+1] with actions [n, L]"
            )
        if s.ndim not in (1, 2):
            raise ValueError(f"states: expected 1 or 2 dimensions, got shape {s.shape}")
        n_groups = s.shape[0]
        if s.ndim == 2:
            s, a, group = _unpad(s, a)
        else:
            group = np.arange(s.shape[0])
    if s.size == 0:
        raise ValueError("states: no demonstrated pairs")
    s, a = s.reshape(-1), a.reshape(-1)
    return DemoPairs(
        torch.from_numpy(np.ascontiguousarray(s)),
        torch.from_numpy(np.ascontiguousarray(a)),
        torch.from_numpy(np.ascontiguousarray(group, dtype=np.int64)),
        n_groups=int(n_groups),
    )


def holdout_mask(group: torch.Tensor, holdout: float, seed: int) -> torch.Tensor | None:
    """The one hold-out draw: which items are held out, whole groups (trajectories) at once.

    Args:
        group: int ``[M]``, the group (trajectory) of each item.
        holdout: fraction of the groups to hold out, in ``[0, 1)``.
        seed: seeds the draw (``numpy.random.default_rng``).

    Returns:
        bool ``[M]``, true for held-out items; None when ``holdout == 0`` or there is only
        one group. With ``holdout > 0`` and two or more groups at least one group is held
        out and at least one kept, so early stopping never switches itself off.
    """
    holdout = fraction(holdout, "holdout")
    group = group.cpu()
    # Trajectory ids are small non-negative integers: a count per id and a lookup table
    # find the same sorted ids and the same mask as unique and isin, without their sorts.
    dense = group.numel() > 0 and int(group.min()) >= 0 and int(group.max()) < 2 * group.numel()
    ids = torch.bincount(group).nonzero().squeeze(1) if dense else torch.unique(group)
    n_groups = int(ids.numel())
    if holdout == 0 or n_groups < 2:
        return None
    n_hold = min(max(round(holdout * n_groups), 1), n_groups - 1)
    rng = np.random.default_rng(seed_number(seed))
    held_ids = ids[torch.from_numpy(rng.choice(n_groups, size=n_hold, replace=False))]
    if not dense:
        return torch.isin(group, held_ids)
    held = torch.zeros(int(ids[-1]) + 1, dtype=torch.bool)
    held[held_ids] = True
    return held[group]


def split_holdout(
    pairs: DemoPairs, holdout: float, seed: int
) -> tuple[DemoPairs, DemoPairs | None]:
    """Split off a fraction ``holdout`` of the groups (trajectories) at random.

    Returns ``(train, held_out)``; ``held_out`` is None when ``holdout == 0`` or there is
    only one group (see ``holdout_mask``, the draw every fit uses).
    """
    mask = holdout_mask(pairs.group, holdout, seed)
    if mask is None:
        return pairs, None
    return pairs.take(~mask), pairs.take(mask)


def pair_counts(
    states: torch.Tensor,
    actions: torch.Tensor,
    n_states: int,
    n_actions: int,
    weight: torch.Tensor | None = None,
) -> tuple[torch.Tensor | None, torch.Tensor]:
    """Aggregate pairs into counts, so 10^6 pairs cost one gather per step.

    ``weight [M]`` (optional) counts each pair with its weight: eq. 11 on weighted counts
    is the weighted likelihood ``sum_m weight[m] log P(a_m | s_m)`` (a mixture's M-step).

    Returns ``(rows, counts)``: ``counts [B, A]`` float32 for the visited states ``rows
    [B]``, or ``rows = None`` and ``counts [S, A]`` when most states are visited (a full
    pass is then cheaper than an indexed one). A state whose pairs all weigh 0 counts as
    unvisited.
    """
    flat = torch.bincount(
        states * n_actions + actions,
        weights=None if weight is None else weight.double(),
        minlength=n_states * n_actions,
    )
    counts = flat.view(n_states, n_actions).float()
    visited = torch.nonzero(counts.sum(1) > 0).squeeze(1)
    if 2 * visited.numel() > n_states:
        return None, counts
    return visited, counts.index_select(0, visited)


@dataclass(frozen=True)
class DemoMoves:
    """Demonstrated moves ``states [T] --actions [T]--> next_states [T]``, each at step
    ``step [T]`` of trajectory ``trajectory [T]`` (int64 numpy arrays)."""

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    trajectory: np.ndarray
    step: np.ndarray


def demo_moves(states: Any, actions: Any) -> DemoMoves:
    """The moves the demonstrations show, where they say what followed a pair: the
    consecutive entries of a per-trajectory list or of an ``[n, L]`` or ``[n, L+1]``
    array (``-1`` padding ends a row). Flat ``[M]`` pairs and ``DemoPairs`` show none.
    Takes what ``as_pairs`` accepts (call that first: this checks nothing)."""
    rows: list[tuple[np.ndarray, np.ndarray]] = []
    if isinstance(states, DemoPairs):
        pass
    elif _per_trajectory(states, actions):
        rows = [
            (np.asarray(s_i, np.int64), np.asarray(a_i, np.int64))
            for s_i, a_i in zip(states, actions, strict=True)
        ]
    else:
        s, a = np.asarray(states, np.int64), np.asarray(actions, np.int64)
        if s.ndim == 2:
            rows = list(zip(s, a, strict=True))
    parts: list[tuple[np.ndarray, ...]] = []
    for i, (s_i, a_i) in enumerate(rows):
        n = min(len(a_i), len(s_i) - 1)  # the pairs with a state after them
        cur, act, nxt = s_i[:n], a_i[:n], s_i[1 : n + 1]
        steps = np.arange(n)
        keep = (cur != PAD) & (act != PAD) & (nxt != PAD)
        parts.append((cur[keep], act[keep], nxt[keep], np.full(int(keep.sum()), i), steps[keep]))
    if not parts:
        empty = np.zeros(0, np.int64)
        return DemoMoves(empty, empty, empty, empty, empty)
    return DemoMoves(
        *(np.concatenate(column).astype(np.int64) for column in zip(*parts, strict=True))
    )
