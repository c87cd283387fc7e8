"""imitation interop with the real library: Trajectory sequences in, the learned reward out
as a RewardNet in imitation's wrappers, and an IRL fit from demonstrations sampled in a
gymnasium environment."""

from __future__ import annotations

import numpy as np
import pytest
import torch

gym = pytest.importorskip("gymnasium", reason="the gym extra is not installed")
pytest.importorskip("imitation", reason="the imitation extra is not installed")

from imitation.data.types import Trajectory, TrajectoryWithRew  # noqa: E402
from imitation.rewards.reward_nets import NormalizedRewardNet, RewardNet  # noqa: E402
from imitation.rewards.reward_wrapper import RewardVecEnvWrapper  # noqa: E402
from imitation.util.networks import RunningNorm  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

from vrirl import VRModel, fit_irl, policy_evaluation, value_iteration  # noqa: E402
from vrirl.demos import as_pairs  # noqa: E402
from vrirl.interop import from_gymnasium, from_imitation, reward_net, state_indices  # noqa: E402
from vrirl.solvers import greedy_policy  # noqa: E402


def _rollouts(env, policy: np.ndarray, n: int, seed: int, with_rew: bool = False):
    """``n`` episodes of ``policy [S, A]`` in ``env`` as imitation trajectories."""
    rng = np.random.default_rng(seed)
    out = []
    for ep in range(n):
        obs, _ = env.reset(seed=seed + ep)
        observations, actions, rewards = [obs], [], []
        while True:
            a = int(rng.choice(policy.shape[1], p=policy[obs]))
            obs, rew, terminated, truncated, _ = env.step(a)
            observations.append(obs)
            actions.append(a)
            rewards.append(rew)
            if terminated or truncated:
                break
        kwargs = dict(obs=np.array(observations), acts=np.array(actions), infos=None)
        if with_rew:
            out.append(TrajectoryWithRew(**kwargs, terminal=terminated, rews=np.array(rewards)))
        else:
            out.append(Trajectory(**kwargs, terminal=terminated))
    return out


def test_trajectories_become_per_trajectory_arrays():
    env = gym.make("FrozenLake-v1")
    uniform = np.full((16, 4), 0.25)
    trajs = _rollouts(env, uniform, 20, seed=0, with_rew=True)
    states, actions = from_imitation(trajs)
    assert len(states) == len(actions) == 20
    for traj, s, a in zip(trajs, states, actions, strict=True):
        assert s.dtype == np.int64 and a.dtype == np.int64
        assert s.tolist() == traj.obs.tolist() and a.tolist() == traj.acts.tolist()
    assert len({len(a) for a in actions}) > 1  # episodes of different lengths
    pairs = as_pairs(states, actions, 16, 4)
    assert len(pairs) == sum(len(t) for t in trajs)
    assert pairs.group.max() == 19


def test_vector_observations_map_to_states_through_a_table():
    seals = pytest.importorskip("seals", reason="the seals extra is not installed")
    from seals.diagnostics.random_trans import RandomTransitionEnv

    env = RandomTransitionEnv(
        n_states=8,
        n_actions=2,
        branch_factor=2,
        horizon=6,
        random_obs=True,
        obs_dim=3,
        generator_seed=1,
    )
    assert seals is not None
    env.reset(seed=0)
    obs_list, acts, true_states = [env.obs_from_state(env.state)], [], [int(env.state)]
    for t in range(6):
        obs, *_ = env.step(t % 2)
        obs_list.append(obs)
        acts.append(t % 2)
        true_states.append(int(env.state))
    traj = Trajectory(obs=np.array(obs_list), acts=np.array(acts), infos=None, terminal=True)
    states, actions = from_imitation([traj], observations=env.observation_matrix)
    assert states[0].tolist() == true_states and actions[0].tolist() == acts
    with pytest.raises(ValueError, match="are not state indices; pass observations="):
        from_imitation([traj])
    with pytest.raises(ValueError, match=r"obs\[0\] = \[9\.0, 9\.0, 9\.0\] is no row"):
        state_indices(np.full((1, 3), 9.0), env.observation_matrix)
    # Observations rounded to float32 on the way still name their states.
    rounded = np.array(obs_list, dtype=np.float32)
    assert state_indices(rounded, env.observation_matrix).tolist() == true_states
    # A callable works as well.
    assert state_indices(np.array([[1], [3]]), lambda o: o[:, 0]).tolist() == [1, 3]


def test_bad_trajectories_are_refused_by_name():
    with pytest.raises(TypeError, match=r"trajectories\[0\]: expected an imitation Trajectory"):
        from_imitation([(np.zeros(2), np.zeros(1))])
    with pytest.raises(ValueError, match="trajectories: none given"):
        from_imitation([])
    traj = Trajectory(obs=np.array([0, 1]), acts=np.array([[0.5, 0.2]]), infos=None, terminal=True)
    with pytest.raises(ValueError, match=r"trajectories\[0\]\.acts: expected Discrete actions"):
        from_imitation([traj])


