"""Data-parallel fitting on ``torch.distributed``: process groups, state shards, gathered f.

Under ``torchrun`` every rank runs the same fit. For a tabular MDP each rank models a
contiguous shard of the states, and so takes the demonstrated pairs whose state lies there,
and it evaluates the VR function f (eq. 5) on a contiguous shard of the feature rows. An
autograd-aware all-gather assembles f on every row, each rank computes Q* (eq. 6) and the
likelihood (eqs. 9, 11) of its own states only, and the all-gather's backward returns to
each rank the gradient of its own rows. The loss of every rank is normalised by the
*global* pair count, so the sum of the ranks' parameter gradients (one all-reduce) is the
single-process full-batch gradient and every rank takes the same Adam step.

Memory per rank is bounded by ``chunk_rows``: f is evaluated on at most that many rows at
a time and recomputed in the backward pass (activation checkpointing), and Q is evaluated
for at most that many states at a time with its gradient accumulated on a detached copy of
f. ``object_grid_shard`` builds one rank's part of the seed's object grid without ever
building the whole, so S grows with the number of ranks.
"""

from __future__ import annotations

import itertools
import os
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.autograd.function import once_differentiable

from vrirl.backups import at_level
from vrirl.envs.grid import (
    cell_coords,
    draw_objects,
    emission_reward,
    grid_moves,
    move_successors,
    object_distances,
    with_slip,
)
from vrirl.equations import expect, expectation, gather, neumann_series, neumann_terms
from vrirl.mdp import TabularMDP
from vrirl.vr import VRModel, resolve_device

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
    from torch.distributed.nn.functional import all_gather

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


def _blocks(n: int, size: int | None) -> Iterator[slice]:
    size = n if size is None else max(1, int(size))
    for i in range(0, n, max(size, 1)):
        yield slice(i, min(i + size, n))


class _ChunkedRows(torch.autograd.Function):
    """``f = net(x)`` row-chunk by row-chunk into one buffer; chunks re-run in the backward.

    Memory is one chunk's activations however many rows there are. Writing every chunk
    into a preallocated output (rather than concatenating per-chunk outputs) also keeps
    the allocator from fragmenting: each chunk's temporaries reuse the last chunk's.
    """

    @staticmethod
    def forward(ctx: Any, net: nn.Module, x: torch.Tensor, chunk: int, *params: Any) -> Any:
        ctx.net, ctx.chunk = net, chunk
        ctx.save_for_backward(x)
        out = x.new_empty(x.shape[0])
        with torch.no_grad():
            for b in _blocks(x.shape[0], chunk):
                out[b] = net(x[b])
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> Any:
        (x,) = ctx.saved_tensors
        params = list(ctx.net.parameters())
        total = [torch.zeros_like(p) for p in params]
        for b in _blocks(x.shape[0], ctx.chunk):
            with torch.enable_grad():
                parts = torch.autograd.grad(ctx.net(x[b]), params, grad[b], allow_unused=True)
            for acc, g in zip(total, parts, strict=True):
                if g is not None:
                    acc += g
        return (None, None, None, *total)


