"""Rewards out: the learned reward in the form imitation's training wrappers take."""

from __future__ import annotations

from typing import Any

from vrirl.extras import require

__all__ = ["reward_net"]


def reward_net(
    reward: Any,
    observation_space: Any = None,
    action_space: Any = None,
    observations: Any = None,
) -> Any:
    """The learned reward as an imitation ``RewardNet`` (``vrirl.interop.imitation_net.
    VRRewardNet``): ``forward(state, action, next_state, done) = r(next_state)``.

    Plugs into imitation's wrappers, e.g.
    ``RewardVecEnvWrapper(venv, reward_fn=reward_net(model).predict_processed)`` trains
    any stable-baselines3 agent on the learned reward.

    Args:
        reward: a tabular ``VRModel`` (gradients reach its parameters) or a table ``[S]``.
        observation_space, action_space: the environment's; None for ``Discrete`` spaces
            of the model's sizes (``action_space`` is required with a table).
        observations: ``[S, d]`` each state's observation, for a ``Box`` observation space.

    Raises:
        ImportError: without imitation (``pip install "vrirl[imitation]"``).
    """
    require("imitation", "reward_net")  # the one-line error names this function
    module = require("vrirl.interop.imitation_net", "reward_net")
    return module.VRRewardNet(reward, observation_space, action_space, observations)
