"""vrirl's models as gymnasium environments, so a learned policy rolls out with the
standard API; importing this module registers ``vrirl/ObjectGrid-v0``.

Needs gymnasium (``pip install "vrirl[gym]"``); ``vrirl.interop.register_envs`` and
``vrirl.interop.tabular_env`` import it when called.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch

from vrirl.checks import as_integer
from vrirl.envs.grid import ObjectGrid
from vrirl.extras import require
from vrirl.interop.gym_mdp import _renormalised, _start_distribution
from vrirl.mdp import TabularMDP, as_tensor

gym = require("gymnasium", "vrirl.interop.gym_env")
spaces = require("gymnasium.spaces", "vrirl.interop.gym_env")

__all__ = ["ENV_IDS", "MAX_EPISODE_STEPS", "ObjectGridEnv", "TabularEnv"]

ENV_IDS = ("vrirl/ObjectGrid-v0",)
MAX_EPISODE_STEPS = 100
"""The registered time limit (``gymnasium.make(..., max_episode_steps=N)`` changes it):
the problem is discounted with no end, and at gamma = 0.9 the steps after 100 weigh 3e-5."""


class TabularEnv(gym.Env):
    """A full ``TabularMDP`` behind gymnasium's API.

    Observations and actions are ``Discrete(S)`` and ``Discrete(A)`` integers; ``step``
    draws the successor from the model's ``probs`` and pays ``reward[s']``, the reward
    received on arrival (vrirl's convention). Arriving in a ``terminal`` state ends the
    episode (``terminated``); the model itself never ends, so a time limit (``truncated``)
    comes from gymnasium's ``TimeLimit`` (``max_episode_steps``).

    Args:
        mdp: a full model (every successor is a modelled state).
        reward: ``[S]``.
        start: ``[S]`` initial-state distribution; None for uniform over the states that
            are not terminal (an episode that starts in one has already ended).
        terminal: bool ``[S]``; None for none.

    ``reset(options={"state": s})`` starts in ``s``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self, mdp: TabularMDP, reward: Any, start: Any = None, terminal: Any = None
    ) -> None:
        mdp.require_full("TabularEnv")
        n_states, n_actions = mdp.n_states, mdp.n_actions
        self.mdp = mdp
        self.reward = _vector(reward, n_states, "reward", torch.float64)
        # Checked, then renormalised in float64: reset() draws from it with numpy's choice.
        self.start = None if start is None else _start_distribution(start, n_states)
        self.terminal = (
            np.zeros(n_states, dtype=bool)
            if terminal is None
            else _vector(terminal, n_states, "terminal", torch.bool)
        )
        self._successors = mdp.successors.cpu().numpy()
        # float64 and renormalised once: numpy's choice wants probabilities that sum to 1.
        self._probs = _renormalised(mdp.probs.cpu().double().numpy())
        self.observation_space = spaces.Discrete(n_states)
        self.action_space = spaces.Discrete(n_actions)
        self._state: int | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[int, dict[str, Any]]:
        """Start an episode: in ``options["state"]`` if given, else drawn from ``start``."""
        super().reset(seed=seed)
        n_states = self.mdp.n_states
        if options and "state" in options:
            state = _index(options["state"], n_states, "options['state']")
        elif self.start is None:
            live = np.flatnonzero(~self.terminal)
            if live.size == 0:
                raise ValueError("reset: every state is terminal (no episode can start)")
            state = int(live[self.np_random.integers(live.size)])
        else:
            state = int(self.np_random.choice(n_states, p=self.start))
        self._state = state
        return state, {}

    def step(self, action: Any) -> tuple[int, float, bool, bool, dict[str, Any]]:
        """One transition: ``(s', reward[s'], terminal[s'], False, {"prob": P(s'|s, a)})``."""
        if self._state is None:
            raise RuntimeError("step: call reset() first")
        a = _index(action, self.mdp.n_actions, "action")
        p, successors = self._probs[self._state, a], self._successors[self._state, a]
        k = int(self.np_random.choice(p.shape[0], p=p)) if p.shape[0] > 1 else 0
        nxt = int(successors[k])
        self._state = nxt
        # P(s'|s, a) sums every slot that holds s' (a successor may fill several).
        prob = float(p[successors == nxt].sum())
        return nxt, float(self.reward[nxt]), bool(self.terminal[nxt]), False, {"prob": prob}


class ObjectGridEnv(TabularEnv):
    """The seed paper's object grid (``vrirl.envs.ObjectGrid``) as ``vrirl/ObjectGrid-v0``.

    The arguments are ``ObjectGrid``'s (the same defaults: the paper's 4-D grid of 10^4
    cells and 81 actions); the reward is the true emission reward, starts are uniform.
    ``env.unwrapped.grid`` is the ``ObjectGrid`` (its ``mdp``, ``reward``, ``q``).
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
        self.grid = ObjectGrid(dims, size, n_objects, slip, decay, gamma, seed)
        super().__init__(self.grid.mdp, self.grid.reward)


def _index(value: Any, n: int, name: str) -> int:
    """``value`` as an ``int`` in ``[0, n)``: an integer of any kind (``as_integer``: a
    numpy integer such as ``Discrete.sample()`` gives, a 0-d integer array); a fraction,
    which ``int()`` would truncate to another action or state, is refused."""
    out = as_integer(value)
    if out is None:
        raise ValueError(f"{name}: expected an integer, got {value!r}")
    if not 0 <= out < n:
        raise ValueError(f"{name}: {out} is outside [0, {n})")
    return out


def _vector(x: Any, n: int, name: str, dtype: torch.dtype) -> np.ndarray:
    """``x`` as a numpy ``[n]`` of ``dtype``, checked."""
    arr = as_tensor(x, dtype, name).cpu().numpy().reshape(-1)
    if arr.shape[0] != n:
        raise ValueError(f"{name}: expected shape [S={n}], got {arr.shape[0]} values")
    if arr.dtype != np.bool_ and not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def _register() -> None:
    for env_id in ENV_IDS:
        if env_id not in gym.registry:  # importing twice must not re-register (a warning)
            gym.register(
                id=env_id,
                entry_point=f"{__name__}:ObjectGridEnv",
                max_episode_steps=MAX_EPISODE_STEPS,
            )


_register()