class ShardedObjective:
    """The IRL likelihood (eqs. 9, 11), the RL least squares (Algorithm 1) and their
    gradients over one rank's shard.

    Args:
        model: a tabular ``VRModel``; its MDP is the whole problem or this rank's part.
        shard: which states and rows are this rank's (``TabularShard``).
        chunk_rows: the most rows of f, and states of Q, evaluated at once (None: all).
    """

    def __init__(self, model: VRModel, shard: TabularShard, chunk_rows: int | None = None):
        shard.check(model.mdp)
        mdp = model.mdp
        lo, hi = shard.states
        self.model, self.shard, self.chunk_rows = model, shard, chunk_rows
        self.n_actions = mdp.n_actions
        self.successors = mdp.successors[lo:hi]  # views: no copy of the tables
        self.probs = mdp.probs[lo:hi]
        self.features = mdp.features[shard.rows[0] : shard.rows[1]]
        self.local_rows = None if shard.local_rows is None else shard.local_rows.to(model.device)
        self.global_lo, self.global_hi = shard.global_states

    # ------------------------------------------------------------------------- f and Q
    def f_own(self) -> torch.Tensor:
        """Eq. 5 on this rank's rows ``[R_own]``, recomputed chunk-wise in the backward."""
        net, x, c = self.model.f_net, self.features, self.chunk_rows
        if c is None or x.shape[0] <= c:
            return net(x)
        return _ChunkedRows.apply(net, x, c, *net.parameters())

    def f_all(self) -> torch.Tensor:
        """f on every row of the model's MDP ``[N]``, assembled from all ranks (autograd)."""
        f = gather_rows(self.f_own(), self.shard.row_counts)
        return f if self.local_rows is None else f.index_select(0, self.local_rows)

    def _tables(self, block: slice | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if isinstance(block, slice):
            return self.successors[block], self.probs[block]
        return self.successors.index_select(0, block), self.probs.index_select(0, block)

    def q(self, f: torch.Tensor, block: slice | torch.Tensor) -> torch.Tensor:
        """Eq. 6 for some of this rank's states (a slice or indices into them) -> ``[B, A]``."""
        succ, probs = self._tables(block)
        return expect(f, succ, probs)

    def q_backward(
        self, f: torch.Tensor, block: slice | torch.Tensor, loss_of_q: Any, grad: torch.Tensor
    ) -> torch.Tensor:
        """Backpropagate ``loss_of_q(Q(block))`` into the f-gradient ``grad [N]`` (in place).

        The gathered ``f(successors)`` is the leaf, and its gradient is scattered into
        ``grad`` with one index_add: O(block) work, where autograd through ``index_select``
        would zero an ``[N]`` buffer for every block. Returns the (detached) loss.
        """
        succ, probs = self._tables(block)
        flat = succ.reshape(-1)
        f_succ = gather(f, succ).requires_grad_()
        loss = loss_of_q(expectation(f_succ, probs))
        loss.backward()
        grad.index_add_(0, flat, f_succ.grad.reshape(-1))
        return loss.detach()

    def _pieces(
        self, rows: torch.Tensor | None, counts: torch.Tensor
    ) -> Iterator[tuple[slice | torch.Tensor, torch.Tensor]]:
        n = self.shard.n_own if rows is None else int(rows.numel())
        for b in _blocks(n, self.chunk_rows):
            yield (b if rows is None else rows[b]), counts[b]

    # ------------------------------------------------------------------ demonstrations
    def own_pairs(
        self, states: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The pairs whose state is this rank's, with states renumbered into the shard."""
        own = (states >= self.global_lo) & (states < self.global_hi)
        return states[own] - self.global_lo, actions[own]

    def counts(
        self, states: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor | None, torch.Tensor, int]:
        """Aggregate this rank's pairs: ``(rows, counts, n_rows_global)``.

        Like ``vrirl.demos.pair_counts`` with one decision for all ranks: ``rows`` is None
        (``counts [S_own, A]``) when most of the global states are visited, else the visited
        own states (``counts [B, A]``). ``n_rows_global`` is the number of states the mean
        of Q runs over (all S, or the visited ones), as a single process would choose.
        """
        s, a = self.own_pairs(states, actions)
        n_own, n_act = self.shard.n_own, self.n_actions
        # Sorting the pairs needs O(M) memory where bincount's int64 [S_own * A] would not.
        keys, n_pairs = torch.unique(s * n_act + a, return_counts=True)
        counts = torch.zeros(n_own * n_act, device=s.device)
        counts[keys] = n_pairs.float()
        counts = counts.view(n_own, n_act)
        visited = torch.nonzero(counts.sum(1) > 0).squeeze(1)
        (n_visited,) = all_reduce_sum([visited.numel()], counts.device)
        if 2 * n_visited > self.shard.n_states:
            return None, counts, self.shard.n_states
        return visited, counts.index_select(0, visited), int(n_visited)

    def batch_counts(
        self, states: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, int]:
        """A minibatch (the same on every rank) as this rank's ``(rows, counts)`` and the
        number of distinct states in the whole batch (what the mean of Q runs over)."""
        n_distinct = int(torch.unique(states).numel())
        s, a = self.own_pairs(states, actions)
        rows, inv = torch.unique(s, return_inverse=True)
        counts = torch.zeros(rows.numel(), self.n_actions, device=s.device)
        counts.index_put_((inv, a), torch.ones_like(inv, dtype=torch.float32), accumulate=True)
        return rows, counts, n_distinct

    def center_weights(self, rows: torch.Tensor | None) -> torch.Tensor:
        """``w [N]`` with ``w . f = sum over (own rows, actions) of Q`` (eq. 6 is linear in f).

        It makes the mean of Q, which couples every chunk, one dot product.
        """
        n_rows = self.model.mdp.n_rows
        w = torch.zeros(n_rows, device=self.probs.device)
        n = self.shard.n_own if rows is None else int(rows.numel())
        for b in _blocks(n, self.chunk_rows):
            idx = b if rows is None else rows[b]
            if isinstance(idx, slice):
                succ, probs = self.successors[idx], self.probs[idx]
            else:
                succ, probs = self.successors.index_select(0, idx), self.probs.index_select(0, idx)
            w.index_add_(0, succ.reshape(-1), probs.reshape(-1))
        return w

    # ----------------------------------------------------------------------- the loss
    def loss_backward(
        self,
        rows: torch.Tensor | None,
        counts: torch.Tensor,
        n: int,
        motion: Any,
        center: float = 0.0,
        center_w: torch.Tensor | None = None,
        center_count: int = 1,
    ) -> float:
        """Backpropagate the global loss into ``.grad`` (summed over ranks); return its nll.

        The loss is ``-(1/n) sum counts log P(a|s)`` (eq. 11) plus ``center (mean Q)^2``,
        with ``n`` the global pair count and the mean over ``center_count`` states' actions
        (``center_w`` from ``center_weights``). Every rank must call this (collectives).
        """
        f = self.f_all()
        leaf = f.detach()
        grad = torch.zeros_like(leaf)
        nll = torch.zeros((), dtype=torch.float64, device=f.device)
        for block, cnt in self._pieces(rows, counts):

            def loss_of_q(q: torch.Tensor, cnt: torch.Tensor = cnt) -> torch.Tensor:
                return -(cnt * motion.log_prob(q)).sum() / n

            nll += self.q_backward(leaf, block, loss_of_q, grad)
        if center and center_w is not None:
            denom = center_count * self.n_actions
            (q_sum,) = all_reduce_sum([float(leaf @ center_w)], f.device)
            # d/df of center (q_sum / denom)^2 is 2 center mean / denom * w.
            grad.add_(center_w, alpha=2.0 * center * q_sum / denom**2)
        f.backward(grad)
        (total,) = all_reduce_gradients(list(self.model.parameters()), [float(nll)])
        return total

    @torch.no_grad()
    def nll(self, rows: torch.Tensor | None, counts: torch.Tensor, n: int, motion: Any) -> float:
        """The global ``-(1/n) sum counts log P(a|s)`` (eq. 11) without gradients."""
        f = self.f_all()
        total = 0.0
        for block, cnt in self._pieces(rows, counts):
            total += float(-(cnt * motion.log_prob(self.q(f, block))).sum() / n)
        (total,) = all_reduce_sum([total], f.device)
        return total

    # ------------------------------------------------------------------ RL (Algorithm 1)
    def rl_backward(
        self,
        rewards: torch.Tensor,
        level: float | None,
        residual: float = 0.0,
        precondition: int | str = "auto",
    ) -> tuple[float, float | None]:
        """``vrirl.fit.rl_backward`` over this rank's states: the same global loss and
        constant Newton shift (``mean delta`` over all S states, None unpreconditioned).

        ``rewards [S_own]`` are the observed ``R(s)`` of the own states; ``level`` the
        generalized-softmax level (None: the hard max). The gradient pushed into ``.grad``
        (summed over ranks) is fit_rl's ``(2/S) [J_f^T delta - residual gamma J_v^T delta]``
        with ``delta`` the Neumann-preconditioned residual, whose terms gather the state
        vector from every rank.
        """
        backup = at_level(level)
        gamma, n_states = self.model.gamma, self.shard.n_states
        precondition = neumann_terms(gamma, precondition)
        lo, hi = self.shard.states
        f = self.f_all()
        leaf = f.detach()
        v = leaf.new_empty(self.shard.n_own)
        greedy = torch.empty(self.shard.n_own, dtype=torch.int64, device=leaf.device)
        with torch.no_grad():
            for b in _blocks(self.shard.n_own, self.chunk_rows):
                q = self.q(leaf, b)
                v[b], greedy[b] = backup(q), q.argmax(-1)
        e = leaf[lo:hi] - gamma * v - rewards  # r - R on the own states, eq. 8
        delta = self._neumann(e, greedy, precondition) if precondition > 1 else e
        sq_sum, delta_sum = all_reduce_sum(
            [float(e.double().square().sum()), float(delta.double().sum())], leaf.device
        )
        grad = torch.zeros_like(leaf)
        grad[lo:hi] = delta * (2.0 / n_states)
        if residual:
            scale = -2.0 * residual * gamma / n_states
            for b in _blocks(self.shard.n_own, self.chunk_rows):

                def loss_of_q(q: torch.Tensor, b: slice = b) -> torch.Tensor:
                    return (backup(q) * delta[b]).sum() * scale

                self.q_backward(leaf, b, loss_of_q, grad)
        f.backward(grad)
        all_reduce_gradients(list(self.model.parameters()))
        return sq_sum / n_states, (delta_sum / n_states if precondition > 1 else None)

    def _neumann(self, e: torch.Tensor, greedy: torch.Tensor, terms: int) -> torch.Tensor:
        """``equations.neumann_series`` of the own states' ``e`` under the greedy policy,
        over all ranks' states: each term all-gathers the state vector."""
        k = self.successors.shape[-1]
        pick = greedy[:, None, None].expand(-1, 1, k)
        succ = self.successors.gather(1, pick).reshape(-1, k)
        probs = self.probs.gather(1, pick).reshape(-1, k)
        glob = succ if self.local_rows is None else self.local_rows[succ]
        counts = [h - lo for lo, h in shard_bounds(self.shard.n_states, self.shard.world_size)]
        return neumann_series(
            e, glob, probs, self.model.gamma, terms, lambda t: all_gather_rows(t, counts)
        )


def sync_standardisation(model: VRModel, shard: TabularShard) -> None:
    """Set f's input mean and std to those of every global row (all ranks' own rows).

    A rank's part of an MDP holds only some rows, so ``VRModel``'s statistics, taken over
    them, would differ between ranks; this replaces them with the global ones (float64).
    """
    lo, hi = shard.rows
    x = model.mdp.features[lo:hi].double()
    d = x.shape[1]
    sums = all_reduce_sum(
        [float(hi - lo), *x.sum(0).tolist(), *x.square().sum(0).tolist()], x.device
    )
    n = max(sums[0], 1.0)
    mean = torch.tensor(sums[1 : 1 + d], dtype=torch.float64) / n
    var = (torch.tensor(sums[1 + d :], dtype=torch.float64) / n - mean.square()).clamp_min(0)
    std = var.sqrt()
    std = torch.where(std > 0, std, torch.ones_like(std))
    with torch.no_grad():
        model.f_net.mean.copy_(mean.float())
        model.f_net.std.copy_(std.float())


def shard_model(mdp: TabularMDP, shard: TabularShard, **kwargs: Any) -> VRModel:
    """A ``VRModel`` on a rank's part of an MDP, standardised over the whole problem."""
    model = VRModel(mdp, **kwargs)
    if shard.local_rows is not None:
        sync_standardisation(model, shard)
    return model


# ------------------------------------------------------------------ sharded object grid
@dataclass
class GridShard:
    """One rank's part of an ``ObjectGrid``: a partial MDP, its shard, its true reward.

    ``mdp`` models this rank's states (rows ``0..S_own-1``) and carries the feature rows
    their successors reach (the halo) after them; ``reward`` is the true reward ``[S_own]``
    (float64) of the own states.
    """

    mdp: TabularMDP
    shard: TabularShard
    reward: torch.Tensor


def object_grid_shard(
    dims: int = 4,
    size: int = 10,
    n_objects: int = 8,
    slip: float = 0.0,
    decay: float = 2.0,
    gamma: float = 0.9,
    seed: int = 0,
    rank: int = 0,
    world_size: int = 1,
    block: int = 1 << 16,
) -> GridShard:
    """Rank ``rank``'s part of ``ObjectGrid(dims, size, n_objects, slip, decay, gamma, seed)``.

    Only the states ``[lo, hi)`` of a contiguous split and the rows their successors reach
    are built, ``block`` states at a time (bounding the temporaries), so no array of the
    whole grid exists; with the same arguments the objects, features, successors and reward
    equal ``ObjectGrid``'s.
    Feature rows are owned by the rank that owns the state (``N == S``).
    """
    n_states = int(size) ** int(dims)
    bounds = shard_bounds(n_states, world_size)
    lo, hi = bounds[rank]
    n_own = hi - lo
    cells, weights = draw_objects(seed, n_states, n_objects)  # the same as ObjectGrid's
    objects = cell_coords(cells, size, dims)
    moves = grid_moves(dims)

    succ = np.empty((n_own, moves.shape[0]), dtype=np.int64)
    for b in _blocks(n_own, block):
        c = cell_coords(np.arange(lo + b.start, lo + b.stop), size, dims)
        succ[b] = move_successors(c, moves, size)
    # The halo: the rows outside [lo, hi) that successors reach; for a C-order grid they
    # lie within one step of the slab, so a contiguous range on each side.
    g_min = int(succ.min(initial=lo)) if n_own else lo
    g_max = int(succ.max(initial=hi - 1)) if n_own else hi - 1
    below, above = np.arange(g_min, lo), np.arange(hi, g_max + 1)
    # Renumber in place, block by block: own rows j -> j - lo, then the halo below [lo, hi)
    # and the halo above it (two masks per block are the only temporaries).
    for b in _blocks(n_own, block):
        s = succ[b]
        low, high = s < lo, s >= hi
        s -= lo
        s[low] += n_own + lo - g_min
        s[high] += below.size
    local_rows = np.concatenate([np.arange(lo, hi), below, above])
    feats = np.empty((local_rows.size, n_objects), dtype=np.float32)
    reward = np.empty(n_own, dtype=np.float64)
    for b in _blocks(local_rows.size, block):
        d = object_distances(cell_coords(local_rows[b], size, dims), objects)
        feats[b] = d
        own = slice(b.start, min(b.stop, n_own))
        if own.start < own.stop:
            reward[own] = emission_reward(d[: own.stop - own.start], weights, decay)
    successors, probs = with_slip(succ, np.arange(n_own), slip)
    mdp = TabularMDP(successors, probs, feats, gamma)
    shard = TabularShard(
        states=(0, n_own),
        global_states=(lo, hi),
        n_states=n_states,
        rows=(0, n_own),
        row_counts=tuple(h - lo_ for lo_, h in bounds),
        local_rows=torch.from_numpy(local_rows),
        rank=rank,
        world_size=world_size,
    )
    return GridShard(mdp, shard, torch.from_numpy(reward))
