"""Meet users where they are: gymnasium, seals, imitation and Minari.

Every adapter imports its library when it is called (``vrirl.extras.require``), so
this package imports none of them; without one, the call fails with a one-line error
naming the extra to install (``pip install "vrirl[gym]"``, ``"vrirl[seals]"``,
``"vrirl[imitation]"``, ``"vrirl[minari]"``, or all of them: ``"vrirl[interop]"``).

- Models in: ``from_gymnasium`` (``env.unwrapped.P``: FrozenLake, Taxi, CliffWalking) and
  ``from_seals`` (tabular model environments) -> ``GymMDP`` (a ``TabularMDP``, terminal
  states, rewards, start distribution).
- Models out: ``register_envs`` (``vrirl/ObjectGrid-v0``) and ``tabular_env`` (any
  ``TabularMDP``) as gymnasium environments; ``to_seals``, a seals tabular model
  environment (dense, ``dense_bytes``) for imitation's tabular algorithms.
- Demonstrations in: ``from_imitation`` (``Trajectory`` sequences) and ``from_minari``
  (datasets on local disk) -> per-trajectory state and action lists. Out: ``to_imitation``
  (``Trajectory`` objects).
- Rewards out: ``reward_net``, an imitation ``RewardNet``.
"""

from vrirl.interop.gym_mdp import (
    GymMDP,
    dense_bytes,
    from_gymnasium,
    from_seals,
    register_envs,
    tabular_env,
    to_seals,
)
from vrirl.interop.rewards import reward_net
from vrirl.interop.trajectories import from_imitation, from_minari, state_indices, to_imitation

__all__ = [
    "GymMDP",
    "dense_bytes",
    "from_gymnasium",
    "from_imitation",
    "from_minari",
    "from_seals",
    "register_envs",
    "reward_net",
    "state_indices",
    "tabular_env",
    "to_imitation",
    "to_seals",
]
