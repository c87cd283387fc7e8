"""One rank's part of the seed's object grid, built without ever building the whole.

``object_grid_shard`` builds the states of a contiguous split and the feature rows their
successors reach, block by block, so S grows with the number of ranks (``torchrun``).
``object_grid_demos`` draws the Boltzmann demonstrations of the true Q* from the true VR
function ``f* = r + gamma V*`` alone (eq. 6 on the fly), so no ``[S, A]`` table exists.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from vrirl.checks import positive_int, seed_number
from vrirl.envs.grid import (
    cell_coords,
    draw_objects,
    emission_reward,
    grid_moves,
    move_successors,
    object_distances,
    with_slip,
)
from vrirl.equations import expect
from vrirl.mdp import TabularMDP
from vrirl.parallel import TabularShard, blocks, shard_bounds

__all__ = ["GridShard", "object_grid_demos", "object_grid_shard"]


@dataclass
class GridShard:
    """One rank's part of an ``ObjectGrid``: a partial MDP, its shard, its true reward.

    ``mdp`` models this rank's states (rows ``0..S_own-1``) and carries the feature rows
    their successors reach (the halo) after them; ``reward`` is the true reward ``[S_own]``
    (float64) of the own states.
    """

    mdp: TabularMDP
    shard: TabularShard
    reward: torch.Tensor


def object_grid_shard(
    dims: int = 4,
    size: int = 10,
    n_objects: int = 8,
    slip: float = 0.0,
    decay: float = 2.0,
    gamma: float = 0.9,
    seed: int = 0,
    rank: int = 0,
    world_size: int = 1,
    block: int = 1 << 16,
) -> GridShard:
    """Rank ``rank``'s part of ``ObjectGrid(dims, size, n_objects, slip, decay, gamma, seed)``.

    Only the states ``[lo, hi)`` of a contiguous split and the rows their successors reach
    are built, ``block`` states at a time (bounding the temporaries), so no array of the
    whole grid exists; with the same arguments the objects, features, successors and reward
    equal ``ObjectGrid``'s.
    Feature rows are owned by the rank that owns the state (``N == S``).
    """
    n_states = int(size) ** int(dims)
    bounds = shard_bounds(n_states, world_size)
    lo, hi = bounds[rank]
    n_own = hi - lo
    cells, weights = draw_objects(seed, n_states, n_objects)  # the same as ObjectGrid's
    objects = cell_coords(cells, size, dims)
    moves = grid_moves(dims)

    succ = np.empty((n_own, moves.shape[0]), dtype=np.int64)
    for b in blocks(n_own, block):
        c = cell_coords(np.arange(lo + b.start, lo + b.stop), size, dims)
        succ[b] = move_successors(c, moves, size)
    # The halo: the rows outside [lo, hi) that successors reach; for a C-order grid they
    # lie within one step of the slab, so a contiguous range on each side.
    g_min = int(succ.min(initial=lo)) if n_own else lo
    g_max = int(succ.max(initial=hi - 1)) if n_own else hi - 1
    below, above = np.arange(g_min, lo), np.arange(hi, g_max + 1)
    # Renumber in place, block by block: own rows j -> j - lo, then the halo below [lo, hi)
    # and the halo above it (two masks per block are the only temporaries).
    for b in blocks(n_own, block):
        s = succ[b]
        low, high = s < lo, s >= hi
        s -= lo
        s[low] += n_own + lo - g_min
        s[high] += below.size
    local_rows = np.concatenate([np.arange(lo, hi), below, above])
    feats = np.empty((local_rows.size, n_objects), dtype=np.float32)
    reward = np.empty(n_own, dtype=np.float64)
    for b in blocks(local_rows.size, block):
        d = object_distances(cell_coords(local_rows[b], size, dims), objects)
        feats[b] = d
        own = slice(b.start, min(b.stop, n_own))
        if own.start < own.stop:
            reward[own] = emission_reward(d[: own.stop - own.start], weights, decay)
    successors, probs = with_slip(succ, np.arange(n_own), slip)
    mdp = TabularMDP(successors, probs, feats, gamma)
    shard = TabularShard(
        states=(0, n_own),
        global_states=(lo, hi),
        n_states=n_states,
        rows=(0, n_own),
        row_counts=tuple(h - lo_ for lo_, h in bounds),
        local_rows=torch.from_numpy(local_rows),
        rank=rank,
        world_size=world_size,
    )
    return GridShard(mdp, shard, torch.from_numpy(reward))


def object_grid_demos(
    dims: int,
    size: int,
    slip: float,
    f_star: torch.Tensor,
    n_trajectories: int,
    length: int,
    beta: float,
    seed: int = 0,
    block: int = 1 << 16,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``boltzmann_demos`` on ``ObjectGrid(dims, size, ..., slip)`` from ``f* [S]`` alone.

    ``f_star`` float64 ``[S]`` is the true VR function ``r + gamma V*`` (eq. 5) of every
    state, e.g. all-gathered from ``vrirl.solvers.value_iteration_sharded``. Each step
    computes Q* (eq. 6) of the current states only, ``block`` at a time, from successors
    built on the fly, so memory is ``O(S + n length)`` where ``ObjectGrid.sample_demos``
    holds ``[S, A]`` tables. The generator is drawn in ``boltzmann_demos``' order, so with
    the same ``f*`` and seed the trajectories are the same. Returns ``(states [n,
    length+1], actions [n, length])`` int64.
    """
    n_trajectories = positive_int(n_trajectories, "n_trajectories")
    length = positive_int(length, "length")
    if not (np.isfinite(beta) and beta >= 0):
        raise ValueError(f"beta: expected a finite non-negative number, got {beta!r}")
    n_states = int(size) ** int(dims)
    if f_star.shape != (n_states,):
        raise ValueError(f"f_star: expected shape [S={n_states}], got {tuple(f_star.shape)}")
    moves = grid_moves(dims)
    n_act, n_slots = moves.shape[0], 2 if slip > 0 else 1  # with_slip's K
    gen = torch.Generator().manual_seed(seed_number(seed))
    n = n_trajectories
    states = torch.empty(n, length + 1, dtype=torch.int64)
    actions = torch.empty(n, length, dtype=torch.int64)
    nxt = torch.empty(n, n_slots, dtype=torch.int64)  # the taken action's successors
    nxt_p = torch.empty(n, n_slots, dtype=torch.float64)  # and their probabilities
    states[:, 0] = torch.randint(n_states, (n,), generator=gen)
    for t in range(length):
        s = states[:, t]
        u = torch.rand(n, 1, generator=gen, dtype=torch.float64)
        for b in blocks(n, block):
            s_b = s[b].numpy()
            succ_b = move_successors(cell_coords(s_b, size, dims), moves, size)
            succ, probs = (torch.from_numpy(x) for x in with_slip(succ_b, s_b, slip))
            # The Boltzmann policy's inverse CDF (eq. 9), as boltzmann_demos builds it.
            cdf = torch.softmax(beta * expect(f_star, succ, probs), dim=-1).cumsum(-1)
            cdf[:, -1] = 1.0
            a = torch.searchsorted(cdf, u[b], right=True).squeeze(1).clamp_(max=n_act - 1)
            actions[b, t] = a
            pick = a[:, None, None].expand(-1, 1, n_slots)
            nxt[b] = succ.gather(1, pick).squeeze(1)
            nxt_p[b] = probs.gather(1, pick).squeeze(1).double()
        if n_slots == 1:
            states[:, t + 1] = nxt[:, 0]
        else:
            k = torch.multinomial(nxt_p, 1, generator=gen).squeeze(1)
            states[:, t + 1] = nxt.gather(1, k[:, None]).squeeze(1)
    return states, actions
