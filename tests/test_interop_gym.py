"""gymnasium interop with the real library: toy-text models in (entry by entry, value
iteration against dense references, the episodic semantics of the terminal mask) and
vrirl's models out as registered environments."""

from __future__ import annotations

import numpy as np
import pytest
import torch

gym = pytest.importorskip("gymnasium", reason="the gym extra is not installed")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from vrirl import value_iteration  # noqa: E402
from vrirl.envs import ObjectGrid  # noqa: E402
from vrirl.interop import from_gymnasium, register_envs, tabular_env  # noqa: E402
from vrirl.solvers import greedy_policy  # noqa: E402

TOY_TEXT = [
    ("FrozenLake-v1", {"is_slippery": True}),
    ("FrozenLake-v1", {"is_slippery": False}),
    ("FrozenLake-v1", {"map_name": "8x8"}),
    ("Taxi-v3", {}),
    ("CliffWalking-v0", {}),
]


def _dense_from_p(env) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``P [S, A, S]`` with terminal states absorbing, the terminal mask and ``R(s, a)``,
    straight from ``env.unwrapped.P`` by loops."""
    table = env.unwrapped.P
    n_s, n_a = env.observation_space.n, env.action_space.n
    terminal = np.zeros(n_s, dtype=bool)
    for s in range(n_s):
        for a in range(n_a):
            for prob, nxt, _, done in table[s][a]:
                if prob > 0 and done:
                    terminal[nxt] = True
    dense = np.zeros((n_s, n_a, n_s))
    r_sa = np.zeros((n_s, n_a))
    for s in range(n_s):
        for a in range(n_a):
            if terminal[s]:
                dense[s, a, s] = 1.0
                continue
            for prob, nxt, rew, _ in table[s][a]:
                dense[s, a, nxt] += prob
                r_sa[s, a] += prob * rew
    return dense, terminal, r_sa


@pytest.mark.parametrize(("name", "kwargs"), TOY_TEXT)
def test_the_model_equals_env_p_entry_by_entry(name, kwargs):
    env = gym.make(name, **kwargs)
    g = from_gymnasium(env, gamma=0.9)
    dense, terminal, r_sa = _dense_from_p(env)
    assert g.mdp.n_states == env.observation_space.n
    assert g.mdp.n_actions == env.action_space.n
    np.testing.assert_allclose(g.mdp.to_dense().numpy(), dense, atol=1e-7)
    assert g.terminal.tolist() == terminal.tolist()
    np.testing.assert_allclose(g.reward_sa.numpy(), r_sa, atol=1e-12)
    np.testing.assert_allclose(g.start.numpy(), env.unwrapped.initial_state_distrib)
    assert torch.equal(g.mdp.features, torch.eye(g.mdp.n_states))
    # Sparse: K is the most distinct successors (a wall bump listed twice is one).
    nnz = (dense > 0).sum(-1).max()
    assert g.mdp.n_successors == nnz


def test_frozenlake_in_numbers():
    env = gym.make("FrozenLake-v1", is_slippery=True)
    g = from_gymnasium(env)
    assert g.mdp.n_successors == 3
    assert g.terminal.nonzero().ravel().tolist() == [5, 7, 11, 12, 15]  # holes and the goal
    want = torch.zeros(16, dtype=torch.float64)
    want[15] = 1.0  # paid on arriving at the goal
    assert torch.equal(g.reward, want)
    # From the start, "left" slips down (to 4) or stays (wall bumps, twice).
    succ, probs = g.mdp.successors[0, 0], g.mdp.probs[0, 0]
    reached = {s: p for s, p in zip(succ.tolist(), probs.tolist(), strict=True) if p > 0}
    assert reached == pytest.approx({0: 2 / 3, 4: 1 / 3})


@pytest.mark.parametrize(("name", "kwargs"), TOY_TEXT[:3])
def test_value_iteration_on_the_converted_model_equals_a_dense_reference(name, kwargs):
    env = gym.make(name, **kwargs)
    g = from_gymnasium(env, gamma=0.95)
    dense, terminal, _ = _dense_from_p(env)
    r = g.reward.numpy()
    v = np.zeros(len(r))
    for _ in range(2000):
        q = (dense * (r + 0.95 * v)[None, None, :]).sum(-1)
        v = np.where(terminal, 0.0, q.max(-1))  # the episode ends on arrival
    assert torch.equal(g.mdp.terminal, torch.from_numpy(terminal))
    v_sparse, q_sparse = value_iteration(g.mdp, g.reward)
    # The model stores float32 probabilities (1/3 to 3e-8), which values amplify 1/(1-gamma).
    np.testing.assert_allclose(v_sparse.numpy(), v, rtol=2e-6, atol=1e-9)
    np.testing.assert_allclose(q_sparse.numpy(), q, rtol=2e-6, atol=1e-9)


@pytest.mark.parametrize(("name", "kwargs"), TOY_TEXT[:3])
def test_the_episodic_reward_gives_the_episodes_q_star(name, kwargs):
    """Episodic value iteration on ``env.P`` itself (V = 0 after ``done``) against the
    model with its terminal mask, every state's Q* and V* included."""
    env = gym.make(name, **kwargs)
    gamma = 0.9
    g = from_gymnasium(env, gamma=gamma)
    table = env.unwrapped.P
    n_s, n_a = g.mdp.n_states, g.mdp.n_actions
    v = np.zeros(n_s)
    for _ in range(2000):
        q = np.array(
            [
                [
                    sum(
                        p * (rew + gamma * (1 - done) * v[nxt]) for p, nxt, rew, done in table[s][a]
                    )
                    for a in range(n_a)
                ]
                for s in range(n_s)
            ]
        )
        v = np.where(g.terminal.numpy(), 0.0, q.max(-1))
    v_mask, q_mask = value_iteration(g.mdp, g.episodic_reward())
    live = ~g.terminal.numpy()
    np.testing.assert_allclose(q_mask.numpy()[live], q[live], rtol=2e-6, atol=1e-9)
    np.testing.assert_allclose(v_mask.numpy(), v, rtol=2e-6, atol=1e-9)
    assert torch.equal(g.episodic_reward(), g.reward)


