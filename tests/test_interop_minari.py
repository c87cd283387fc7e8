"""Minari datasets on local disk, written with minari's own API, read back as vrirl
trajectories."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium", reason="the gym extra is not installed")
minari = pytest.importorskip("minari", reason="the minari extra is not installed")
pytest.importorskip("h5py", reason="minari's hdf5 storage (the minari extra) is not installed")

from minari.data_collector import EpisodeBuffer  # noqa: E402

from vrirl.demos import as_pairs  # noqa: E402
from vrirl.interop import from_minari  # noqa: E402

DATASET_ID = "vrirl/frozenlake/random-v0"


def _create(dataset_id: str, buffers: list, env, description: str, low: float = 0.0):
    """A dataset under ``MINARI_DATASETS_PATH`` from ``buffers``, with minari's own API."""
    return minari.create_dataset_from_buffers(
        dataset_id,
        buffers,
        env=env,
        eval_env=env.spec,
        algorithm_name="random",
        author="vrirl tests",
        author_email="tests@example.invalid",
        code_permalink="https://example.invalid/vrirl",
        description=description,
        ref_min_score=low,
        ref_max_score=1.0,
    )


def _episode(env, rng: np.random.Generator, seed: int, max_steps: int | None = None) -> tuple:
    """One uniformly random episode: (observations, actions, rewards, terminations,
    truncations), the last step truncated at ``max_steps`` if the episode has not ended."""
    obs, _ = env.reset(seed=seed)
    observations, actions, rewards, terms, truncs = [obs], [], [], [], []
    t = 0
    while max_steps is None or t < max_steps:
        a = int(rng.integers(env.action_space.n))
        obs, rew, terminated, truncated, _ = env.step(a)
        t += 1
        observations.append(obs)
        actions.append(a)
        rewards.append(rew)
        terms.append(terminated)
        truncs.append(truncated or (t == max_steps and not terminated))
        if terminated or truncated:
            break
    return observations, actions, rewards, terms, truncs


@pytest.fixture
def dataset(tmp_path, monkeypatch):
    """Five random FrozenLake episodes (at most 8 steps) in a dataset under ``tmp_path``,
    and the episodes as recorded."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    env = gym.make("FrozenLake-v1", is_slippery=True)
    rng = np.random.default_rng(0)
    buffers, recorded = [], []
    for ep in range(5):
        observations, actions, rewards, terms, truncs = _episode(env, rng, ep, 8)
        buffers.append(
            EpisodeBuffer(
                id=ep,
                observations=observations,
                actions=actions,
                rewards=rewards,
                terminations=terms,
                truncations=truncs,
                infos={},
            )
        )
        recorded.append((observations, actions))
    ds = _create(DATASET_ID, buffers, env, "random FrozenLake episodes for vrirl's interop tests")
    return ds, recorded, tmp_path / DATASET_ID


def test_a_local_minari_dataset_reads_as_its_episodes(dataset):
    ds, recorded, folder = dataset
    for source in (ds, folder, folder / "data", DATASET_ID):
        states, actions = from_minari(source)
        assert [s.tolist() for s in states] == [list(map(int, o)) for o, _ in recorded]
        assert [a.tolist() for a in actions] == [a for _, a in recorded]
    pairs = as_pairs(states, actions, 16, 4)
    assert len(pairs) == sum(len(a) for _, a in recorded)
    assert pairs.group.unique().numel() == 5


def test_a_dataset_that_is_not_on_disk_is_refused(dataset, tmp_path):
    with pytest.raises(ValueError, match="vrirl does not download datasets"):
        from_minari("vrirl/frozenlake/absent-v0")
    with pytest.raises(TypeError, match="dataset: expected a MinariDataset"):
        from_minari(3)


def test_continuous_actions_are_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=0)
    observations, actions = [obs], []
    for _ in range(3):
        a = env.action_space.sample()
        obs, *_ = env.step(a)
        observations.append(obs)
        actions.append(a)
    buffer = EpisodeBuffer(
        id=0,
        observations=np.array(observations),
        actions=np.array(actions),
        rewards=[0.0] * 3,
        terminations=[False] * 3,
        truncations=[False, False, True],
        infos={},
    )
    ds = _create("vrirl/pendulum/three-steps-v0", [buffer], env, "three steps")
    with pytest.raises(ValueError, match="expected a Discrete action space"):
        from_minari(ds)


def test_a_tuple_observation_space_reads_as_one_row_per_frame(tmp_path, monkeypatch):
    # Blackjack's (sum, dealer card, usable ace): Minari returns one array per part; the
    # callable sees them stacked [L + 1, 3], as state_indices documents (it read a
    # transposed [3, L + 1] array before, silently wrong or of the wrong length).
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    env = gym.make("Blackjack-v1")
    rng = np.random.default_rng(0)
    buffers, recorded = [], []
    for ep in range(6):
        frames, acts, rews, terms, truncs = _episode(env, rng, ep)
        parts = tuple(np.array([f[i] for f in frames]) for i in range(3))
        buffers.append(EpisodeBuffer(id=ep, observations=parts, actions=acts, rewards=rews,
                                     terminations=terms, truncations=truncs, infos={}))  # fmt: skip
        recorded.append((frames, acts))
    ds = _create("vrirl/blackjack/random-v0", buffers, env, "random Blackjack episodes", -1.0)

    def index(o: np.ndarray) -> np.ndarray:
        return o[:, 0] * 22 + o[:, 1] * 2 + o[:, 2]

    states, actions = from_minari(ds, observations=index)
    want = [[f[0] * 22 + f[1] * 2 + f[2] for f in frames] for frames, _ in recorded]
    assert [s.tolist() for s in states] == want
    assert [a.tolist() for a in actions] == [a for _, a in recorded]


class _SpacesEnv(gym.Env):
    """An environment with the class's spaces, whose every frame is a sample of them."""

    observation_space: Any
    action_space: Any

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


