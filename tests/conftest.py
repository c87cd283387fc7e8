"""Shared fixtures: tiny MDPs with hand-derived answers and random stochastic MDPs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vrirl import TabularMDP
from vrirl.envs import ObjectGrid
from vrirl.metrics import TransitionReward


def random_mdp(
    n_states: int = 30,
    n_actions: int = 4,
    k: int = 3,
    d: int = 5,
    gamma: float = 0.9,
    seed: int = 0,
    n_extra_rows: int = 0,
) -> TabularMDP:
    """A random stochastic MDP with K successors per (s, a); extra rows make it partial."""
    rng = np.random.default_rng(seed)
    n_rows = n_states + n_extra_rows
    succ = rng.integers(0, n_rows if n_extra_rows else n_states, size=(n_states, n_actions, k))
    probs = rng.dirichlet(np.ones(k), size=(n_states, n_actions))
    feats = rng.normal(size=(n_rows, d))
    return TabularMDP(succ, probs, feats, gamma)


@pytest.fixture
def two_state_mdp() -> TabularMDP:
    """States {0, 1}; action 0 stays, action 1 switches; one-hot features; gamma 0.9."""
    succ = np.array([[[0], [1]], [[1], [0]]])
    probs = np.ones((2, 2, 1))
    return TabularMDP(succ, probs, np.eye(2), 0.9)


@pytest.fixture(autouse=True)
def _deterministic() -> None:
    torch.manual_seed(0)


def write_grid_files(mdp_file, demo_file, size: int, n_objects: int, seed: int, n_demos: int):
    """A 2-D object grid and its demonstrations as the ``.npz`` files ``vrirl fit`` reads."""
    grid = ObjectGrid(dims=2, size=size, n_objects=n_objects, seed=seed)
    m = grid.mdp
    np.savez(
        mdp_file,
        successors=m.successors.numpy(),
        probs=m.probs.numpy(),
        features=m.features.numpy(),
        gamma=m.gamma,
        true_reward=grid.reward.numpy(),
    )
    s, a = grid.sample_demos(n_demos, 5, beta=3.0, seed=0)
    np.savez(demo_file, states=s.numpy(), actions=a.numpy())
    return mdp_file, demo_file


@pytest.fixture
def one_thread():
    """Small tensors gain nothing from intra-op threads, and a busy machine makes them slow
    (test modules opt in with ``pytestmark = pytest.mark.usefixtures("one_thread")``)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def dense_reward(
    reward: TransitionReward | np.ndarray, n_states: int, n_actions: int
) -> np.ndarray:
    """``R(s, a, s')`` as a dense ``[S, A, S]`` array from any accepted form."""
    out = np.zeros((n_states, n_actions, n_states))
    if isinstance(reward, TransitionReward):
        for part, add in (
            (reward.departure, lambda v: v[:, None, None]),
            (reward.action, lambda v: v[:, :, None]),
            (reward.arrival, lambda v: v[None, None, :]),
        ):
            if part is not None:
                out = out + add(np.asarray(part, dtype=np.float64))
        return out
    r = np.asarray(reward, dtype=np.float64)
    if r.ndim == 1:
        return out + r[None, None, :]
    if r.ndim == 2:
        return out + r[:, :, None]
    return out + r


def free_port() -> int:
    """A TCP port free on this machine now, for a gloo group's rendezvous."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def join_gloo(rank: int, world: int, port: int, timeout_s: float = 60.0) -> None:
    """Join a gloo group of ``world`` ranks on one thread each (``mp.spawn``'s workers),
    with a timeout: a hang fails the test, not the suite."""
    import datetime

    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group(
        "gloo",
        init_method=f"tcp://127.0.0.1:{port}",
        rank=rank,
        world_size=world,
        timeout=datetime.timedelta(seconds=timeout_s),
    )
