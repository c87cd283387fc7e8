"""Value iteration, demonstrations and the learned reward over sharded states.

``value_iteration_sharded`` runs the same float64 operations on every state as
``value_iteration`` and stops at the same sweep, so V is compared bit for bit; the
demonstrations drawn from ``f* = r + gamma V*`` alone then equal ``ObjectGrid.sample_demos``
draw for draw. The learned reward (eq. 8) of each rank's states and the Pearson from sharded
sums are float32 network outputs compared with the single-process ones.
"""

from __future__ import annotations

import pytest
import torch
import torch.multiprocessing as mp

from conftest import free_port, join_gloo
from vrirl import VRModel
from vrirl.envs import ObjectGrid
from vrirl.envs.shard import object_grid_demos, object_grid_shard
from vrirl.fit.sharded import ShardedObjective, shard_model
from vrirl.metrics import pearson, pearson_sharded
from vrirl.parallel import TabularShard, all_gather_rows, shard_bounds
from vrirl.solvers import value_iteration, value_iteration_sharded

GRID = dict(dims=2, size=7, n_objects=3, slip=0.2, decay=2.0, gamma=0.9, seed=0)
DEMOS = dict(n_trajectories=200, length=6, beta=3.0, seed=5)


@pytest.mark.parametrize("slip", [0.0, 0.3])
@pytest.mark.parametrize("backup", ["max", "logsumexp"])
def test_one_rank_value_iteration_and_demos_equal_the_whole_grid(slip, backup):
    grid = ObjectGrid(dims=2, size=6, n_objects=3, slip=slip, seed=1)
    v_ref, _ = value_iteration(grid.mdp, grid.reward, backup=backup)
    shard = TabularShard.split(grid.mdp, 0, 1)
    v = value_iteration_sharded(grid.mdp, shard, grid.reward, backup=backup, chunk_rows=5)
    assert torch.equal(v, v_ref)
    if backup == "max":
        f_star = grid.reward + grid.gamma * v
        s, a = object_grid_demos(2, 6, slip, f_star, **DEMOS, block=17)
        s_ref, a_ref = grid.sample_demos(**DEMOS)
        assert torch.equal(s, s_ref) and torch.equal(a, a_ref)


def test_value_iteration_sharded_refuses_a_wrong_reward():
    grid = ObjectGrid(dims=2, size=4, n_objects=2, seed=0)
    shard = TabularShard.split(grid.mdp, 0, 1)
    with pytest.raises(ValueError, match="S_own=16"):
        value_iteration_sharded(grid.mdp, shard, torch.zeros(15))
    with pytest.raises(ValueError, match="f_star"):
        object_grid_demos(2, 4, 0.0, torch.zeros(15), 3, 2, 1.0)


def _worker(rank: int, world: int, port: int, path: str) -> None:
    import torch.distributed as dist

    join_gloo(rank, world, port)
    try:
        n_states = GRID["size"] ** GRID["dims"]
        counts = [hi - lo for lo, hi in shard_bounds(n_states, world)]
        part = object_grid_shard(**GRID, rank=rank, world_size=world)
        v = value_iteration_sharded(part.mdp, part.shard, part.reward, chunk_rows=4)
        v_all = all_gather_rows(v, counts)
        f_star = all_gather_rows(part.reward + GRID["gamma"] * v, counts)
        demos = object_grid_demos(GRID["dims"], GRID["size"], GRID["slip"], f_star, **DEMOS)
        # The whole MDP split evenly (no local rows) takes the same path.
        whole = ObjectGrid(**GRID).mdp
        split = TabularShard.split(whole, rank, world)
        lo, hi = split.states
        v_split = all_gather_rows(
            value_iteration_sharded(whole, split, ObjectGrid(**GRID).reward[lo:hi]), counts
        )
        model = shard_model(part.mdp, part.shard, hidden=(16,), device="cpu", seed=1)
        r_own = ShardedObjective(model, part.shard, chunk_rows=5).reward()
        r_all = all_gather_rows(r_own, counts)
        p = pearson_sharded(r_own, part.reward)
        if rank == 0:
            torch.save({"v": v_all, "v_split": v_split, "demos": demos, "r": r_all, "p": p}, path)
        dist.barrier()
    finally:
        dist.destroy_process_group()


def test_sharded_value_iteration_demos_and_reward_equal_one_process(tmp_path):
    # Three ranks: uneven shards (17, 16, 16 states), and a middle rank with halos on
    # both sides.
    world = 3
    path = str(tmp_path / "rank0.pt")
    mp.spawn(_worker, args=(world, free_port(), path), nprocs=world, join=True)
    got = torch.load(path, weights_only=False)
    grid = ObjectGrid(**GRID)
    assert torch.equal(got["v"], grid.v)  # bit for bit: the same sweeps, the same float64
    assert torch.equal(got["v_split"], grid.v)
    s_ref, a_ref = grid.sample_demos(**DEMOS)
    assert torch.equal(got["demos"][0], s_ref) and torch.equal(got["demos"][1], a_ref)
    model = VRModel(grid.mdp, hidden=(16,), device="cpu", seed=1)
    with torch.no_grad():
        r_ref = model.reward()
    assert torch.allclose(got["r"], r_ref, rtol=1e-5, atol=1e-6)
    assert got["p"] == pytest.approx(pearson(got["r"], grid.reward), abs=1e-12)
    assert got["p"] == pytest.approx(pearson(r_ref, grid.reward), abs=1e-5)