class _ShiftedActions(_SpacesEnv):
    observation_space = gym.spaces.Discrete(4)
    action_space = gym.spaces.Discrete(3, start=1)


class _ShiftedObservations(_SpacesEnv):
    observation_space = gym.spaces.Discrete(4, start=10)
    action_space = gym.spaces.Discrete(3)


class _MixedTuple(_SpacesEnv):
    observation_space = gym.spaces.Tuple(
        (gym.spaces.Discrete(3), gym.spaces.Box(0, 5, (2,), dtype=np.float32))
    )
    action_space = gym.spaces.Discrete(2)


def _three_steps(cls: type, observations, actions):
    """A dataset of one three-step episode of ``cls`` (registered: Minari stores its spec)."""
    env_id = f"vrirl-tests/{cls.__name__.strip('_')}-v0"
    if env_id not in gym.registry:  # registering twice warns
        gym.register(env_id, entry_point=f"{__name__}:{cls.__name__}")
    env = gym.make(env_id, disable_env_checker=True)
    buffer = EpisodeBuffer(
        id=0,
        observations=observations,
        actions=actions,
        rewards=[0.0] * 3,
        terminations=[False] * 3,
        truncations=[False, False, True],
        infos={},
    )
    return _create(f"vrirl/{cls.__name__.strip('_').lower()}/three-v0", [buffer], env, "three")


def test_discrete_spaces_that_do_not_start_at_0_are_refused(tmp_path, monkeypatch):
    # Discrete(n, start=k) holds k .. k+n-1: read raw, its values would be indices shifted
    # by k (silently, wherever they stay in range), as from_gymnasium refuses them too.
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    ds = _three_steps(_ShiftedActions, np.array([0, 1, 2, 3]), np.array([1, 2, 3]))
    with pytest.raises(
        ValueError,
        match=r"dataset\.action_space: expected a Discrete space starting at 0, got "
        r"Discrete\(3, start=1\)",
    ):
        from_minari(ds)
    ds = _three_steps(_ShiftedObservations, np.array([10, 11, 13, 12]), np.array([0, 1, 2]))
    with pytest.raises(
        ValueError,
        match=r"dataset\.observation_space: expected a Discrete space starting at 0, got "
        r"Discrete\(4, start=10\)",
    ):
        from_minari(ds)


def test_tuple_parts_of_different_widths_are_one_row_per_frame(tmp_path, monkeypatch):
    # Tuple(Discrete(3), Box(2,)): parts [L + 1] and [L + 1, 2] become rows [L + 1, 3].
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    cells = np.array([0, 1, 2, 0])
    parts = (cells, np.stack([cells, cells + 1], 1).astype(np.float32))
    ds = _three_steps(_MixedTuple, parts, np.array([0, 1, 0]))
    seen = []

    def index(o: np.ndarray) -> np.ndarray:
        seen.append(o)
        return o[:, 0]

    states, actions = from_minari(ds, observations=index)
    assert [s.tolist() for s in states] == [cells.tolist()]
    assert [a.tolist() for a in actions] == [[0, 1, 0]]
    np.testing.assert_array_equal(seen[0], np.stack([cells, cells, cells + 1], 1))
