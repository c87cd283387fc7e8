"""The first release's home of data-parallel fitting; its names now live by layer.

- ``vrirl.parallel``: process groups, collectives, ``TabularShard``;
- ``vrirl.fit.sharded``: the sharded objective (``ShardedObjective``, ``shard_model``);
- ``vrirl.envs.shard``: the object grid's sharded builder (``object_grid_shard``).

Every name is re-exported here so that code written against ``vrirl.distributed`` keeps
working.
"""

from __future__ import annotations

from vrirl.envs.shard import GridShard, object_grid_shard
from vrirl.fit.sharded import ShardedObjective, shard_model, sync_standardisation
from vrirl.parallel import (
    DistInfo,
    TabularShard,
    all_gather_rows,
    all_reduce_gradients,
    all_reduce_sum,
    barrier,
    broadcast_module,
    current,
    destroy_distributed,
    distributed,
    gather_rows,
    init_distributed,
    launched,
    shard_bounds,
)

__all__ = [
    "DistInfo",
    "GridShard",
    "ShardedObjective",
    "TabularShard",
    "all_gather_rows",
    "all_reduce_gradients",
    "all_reduce_sum",
    "barrier",
    "broadcast_module",
    "current",
    "destroy_distributed",
    "distributed",
    "gather_rows",
    "init_distributed",
    "launched",
    "object_grid_shard",
    "shard_bounds",
    "shard_model",
    "sync_standardisation",
]