def test_rewards_of_the_state_left_are_not_an_arrival_reward():
    for name in ("Taxi-v3", "CliffWalking-v0"):
        g = from_gymnasium(gym.make(name))
        assert g.reward is None
        with pytest.raises(ValueError, match="use reward_sa"):
            g.episodic_reward()
    taxi = from_gymnasium(gym.make("Taxi-v3"))
    assert taxi.terminal.sum() == 4 and taxi.mdp.n_successors == 1
    assert taxi.reward_sa.min() == -10 and taxi.reward_sa.max() == 20
    cliff = from_gymnasium(gym.make("CliffWalking-v0"))
    assert cliff.terminal.nonzero().ravel().tolist() == [47]
    assert cliff.reward_sa[36, 1] == -100  # right from the start walks into the cliff


def test_user_features_and_bad_environments():
    env = gym.make("FrozenLake-v1")
    coords = np.stack(np.divmod(np.arange(16), 4), axis=1).astype(np.float32)
    g = from_gymnasium(env, features=coords)
    assert g.mdp.n_features == 2
    with pytest.raises(ValueError, match=r"features: expected \[S, d\] with S = 16"):
        from_gymnasium(env, features=coords[:3])
    with pytest.raises(ValueError, match=r"exposes its model as env\.unwrapped\.P"):
        from_gymnasium(gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="gamma"):
        from_gymnasium(env, gamma=1.0)
    # An entry whose probabilities do not sum to 1 is named as the env's own table.
    halved = gym.make("FrozenLake-v1", is_slippery=False)
    p = halved.unwrapped.P
    p[0][0] = [(0.5, *p[0][0][0][1:])]
    with pytest.raises(ValueError, match=r"env\.unwrapped\.P\[0\]\[0\]: probabilities sum to 0\.5"):
        from_gymnasium(halved)


# ------------------------------------------------------------------------ models out
def test_objectgrid_is_a_registered_environment():
    assert register_envs() == ("vrirl/ObjectGrid-v0",)
    assert "vrirl/ObjectGrid-v0" in gym.registry
    env = gym.make("vrirl/ObjectGrid-v0", dims=2, size=5, n_objects=3, seed=1)
    assert env.observation_space == gym.spaces.Discrete(25)
    assert env.action_space == gym.spaces.Discrete(9)
    grid = env.unwrapped.grid
    assert torch.equal(grid.mdp.successors, ObjectGrid(2, 5, 3, seed=1).mdp.successors)
    obs, info = env.reset(seed=0)
    assert obs in env.observation_space and info == {}
    nxt, reward, terminated, truncated, info = env.step(8)
    assert nxt == int(grid.mdp.successors[obs, 8, 0])
    assert reward == pytest.approx(float(grid.reward[nxt]))
    assert not terminated and not truncated and info["prob"] == 1.0
    # The "module:id" form imports and registers in one go.
    other = gym.make("vrirl.interop.gym_env:vrirl/ObjectGrid-v0", dims=1, size=4, n_objects=1)
    assert other.observation_space.n == 4


def test_a_greedy_rollout_earns_v_star():
    """A policy rolled out with reset/step earns the value the model assigns it."""
    grid = ObjectGrid(dims=2, size=5, n_objects=3, seed=0)
    policy = greedy_policy(grid.q)
    env = gym.make(
        "vrirl/ObjectGrid-v0", dims=2, size=5, n_objects=3, seed=0, max_episode_steps=300
    )
    for start in (0, 7, 24):
        obs, _ = env.reset(seed=start, options={"state": start})
        ret, discount, truncated = 0.0, 1.0, False
        while not truncated:
            obs, reward, _, truncated, _ = env.step(int(policy[obs]))
            ret += discount * reward
            discount *= grid.gamma
        assert ret == pytest.approx(float(grid.v[start]), abs=1e-9)


