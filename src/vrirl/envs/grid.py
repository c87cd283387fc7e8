"""The seed paper's N-dimensional object grid.

Objects sit at random cells with random weights ``w`` in [-1, 1]; each emits
``w exp(-distance / decay)`` (Euclidean distance in cells) and the true reward of a cell
is the sum. The features of a cell are its distances to the objects, so the reward is a
nonlinear function of the features.
"""

from __future__ import annotations

import itertools
import math
from functools import cached_property

import numpy as np
import torch

from vrirl.mdp import TabularMDP
from vrirl.solvers import value_iteration

__all__ = ["ObjectGrid"]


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
        if not (0.0 <= slip < 1.0):
            raise ValueError(f"slip: expected a probability in [0, 1), got {slip!r}")
        if not (math.isfinite(decay) and decay > 0):
            raise ValueError(f"decay: expected a finite positive length, got {decay!r}")
        self.dims, self.size, self.n_objects = int(dims), int(size), int(n_objects)
        self.slip, self.decay, self.gamma, self.seed = float(slip), float(decay), float(gamma), seed
        n_states = self.size**self.dims
        rng = np.random.default_rng(seed)
        # Coordinates in C order, so state = ravel_multi_index(coords).
        self.coords = np.stack(
            np.unravel_index(np.arange(n_states), (self.size,) * self.dims), axis=1
        ).astype(np.int64)
        self.moves = np.array(list(itertools.product((-1, 0, 1), repeat=self.dims)), dtype=np.int64)
        cells = rng.choice(n_states, size=self.n_objects, replace=self.n_objects > n_states)
        self.object_cells = self.coords[cells]
        self.weights = rng.uniform(-1.0, 1.0, size=self.n_objects)
        diff = self.coords[:, None, :] - self.object_cells[None, :, :]
        self.distances = np.sqrt((diff.astype(np.float64) ** 2).sum(-1))  # [S, n_objects]
        self._reward = (self.weights * np.exp(-self.distances / self.decay)).sum(-1)
        self._mdp = self._build_mdp()

    def _build_mdp(self) -> TabularMDP:
        strides = self.size ** np.arange(self.dims - 1, -1, -1)
        n_states, n_actions = self.coords.shape[0], self.moves.shape[0]
        succ = np.empty((n_states, n_actions), dtype=np.int64)
        # One action at a time keeps the temporary at [S, dims].
        for a, move in enumerate(self.moves):
            nxt = np.clip(self.coords + move, 0, self.size - 1)
            succ[:, a] = nxt @ strides
        if self.slip > 0:
            stay = np.broadcast_to(np.arange(n_states)[:, None], succ.shape)
            successors = np.stack([succ, stay], axis=-1)
            probs = np.empty(successors.shape, dtype=np.float32)
            probs[..., 0], probs[..., 1] = 1.0 - self.slip, self.slip
        else:
            successors, probs = succ[..., None], np.ones((n_states, n_actions, 1), np.float32)
        return TabularMDP(successors, probs, self.distances.astype(np.float32), self.gamma)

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
        length])`` int64 tensors; vectorised over trajectories.
        """
        if n_trajectories < 1 or length < 1:
            raise ValueError("n_trajectories and length must be positive")
        if not (math.isfinite(beta) and beta >= 0):
            raise ValueError(f"beta: expected a finite non-negative number, got {beta!r}")
        gen = torch.Generator().manual_seed(seed)
        # Inverse-CDF sampling on the cumulative policy: one searchsorted per step is far
        # cheaper than torch.multinomial over [n, A] rows.
        cdf = torch.softmax(beta * self.q, dim=-1).cumsum(-1)  # float64 [S, A]
        cdf[:, -1] = 1.0  # guard against round-off below the last draw
        mdp = self._mdp
        n_states = mdp.n_states
        states = torch.empty(n_trajectories, length + 1, dtype=torch.int64)
        actions = torch.empty(n_trajectories, length, dtype=torch.int64)
        states[:, 0] = torch.randint(n_states, (n_trajectories,), generator=gen)
        for t in range(length):
            s = states[:, t]
            u = torch.rand(n_trajectories, 1, generator=gen, dtype=torch.float64)
            a = torch.searchsorted(cdf.index_select(0, s), u, right=True).squeeze(1)
            a = a.clamp_(max=cdf.shape[1] - 1)
            actions[:, t] = a
            succ = mdp.successors[s, a]  # [n, K]
            if succ.shape[1] == 1:
                states[:, t + 1] = succ[:, 0]
            else:
                k = torch.multinomial(mdp.probs[s, a].double(), 1, generator=gen).squeeze(1)
                states[:, t + 1] = succ.gather(1, k[:, None]).squeeze(1)
        return states, actions
