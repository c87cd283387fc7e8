"""Process groups, collectives and shards on ``torch.distributed`` (the parallel layer).

Under ``torchrun`` every rank runs the same fit. This module holds what the fits need to
take part: where this process stands (``current``), the process group's set-up and
teardown, the few collectives the fits use (sums of floats and of gradients, broadcasts,
an autograd-aware all-gather of f's rows), and ``TabularShard``, the description of one
rank's contiguous part of a tabular problem. The maths of a sharded fit lives in
``vrirl.fit.sharded``; the object grid's sharded builder in ``vrirl.envs.shard``.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.distributed.nn.functional import all_gather

from vrirl.device import resolve_device
from vrirl.mdp import TabularMDP

__all__ = [
    "DistInfo",
    "TabularShard",
    "all_gather_rows",
    "all_reduce_gradients",
    "all_reduce_max",
    "all_reduce_mod64",
    "all_reduce_sum",
    "barrier",
    "blocks",
    "broadcast_module",
    "current",
    "destroy_distributed",
    "distributed",
    "gather_rows",
    "init_distributed",
    "launched",
    "refuse_together",
    "same_on_every_rank",
    "same_settings_on_every_rank",
    "shard_bounds",
]

# The variables torchrun (and torch.distributed.launch) set for every worker.
_LAUNCH_VARS = ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")


# ----------------------------------------------------------------------- process groups
@dataclass(frozen=True)
class DistInfo:
    """Where this process stands: ``rank`` of ``world_size``, ``local_rank`` on its node."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        """True on rank 0, the rank that prints and writes files."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        """True when more than one rank takes part."""
        return self.world_size > 1


def launched() -> bool:
    """True when the environment variables of ``torchrun`` are set (a launched worker)."""
    return all(name in os.environ for name in _LAUNCH_VARS)


def current() -> DistInfo:
    """The initialised process group's view of this process (a single rank if none)."""
    if not (dist.is_available() and dist.is_initialized()):
        return DistInfo()
    world = dist.get_world_size()
    return DistInfo(
        rank=dist.get_rank(),
        world_size=world,
        local_rank=int(os.environ.get("LOCAL_RANK", 0)),
        local_world_size=int(os.environ.get("LOCAL_WORLD_SIZE", world)),
        backend=str(dist.get_backend()),
    )


def init_distributed(
    device: str | torch.device | None = "auto", timeout_s: float = 1800.0
) -> tuple[DistInfo, torch.device]:
    """Join the process group ``torchrun`` describes; return this rank and its device.

    Outside a launcher this is a no-op that returns a single rank and ``resolve_device``'s
    device. On CUDA each rank takes GPU ``LOCAL_RANK`` and the NCCL backend; on CPU the
    gloo backend. Raises ``ValueError`` when CUDA is asked for but missing, or when a node
    has fewer GPUs than ranks.
    """
    dev = resolve_device(device)
    if not launched() or (dist.is_available() and dist.is_initialized()):
        info = current()
        if dev.type == "cuda" and info.active:
            dev = torch.device("cuda", info.local_rank)
        return info, dev
    if not dist.is_available():  # pragma: no cover - every supported build has it
        raise ValueError("torch.distributed is not available in this build of PyTorch")
    local_rank = int(os.environ.get("LOCAL_RANK", 0))
    kwargs: dict[str, Any] = {"timeout": timedelta(seconds=timeout_s)}
    if dev.type == "cuda":
        n_gpus = torch.cuda.device_count()
        if local_rank >= n_gpus:
            raise ValueError(
                f"device: rank {local_rank} on this node has no GPU of its own "
                f"({n_gpus} visible); start at most {n_gpus} ranks per node"
            )
        dev = torch.device("cuda", local_rank)
        torch.cuda.set_device(dev)
        kwargs["backend"] = "nccl"
        kwargs["device_id"] = dev  # binds the communicator to this rank's GPU up front
    else:
        kwargs["backend"] = "gloo"
    dist.init_process_group(**kwargs)
    return current(), dev


