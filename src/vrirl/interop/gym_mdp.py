"""Known models of gymnasium and seals environments as ``TabularMDP``s, and back.

Gymnasium's toy-text environments (FrozenLake, Taxi, CliffWalking) expose their model as
``env.unwrapped.P[s][a] = [(prob, next_state, reward, done), ...]``; seals' tabular model
environments hold a dense ``transition_matrix [S, A, S]``. Either becomes a sparse
``TabularMDP`` (K = the most distinct successors of any (s, a)) with what a
``TabularMDP`` does not hold: the rewards and the start distribution (``GymMDP``).

Terminal states. A state reached by a transition flagged ``done`` is terminal: the
``TabularMDP`` carries the mask (``TabularMDP.terminal``, also ``GymMDP.terminal``), so
arriving there pays its reward once and nothing after (V = 0 there; the equations are in
``vrirl.equations``' docstring), and ``vrirl.value_iteration(g.mdp, g.reward)`` solves the
episodic problem. A terminal state's own transitions are made absorbing (every action
loops back with probability 1): they are never followed, and the model stays full.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vrirl.checks import positive_int
from vrirl.extras import require
from vrirl.mdp import PROB_TOL, TabularMDP, as_tensor

__all__ = [
    "GymMDP",
    "dense_bytes",
    "from_gymnasium",
    "from_seals",
    "register_envs",
    "tabular_env",
    "to_seals",
]

# Rewards of the transitions into one state that differ by less than this are one reward.
_SAME_REWARD = 1e-12
# How far from 1 a given start distribution may sum (float32 round-off and more).
_START_TOL = 1e-6


def _renormalised(probs: np.ndarray) -> np.ndarray:
    """``probs`` as float64 with each row (the last axis) divided by its sum, in place when
    it is float64 already. numpy's ``Generator.choice`` (what ``TabularEnv`` and seals
    sample with) refuses rows more than about 1.5e-8 from 1, and a model's float32
    probabilities miss by up to 3e-8 (``3 * float32(1/3)``); checked rows, so this only
    removes round-off. Rows must not sum to 0."""
    probs = np.asarray(probs, dtype=np.float64)
    probs /= probs.sum(-1, keepdims=True)
    return probs


def _start_distribution(start: Any, n_states: int) -> np.ndarray:
    """A given initial-state distribution as float64 ``[S]``, checked and renormalised.

    It may sum to 1 within 1e-6 (a float32 distribution does not to numpy's 1.5e-8), and is
    returned divided by its sum so that ``reset`` can draw from it (``_renormalised``).

    Raises:
        ValueError: naming ``start``, for the wrong length, a non-finite or negative
            entry, or a sum away from 1.
    """
    p0 = as_tensor(start, torch.float64, "start").reshape(-1).cpu().numpy()
    if (
        p0.shape[0] != n_states
        or not np.isfinite(p0).all()
        or (p0 < 0).any()
        or abs(p0.sum() - 1.0) > _START_TOL
    ):
        raise ValueError(
            f"start: expected a probability distribution over the S={n_states} states "
            f"(entries >= 0 summing to 1), got {p0.shape[0]} entries summing to {p0.sum():.6g}"
        )
    return _renormalised(p0.copy())


@dataclass(frozen=True, eq=False)
class GymMDP:
    """An environment's known model in vrirl's terms.

    Attributes:
        mdp: the ``TabularMDP``, with the terminal mask; a terminal state's own
            transitions loop back with probability 1 (never followed).
        terminal: bool ``[S]``, the states whose arrival ends an episode (``mdp.terminal``).
        reward: float64 ``[S]``, the reward received on arrival in each state (vrirl's
            convention), where the environment's rewards depend on the arrival state alone
            (FrozenLake); None where they depend on the state or action left (Taxi,
            CliffWalking). States that no transition reaches get 0.
        reward_sa: float64 ``[S, A]``, the expected reward of taking ``a`` in ``s``,
            ``sum_s' P(s'|s, a) R(s, a, s')``; 0 on terminal states, whose episode is over.
            Always defined, and an input of ``vrirl.metrics.epic``.
        start: float64 ``[S]``, the initial-state distribution, or None if not known.
        horizon: the episode length of a fixed-horizon environment (seals), or None.
    """

    mdp: TabularMDP
    terminal: torch.Tensor
    reward: torch.Tensor | None
    reward_sa: torch.Tensor
    start: torch.Tensor | None = None
    horizon: int | None = None

    def episodic_reward(self) -> torch.Tensor:
        """The reward on arrival of the episodic problem, float64 ``[S]``: ``reward``.

        ``mdp`` carries the terminal mask, so arriving in a terminal state pays its reward
        once and ``vrirl.value_iteration(g.mdp, g.episodic_reward())`` gives the episode's
        Q* and V* (V* = 0 on terminal states). Kept for code written when terminal states
        were absorbing without a mask and their rewards had to be scaled by ``1 - gamma``.

        Raises:
            ValueError: when the rewards are not a function of the arrival state.
        """
        if self.reward is None:
            raise ValueError(
                "episodic_reward: the environment's rewards depend on the state or action "
                "left, not on the arrival state alone; use reward_sa"
            )
        return self.reward.clone()


def _features(features: Any, n_states: int) -> torch.Tensor:
    """One-hot ``[S, S]`` for None, else the given ``[N, d]`` with ``N >= S`` rows."""
    if features is None:
        return torch.eye(n_states)
    feats = as_tensor(features, torch.float32, "features")
    if feats.ndim == 1:
        feats = feats[:, None]
    if feats.ndim != 2 or feats.shape[0] < n_states:
        raise ValueError(
            f"features: expected [S, d] with S = {n_states} rows, got {list(feats.shape)}"
        )
    return feats


def _discrete_size(space: Any, spaces: Any, name: str) -> int:
    """The size ``n`` of a ``Discrete(n)`` space whose values are the indices ``0 .. n-1``.

    gymnasium's ``Discrete(n, start=k)`` holds ``k .. k+n-1``: read as indices they would
    be shifted by ``k`` (silently, wherever they stay in range), so it is refused.

    Args:
        space: the space.
        spaces: the ``gymnasium.spaces`` module.
        name: names the space in errors (``"env.action_space"``).

    Raises:
        ValueError: naming ``name``, for a space that is not ``Discrete`` or does not
            start at 0.
    """
    if not isinstance(space, spaces.Discrete):
        raise ValueError(f"{name}: expected a Discrete space, got {space}")
    if int(getattr(space, "start", 0)) != 0:
        raise ValueError(f"{name}: expected a Discrete space starting at 0, got {space}")
    return int(space.n)


def from_gymnasium(env: Any, gamma: float = 0.9, features: Any = None) -> GymMDP:
    """A discrete gymnasium environment's own model ``env.unwrapped.P`` as a ``TabularMDP``.

    ``P[s][a]`` lists ``(prob, next_state, reward, done)``; the entries of one ``(s, a)``
    that reach the same state are merged (slippery FrozenLake lists a wall bump twice), so
    K is the most distinct successors of any ``(s, a)``. A state reached by a transition
    flagged ``done`` is terminal (``TabularMDP.terminal``; see the module's docstring):
    gymnasium flags transitions, ``TabularMDP`` flags states, so an environment whose
    episodes can enter such a state without ``done`` (from a state reached from the start
    distribution) is refused. In Taxi the four states where the passenger has arrived are
    reached with ``done`` by the drop-off and without it only from states no episode
    visits.

    Args:
        env: a gymnasium environment (wrapped or not) with ``Discrete`` observation and
            action spaces whose unwrapped environment has ``P`` (FrozenLake-v1, Taxi-v3,
            CliffWalking-v0).
        gamma: the discount of the ``TabularMDP`` (the environments state none).
        features: ``[S, d]`` state features; None for one-hot ``[S, S]``.

    Returns:
        ``GymMDP``: the model, the terminal mask, the rewards and the start distribution
        (``initial_state_distrib`` where the environment has one).

    Raises:
        ValueError: naming what the environment lacks (``P``, Discrete spaces starting at
            0, an entry), or a state its episodes enter both with and without ``done``.
        ImportError: without gymnasium (``pip install "vrirl[gym]"``).
    """
    spaces = require("gymnasium.spaces", "from_gymnasium")
    base = getattr(env, "unwrapped", env)
    table = getattr(base, "P", None)
    if not isinstance(table, Mapping | list):
        raise ValueError(
            f"env: expected a discrete environment that exposes its model as "
            f"env.unwrapped.P (FrozenLake, Taxi, CliffWalking); {type(base).__name__} has no P"
        )
    n_states = _discrete_size(base.observation_space, spaces, "env.observation_space")
    n_actions = _discrete_size(base.action_space, spaces, "env.action_space")
    rows: list[list[dict[int, float]]] = []
    reward_sa = np.zeros((n_states, n_actions))
    terminal = np.zeros(n_states, dtype=bool)
    arrivals: list[tuple[int, int, float]] = []  # (source, arrival, reward) with prob > 0
    done_entry: dict[int, tuple[int, int]] = {}  # a state -> one (s, a) entering it with done
    live_moves: list[list[tuple[int, int]]] = [[] for _ in range(n_states)]  # without done
    for s in range(n_states):
        row = []
        for a in range(n_actions):
            try:
                entries = table[s][a]
            except (KeyError, IndexError, TypeError):
                raise ValueError(f"env.unwrapped.P[{s}][{a}]: missing") from None
            merged: dict[int, float] = {}
            for entry in entries:
                try:
                    prob, nxt, rew, done = entry
                except (TypeError, ValueError):
                    raise ValueError(
                        f"env.unwrapped.P[{s}][{a}]: expected (prob, next_state, reward, "
                        f"done) tuples, got {entry!r}"
                    ) from None
                prob, nxt = float(prob), int(nxt)
                if not 0 <= nxt < n_states:
                    raise ValueError(
                        f"env.unwrapped.P[{s}][{a}]: next state {nxt} is outside [0, {n_states})"
                    )
                if prob <= 0:
                    continue
                merged[nxt] = merged.get(nxt, 0.0) + prob
                reward_sa[s, a] += prob * float(rew)
                if done:
                    terminal[nxt] = True
                    done_entry.setdefault(nxt, (s, a))
                else:
                    live_moves[s].append((a, nxt))
                arrivals.append((s, nxt, float(rew)))
            row.append(merged)
        rows.append(row)
    start = getattr(base, "initial_state_distrib", None)
    _refuse_done_of_transitions(terminal, done_entry, live_moves, start)
    # A terminal state's episode is over: its transitions (absorbing, so the model stays
    # full) are never followed, and no reward is taken there.
    for t in np.flatnonzero(terminal):
        rows[t] = [{int(t): 1.0} for _ in range(n_actions)]
        reward_sa[t] = 0.0
    for s, row in enumerate(rows):  # named as the env's entry, not as vrirl's array
        for a, merged in enumerate(row):
            total = sum(merged.values())
            if abs(total - 1.0) > PROB_TOL:
                raise ValueError(
                    f"env.unwrapped.P[{s}][{a}]: probabilities sum to {total:.6g}, expected 1"
                )
    k = max(len(m) for row in rows for m in row)
    succ = np.zeros((n_states, n_actions, k), dtype=np.int64)
    probs = np.zeros((n_states, n_actions, k))
    for s, row in enumerate(rows):
        for a, merged in enumerate(row):
            for slot, (nxt, prob) in enumerate(merged.items()):
                succ[s, a, slot], probs[s, a, slot] = nxt, prob
    mdp = TabularMDP(succ, probs, _features(features, n_states), gamma, terminal=terminal)
    return GymMDP(
        mdp=mdp,
        terminal=mdp.terminal,
        reward=_arrival_reward(arrivals, terminal, n_states),
        reward_sa=torch.from_numpy(reward_sa),
        start=None if start is None else torch.as_tensor(np.asarray(start, dtype=np.float64)),
    )


def _refuse_done_of_transitions(
    terminal: np.ndarray,
    done_entry: dict[int, tuple[int, int]],
    live_moves: list[list[tuple[int, int]]],
    start: Any,
) -> None:
    """Refuse a ``done`` flag that depends on the transition, not on the state entered,
    where an episode can tell.

    gymnasium flags transitions, ``TabularMDP`` states: a state entered with ``done`` by one
    transition is terminal for every transition. That is the environment's own semantics
    unless an episode enters it without ``done``; then the episode would go on there, and a
    terminal mask would cut it short and drop the rewards after it, silently. Only the
    entries an episode can make count: those from the states reached from the start
    distribution (every state, without one) by moves that do not end the episode. Taxi
    enters its arrived-passenger states without ``done`` only from states no episode
    reaches, and passes.

    Raises:
        ValueError: naming the state, an entry with ``done`` and one without it.
    """
    n_states = len(terminal)
    if start is None:
        frontier = list(range(n_states))
    else:
        frontier = [int(s) for s in np.flatnonzero(np.asarray(start, dtype=np.float64) > 0)]
    seen = np.zeros(n_states, dtype=bool)
    seen[frontier] = True
    while frontier:
        s = frontier.pop()
        if terminal[s]:
            continue  # the episode ended here (or started in a terminal state): no moves on
        for a, nxt in live_moves[s]:
            if terminal[nxt]:
                ds, da = done_entry[nxt]
                raise ValueError(
                    f"env.unwrapped.P: state {nxt} is entered with done (P[{ds}][{da}]) and "
                    f"without it (P[{s}][{a}], which an episode from the start can take); "
                    "vrirl marks states terminal, not transitions, so this environment's "
                    "episodes cannot be modelled"
                )
            if not seen[nxt]:
                seen[nxt] = True
                frontier.append(nxt)


def _arrival_reward(
    arrivals: list[tuple[int, int, float]], terminal: np.ndarray, n_states: int
) -> torch.Tensor | None:
    """``r(s')`` when every transition into ``s'`` (from a non-terminal state: a terminal
    state's own transitions are replaced) pays the same reward; None otherwise."""
    reward = np.zeros(n_states)
    seen = np.zeros(n_states, dtype=bool)
    for s, nxt, rew in arrivals:
        if terminal[s]:
            continue
        if seen[nxt] and abs(reward[nxt] - rew) > _SAME_REWARD:
            return None
        reward[nxt], seen[nxt] = rew, True
    return torch.from_numpy(reward)


def from_seals(env: Any, gamma: float = 0.9, features: Any = None) -> GymMDP:
    """A seals tabular model environment (``seals.base_envs.BaseTabularModelPOMDP``:
    ``TabularModelPOMDP`` and ``TabularModelMDP``) as a ``TabularMDP``.

    seals pays ``R(s)`` (a 1-D ``reward_matrix``) in the state *left*; used as vrirl's
    reward received on arrival it gives the same optimal policies: ``gamma R(s') = R(s) +
    [gamma R(s') - R(s)]`` is the seals reward plus a potential shaping (``Phi = R``),
    scaled by gamma, so their EPIC distance is 0 and the Boltzmann demonstrator of inverse
    temperature ``b`` under seals' Q* is the one of ``b gamma`` under vrirl's. ``GymMDP.reward``
    is that ``R``; ``reward_sa`` holds seals' rewards exactly as ``[S, A]``.

    Terminal states: where the environment overrides seals' ``terminal(state, n)`` (as
    ``EarlyTermPos`` / ``EarlyTermNeg`` do), the states it calls terminal at ``n = 0`` are
    terminal here too (``GymMDP.terminal``, ``mdp.terminal``). seals ends the episode on
    arriving there and never pays their ``R``, so their ``reward`` and ``reward_sa`` are 0.

    Args:
        env: the environment (wrapped or not).
        gamma: the discount of the ``TabularMDP`` (seals' environments are fixed-horizon).
        features: ``[S, d]``; None for the environment's observations (a
            ``TabularModelPOMDP``'s ``observation_matrix``) or one-hot (an MDP).

    Returns:
        ``GymMDP`` with the environment's own terminal states (none in most: their
        episodes end at ``horizon``), ``start`` the environment's ``initial_state_dist``.
    """
    base_envs = require("seals.base_envs", "from_seals")
    base = getattr(env, "unwrapped", env)
    if not isinstance(base, base_envs.BaseTabularModelPOMDP):
        raise ValueError(
            "env: expected a seals tabular model environment (seals.base_envs."
            f"BaseTabularModelPOMDP), got {type(base).__name__}"
        )
    transitions = np.asarray(base.transition_matrix, dtype=np.float64)
    n_states, n_actions = transitions.shape[:2]
    if features is None:
        features = getattr(base, "observation_matrix", None)
    terminal = np.zeros(n_states, dtype=bool)
    if type(base).terminal is not base_envs.BaseTabularModelPOMDP.terminal:
        # The environment's own terminal states (the horizon's test needs n >= horizon).
        terminal = np.array([bool(base.terminal(s, 0)) for s in range(n_states)])
    mdp = TabularMDP.from_dense(
        transitions,
        _features(features, n_states),
        gamma,
        terminal=terminal if terminal.any() else None,
    )
    r = np.asarray(base.reward_matrix, dtype=np.float64)
    if r.ndim == 1:
        reward_sa = np.broadcast_to(r[:, None], (n_states, n_actions)).copy()
    elif r.ndim == 2:
        reward_sa = r.copy()
    else:
        reward_sa = (transitions * r).sum(-1)
    reward_sa[terminal] = 0.0  # seals never pays in a state whose arrival ended the episode
    reward = None
    if r.ndim == 1:
        reward = r.copy()
        reward[terminal] = 0.0
    return GymMDP(
        mdp=mdp,
        terminal=torch.from_numpy(terminal),
        reward=None if reward is None else torch.from_numpy(reward),
        reward_sa=torch.from_numpy(np.ascontiguousarray(reward_sa)),
        start=torch.as_tensor(np.asarray(base.initial_state_dist, dtype=np.float64)),
        horizon=_horizon(env, base),
    )


def _horizon(env: Any, base: Any) -> int | None:
    """A seals environment's episode length: the shorter of its model's own ``horizon``
    and its time limit, whichever is set (``EarlyTermPos``, ``RiskyPath``: the model
    leaves the horizon None and gymnasium's ``TimeLimit`` ends the episode), else None.

    An episode ends at whichever comes first. The time limit is that of the ``TimeLimit``
    wrappers around ``env`` (``gymnasium.make(..., max_episode_steps=N)`` adds one, and
    so may a user by hand, with no spec to say so); without one, the spec's."""
    limits = []
    wrapper = env
    while wrapper is not base and wrapper is not None:
        steps = getattr(wrapper, "_max_episode_steps", None)  # gymnasium's TimeLimit
        if steps is not None:
            limits.append(int(steps))
        wrapper = getattr(wrapper, "env", None)
    if not limits:
        spec = getattr(env, "spec", None) or getattr(base, "spec", None)
        steps = getattr(spec, "max_episode_steps", None)
        if steps is not None:
            limits.append(int(steps))
    if base.horizon is not None:
        limits.append(int(base.horizon))
    return min(limits) if limits else None


def register_envs() -> tuple[str, ...]:
    """Register vrirl's gymnasium environments (``vrirl/ObjectGrid-v0``); returns their ids.

    ``gymnasium.make("vrirl/ObjectGrid-v0", dims=2, size=5)`` then builds an ``ObjectGrid``
    behind the standard API. Equivalently, without calling this,
    ``gymnasium.make("vrirl.interop.gym_env:vrirl/ObjectGrid-v0")``.
    """
    require("gymnasium", "register_envs")  # the one-line error names this function
    return require("vrirl.interop.gym_env", "register_envs").ENV_IDS


def tabular_env(mdp: TabularMDP, reward: Any, start: Any = None, terminal: Any = None) -> Any:
    """Any full ``TabularMDP`` as a gymnasium environment (``vrirl.interop.gym_env.
    TabularEnv``): ``reset``/``step`` on ``Discrete`` spaces, the reward received on arrival.

    Args:
        mdp: a full model.
        reward: ``[S]``, paid on arrival in each state.
        start: ``[S]`` initial-state distribution; None for uniform over the states that
            are not terminal.
        terminal: bool ``[S]``; arriving in one ends the episode (``terminated``). None:
            the model's own mask (``mdp.terminal``), if it has one.
    """
    require("gymnasium", "tabular_env")
    module = require("vrirl.interop.gym_env", "tabular_env")
    if terminal is None:
        terminal = mdp.terminal
    return module.TabularEnv(mdp, reward, start=start, terminal=terminal)


def dense_bytes(n_states: int, n_actions: int) -> int:
    """Bytes of a dense float64 ``[S, A, S]`` transition array, what ``to_seals`` builds
    and seals' tabular environments hold (``8 S^2 A``)."""
    return 8 * n_states * n_states * n_actions


def to_seals(
    mdp: TabularMDP,
    reward: Any,
    horizon: int,
    start: Any = None,
    observations: Any = None,
) -> Any:
    """A full ``TabularMDP`` as a seals ``TabularModelPOMDP`` (dense ``transition_matrix``),
    the environment imitation's tabular algorithms (``mce_irl.MCEIRL``) take; the reverse
    of ``from_seals``.

    The transition array is dense float64 ``[S, A, S]`` (``dense_bytes``: 3.7 GB at
    S = 2 401, A = 81), built once from the sparse successors; seals keeps it without a copy.

    seals pays ``reward_matrix[s]`` in the state *left*, vrirl ``reward[s']`` on arrival;
    over an infinite horizon the same ``[S]`` vector under either convention gives the same
    optimal policies (a potential shaping, see ``from_seals``), so ``reward`` is passed
    through unchanged. At seals' finite ``horizon`` the two differ by one step: an
    ``H``-step seals episode pays ``R(s_0) .. R(s_{H-1})``, vrirl's ``r(s_1) .. r(s_H)``, so
    seals' time-indexed policy at step t is vrirl's with one step fewer to go (and its last
    step is uniform). Models with terminal states are refused: seals' tabular environments
    end episodes at the horizon alone and would pay a terminal state's reward on every step
    left.

    Args:
        mdp: a full model (every successor a modelled state).
        reward: ``[S]``.
        horizon: the episode length (seals' tabular algorithms are finite-horizon).
        start: ``[S]`` initial-state distribution; None for uniform.
        observations: ``[S, d]`` observation of each state (the features a reward network
            sees); None for the model's own ``features``.

    Raises:
        ValueError: for a model that is not full or has terminal states, or shapes that do
            not match.
        ImportError: without seals (``pip install "vrirl[seals]"``).
    """
    base_envs = require("seals.base_envs", "to_seals")
    mdp.require_full("to_seals")
    if mdp.terminal is not None and bool(mdp.terminal.any()):
        raise ValueError(
            "mdp: has terminal states, which seals' tabular environments cannot end an "
            "episode in (they would pay the terminal state's reward on every step left)"
        )
    n_states = mdp.n_states
    r = as_tensor(reward, torch.float64, "reward").reshape(-1)
    if r.shape[0] != n_states:
        raise ValueError(f"reward: expected [S={n_states}], got {r.shape[0]} entries")
    horizon = positive_int(horizon, "horizon")  # numpy and tensor integers too
    p0 = (
        np.full(n_states, 1.0 / n_states) if start is None else _start_distribution(start, n_states)
    )
    obs = mdp.features[:n_states] if observations is None else observations
    obs = as_tensor(obs, torch.float32, "observations")
    if obs.ndim != 2 or obs.shape[0] != n_states:
        raise ValueError(f"observations: expected [S={n_states}, d], got {list(obs.shape)}")
    dense = mdp.to_dense()  # [S, A, N]; a full model's successors all lie below S
    if dense.shape[2] != n_states:
        dense = dense[..., :n_states].contiguous()
    return base_envs.TabularModelPOMDP(
        # In place (a fresh array): the float32 probabilities' rows, off 1 by up to 3e-8,
        # would fail numpy's choice when seals steps the environment.
        transition_matrix=_renormalised(dense.numpy()),
        observation_matrix=obs.cpu().numpy(),
        reward_matrix=r.cpu().numpy(),
        horizon=horizon,
        initial_state_dist=p0,
    )
