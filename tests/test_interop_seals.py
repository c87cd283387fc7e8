"""seals' tabular model environments as TabularMDPs, with the real library."""

from __future__ import annotations

import numpy as np
import pytest
import torch

seals = pytest.importorskip("seals", reason="the seals extra is not installed")
gym = pytest.importorskip("gymnasium", reason="the gym extra is not installed")

from seals.diagnostics.random_trans import RandomTransitionEnv  # noqa: E402

from vrirl import value_iteration  # noqa: E402
from vrirl.interop import from_seals  # noqa: E402
from vrirl.metrics import epic  # noqa: E402


def _random_env(random_obs: bool = True) -> RandomTransitionEnv:
    return RandomTransitionEnv(
        n_states=12,
        n_actions=3,
        branch_factor=3,
        horizon=20,
        random_obs=random_obs,
        obs_dim=5 if random_obs else None,
        generator_seed=0,
    )


def test_a_random_transition_pomdp_in_numbers():
    env = _random_env()
    g = from_seals(env, gamma=0.9)
    np.testing.assert_allclose(g.mdp.to_dense().numpy(), env.transition_matrix, atol=1e-7)
    assert g.mdp.n_successors <= 3  # branch_factor: sparse, not S
    np.testing.assert_allclose(g.mdp.features.numpy(), env.observation_matrix, rtol=1e-6)
    np.testing.assert_allclose(g.reward.numpy(), env.reward_matrix)
    np.testing.assert_allclose(g.reward_sa.numpy(), np.repeat(env.reward_matrix[:, None], 3, 1))
    np.testing.assert_allclose(g.start.numpy(), env.initial_state_dist)
    assert g.horizon == 20 and not bool(g.terminal.any())


def test_the_departure_reward_as_arrival_reward_keeps_the_optimal_policy():
    """seals pays R(s) in the state left: ``Q_seals(s, a) = R(s) + gamma Q_vrirl(s, a)``,
    and the two rewards are EPIC-equivalent (a potential shaping and the scale gamma)."""
    env = _random_env()
    gamma = 0.9
    g = from_seals(env, gamma=gamma)
    t, r = env.transition_matrix.astype(np.float64), env.reward_matrix
    v = np.zeros(len(r))
    for _ in range(2000):  # seals' own semantics, infinitely discounted
        q_seals = r[:, None] + gamma * (t * v[None, None, :]).sum(-1)
        v = q_seals.max(-1)
    _, q_vrirl = value_iteration(g.mdp, g.reward)
    np.testing.assert_allclose(q_seals, r[:, None] + gamma * q_vrirl.numpy(), rtol=1e-6)
    assert np.array_equal(q_seals.argmax(-1), q_vrirl.argmax(-1).numpy())
    assert epic(g.reward, g.reward_sa, g.mdp) == pytest.approx(0.0, abs=1e-6)


def test_registered_seals_environments():
    cliff = gym.make("seals/CliffWorld7x4-v0")
    g = from_seals(cliff)
    base = cliff.unwrapped
    np.testing.assert_allclose(g.mdp.to_dense().numpy(), base.transition_matrix, atol=1e-7)
    assert g.mdp.n_states == 28 and g.mdp.n_actions == 4
    assert torch.equal(g.mdp.features, torch.as_tensor(base.observation_matrix).float())
    risky_env = gym.make("seals/RiskyPath-v0")
    risky = from_seals(risky_env)  # a TabularModelMDP: one-hot features
    assert torch.equal(risky.mdp.features, torch.eye(4))
    # Its model's own horizon is None: the episode length is the registered time limit.
    assert risky_env.unwrapped.horizon is None and risky.horizon == 5
    assert from_seals(gym.make("seals/EarlyTermPos-v0")).horizon == 10
    assert g.horizon == base.horizon == 9
    with pytest.raises(ValueError, match="expected a seals tabular model environment"):
        from_seals(gym.make("FrozenLake-v1"))


def test_a_two_dimensional_reward_is_kept_as_state_action_reward():
    env = _random_env(random_obs=False)
    rng = np.random.default_rng(0)
    env.reward_matrix = rng.normal(size=(12, 3))
    g = from_seals(env)
    assert g.reward is None
    np.testing.assert_allclose(g.reward_sa.numpy(), env.reward_matrix)
    assert torch.equal(g.mdp.features, torch.eye(12))  # one-hot observations
    env.reward_matrix = rng.normal(size=(12, 3, 12))
    g = from_seals(env)
    t = env.transition_matrix.astype(np.float64)
    np.testing.assert_allclose(g.reward_sa.numpy(), (t * env.reward_matrix).sum(-1))


