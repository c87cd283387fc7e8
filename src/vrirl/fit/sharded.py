"""The sharded objective: the IRL likelihood and the RL step over one rank's states.

Each rank models a contiguous shard of a tabular MDP's states and evaluates the VR
function f (eq. 5) on a contiguous shard of the feature rows. An autograd-aware all-gather
assembles f on every row, each rank computes Q* (eq. 6) and the likelihood (eqs. 9, 11)
of its own states only, and the all-gather's backward returns to each rank the gradient
of its own rows. The loss of every rank is normalised by the *global* pair count, so the
sum of the ranks' parameter gradients (one all-reduce) is the single-process full-batch
gradient and every rank takes the same Adam step.

Memory per rank is bounded by ``chunk_rows``: f is evaluated on at most that many rows at
a time and recomputed in the backward pass (activation checkpointing), and Q is evaluated
for at most that many states at a time with its gradient accumulated on a detached copy of
f.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from vrirl.backups import at_level
from vrirl.equations import (
    continuation,
    expect,
    expectation,
    gather,
    neumann_series,
    neumann_terms,
    reward_from_f,
)
from vrirl.mdp import TabularMDP
from vrirl.motion import counts_nll_of
from vrirl.parallel import (
    TabularShard,
    all_gather_rows,
    all_reduce_gradients,
    all_reduce_sum,
    blocks,
    gather_rows,
)
from vrirl.vr import VRModel

__all__ = ["ShardedObjective", "shard_model", "sync_standardisation"]


NET_ROWS = 8192
"""The most rows ``_ChunkedRows`` passes through f's network at once, whatever the chunk:
a block's ``[rows, hidden]`` activations then stay in the CPU's cache. Measured on one
thread (8 features, hidden 32, 32; 5e5 rows): forward and backward 1.4x faster than in
blocks of 65 536 rows, and no faster below 8192."""


class _ChunkedRows(torch.autograd.Function):
    """``f = net(x)`` row-chunk by row-chunk into one buffer; chunks re-run in the backward.

    Memory is one chunk's activations however many rows there are. Writing every chunk
    into a preallocated output (rather than concatenating per-chunk outputs) also keeps
    the allocator from fragmenting: each chunk's temporaries reuse the last chunk's.
    Chunks are at most ``NET_ROWS`` rows (the cache, not the memory bound, sets that).
    """

    @staticmethod
    def forward(ctx: Any, net: nn.Module, x: torch.Tensor, chunk: int, *params: Any) -> Any:
        chunk = min(chunk, NET_ROWS)
        ctx.net, ctx.chunk = net, chunk
        ctx.save_for_backward(x)
        out = x.new_empty(x.shape[0])
        with torch.no_grad():
            for b in blocks(x.shape[0], chunk):
                out[b] = net(x[b])
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> Any:
        (x,) = ctx.saved_tensors
        params = list(ctx.net.parameters())
        total = [torch.zeros_like(p) for p in params]
        for b in blocks(x.shape[0], ctx.chunk):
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
        self._state_counts: list[int] | None = None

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
        ``grad`` with one scatter_add: O(block) work, where autograd through
        ``index_select`` would zero an ``[N]`` buffer for every block (``scatter_add_``
        adds in the same order as ``index_add_``, bit for bit, and measured 1.2x faster
        on one thread). Returns the (detached) loss.
        """
        succ, probs = self._tables(block)
        flat = succ.reshape(-1)
        f_succ = gather(f, succ).requires_grad_()
        loss = loss_of_q(expectation(f_succ, probs))
        loss.backward()
        grad.scatter_add_(0, flat, f_succ.grad.reshape(-1))
        return loss.detach()

    def _pieces(
        self, rows: torch.Tensor | None, counts: torch.Tensor
    ) -> Iterator[tuple[slice | torch.Tensor, torch.Tensor]]:
        n = self.shard.n_own if rows is None else int(rows.numel())
        for b in blocks(n, self.chunk_rows):
            yield (b if rows is None else rows[b]), counts[b]

    @torch.no_grad()
    def reward(self) -> torch.Tensor:
        """Eq. 8 on this rank's states: ``r = f - gamma (1 - T) backup_a Q`` ``[S_own]``,
        with the model's backup (``VRModel.reward`` of the own states). Every rank must
        call it (f is all-gathered)."""
        f = self.f_all()
        lo, hi = self.shard.states
        v = f.new_empty(hi - lo)
        for b in blocks(hi - lo, self.chunk_rows):
            v[b] = self.model.backup(self.q(f, b), dim=-1)
        return reward_from_f(f[lo:hi], v, self.model.gamma, self._terminal())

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
        for b in blocks(n, self.chunk_rows):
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
                return counts_nll_of(motion, q, cnt, n)[0]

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
            total += float(counts_nll_of(motion, self.q(f, block), cnt, n)[0])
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
            for b in blocks(self.shard.n_own, self.chunk_rows):
                q = self.q(leaf, b)
                v[b], greedy[b] = backup(q), q.argmax(-1)
        ends = self._terminal()
        e = reward_from_f(leaf[lo:hi], v, gamma, ends) - rewards  # r - R on the own states, eq. 8
        delta = self._neumann(e, greedy, precondition, ends) if precondition > 1 else e
        sq_sum, delta_sum = all_reduce_sum(
            [float(e.double().square().sum()), float(delta.double().sum())], leaf.device
        )
        grad = torch.zeros_like(leaf)
        grad[lo:hi] = delta * (2.0 / n_states)
        if residual:
            scale = -2.0 * residual * gamma / n_states
            for b in blocks(self.shard.n_own, self.chunk_rows):

                def loss_of_q(q: torch.Tensor, b: slice = b) -> torch.Tensor:
                    v_b = continuation(backup(q), None if ends is None else ends[b])
                    return (v_b * delta[b]).sum() * scale

                self.q_backward(leaf, b, loss_of_q, grad)
        f.backward(grad)
        all_reduce_gradients(list(self.model.parameters()))
        return sq_sum / n_states, (delta_sum / n_states if precondition > 1 else None)

    def _terminal(self) -> torch.Tensor | None:
        """The terminal mask of the own states ``[S_own]`` (None: the MDP has none)."""
        mask = self.model.mdp.terminal
        lo, hi = self.shard.states
        return None if mask is None else mask[lo:hi]

    def _neumann(
        self, e: torch.Tensor, greedy: torch.Tensor, terms: int, ends: torch.Tensor | None
    ) -> torch.Tensor:
        """``equations.neumann_series`` of the own states' ``e`` under the greedy policy,
        over all ranks' states: each term all-gathers the state vector; the own states'
        terminal mask ``ends`` cuts their rows."""
        k = self.successors.shape[-1]
        pick = greedy[:, None, None].expand(-1, 1, k)
        succ = self.successors.gather(1, pick).reshape(-1, k)
        probs = self.probs.gather(1, pick).reshape(-1, k)
        glob = succ if self.local_rows is None else self.local_rows[succ]
        counts = self.state_counts()
        return neumann_series(
            e,
            glob,
            probs,
            self.model.gamma,
            terms,
            lambda t: all_gather_rows(t, counts),
            terminal=ends,
        )

    def state_counts(self) -> list[int]:
        """Every rank's number of own states, in rank order (``TabularShard.state_counts``),
        gathered on the first call: the real split, where sizes rebuilt by ``shard_bounds``
        mis-cut the state vector of any other contiguous one. Every rank must call it."""
        if self._state_counts is None:
            self._state_counts = self.shard.state_counts(self.probs.device)
        return self._state_counts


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