def test_slip_draws_successors_with_the_models_probabilities():
    env = gym.make("vrirl/ObjectGrid-v0", dims=2, size=5, n_objects=2, slip=0.3)
    obs, _ = env.reset(seed=0, options={"state": 12})
    stays = 0
    for _ in range(2000):
        env.unwrapped.reset(options={"state": 12})
        obs, *_ = env.step(8)  # the move to (+1, +1); staying put with probability 0.3
        stays += obs == 12
    assert stays / 2000 == pytest.approx(0.3, abs=0.04)


def test_any_tabular_mdp_rolls_out_and_terminates():
    lake = from_gymnasium(gym.make("FrozenLake-v1", is_slippery=False))
    env = tabular_env(lake.mdp, lake.reward, start=lake.start, terminal=lake.terminal)
    obs, _ = env.reset(seed=0)
    assert obs == 0
    # Down, down, right, right, down, right: the shortest path to the goal.
    for a in (1, 1, 2, 2, 1):
        obs, reward, terminated, *_ = env.step(a)
        assert not terminated and reward == 0.0
    obs, reward, terminated, *_ = env.step(2)
    assert (obs, reward, terminated) == (15, 1.0, True)
    check_env(env, skip_render_check=True)
    with pytest.raises(ValueError, match=r"action: 4 is outside \[0, 4\)"):
        env.step(4)
    with pytest.raises(ValueError, match="start: expected a probability distribution"):
        tabular_env(lake.mdp, lake.reward, start=np.ones(16))
    with pytest.raises(RuntimeError, match="call reset"):
        tabular_env(lake.mdp, lake.reward).step(0)


def test_the_default_start_is_never_a_terminal_state():
    # An episode that starts in a terminal state has already ended: the default start is
    # uniform over the others (it once landed in a hole or the goal a third of the time).
    lake = from_gymnasium(gym.make("FrozenLake-v1", is_slippery=False))
    env = tabular_env(lake.mdp, lake.reward)  # the model's own terminal mask
    starts = {env.reset(seed=i)[0] for i in range(400)}
    live = set(np.flatnonzero(~lake.terminal.numpy()).tolist())
    assert starts == live and len(live) == 11


class _TableEnv:
    """A bare environment exposing only what ``from_gymnasium`` reads: ``P``, the spaces
    and the start distribution."""

    def __init__(self, table: dict, start: list[float]) -> None:
        self.P = table
        self.observation_space = gym.spaces.Discrete(len(table))
        self.action_space = gym.spaces.Discrete(len(table[0]))
        self.initial_state_distrib = np.asarray(start)


def test_a_state_entered_both_with_and_without_done_is_refused():
    # gymnasium flags transitions, vrirl states: state 1 ends the episode when entered by
    # action 0 and not by action 1, whose route on to state 2 pays +1. Marking 1 terminal
    # would cut that route silently (Q(0, .) = [0, 0] instead of [0, 0.9]).
    table = {
        0: {0: [(1.0, 1, 0.0, True)], 1: [(1.0, 1, 0.0, False)]},
        1: {0: [(1.0, 2, 1.0, True)], 1: [(1.0, 2, 1.0, True)]},
        2: {0: [(1.0, 2, 0.0, True)], 1: [(1.0, 2, 0.0, True)]},
    }
    with pytest.raises(
        ValueError, match=r"state 1 is entered with done .*P\[0\]\[0\].*P\[0\]\[1\]"
    ):
        from_gymnasium(_TableEnv(table, [1.0, 0.0, 0.0]))
    # A not-done entry from a state no episode reaches changes no episode (as in Taxi,
    # whose arrived-passenger states are entered without done only from such states).
    table[0][1] = [(1.0, 1, 0.0, True)]
    table[3] = {0: [(1.0, 1, 0.0, False)], 1: [(1.0, 3, 0.0, False)]}
    g = from_gymnasium(_TableEnv(table, [1.0, 0.0, 0.0, 0.0]))
    assert g.terminal.tolist() == [False, True, True, False]
    # Reached from the start, it is refused again.
    with pytest.raises(ValueError, match=r"state 1 is entered with done .*P\[3\]\[0\]"):
        from_gymnasium(_TableEnv(table, [0.5, 0.0, 0.0, 0.5]))


@pytest.mark.parametrize("name", ["Taxi-v3", "CliffWalking-v0", "FrozenLake-v1"])
def test_the_toy_text_environments_pass_the_done_check(name):
    g = from_gymnasium(gym.make(name))
    assert bool(g.terminal.any())


def test_info_prob_is_the_probability_of_the_successor_reached():
    # A successor may fill several slots (vrirl.TabularMDP.probability sums them).
    from vrirl import TabularMDP

    mdp = TabularMDP([[[1, 1]], [[0, 0]]], np.full((2, 1, 2), 0.5), np.eye(2), 0.9)
    env = tabular_env(mdp, np.zeros(2), start=[1.0, 0.0])
    env.reset(seed=0)
    nxt, *_, info = env.step(0)
    assert nxt == 1 and info["prob"] == pytest.approx(float(mdp.probability([0], [0], [1])[0]))
    assert info["prob"] == pytest.approx(1.0)