# ---------------------------------------------------------------------------- rewards out
# imitation 1.0's RewardVecEnvWrapper warns for every scalar (Discrete) observation it
# re-wraps, a harmless note about its own types; only that message is ignored here.
@pytest.mark.filterwarnings("ignore:tried to wrap <class 'numpy.int64'>:UserWarning")
def test_the_reward_net_pays_the_arrival_reward_in_imitations_vec_env_wrapper():
    r = np.linspace(-1.0, 1.0, 16)
    net = reward_net(r, action_space=gym.spaces.Discrete(4))
    assert isinstance(net, RewardNet)
    venv = DummyVecEnv([lambda: gym.make("FrozenLake-v1")])
    wrapped = RewardVecEnvWrapper(venv, reward_fn=net.predict_processed)
    wrapped.seed(0)
    wrapped.reset()
    rng = np.random.default_rng(0)
    dones = 0
    for _ in range(300):
        obs, rews, done, infos = wrapped.step(rng.integers(4, size=1))
        arrived = infos[0]["terminal_observation"] if done[0] else obs[0]
        assert rews[0] == pytest.approx(r[int(arrived)])  # also on arriving in a terminal
        dones += int(done[0])
    assert dones > 5
    # And under imitation's normalising wrapper.
    normed = NormalizedRewardNet(net, normalize_output_layer=RunningNorm)
    out = normed.predict_processed(
        np.array([0, 1]),
        np.array([0, 0]),
        np.array([2, 3]),
        np.array([False, False]),
        update_stats=True,
    )
    assert out.shape == (2,) and np.isfinite(out).all()


def test_a_vrmodel_reward_net_keeps_its_gradients():
    lake = from_gymnasium(gym.make("FrozenLake-v1"))
    model = VRModel(lake.mdp, hidden=(8,), seed=0)
    net = reward_net(model)
    assert net.observation_space == gym.spaces.Discrete(16)
    assert net.action_space == gym.spaces.Discrete(4)
    state, action, nxt, done = net.preprocess(
        np.array([0, 4]), np.array([1, 2]), np.array([4, 5]), np.array([False, True])
    )
    out = net(state, action, nxt, done)
    with torch.no_grad():
        want = model.reward()[torch.tensor([4, 5])]
    assert torch.allclose(out, want)
    out.sum().backward()
    assert all(p.grad is not None for p in model.parameters())
    with pytest.raises(ValueError, match="action_space: required with a reward table"):
        reward_net(np.zeros(16))


def test_a_box_observation_space_needs_the_observation_table():
    table = np.eye(4, 3, dtype=np.float32) + 0.5
    box = gym.spaces.Box(low=-10, high=10, shape=(3,))
    net = reward_net(
        np.arange(4.0),
        observation_space=box,
        action_space=gym.spaces.Discrete(2),
        observations=table,
    )
    got = net.predict(table[[1, 0]], np.zeros(2), table[[3, 2]], np.zeros(2))
    assert got.tolist() == [3.0, 2.0]
    with pytest.raises(ValueError, match="observations: required for a Box observation space"):
        reward_net(np.arange(4.0), observation_space=box, action_space=gym.spaces.Discrete(2))


# ------------------------------------------------------------------------ IRL end to end
def test_irl_from_gym_demonstrations_recovers_a_reward_that_plans_optimally():
    """Boltzmann demonstrations sampled in slippery FrozenLake, through imitation
    Trajectories, fit by vrirl on the converted model: planning with the recovered reward
    reaches the goal as often as the optimal policy."""
    env = gym.make("FrozenLake-v1", is_slippery=True)
    lake = from_gymnasium(env, gamma=0.9)
    v_opt, q_opt = value_iteration(lake.mdp, lake.episodic_reward())
    policy = torch.softmax(100.0 * q_opt, -1).numpy()
    states, actions = from_imitation(_rollouts(env, policy, 300, seed=0))
    model = VRModel(lake.mdp, hidden=(32,), seed=0)
    fit_irl(model, states, actions, beta=1.0, steps=200, eval_every=50, seed=0)
    with torch.no_grad():
        r = model.reward().double()
    _, q = value_iteration(lake.mdp, r)
    live = ~lake.terminal
    assert bool((greedy_policy(q) == greedy_policy(q_opt))[live].all())
    v = policy_evaluation(lake.mdp, lake.episodic_reward(), greedy_policy(q))
    assert float(v[0]) == pytest.approx(float(v_opt[0]), rel=1e-6)


def test_an_integer_observation_table_matches_only_its_own_rows():
    """Observations were cast to an integer table's dtype before matching: 0.7 read as 0,
    and [0.7, 0.2] silently became state 0."""
    table = np.array([[0, 0], [0, 1], [1, 0], [1, 1]])
    assert state_indices(np.array([[1.0, 0.0], [0.0, 1.0]]), table).tolist() == [2, 1]
    assert state_indices(np.array([[1, 1]]), table).tolist() == [3]
    for obs in ([[0.7, 0.2]], [[0.999, 1.0]]):
        with pytest.raises(ValueError, match=r"obs\[0\] = .* is no row of observations"):
            state_indices(np.array(obs), table)


def test_the_reward_net_refuses_a_table_or_state_it_cannot_read():
    lake = from_gymnasium(gym.make("FrozenLake-v1"))
    acts = gym.spaces.Discrete(4)
    # An [S, A] table was flattened into S * A states' rewards.
    with pytest.raises(ValueError, match=r"reward: expected a table \[S\] .*got shape \[16, 4\]"):
        reward_net(lake.reward_sa, action_space=acts)
    with pytest.raises(ValueError, match=r"observation_space: Discrete\(9\) for a reward of 16"):
        reward_net(lake.reward, observation_space=gym.spaces.Discrete(9), action_space=acts)
    column = reward_net(lake.reward[:, None], action_space=acts)  # [S, 1] is [S]
    assert column.n_states == 16
    net = reward_net(lake.reward, action_space=acts)
    with pytest.raises(ValueError, match=r"next_state: indices must lie in \[0, S=16\)"):
        net(torch.zeros(1), torch.zeros(1), torch.tensor([16]), torch.zeros(1))


def test_to_imitation_names_a_row_without_actions():
    from vrirl.interop import to_imitation

    states = np.array([[0, 1, 2], [3, -1, -1]])
    actions = np.array([[0, 1], [-1, -1]])
    with pytest.raises(ValueError, match=r"actions\[1\]: no action"):
        to_imitation(states, actions)
    assert len(to_imitation(states[:1], actions[:1])) == 1