@pytest.mark.parametrize("name", ["seals/EarlyTermPos-v0", "seals/EarlyTermNeg-v0"])
def test_an_environments_own_terminal_states_end_the_episode(name):
    # Arriving in state 2 ends these episodes in seals, whose R(2) is never paid: the model
    # marks it terminal (reward 0), so Q_seals = R(s) + gamma Q_vrirl again, on seals' own
    # episodic semantics (before, state 2 was an absorbing state that kept paying).
    env = gym.make(name)
    base = env.unwrapped
    gamma = 0.9
    g = from_seals(env, gamma=gamma)
    assert g.terminal.tolist() == [False, False, True]
    assert g.mdp.terminal is not None and g.mdp.terminal.tolist() == [False, False, True]
    assert float(g.reward[2]) == 0.0 and float(g.reward_sa[2].abs().sum()) == 0.0
    _, q_vrirl = value_iteration(g.mdp, g.reward)
    t, r = base.transition_matrix, base.reward_matrix
    v = np.zeros(3)
    for _ in range(2000):  # seals' semantics: R(s) paid in s, no value after state 2
        q_seals = r[:, None] + gamma * (t * np.where([False, False, True], 0.0, v)).sum(-1)
        v = q_seals.max(-1)
    live = [0, 1]
    np.testing.assert_allclose(
        q_seals[live], (r[:, None] + gamma * q_vrirl.numpy())[live], rtol=1e-6
    )
    assert q_seals[1].argmax() == q_vrirl[1].argmax()
    assert abs(float(q_vrirl[1, 0] - q_vrirl[1, 1])) > 0.5  # staying and ending now differ
    # Back to seals the terminal state cannot end an episode: refused by name.
    from vrirl.interop import to_seals

    with pytest.raises(ValueError, match="mdp: has terminal states"):
        to_seals(g.mdp, g.reward, horizon=5)


def test_to_seals_steps_a_model_whose_float32_probabilities_do_not_sum_to_1():
    # The model stores float32 probabilities (3 * float32(1/3) - 1 = 3e-8); numpy's choice,
    # which seals samples with, refuses rows more than 1.5e-8 from 1 ("Probabilities do not
    # sum to 1"), so to_seals hands seals rows renormalised in float64.
    from vrirl import TabularMDP
    from vrirl.envs import ObjectGrid
    from vrirl.interop import to_seals

    thirds = TabularMDP(np.tile([0, 1, 2], (3, 1, 1)), np.full((3, 1, 3), 1 / 3), np.eye(3), 0.9)
    grid = ObjectGrid(dims=2, size=5, n_objects=3, slip=0.1, seed=0)
    for mdp, reward in ((thirds, np.zeros(3)), (grid.mdp, grid.reward)):
        env = to_seals(mdp, reward, horizon=10)
        np.testing.assert_allclose(env.transition_matrix.sum(-1), 1.0, rtol=0, atol=1e-15)
        np.testing.assert_allclose(env.transition_matrix, mdp.to_dense().numpy(), atol=1e-7)
        env.reset(seed=0)
        for t in range(30):
            env.step(t % mdp.n_actions)
    back = to_seals(from_seals(_random_env()).mdp, _random_env().reward_matrix, horizon=20)
    np.testing.assert_allclose(back.transition_matrix.sum(-1), 1.0, rtol=0, atol=1e-15)


def test_a_time_limit_shorter_than_the_models_horizon_is_the_horizon():
    # An episode ends at seals' horizon or gymnasium's TimeLimit, whichever comes first.
    from gymnasium.wrappers import TimeLimit

    assert from_seals(gym.make("seals/CliffWorld7x4-v0", max_episode_steps=4)).horizon == 4
    assert from_seals(gym.make("seals/CliffWorld7x4-v0", max_episode_steps=30)).horizon == 9
    assert from_seals(TimeLimit(_random_env(), max_episode_steps=5)).horizon == 5
    assert from_seals(TimeLimit(_random_env(), max_episode_steps=50)).horizon == 20
