"""The seed paper's N-dimensional object grid.

Objects sit at random cells with random weights ``w`` in [-1, 1]; each emits
``w exp(-distance / decay)`` (Euclidean distance in cells) and the true reward of a cell
is the sum. The features of a cell are its distances to the objects, so the reward is a
nonlinear function of the features.
"""

from __future__ import annotations

import itertools
from functools import cached_property

import numpy as np
import torch

from vrirl.checks import (
    as_integer,
    fraction,
    nonnegative_float,
    positive_float,
    positive_int,
    seed_number,
)
from vrirl.demos import PAD
from vrirl.mdp import TabularMDP
from vrirl.solvers import value_iteration

__all__ = [
    "ObjectGrid",
    "boltzmann_demos",
    "cell_coords",
    "draw_objects",
    "emission_reward",
    "grid_moves",
    "move_successors",
    "object_distances",
    "with_slip",
]


def grid_moves(dims: int) -> np.ndarray:
    """The actions ``{-1, 0, +1} ** dims`` as int64 moves ``[3 ** dims, dims]``."""
    return np.array(list(itertools.product((-1, 0, 1), repeat=dims)), dtype=np.int64)


def cell_coords(states: np.ndarray, size: int, dims: int) -> np.ndarray:
    """C-order coordinates int64 ``[B, dims]`` of state indices ``[B]``."""
    return np.stack(np.unravel_index(states, (size,) * dims), axis=1).astype(np.int64)


def draw_objects(seed: int, n_states: int, n_objects: int) -> tuple[np.ndarray, np.ndarray]:
    """The objects' cells (state indices ``[n_objects]``) and weights in [-1, 1].

    One place for the draws, so every builder of the same grid places the same objects.
    """
    rng = np.random.default_rng(seed_number(seed))
    cells = rng.choice(n_states, size=n_objects, replace=n_objects > n_states)
    return cells, rng.uniform(-1.0, 1.0, size=n_objects)


def object_distances(
    coords: np.ndarray, object_cells: np.ndarray, block: int = 1 << 16
) -> np.ndarray:
    """Euclidean distances float64 ``[B, n_objects]`` from cells ``[B, dims]`` to objects.

    Computed ``block`` cells at a time, so the ``[block, n_objects, dims]`` temporary stays
    small for any grid.
    """
    out = np.empty((coords.shape[0], object_cells.shape[0]), dtype=np.float64)
    objects = object_cells.astype(np.float64)
    for start in range(0, coords.shape[0], block):
        diff = coords[start : start + block, None, :].astype(np.float64) - objects[None]
        out[start : start + block] = np.sqrt((diff**2).sum(-1))
    return out


def emission_reward(distances: np.ndarray, weights: np.ndarray, decay: float) -> np.ndarray:
    """The true reward ``sum_o w_o exp(-distance_o / decay)`` ``[B]`` from distances ``[B, O]``."""
    return (weights * np.exp(-distances / decay)).sum(-1)


def move_successors(coords: np.ndarray, moves: np.ndarray, size: int) -> np.ndarray:
    """The cell each move reaches, clipped at the walls: int64 state indices ``[B, A]``."""
    strides = size ** np.arange(coords.shape[1] - 1, -1, -1)
    succ = np.empty((coords.shape[0], moves.shape[0]), dtype=np.int64)
    # One action at a time keeps the temporary at [B, dims].
    for a, move in enumerate(moves):
        succ[:, a] = np.clip(coords + move, 0, size - 1) @ strides
    return succ


def with_slip(succ: np.ndarray, stay: np.ndarray, slip: float) -> tuple[np.ndarray, np.ndarray]:
    """Successors ``[B, A, K]`` and probabilities: the move, and with ``slip > 0`` also
    staying at ``stay [B]`` with probability ``slip`` (K = 2); K = 1 otherwise."""
    if slip > 0:
        stay_b = np.broadcast_to(stay[:, None], succ.shape)
        successors = np.stack([succ, stay_b], axis=-1)
        probs = np.empty(successors.shape, dtype=np.float32)
        probs[..., 0], probs[..., 1] = 1.0 - slip, slip
        return successors, probs
    return succ[..., None], np.ones((*succ.shape, 1), np.float32)