def destroy_distributed() -> None:
    """Leave the process group (no-op when none is initialised)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


@contextmanager
def distributed(
    device: str | torch.device | None = "auto",
) -> Iterator[tuple[DistInfo, torch.device]]:
    """``with distributed("auto") as (info, device):`` init under torchrun, destroy after."""
    owned = launched() and not (dist.is_available() and dist.is_initialized())
    info, dev = init_distributed(device)
    try:
        yield info, dev
    finally:
        if owned:
            destroy_distributed()


# -------------------------------------------------------------------------- collectives
def _world() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def barrier() -> None:
    """Wait for every rank (no-op on one)."""
    if _world() > 1:
        dist.barrier()


def all_reduce_sum(values: Sequence[float], device: torch.device | str = "cpu") -> list[float]:
    """The sums over ranks of a few numbers, in float64 (identity on one rank)."""
    if _world() == 1:
        return [float(v) for v in values]
    t = torch.tensor([float(v) for v in values], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return t.tolist()


def all_reduce_max(values: Sequence[float], device: torch.device | str = "cpu") -> list[float]:
    """The maxima over ranks of a few numbers, in float64 (identity on one rank)."""
    if _world() == 1:
        return [float(v) for v in values]
    t = torch.tensor([float(v) for v in values], dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return t.tolist()


def all_reduce_mod64(values: Sequence[int], device: torch.device | str = "cpu") -> list[int]:
    """The sums over ranks of a few integers modulo 2^64, exactly (identity on one rank).

    Values and results are in ``[0, 2^64)``; int64 addition wraps, which is the sum
    modulo 2^64 in two's complement.
    """
    if _world() == 1:
        return [int(v) % _MOD64 for v in values]
    signed = [int(v) % _MOD64 - (_MOD64 if int(v) % _MOD64 >= 1 << 63 else 0) for v in values]
    t = torch.tensor(signed, dtype=torch.int64, device=device)
    dist.all_reduce(t)
    return [int(v) % _MOD64 for v in t.tolist()]


_MOD64 = 1 << 64


def same_on_every_rank(values: dict[str, int], device: torch.device | str = "cpu") -> None:
    """Raise ``ValueError`` on every rank when the ranks hold different ``values`` (flags
    or small integers by name); a no-op on one rank. For the arguments that decide whether
    a rank enters a collective (a checkpoint's fingerprints, a resume's step comparison):
    a rank given them beside one not would otherwise wait for it until the timeout."""
    if _world() == 1:
        return
    mine = [float(v) for v in values.values()]
    high = all_reduce_max(mine, device)
    low = [-v for v in all_reduce_max([-v for v in mine], device)]
    differ = [name for name, hi, lo in zip(values, high, low, strict=True) if hi != lo]
    if differ:
        given = ", ".join(f"{name}={int(v)}" for name, v in zip(values, mine, strict=True))
        raise ValueError(
            f"{', '.join(differ)}: the ranks were given different values (rank "
            f"{dist.get_rank()}: {given}); every rank must pass the same (only rank 0 writes "
            "a checkpoint, every rank reads it)"
        )


def same_settings_on_every_rank(
    settings: dict[str, Any], device: torch.device | str = "cpu"
) -> None:
    """Raise ``ValueError`` on every rank, naming the keys, where the ranks hold different
    ``settings`` (a fit's arguments and data fingerprints, any JSON-able values); a no-op
    on one rank. Each value is compared by a 48-bit hash of its JSON text (exact in the
    float64 all-reduce), in one collective for all of them.

    For the arguments of one sharded fit: each rank holds its own states' rows of it, so
    a seed, a hold-out or demonstrations that differ by rank make no error of their own,
    just a fit that equals no single-process one (each rank draws its own hold-out).
    """
    if _world() == 1:
        return
    hashes = [_setting_hash(v) for v in settings.values()]
    both = all_reduce_max([*hashes, *(-h for h in hashes)], device)
    n = len(hashes)
    differ = [name for name, hi, lo in zip(settings, both[:n], both[n:], strict=True) if hi != -lo]
    if differ:
        raise ValueError(
            f"{', '.join(differ)}: the ranks were given different values; every rank of a "
            "sharded fit must pass the same arguments and demonstrations (each holds its "
            "own states' rows of one fit)"
        )


def _setting_hash(value: Any) -> float:
    text = json.dumps(value, sort_keys=True, default=repr).encode()
    return float(int.from_bytes(hashlib.blake2b(text, digest_size=6).digest(), "big"))


def refuse_together(
    error: ValueError | None, name: str, device: torch.device | str = "cpu"
) -> None:
    """Raise ``ValueError`` on every rank when any rank refused (``error`` is its own
    refusal, None where it accepted); a no-op when none did. One all-reduce of a flag per
    rank: a check whose outcome depends on the rank (its own part of an argument) would
    otherwise end one rank while the others wait in their next collective until the
    timeout. A rank that refused raises its own ``error``; the others name ``name`` and
    the first rank that refused."""
    if _world() == 1:
        if error is not None:
            raise error
        return
    flags = [0.0] * _world()
    flags[dist.get_rank()] = float(error is not None)
    refused = [r for r, flag in enumerate(all_reduce_max(flags, device)) if flag]
    if error is not None:
        raise error
    if refused:
        raise ValueError(f"{name}: refused on rank {refused[0]} (its message says why)")


def broadcast_module(module: nn.Module, src: int = 0) -> None:
    """Copy rank ``src``'s parameters and buffers to every rank (in place)."""
    if _world() == 1:
        return
    with torch.no_grad():
        for t in itertools.chain(module.parameters(), module.buffers()):
            dist.broadcast(t.data, src)


def all_reduce_gradients(
    params: Sequence[torch.Tensor], extra: Sequence[float] = ()
) -> list[float]:
    """Sum every parameter's ``.grad`` over ranks in one flat all-reduce, in place.

    ``extra`` numbers (a loss, say) ride along in the same message; their sums are
    returned. A missing gradient counts as zero. Summing is right because every rank's
    loss carries the global normalisation.
    """
    extra = [float(v) for v in extra]
    if _world() == 1:
        return extra
    params = list(params)
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    ref = params[0].grad
    flat = torch.cat(
        [p.grad.reshape(-1) for p in params] + [torch.tensor(extra, dtype=ref.dtype).to(ref)]
    )
    dist.all_reduce(flat)
    offset = 0
    for p in params:
        n = p.grad.numel()
        p.grad.copy_(flat[offset : offset + n].view_as(p.grad))
        offset += n
    return flat[offset:].double().tolist()


def shard_bounds(n: int, world_size: int) -> list[tuple[int, int]]:
    """A split of ``range(n)`` into ``world_size`` contiguous, near-equal ``(lo, hi)``."""
    if world_size < 1:
        raise ValueError(f"world_size: expected a positive integer, got {world_size!r}")
    base, extra = divmod(int(n), int(world_size))
    bounds, lo = [], 0
    for r in range(world_size):
        hi = lo + base + (1 if r < extra else 0)
        bounds.append((lo, hi))
        lo = hi
    return bounds


def gather_rows(f_own: torch.Tensor, counts: Sequence[int]) -> torch.Tensor:
    """Concatenate every rank's ``f_own [counts[r]]`` -> ``[sum(counts)]``, with autograd.

    The backward pass sends each rank the summed gradient of its own rows (the all-gather's
    adjoint, a reduce-scatter). Rows are padded to the longest shard, as all-gather needs
    equal sizes.
    """
    if _world() == 1:
        return f_own
    width = max(counts)
    padded = nn.functional.pad(f_own, (0, width - f_own.shape[0]))
    with warnings.catch_warnings():
        # Newer torch marks it deprecated in favour of functional collectives, whose
        # backward needs reduce-scatter, which gloo lacks; this one works on gloo and NCCL.
        warnings.simplefilter("ignore", FutureWarning)
        parts = all_gather(padded)
    return torch.cat([p[:c] for p, c in zip(parts, counts, strict=True)])


def all_gather_rows(x_own: torch.Tensor, counts: Sequence[int]) -> torch.Tensor:
    """``gather_rows`` without autograd, for vectors that need no gradient."""
    if _world() == 1:
        return x_own
    width = max(counts)
    padded = x_own.new_zeros(width)
    padded[: x_own.shape[0]] = x_own
    parts = [torch.empty_like(padded) for _ in counts]
    dist.all_gather(parts, padded)
    return torch.cat([p[:c] for p, c in zip(parts, counts, strict=True)])


# ------------------------------------------------------------------------------- shards


def blocks(n: int, size: int | None) -> Iterator[slice]:
    """Consecutive slices of ``range(n)`` of ``size`` (None: one slice of all ``n``)."""
    size = n if size is None else max(1, int(size))
    for i in range(0, n, max(size, 1)):
        yield slice(i, min(i + size, n))


@dataclass(frozen=True, eq=False)
class TabularShard:
    """One rank's part of a tabular fit, in the numbering of the model's own MDP.

    Attributes:
        states: ``(lo, hi)``: the model MDP's states this rank fits.
        global_states: the same states in the global numbering of the demonstrations.
        n_states: S of the whole problem (all ranks).
        rows: ``(lo, hi)``: the model MDP's feature rows on which this rank evaluates f.
        row_counts: the rows every rank evaluates, in rank order; their concatenation is f
            on every global row, in order.
        local_rows: None when the model's MDP is the global one; else int64 ``[N_local]``,
            the global row of each of the model MDP's rows (a rank's own shard of a bigger
            MDP, as ``object_grid_shard`` builds).
        rank, world_size: this rank and the number of ranks.
    """

    states: tuple[int, int]
    global_states: tuple[int, int]
    n_states: int
    rows: tuple[int, int]
    row_counts: tuple[int, ...]
    local_rows: torch.Tensor | None = None
    rank: int = 0
    world_size: int = 1

    @classmethod
    def split(cls, mdp: TabularMDP, rank: int = 0, world_size: int = 1) -> TabularShard:
        """Rank ``rank``'s contiguous share of the states and rows of a whole MDP."""
        s_lo, s_hi = shard_bounds(mdp.n_states, world_size)[rank]
        row_bounds = shard_bounds(mdp.n_rows, world_size)
        return cls(
            states=(s_lo, s_hi),
            global_states=(s_lo, s_hi),
            n_states=mdp.n_states,
            rows=row_bounds[rank],
            row_counts=tuple(hi - lo for lo, hi in row_bounds),
            rank=rank,
            world_size=world_size,
        )

    @property
    def n_own(self) -> int:
        """The number of states this rank fits."""
        return self.states[1] - self.states[0]

    @property
    def n_rows(self) -> int:
        """N of the whole problem: the length of the gathered f."""
        return int(sum(self.row_counts))

    def state_counts(self, device: torch.device | str = "cpu") -> list[int]:
        """Every rank's number of own states, in rank order: the ``counts`` with which
        ``all_gather_rows`` assembles a state vector ``[S]`` (one all-reduce; every rank
        must call it).

        Each rank's real ``global_states`` are gathered, not rebuilt by ``shard_bounds``,
        so any contiguous split is assembled right. Raises ``ValueError`` on every rank
        alike (all hold the same gathered spans) when the spans do not tile ``[0, S)`` in
        rank order, or a rank's span is not as long as its own ``states``: rank order is
        the order the gathered parts are concatenated in.
        """
        if self.world_size != _world():
            raise ValueError(
                f"shard: made for {self.world_size} ranks, the process group has {_world()}"
            )
        spans = [0.0] * (3 * self.world_size)
        spans[3 * self.rank : 3 * self.rank + 3] = [*self.global_states, self.n_own]
        table = [int(v) for v in all_reduce_sum(spans, device)]
        bounds = [tuple(table[3 * r : 3 * r + 2]) for r in range(self.world_size)]
        lengths = table[2::3]
        ends = [0, *(hi for _, hi in bounds)]
        tiled = all(lo == end and lo <= hi for (lo, hi), end in zip(bounds, ends[:-1], strict=True))
        if not (tiled and ends[-1] == self.n_states) or any(
            hi - lo != n for (lo, hi), n in zip(bounds, lengths, strict=True)
        ):
            raise ValueError(
                f"shard: the ranks' global states {bounds} (own states {lengths}) do not "
                f"split [0, S={self.n_states}) contiguously in rank order"
            )
        return lengths

    def check(self, mdp: TabularMDP) -> None:
        """Raise ``ValueError`` when this shard does not describe ``mdp``."""
        lo, hi = self.states
        if not (0 <= lo <= hi <= mdp.n_states):
            raise ValueError(f"shard: states {self.states} outside the MDP's S={mdp.n_states}")
        r_lo, r_hi = self.rows
        if not (0 <= r_lo <= r_hi <= mdp.n_rows):
            raise ValueError(f"shard: rows {self.rows} outside the MDP's N={mdp.n_rows}")
        if r_hi - r_lo != self.row_counts[self.rank]:
            raise ValueError("shard: rows and row_counts disagree for this rank")
        expect = mdp.n_rows if self.local_rows is None else int(self.local_rows.numel())
        if self.local_rows is None and self.n_rows != expect:
            raise ValueError(f"shard: row_counts sum to {self.n_rows}, the MDP has N={expect}")
        if self.local_rows is not None and expect != mdp.n_rows:
            raise ValueError(
                f"shard: local_rows has {expect} entries, the MDP has N={mdp.n_rows} rows"
            )
        if len(self.row_counts) != self.world_size:
            raise ValueError(
                f"shard: {len(self.row_counts)} row counts for {self.world_size} ranks"
            )
        if self.world_size != _world():
            raise ValueError(
                f"shard: made for {self.world_size} ranks, the process group has {_world()}"
            )
