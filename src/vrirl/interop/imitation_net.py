"""The learned reward as an imitation ``RewardNet``, for imitation's reward wrappers
(``RewardVecEnvWrapper``, ``NormalizedRewardNet``, ...).

Needs imitation (``pip install "vrirl[imitation]"``); ``vrirl.interop.reward_net`` imports
it when called.
"""

from __future__ import annotations

from typing import Any

import torch

from vrirl.extras import require
from vrirl.mdp import as_tensor, index_tensor
from vrirl.vr import VRModel

reward_nets = require("imitation.rewards.reward_nets", "vrirl.interop.imitation_net")
spaces = require("gymnasium.spaces", "vrirl.interop.imitation_net")

__all__ = ["VRRewardNet"]


class VRRewardNet(reward_nets.RewardNet):
    """vrirl's reward, received on arrival, as ``forward(state, action, next_state, done)
    = r(next_state)``.

    The reward of a transition depends on the state it arrives in alone (eq. 8's
    ``r(s') = f(s') - gamma V*(s')``), also when ``done``: arriving in a terminal state
    pays its reward once.

    Args:
        reward: a tabular ``VRModel`` (its ``reward()``, recomputed at each call so that
            gradients reach its parameters) or a fixed reward table ``[S]``.
        observation_space: the environment's; None for ``Discrete(S)``.
        action_space: the environment's; None for ``Discrete(A)`` of the model (required
            with a table).
        observations: ``[S, d]`` observation of each state, for a ``Box`` observation space
            (seals' ``observation_matrix``): a batch row maps to the nearest table row.

    ``preprocess`` (imitation's) one-hot encodes ``Discrete`` observations; ``forward``
    takes those, plain integer states, or vectors with ``observations``.
    """

    def __init__(
        self,
        reward: VRModel | Any,
        observation_space: Any = None,
        action_space: Any = None,
        observations: Any = None,
    ) -> None:
        if isinstance(reward, VRModel):
            if not reward.is_tabular:
                raise ValueError("reward: expected a tabular VRModel (a TabularMDP's states)")
            n_states, n_actions = reward.mdp.n_states, reward.mdp.n_actions
            table = None
        else:
            table = as_tensor(reward, torch.float32, "reward")
            if table.ndim == 2 and table.shape[1] == 1:  # a column of rewards is [S] too
                table = table[:, 0]
            if table.ndim != 1:
                # An [S, A] table flattened would be read as S * A states' rewards.
                raise ValueError(
                    f"reward: expected a table [S] of rewards on arrival, got shape "
                    f"{list(table.shape)}"
                )
            n_states, n_actions = int(table.shape[0]), None
            if action_space is None:
                raise ValueError("action_space: required with a reward table")
        if observation_space is None:
            observation_space = spaces.Discrete(n_states)
        elif isinstance(observation_space, spaces.Discrete) and observation_space.n != n_states:
            raise ValueError(
                f"observation_space: Discrete({observation_space.n}) for a reward of "
                f"{n_states} states"
            )
        if action_space is None:
            action_space = spaces.Discrete(n_actions)
        super().__init__(observation_space, action_space, normalize_images=False)
        self.model = reward if table is None else None
        self.register_buffer("table", table)
        obs = None if observations is None else as_tensor(observations, torch.float32, "obs")
        if obs is not None and (obs.ndim != 2 or obs.shape[0] != n_states):
            raise ValueError(f"observations: expected [S={n_states}, d], got {list(obs.shape)}")
        if obs is None and not isinstance(observation_space, spaces.Discrete):
            raise ValueError(
                f"observations: required for a {type(observation_space).__name__} "
                "observation space (an [S, d] table of each state's observation)"
            )
        self.register_buffer("observations", obs)
        self.n_states = n_states

    @property
    def device(self) -> torch.device:
        """Where the reward lives (imitation's default looks at parameters only)."""
        if self.model is not None:
            return self.model.device
        return self.table.device

    def rewards(self) -> torch.Tensor:
        """``r [S]``: the model's eq. 8 reward, or the table."""
        return self.model.reward() if self.model is not None else self.table

    def state_index(self, obs: torch.Tensor) -> torch.Tensor:
        """int64 ``[B]`` states of a batch of observations (one-hot, indices or vectors)."""
        if self.observations is not None and obs.ndim == 2:
            return torch.cdist(obs.float(), self.observations).argmin(-1)
        if obs.ndim == 2 and obs.shape[1] == self.n_states:  # one-hot from preprocess
            return obs.argmax(-1)
        if obs.ndim == 2 and obs.shape[1] == 1:
            obs = obs[:, 0]
        if obs.ndim != 1:
            raise ValueError(f"next_state: cannot read states from shape {list(obs.shape)}")
        return index_tensor(obs, self.n_states, "next_state", "S")

    def forward(
        self,
        state: torch.Tensor,
        action: torch.Tensor,
        next_state: torch.Tensor,
        done: torch.Tensor,
    ) -> torch.Tensor:
        """Rewards ``[B]`` of a batch of transitions: ``r(next_state)``, with gradients."""
        del state, action, done  # the reward of the arrival state alone
        r = self.rewards()
        return r.index_select(0, self.state_index(next_state).to(r.device))
