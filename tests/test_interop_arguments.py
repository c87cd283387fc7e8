"""Argument checks of the gymnasium and seals interop: integers of any kind are taken,
fractions are refused with the argument's name instead of truncated."""

from __future__ import annotations

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium", reason="the gym extra is not installed")

from vrirl import TabularMDP  # noqa: E402
from vrirl.interop import from_gymnasium, tabular_env, to_seals  # noqa: E402


@pytest.fixture
def lake():
    return from_gymnasium(gym.make("FrozenLake-v1", is_slippery=False))


def test_to_seals_takes_a_horizon_of_any_integer_kind_and_refuses_the_rest(lake):
    pytest.importorskip("seals", reason="the seals extra is not installed")
    full = TabularMDP(lake.mdp.successors, lake.mdp.probs, lake.mdp.features, 0.9)
    for horizon in (10, np.int64(10), np.int32(10), np.array(10)):
        env = to_seals(full, lake.reward, horizon)
        assert env.horizon == 10 and type(env.horizon) is int
    for horizon in (0, -1, 2.5, 10.0, True, "10", None):
        with pytest.raises(ValueError, match=r"^horizon: expected a positive integer, got"):
            to_seals(full, lake.reward, horizon)


@pytest.mark.parametrize("action", [1.5, 3.99, np.float64(2.0), 1.0, np.array(1.5), True])
def test_tabular_env_refuses_a_non_integer_action(lake, action):
    env = tabular_env(lake.mdp, lake.reward, start=lake.start)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"^action: expected an integer, got"):
        env.step(action)


@pytest.mark.parametrize("state", [2.7, 2.0, np.float32(1.5), "2"])
def test_tabular_env_refuses_a_non_integer_start_state(lake, state):
    env = tabular_env(lake.mdp, lake.reward, start=lake.start)
    with pytest.raises(ValueError, match=r"^options\['state'\]: expected an integer, got"):
        env.reset(seed=0, options={"state": state})


def test_tabular_env_takes_integers_of_any_kind_only_in_range(lake):
    # gymnasium's spaces sample numpy integers; a fraction is refused, not truncated, and
    # an integer out of range keeps its own refusal.
    env = tabular_env(lake.mdp, lake.reward, start=lake.start)
    for state in (np.int64(4), np.array(4), np.uint8(4)):
        obs, _ = env.reset(seed=0, options={"state": state})
        assert obs == 4 and type(obs) is int
    env.reset(seed=0, options={"state": 0})
    obs, *_ = env.step(np.int64(2))  # right, on the slip-free lake
    assert obs == 1
    obs, *_ = env.step(np.array(1))  # down
    assert obs == 5
    env.reset(seed=0)
    env.step(env.action_space.sample())  # gymnasium's own samples are numpy integers
    with pytest.raises(ValueError, match=r"^action: expected an integer, got 1.5"):
        env.step(1.5)
    with pytest.raises(ValueError, match=r"^action: 4 is outside \[0, 4\)"):
        env.step(np.int64(4))
    with pytest.raises(ValueError, match=r"^action: -1 is outside \[0, 4\)"):
        env.step(-1)
    with pytest.raises(ValueError, match=r"^options\['state'\]: 16 is outside \[0, 16\)"):
        env.reset(options={"state": np.int64(16)})


def test_a_float32_start_distribution_is_renormalised(lake):
    # float32(1/3) * 3 - 1 = 3e-8 passes the 1e-6 check but not numpy's choice (1.5e-8),
    # which reset() draws the start with: the distribution is kept renormalised in float64.
    full = TabularMDP(np.tile([0, 1, 2], (3, 1, 1)), np.full((3, 1, 3), 1 / 3), np.eye(3), 0.9)
    start = np.full(3, 1 / 3, dtype=np.float32)
    env = tabular_env(full, np.zeros(3), start=start)
    assert env.start.dtype == np.float64 and abs(env.start.sum() - 1.0) <= 1e-15
    starts = {env.reset(seed=i)[0] for i in range(50)}
    assert starts == {0, 1, 2}
    with pytest.raises(ValueError, match="start: expected a probability distribution"):
        tabular_env(full, np.zeros(3), start=[0.5, 0.5, np.nan])
    pytest.importorskip("seals", reason="the seals extra is not installed")
    seals_env = to_seals(full, np.zeros(3), 5, start=start)
    assert abs(seals_env.initial_state_dist.sum() - 1.0) <= 1e-15
    seals_env.reset(seed=0)
    with pytest.raises(ValueError, match="start: expected a probability distribution"):
        to_seals(full, np.zeros(3), 5, start=[0.5, 0.5, np.nan])