class ObjectGrid:
    """An N-dimensional grid world with reward-emitting objects.

    Args:
        dims: number of dimensions (>= 1).
        size: cells per dimension (>= 2); S = size ** dims.
        n_objects: number of objects (>= 1).
        slip: probability that the agent stays where it is instead of moving (K = 2 when
            positive, else K = 1).
        decay: length scale of each object's emission, in cells.
        gamma: discount factor in [0, 1).
        seed: seeds object cells and weights.

    Actions are ``{-1, 0, +1} ** dims`` (81 for 4 dims), moves clipped at the walls.
    Attributes: ``mdp`` (TabularMDP), ``reward`` float64 ``[S]`` (true), ``q`` float64
    ``[S, A]`` (true Q*, by value iteration), ``coords`` int ``[S, dims]``,
    ``object_cells`` int ``[n_objects, dims]``, ``weights`` ``[n_objects]``.
    """

    def __init__(
        self,
        dims: int = 4,
        size: int = 10,
        n_objects: int = 8,
        slip: float = 0.0,
        decay: float = 2.0,
        gamma: float = 0.9,
        seed: int = 0,
    ) -> None:
        for name, value, low in (("dims", dims, 1), ("size", size, 2), ("n_objects", n_objects, 1)):
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
                raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
        slip = fraction(slip, "slip", "probability")
        decay = positive_float(decay, "decay", "length")
        self.dims, self.size, self.n_objects = int(dims), int(size), int(n_objects)
        gamma = fraction(gamma, "gamma", "value")
        self.slip, self.decay, self.gamma, self.seed = slip, decay, gamma, seed
        n_states = self.size**self.dims
        # Coordinates in C order, so state = ravel_multi_index(coords).
        self.coords = cell_coords(np.arange(n_states), self.size, self.dims)
        self.moves = grid_moves(self.dims)
        cells, self.weights = draw_objects(seed, n_states, self.n_objects)
        self.object_cells = self.coords[cells]
        self.distances = object_distances(self.coords, self.object_cells)  # [S, n_objects]
        self._reward = emission_reward(self.distances, self.weights, self.decay)
        succ = move_successors(self.coords, self.moves, self.size)
        successors, probs = with_slip(succ, np.arange(n_states), self.slip)
        self._mdp = TabularMDP(successors, probs, self.distances.astype(np.float32), self.gamma)

    @property
    def mdp(self) -> TabularMDP:
        """The grid as a ``TabularMDP`` (features = distances to the objects)."""
        return self._mdp

    @property
    def reward(self) -> torch.Tensor:
        """True reward ``[S]`` (float64)."""
        return torch.from_numpy(self._reward)

    @cached_property
    def _solution(self) -> tuple[torch.Tensor, torch.Tensor]:
        return value_iteration(self._mdp, self.reward)

    @property
    def v(self) -> torch.Tensor:
        """True V* ``[S]`` (float64, hard-max value iteration)."""
        return self._solution[0]

    @property
    def q(self) -> torch.Tensor:
        """True Q* ``[S, A]`` (float64, hard-max value iteration)."""
        return self._solution[1]

    def sample_demos(
        self, n_trajectories: int, length: int, beta: float, seed: int = 0
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample Boltzmann demonstrations of the true Q* (eq. 9 at inverse temperature beta).

        Starts are uniform over cells. Returns ``(states [n, length+1], actions [n,
        length])`` int64 tensors; vectorised over trajectories (``boltzmann_demos``).
        """
        return boltzmann_demos(self._mdp, self.q, n_trajectories, length, beta, seed)

    def intention_rewards(self, k: int) -> torch.Tensor:
        """The rewards of ``k`` intentions, each emitted by its own object set: float64
        ``[k, S]``, row j from the objects ``j * n, ..., (j + 1) * n - 1`` with
        ``n = n_objects // k`` (the features stay the distances to all objects)."""
        count = as_integer(k)
        if count is None or not 1 <= count <= self.n_objects:
            raise ValueError(f"k: expected an integer in [1, {self.n_objects}], got {k!r}")
        k = count
        n = self.n_objects // k
        rows = [
            emission_reward(
                self.distances[:, j * n : (j + 1) * n],
                self.weights[j * n : (j + 1) * n],
                self.decay,
            )
            for j in range(k)
        ]
        return torch.from_numpy(np.stack(rows))


def boltzmann_demos(
    mdp: TabularMDP, q: torch.Tensor, n_trajectories: int, length: int, beta: float, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample trajectories of the Boltzmann policy ``softmax_a(beta q)`` (eq. 9) on ``mdp``.

    ``q [S, A]`` (float64 true Q*). Returns ``(states [n, length+1], actions [n,
    length])`` int64 tensors; vectorised over trajectories. Starts are uniform over the
    states, the terminal ones excepted: on an ``mdp`` with terminal states an episode ends
    on arriving in one, and after its last state its entries are ``vrirl.demos.PAD`` (-1),
    the padding ``as_pairs`` reads as a shorter trajectory.
    """
    n_trajectories = positive_int(n_trajectories, "n_trajectories")
    length = positive_int(length, "length")
    beta = nonnegative_float(beta, "beta")
    gen = torch.Generator().manual_seed(seed_number(seed))
    # Inverse-CDF sampling on the cumulative policy: one searchsorted per step is far
    # cheaper than torch.multinomial over [n, A] rows.
    cdf = torch.softmax(beta * q, dim=-1).cumsum(-1)  # float64 [S, A]
    cdf[:, -1] = 1.0  # guard against round-off below the last draw
    n_states = mdp.n_states
    states = torch.empty(n_trajectories, length + 1, dtype=torch.int64)
    actions = torch.empty(n_trajectories, length, dtype=torch.int64)
    terminal = None if mdp.terminal is None or not mdp.terminal.any() else mdp.terminal.cpu()
    if terminal is None:
        states[:, 0] = torch.randint(n_states, (n_trajectories,), generator=gen)
    else:  # an episode that starts in a terminal state has already ended
        live = torch.nonzero(~terminal).squeeze(1)
        if not live.numel():
            raise ValueError("mdp: every state is terminal (no episode can start)")
        states[:, 0] = live[torch.randint(live.numel(), (n_trajectories,), generator=gen)]
    for t in range(length):
        s = states[:, t]
        ended = None if terminal is None else (s == PAD) | terminal[s.clamp(min=0)]
        if ended is not None:
            s = s.masked_fill(ended, 0)  # drawn for, then padded: the draws stay aligned
        u = torch.rand(n_trajectories, 1, generator=gen, dtype=torch.float64)
        a = _inverse_cdf(cdf, s, u[:, 0]).clamp_(max=cdf.shape[1] - 1)
        actions[:, t] = a
        succ = mdp.successors[s, a]  # [n, K]
        if succ.shape[1] == 1:
            states[:, t + 1] = succ[:, 0]
        else:
            k = torch.multinomial(mdp.probs[s, a].double(), 1, generator=gen).squeeze(1)
            states[:, t + 1] = succ.gather(1, k[:, None]).squeeze(1)
        if ended is not None:
            actions[ended, t] = PAD
            states[ended, t + 1] = PAD
    return states, actions


def _inverse_cdf(cdf: torch.Tensor, s: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``searchsorted(cdf[s_i], u_i, right=True)`` for each draw: ``cdf [S, A]``, ``s`` int
    ``[n]``, ``u [n]`` -> int ``[n]``.

    The draws are grouped by state into a padded ``[S, width]`` table searched against
    ``cdf`` itself, so no ``[n, A]`` copy of the CDF rows is made (about 2.5x faster on the
    paper's grid); the comparisons are the same, so are the actions. Where that table
    would be the larger, the rows are gathered as before.
    """
    n, (n_states, n_actions) = s.shape[0], cdf.shape
    counts = torch.bincount(s, minlength=n_states)
    width = int(counts.max()) if n else 0
    if n_states * width > n * n_actions:
        return torch.searchsorted(cdf.index_select(0, s), u[:, None], right=True).squeeze(1)
    order = torch.argsort(s, stable=True)
    by_state = s[order]
    col = torch.arange(n) - (torch.cumsum(counts, 0) - counts)[by_state]  # rank within state
    table = torch.full((n_states, width), 2.0, dtype=cdf.dtype)  # padding above every CDF
    table[by_state, col] = u[order].to(cdf.dtype)
    found = torch.searchsorted(cdf, table, right=True)
    out = torch.empty(n, dtype=torch.int64)
    out[order] = found[by_state, col]
    return out
