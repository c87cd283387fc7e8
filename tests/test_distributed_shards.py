"""Sharded fits on the inputs the even split of a whole MDP does not exercise.

A partial model's trajectories that end in an unmodelled row, a contiguous split other
than ``shard_bounds``', and rewards of the wrong length (or of one rank's part only): two
gloo processes either equal one process or refuse alike on every rank, never leaving a
rank waiting in a collective (each group has a 30 s timeout, so a hang fails the test).
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from conftest import free_port, join_gloo
from vrirl import VRModel, fit_irl, fit_rl
from vrirl.envs.shard import object_grid_shard
from vrirl.mdp import TabularMDP
from vrirl.parallel import TabularShard, all_gather_rows, shard_bounds
from vrirl.solvers import value_iteration, value_iteration_sharded

REL = 1e-5  # float32 sums in another order, as in test_distributed


def _params(model: VRModel) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in model.parameters()])


def _rel(x: torch.Tensor, ref: torch.Tensor) -> float:
    return float((x - ref).abs().max() / ref.abs().max())


def _spawn(worker: Any, folder: str) -> None:
    """Run ``worker(rank, folder)`` on 2 gloo ranks, one thread each."""
    mp.spawn(_run, args=(worker, free_port(), folder), nprocs=2, join=True)


def _run(rank: int, worker: Any, port: int, folder: str) -> None:
    import torch.distributed as dist

    join_gloo(rank, 2, port, timeout_s=30.0)
    try:
        worker(rank, folder)
        # Leave together: a rank that tears gloo down while its peer is busy can abort.
        dist.barrier()
    finally:
        dist.destroy_process_group()


def _said(call: Any) -> str:
    """``"ran"``, or the message of the ``ValueError`` that ``call()`` raised."""
    try:
        call()
    except ValueError as exc:
        return str(exc)
    return "ran"


# ------------------------------------------------------- a partial model's final states
def _partial() -> tuple[TabularMDP, np.ndarray, np.ndarray]:
    """S=4 modelled states of N=6 rows; trajectories ``[3, 4]`` ending in rows 5, 5, 4."""
    rng = np.random.default_rng(0)
    n_states, n_rows, n_actions = 4, 6, 2
    mdp = TabularMDP(
        rng.integers(0, n_rows, (n_states, n_actions)),
        np.ones((n_states, n_actions), np.float32),
        rng.normal(size=(n_rows, 2)).astype(np.float32),
        0.9,
    )
    states = np.array([[0, 1, 2, 5], [3, 2, 1, 5], [1, 0, 3, 4]])
    actions = np.array([[0, 1, 0], [1, 1, 0], [0, 0, 1]])
    return mdp, states, actions


def _partial_fit(chunk_rows: int | None = None) -> torch.Tensor:
    mdp, states, actions = _partial()
    model = VRModel(mdp, hidden=(4,), seed=0, device="cpu")
    fit_irl(model, states, actions, steps=5, holdout=0.0, chunk_rows=chunk_rows)
    return _params(model)


def _partial_worker(rank: int, folder: str) -> None:
    params = _partial_fit()  # every rank fits (collectives); rank 0 saves
    if rank == 0:
        torch.save(params, f"{folder}/two.pt")


def test_sharded_fit_takes_trajectories_ending_in_an_unmodelled_row(tmp_path):
    # A final state in [S, N) was range-checked against S on the sharded and chunked
    # paths alone: "states[0, 3] = 5 is outside [0, 4)" where the default path fitted.
    one = _partial_fit()
    assert _rel(_partial_fit(chunk_rows=2), one) < REL
    _spawn(_partial_worker, str(tmp_path))  # two ranks shard automatically
    assert _rel(torch.load(tmp_path / "two.pt"), one) < REL


# ------------------------------------------------------------ another contiguous split
def _seven() -> tuple[TabularMDP, torch.Tensor]:
    """An S=7 MDP (shard_bounds splits it (0, 4), (4, 7)) and a reward ``[7]``."""
    rng = np.random.default_rng(0)
    mdp = TabularMDP(
        rng.integers(0, 7, (7, 3, 2)),
        rng.dirichlet(np.ones(2), (7, 3)).astype(np.float32),
        rng.normal(size=(7, 3)).astype(np.float32),
        0.9,
    )
    return mdp, torch.from_numpy(np.random.default_rng(5).normal(size=7))


def _split_shard(mdp: TabularMDP, spans: list[tuple[int, int]], rank: int) -> TabularShard:
    rows = shard_bounds(mdp.n_rows, 2)
    return TabularShard(
        states=spans[rank],
        global_states=spans[rank],
        n_states=mdp.n_states,
        rows=rows[rank],
        row_counts=tuple(hi - lo for lo, hi in rows),
        rank=rank,
        world_size=2,
    )


RL = dict(steps=10, eval_every=5, optimizer="adam", lr=1e-2)  # Neumann-preconditioned


def _uneven_worker(rank: int, folder: str) -> None:
    mdp, reward = _seven()
    shard = _split_shard(mdp, [(0, 3), (3, 7)], rank)
    shard.check(mdp)  # a valid shard, not shard_bounds' split
    lo, hi = shard.states
    v = all_gather_rows(value_iteration_sharded(mdp, shard, reward[lo:hi]), [3, 4])
    model = VRModel(mdp, hidden=(8,), device="cpu", seed=3)
    fit_rl(model, reward, shard=shard, **RL)
    # Spans out of rank order: refused on every rank, by VI and by the preconditioned fit.
    swapped = _split_shard(mdp, [(3, 7), (0, 3)], rank)
    slo, shi = swapped.states
    said = [
        _said(lambda: value_iteration_sharded(mdp, swapped, reward[slo:shi])),
        _said(lambda: fit_rl(VRModel(mdp, hidden=(8,), device="cpu"), reward, **RL, shard=swapped)),
    ]
    with open(f"{folder}/said{rank}.json", "w") as fh:
        json.dump(said, fh)
    if rank == 0:
        torch.save({"v": v, "p": _params(model)}, f"{folder}/two.pt")


def test_a_split_other_than_shard_bounds_fits_like_one_process(tmp_path):
    # The state vector was gathered with shard_bounds' counts (4, 3) whatever the split:
    # value iteration was off by up to 8.2 and the preconditioned RL fit silently wrong.
    _spawn(_uneven_worker, str(tmp_path))
    got = torch.load(tmp_path / "two.pt")
    mdp, reward = _seven()
    assert torch.allclose(got["v"], value_iteration(mdp, reward)[0], rtol=0, atol=1e-9)
    model = VRModel(mdp, hidden=(8,), device="cpu", seed=3)
    fit_rl(model, reward, **RL)
    assert _rel(got["p"], _params(model)) < REL
    for rank in range(2):
        said = json.loads((tmp_path / f"said{rank}.json").read_text())
        for text in said:
            assert text.startswith("shard: the ranks' global states [(3, 7), (0, 3)]"), text
            assert "contiguously in rank order" in text


# ------------------------------------------------------------------------------ rewards
GRID = dict(dims=2, size=3, n_objects=2, seed=0)  # S=9: parts of 5 and 4 states


def _rewards_worker(rank: int, folder: str) -> None:
    rng = np.random.default_rng(0)
    mdp8 = TabularMDP(
        rng.integers(0, 8, (8, 3, 2)),
        rng.dirichlet(np.ones(2), (8, 3)).astype(np.float32),
        rng.normal(size=(8, 3)).astype(np.float32),
        0.9,
    )
    mdp7, _ = _seven()
    part = object_grid_shard(**GRID, rank=rank, world_size=2)
    whole = np.zeros(9)
    whole[8] = np.nan  # in rank 1's part only

    def fit(mdp: TabularMDP, rewards: Any, **kw: Any) -> str:
        model = VRModel(mdp, hidden=(4,), seed=0, device="cpu")
        return _said(lambda: fit_rl(model, rewards, steps=2, optimizer="adam", **kw))

    said = [
        fit(mdp8, np.arange(4.0)),  # S_own of the automatic split (4 and 4)
        fit(mdp7, np.ones(4)),  # S_own of rank 0 alone (4 and 3)
        fit(part.mdp, np.ones(5), shard=part.shard),  # a bigger MDP's part: rank 0's length
        fit(part.mdp, whole, shard=part.shard),  # NaN in rank 1's part
        fit(part.mdp, part.reward, shard=part.shard),  # each rank its own part: accepted
    ]
    with open(f"{folder}/said{rank}.json", "w") as fh:
        json.dump(said, fh)


def test_rewards_of_one_ranks_part_are_refused_alike_on_every_rank(tmp_path):
    # [S_own] rewards were taken on any shard: under the automatic split each rank fitted
    # the same first S_own values as its own, and where only one rank's length matched,
    # the other raised while it waited in RewardScale's all-reduce (a hang).
    _spawn(_rewards_worker, str(tmp_path))
    said = [json.loads((tmp_path / f"said{r}.json").read_text()) for r in range(2)]
    for rank in range(2):
        auto8, auto7, _, _, ok = said[rank]
        assert auto8 == "rewards: expected S=8 values, got 4"
        assert auto7 == "rewards: expected S=7 values, got 4"
        assert ok == "ran"
    assert said[0][2] == "rewards: refused on rank 1 (its message says why)"
    assert said[1][2] == "rewards: expected S=9 values, or this rank's S_own=4, got 5"
    assert said[0][3] == "rewards: refused on rank 1 (its message says why)"
    assert said[1][3] == "rewards: contains non-finite values"


def _value_iteration_worker(rank: int, folder: str) -> None:
    part = object_grid_shard(**GRID, rank=rank, world_size=2)
    reward = part.reward.clone()
    if rank == 1:
        reward[0] = float("nan")  # one rank's part only
    said = [
        _said(lambda: value_iteration_sharded(part.mdp, part.shard, reward)),
        _said(lambda: value_iteration_sharded(part.mdp, part.shard, reward[: 1 + rank])),
        _said(lambda: value_iteration_sharded(part.mdp, part.shard, part.reward)),
    ]
    with open(f"{folder}/said{rank}.json", "w") as fh:
        json.dump(said, fh)


def test_value_iteration_refuses_one_ranks_bad_reward_on_every_rank(tmp_path):
    # A NaN or a wrong length in one rank's part was refused by that rank alone, before
    # the first sweep; the other waited in the sweep's all-gather (a hang).
    _spawn(_value_iteration_worker, str(tmp_path))
    said = [json.loads((tmp_path / f"said{r}.json").read_text()) for r in range(2)]
    assert said[0][0] == "reward: refused on rank 1 (its message says why)"
    assert said[1][0].startswith("reward: ") and "finite" in said[1][0]
    for rank in range(2):
        assert said[rank][1].startswith("reward: ")
        assert said[rank][2] == "ran"


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(pytest.main([__file__, "-q"]))


def _memory_gate_worker(rank: int, folder: str) -> None:
    import argparse

    from vrirl.cli.common import CliError, memory_gate
    from vrirl.memory import MemoryPlan

    def plan_for(world: int, chunk_rows: int | None) -> MemoryPlan:
        # Each rank reads its own node's available memory: rank 1's is short.
        return MemoryPlan({"tables": 2**30}, available=2**20 if rank == 1 else 2**40)

    args = argparse.Namespace(chunk_rows=None, max_memory=None, quiet=True)
    try:
        memory_gate(args, plan_for, 2, rank == 0)
        said = "ran"
    except CliError as exc:
        said = str(exc)
    with open(f"{folder}/said{rank}.json", "w") as fh:
        json.dump(said, fh)


def test_memory_gate_refuses_on_every_rank_when_one_ranks_memory_is_short(tmp_path):
    # Rank 1 refused its plan alone and ended; rank 0 went on into the fit, where it
    # waited in the first collective until the group's timeout (a hang).
    _spawn(_memory_gate_worker, str(tmp_path))
    said = [json.loads((tmp_path / f"said{r}.json").read_text()) for r in range(2)]
    assert said[0] == "memory plan: refused on rank 1 (its message says why)"
    assert said[1] != "ran" and "GiB" in said[1]
