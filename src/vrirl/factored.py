"""The factored first layer's tile kernels: Q (eq. 6) and the likelihood (eq. 11) for
affine dynamics without materialising successors.

Where the dynamics are affine in the action, ``x' = g(x) + G u_a`` (``AffineModel``), the
first layer of ``f`` is split: ``W1 (x' - mu) / sigma = W1 (g(x) - mu) / sigma + W1 G u_a /
sigma``, i.e. one ``[B, H]`` product per frame plus one ``[A, H]`` product per step, broadcast
to ``[B, A, H]``. The rest of the network then runs over tiles of ``(frame, action)`` pairs
that stay in cache, so memory is ``O(B A)`` for Q itself plus a fixed workspace:

- ``FactoredMLP`` (any loss of Q, ``vrirl.dynamics.factored_q``): a custom autograd function
  recomputes each tile in the backward pass instead of storing ``[B, A, H]`` activations;
- ``FactoredNLL`` and ``OnlineNLL`` (the likelihood, ``vrirl.dynamics.factored_nll``, used
  by the fit): each tile holds whole frames (or, when a frame's actions span several tiles,
  the softmax is taken online), so the gradient of eq. 11 with respect to Q is known right
  after the tile's forward pass and the tile is backpropagated at once: one pass instead of
  forward, recomputation and backward.

The second layer and the tanh over ``[B, A, H]`` dominate the cost once the first layer is
factored; the hand-written tanh backward works from the saved outputs (``1 - h^2``), in
place where it can. With ``VRIRL_NATIVE=1`` the tanh tile loops run compiled
(``vrirl.native``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from vrirl.activations import tanh_ as _tanh_
from vrirl.equations import reference_log_prob
from vrirl.native import online_kernel

__all__ = ["FactoredMLP", "FactoredNLL", "OnlineNLL", "fused_nll", "native_kernel"]


def _hidden_widths(a: torch.Tensor, params: Sequence[torch.Tensor]) -> list[int]:
    """The widths of the hidden outputs a tile keeps: the first layer's (``a [B, H1]``),
    then each later hidden layer's (``params``: the layers after the first, weights and
    biases in turn, the output layer last)."""
    return [a.shape[1], *(params[2 * k].shape[0] for k in range(len(params) // 2 - 1))]


def _tile_bounds(n_frames: int, n_actions: int, tile_rows: int) -> Iterator[tuple[slice, slice]]:
    """Frame-major tiles of at most ``tile_rows`` (frame, action) pairs."""
    af = min(n_actions, tile_rows)
    bf = max(1, tile_rows // af)
    for i in range(0, n_frames, bf):
        for j in range(0, n_actions, af):
            yield slice(i, min(i + bf, n_frames)), slice(j, min(j + af, n_actions))


def _rest_forward(
    z1: torch.Tensor, params: Sequence[torch.Tensor], act: Callable[[torch.Tensor], torch.Tensor]
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Layers after the first: ``act``, then (Linear, act)*, then Linear(., 1). In place."""
    h = act(z1)
    hs = [h]
    n_hidden = len(params) // 2 - 1
    for layer in range(n_hidden):
        w, b = params[2 * layer], params[2 * layer + 1]
        h = act(torch.addmm(b, h, w.T))
        hs.append(h)
    w_out, b_out = params[-2], params[-1]
    return torch.addmv(b_out, h, w_out[0]), hs


class FactoredMLP(torch.autograd.Function):
    """``q[b, a] = rest(act(a_frame[b] + c_action[a]))`` over tiles, recomputed in backward.

    Inputs: ``a [B, H1]`` (first layer on g(x), with bias), ``c [A, H1]`` (first layer on
    ``G u_a``, no bias), the tile size, the activation name, then the remaining layers'
    weights and biases. Only these inputs are saved; the ``[B, A, H]`` activations never
    exist beyond one tile.
    """

    @staticmethod
    def forward(
        ctx: Any,
        a: torch.Tensor,
        c: torch.Tensor,
        tile_rows: int,
        tanh: bool,
        act: Any,
        *params: torch.Tensor,
    ) -> torch.Tensor:
        ctx.save_for_backward(a, c, *params)
        ctx.tile_rows, ctx.tanh, ctx.act = tile_rows, tanh, act
        return _factored_forward(a, c, params, act if not tanh else _tanh_, tile_rows)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, gq: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        a, c, *params = ctx.saved_tensors
        if ctx.tanh:
            grads = _tanh_backward(a, c, params, gq, ctx.tile_rows)
        else:
            grads = _generic_backward(a, c, params, gq, ctx.tile_rows, ctx.act)
        ga, gc, *gp = grads
        return (ga, gc, None, None, None, *gp)


def _factored_forward(
    a: torch.Tensor,
    c: torch.Tensor,
    params: Sequence[torch.Tensor],
    act: Callable[[torch.Tensor], torch.Tensor],
    tile_rows: int,
) -> torch.Tensor:
    n_frames, n_actions = a.shape[0], c.shape[0]
    if act is _tanh_:
        native = native_kernel(a)
        if native is not None:
            # VRIRL_NATIVE=1: the same tiles compiled, frames in one share per thread.
            k = _shares(a)
            return native.forward_q(a, c, list(params), max(1, tile_rows // k), k)
        return _tanh_forward(a, c, params, tile_rows, a.new_empty(n_frames, n_actions))
    q = a.new_empty(n_frames, n_actions)
    with torch.no_grad():
        for fs, as_ in _tile_bounds(n_frames, n_actions, tile_rows):
            z1 = torch.add(a[fs, None, :], c[None, as_, :])
            shape = z1.shape[:2]
            q_t, _ = _rest_forward(z1.view(-1, z1.shape[-1]), params, act)
            q[fs, as_] = q_t.view(shape)
    return q


def _tanh_forward(
    a: torch.Tensor,
    c: torch.Tensor,
    params: Sequence[torch.Tensor],
    tile_rows: int,
    q: torch.Tensor,
) -> torch.Tensor:
    """``_factored_forward`` for tanh networks into ``q [B, A]``: each tile's layers in
    buffers allocated once (``_tanh_layers``), Q written in place where the tile holds
    whole frames (the evaluation's case: no allocation and no copy per tile)."""
    n_frames, n_actions = a.shape[0], c.shape[0]
    rows = min(tile_rows, n_frames * n_actions)
    af = min(n_actions, tile_rows)
    widths = _hidden_widths(a, params)
    hs_buf = [a.new_empty(max(rows, af), w) for w in widths]
    w_out, b_out = params[-2][0], params[-1]
    with torch.no_grad():
        for fs, as_ in _tile_bounds(n_frames, n_actions, tile_rows):
            nf, na = fs.stop - fs.start, as_.stop - as_.start
            hs = [h[: nf * na] for h in hs_buf]
            torch.add(a[fs, None, :], c[None, as_, :], out=hs[0].view(nf, na, -1))
            h_last = _tanh_layers(hs[0], hs, params)
            if na == n_actions:
                torch.addmv(b_out, h_last, w_out, out=q[fs].view(-1))
            else:
                q[fs, as_] = torch.addmv(b_out, h_last, w_out).view(nf, na)
    return q


def _tanh_backward(
    a: torch.Tensor,
    c: torch.Tensor,
    params: Sequence[torch.Tensor],
    gq: torch.Tensor,
    tile_rows: int,
) -> list[torch.Tensor]:
    """Backward of ``FactoredMLP`` for tanh: recompute each tile, then backpropagate it
    from its outputs (``_tanh_tile_grads``)."""
    ga, gc = torch.zeros_like(a), torch.zeros_like(c)
    gp = [torch.zeros_like(p) for p in params]
    rows = min(tile_rows, a.shape[0] * c.shape[0])
    widths = _hidden_widths(a, params)
    bufs = [a.new_empty(rows * max(widths)) for _ in range(2)]
    with torch.no_grad():
        for fs, as_ in _tile_bounds(a.shape[0], c.shape[0], tile_rows):
            z1 = torch.add(a[fs, None, :], c[None, as_, :])
            shape = z1.shape
            _, hs = _rest_forward(z1.view(-1, shape[-1]), params, _tanh_)
            g = gq[fs, as_].reshape(-1)
            gz1 = _tanh_tile_grads(g, hs, params, bufs, gp).view(shape)
            ga[fs] += gz1.sum(1)
            # One frame per tile (many actions) is the common case: no size-1 reduction.
            gc[as_] += gz1[0] if shape[0] == 1 else gz1.sum(0)
    return [ga, gc, *gp]


def _generic_backward(
    a: torch.Tensor,
    c: torch.Tensor,
    params: Sequence[torch.Tensor],
    gq: torch.Tensor,
    tile_rows: int,
    act: Callable[[torch.Tensor], torch.Tensor],
) -> list[torch.Tensor]:
    """Any activation: autograd on each recomputed tile, gradients accumulated."""
    ga, gc = torch.zeros_like(a), torch.zeros_like(c)
    gp = [torch.zeros_like(p) for p in params]
    for fs, as_ in _tile_bounds(a.shape[0], c.shape[0], tile_rows):
        with torch.enable_grad():
            a_t = a[fs].detach().requires_grad_()
            c_t = c[as_].detach().requires_grad_()
            p_t = [p.detach().requires_grad_() for p in params]
            z1 = a_t[:, None, :] + c_t[None, :, :]
            shape = z1.shape[:2]
            q_t, _ = _rest_forward(z1.reshape(-1, z1.shape[-1]), p_t, act)
            grads = torch.autograd.grad(q_t.view(shape), [a_t, c_t, *p_t], gq[fs, as_])
        ga[fs] += grads[0]
        gc[as_] += grads[1]
        for acc, g in zip(gp, grads[2:], strict=True):
            acc += g
    return [ga, gc, *gp]


class FactoredNLL(torch.autograd.Function):
    """Fused eq. 11 on the factored path: ``sum_t [logsumexp_a(b q[t, a] + log pi0[a]) -
    b q[t, a_t] - log pi0[a_t]]`` (``log pi0 = 0``: eq. 9 itself).

    The gradient with respect to Q, ``b (softmax(b q + log pi0) - onehot(a_t))``, is known
    as soon as a block of whole frames has its Q, so each block is forwarded and
    backpropagated at once and its gradients accumulated in the forward pass (the fused
    cross-entropy trick): one pass over the ``[B, A, H]`` activations instead of a forward,
    a recomputed forward and a backward. The gradient with respect to b, ``sum_t (E_p[q_t]
    - q[t, a_t])``, comes from the same softmax. Returns the loss sum, and the sums of Q
    and Q^2 (for centring and Q's spread, no gradient).
    """

    @staticmethod
    def forward(
        ctx: Any,
        a: torch.Tensor,
        c: torch.Tensor,
        actions: torch.Tensor,
        beta: torch.Tensor,
        log_pi0: torch.Tensor | None,
        tile_rows: int,
        act: Any,
        *params: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        need = any(ctx.needs_input_grad[i] for i in (0, 1, 3, *range(7, 7 + len(params))))
        loss, q_sum, q2_sum, grads = fused_nll(
            a, c, actions, beta.detach(), log_pi0, params, act, tile_rows, need
        )
        ctx.save_for_backward(*grads)
        ctx.mark_non_differentiable(q_sum, q2_sum)
        return loss, q_sum, q2_sum

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, g_loss: torch.Tensor, *_: torch.Tensor) -> tuple[Any, ...]:
        ga, gc, g_beta, *gp = (g * g_loss for g in ctx.saved_tensors)
        return (ga, gc, None, g_beta, None, None, None, *gp)


def fused_nll(
    a: torch.Tensor,
    c: torch.Tensor,
    actions: torch.Tensor,
    beta: torch.Tensor,
    log_pi0: torch.Tensor | None,
    params: Sequence[torch.Tensor],
    act: Any,
    tile_rows: int,
    need_grad: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """The loop of ``FactoredNLL``: blocks of whole frames, their Q, softmax and gradients.

    Returns the loss, the sums of Q and Q^2, and the gradients ``[ga, gc, g_beta, *gp]``.
    """
    if isinstance(act, nn.Tanh):
        return _fused_tanh_nll(a, c, actions, beta, log_pi0, params, tile_rows, need_grad)
    n_frames = a.shape[0]
    # Whole frames per block: the softmax of a frame must be complete within its block.
    bf = max(1, tile_rows // c.shape[0])
    loss, q_sum, q2_sum = a.new_zeros(()), a.new_zeros(()), a.new_zeros((), dtype=torch.float64)
    ga, gc, g_beta = torch.zeros_like(a), torch.zeros_like(c), torch.zeros_like(beta)
    gp = [torch.zeros_like(p) for p in params]
    for i in range(0, n_frames, bf):
        fs = slice(i, min(i + bf, n_frames))
        rows = torch.arange(fs.stop - fs.start, device=a.device)
        with torch.enable_grad():
            a_t = a[fs].detach().requires_grad_(need_grad)
            c_t = c.detach().requires_grad_(need_grad)
            b_t = beta.detach().requires_grad_(need_grad)
            p_t = [p.detach().requires_grad_(need_grad) for p in params]
            z1 = a_t[:, None, :] + c_t[None, :, :]
            q, _ = _rest_forward(z1.reshape(-1, z1.shape[-1]), p_t, act)
            q = q.view(z1.shape[:2])
            nll = -reference_log_prob(q, b_t, log_pi0)[rows, actions[fs]].sum()
            if need_grad:
                grads = torch.autograd.grad(nll, [a_t, c_t, b_t, *p_t])
                ga[fs] += grads[0]
                gc += grads[1]
                g_beta += grads[2]
                for acc, g in zip(gp, grads[3:], strict=True):
                    acc += g
        loss += nll.detach()
        q = q.detach()
        q_sum += q.sum()
        q2_sum += q.double().square().sum()
    return loss, q_sum, q2_sum, [ga, gc, g_beta, *gp]


def _fused_tanh_nll(
    a: torch.Tensor,
    c: torch.Tensor,
    actions: torch.Tensor,
    beta: torch.Tensor,
    log_pi0: torch.Tensor | None,
    params: Sequence[torch.Tensor],
    tile_rows: int,
    need_grad: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """``fused_nll`` for tanh networks by hand, in preallocated buffers.

    Where a frame's actions fit one tile, blocks of whole frames (``_kept_tanh_nll``).
    Otherwise a block is one frame: its actions go through the network in tiles of at
    most ``tile_rows`` pairs whose hidden outputs are kept in the frame's buffers
    (``[A, H]`` per layer), then the frame's softmax gives ``dL/dQ`` and the same tiles are
    backpropagated from the kept outputs (``_tanh_tile_grads``). That is the path of
    offsets that carry a gradient; without one, ``factored_nll`` takes
    ``_online_tanh_nll`` instead, which keeps no ``[A, H]`` block.
    """
    n_frames, n_actions = a.shape[0], c.shape[0]
    if n_actions <= tile_rows:
        return _kept_tanh_nll(a, c, actions, beta, log_pi0, params, tile_rows, need_grad)
    tiles = [slice(j, min(j + tile_rows, n_actions)) for j in range(0, n_actions, tile_rows)]
    widths = _hidden_widths(a, params)
    hs_frame = [a.new_empty(n_actions, w) for w in widths]
    tile_hs = [[h[as_] for h in hs_frame] for as_ in tiles]
    bufs = [a.new_empty(tile_rows * max(widths)) for _ in range(2)]
    q = a.new_empty(1, n_actions)  # one frame's Q
    # Q^2 is summed in float64 across frames: Q's spread is a difference of two means.
    loss, q_sum, q2_sum = a.new_zeros(()), a.new_zeros(()), a.new_zeros((), dtype=torch.float64)
    ga, gc, g_beta = torch.zeros_like(a), torch.zeros_like(c), torch.zeros_like(beta)
    gp = [torch.zeros_like(p) for p in params]
    w_out, b_out = params[-2][0], params[-1]
    with torch.no_grad():
        for f in range(n_frames):
            # Forward: each tile's hidden outputs into the frame's buffers, Q into q.
            for as_, hs in zip(tiles, tile_hs, strict=True):
                torch.add(a[f], c[as_], out=hs[0])
                # Q while the tile's last hidden output is still in cache.
                torch.addmv(b_out, _tanh_layers(hs[0], hs, params), w_out, out=q[0, as_])
            logp = reference_log_prob(q, beta, log_pi0)[0]
            taken = int(actions[f])
            loss -= logp[taken]
            q_sum += q.sum()
            q2_sum += torch.dot(q[0], q[0])
            if not need_grad:
                continue
            p = logp.exp_()
            # d/db of eq. 11: E_p[q_t] - q[t, a_t].
            g_beta += torch.dot(p, q[0]) - q[0, taken]
            gq = p.mul_(beta)
            gq[taken] -= beta
            # Backward, tile by tile, from the kept outputs.
            for as_, hs in zip(tiles, tile_hs, strict=True):
                gz1 = _tanh_tile_grads(gq[as_], hs, params, bufs, gp)
                ga[f] += gz1.sum(0)
                gc[as_] += gz1
    return loss, q_sum, q2_sum, [ga, gc, g_beta, *gp]


def _kept_tanh_nll(
    a: torch.Tensor,
    c: torch.Tensor,
    actions: torch.Tensor,
    beta: torch.Tensor,
    log_pi0: torch.Tensor | None,
    params: Sequence[torch.Tensor],
    tile_rows: int,
    need_grad: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """``_fused_tanh_nll`` where a frame's actions fit one tile: blocks of whole frames.

    A block of ``tile_rows // A`` frames is one ``[frames * A, H]`` tile: forwarded into
    buffers allocated once, its softmax (eq. 9 against ``pi0``, ``reference_log_prob``)
    gives ``dL/dQ = b (p - onehot(a_t))`` and the tile is backpropagated from its kept
    outputs (``_tanh_tile_grads``) while it is in cache. Per block only what the backward
    pass needs is computed; the loss, ``sum Q``, ``sum Q^2`` and b's gradient
    ``sum_t (E_p[q_t] - q[t, a_t])`` come once per call from the ``[B, A]`` Q and
    log-probabilities the blocks wrote, so the per-block work is a few large operations.
    """
    n_frames, n_actions = a.shape[0], c.shape[0]
    bf = max(1, tile_rows // n_actions)  # frames per block
    widths = _hidden_widths(a, params)
    block = min(bf, n_frames) * n_actions
    hs_buf = [a.new_empty(block, w) for w in widths]
    bufs = [a.new_empty(block * max(widths)) for _ in range(2)]
    q = a.new_empty(n_frames, n_actions)
    logp = torch.empty_like(q)
    ga, gc, g_beta = torch.zeros_like(a), torch.zeros_like(c), torch.zeros_like(beta)
    gp = [torch.zeros_like(p) for p in params]
    w_out, b_out = params[-2][0], params[-1]
    # Each taken pair's place in its block's flat [frames * A] gradient (blocks start at
    # multiples of bf), and -b for each, to subtract b onehot(a_t) in one indexed add.
    where = (torch.arange(n_frames, device=a.device) % bf) * n_actions + actions
    minus_b = (-beta).expand(min(bf, n_frames))
    with torch.no_grad():
        for i in range(0, n_frames, bf):
            fs = slice(i, min(i + bf, n_frames))
            nf = fs.stop - fs.start
            hs = [h[: nf * n_actions] for h in hs_buf]
            torch.add(a[fs, None, :], c[None], out=hs[0].view(nf, n_actions, -1))
            h_last = _tanh_layers(hs[0], hs, params)
            torch.addmv(b_out, h_last, w_out, out=q[fs].view(-1))
            if not need_grad:
                continue
            lp = reference_log_prob(q[fs], beta, log_pi0)
            logp[fs] = lp
            g = lp.exp_().mul_(beta).view(-1)
            g.index_put_((where[fs],), minus_b[:nf], accumulate=True)
            gz1 = _tanh_tile_grads(g, hs, params, bufs, gp).view(nf, n_actions, -1)
            torch.sum(gz1, 1, out=ga[fs])  # each frame lies in one block only
            gc += gz1[0] if nf == 1 else gz1.sum(0)
        if not need_grad:
            logp = reference_log_prob(q, beta, log_pi0)
        rows = torch.arange(n_frames, device=a.device)
        q_taken = q[rows, actions]
        loss = -logp[rows, actions].sum()
        q_sum = q.sum()
        # Q^2 in float64: Q's spread is a difference of two means.
        q64 = q.double().view(-1)
        q2_sum = torch.dot(q64, q64)
        if need_grad:
            # d/db of eq. 11: sum_t (E_p[q_t] - q[t, a_t]).
            g_beta += torch.dot(logp.exp_().view(-1), q.view(-1)) - q_taken.sum()
    return loss, q_sum, q2_sum, [ga, gc, g_beta, *gp]


class OnlineNLL(torch.autograd.Function):
    """Fused eq. 11 when a frame's actions span several tiles, with no ``[A, H]`` kept (and,
    with ``VRIRL_NATIVE=1``, also where they fit one: the compiled blocks of whole frames).

    Inputs: ``a [B, H1]`` (first layer on g(x)), the offsets ``G u_a / sigma = u gt`` as
    ``u [A, m]`` and ``gt [m, d]`` (no gradient; ``gt`` None: ``u`` is the offsets
    themselves), ``w1 [H1, d]`` (so ``c = u gt w1^T``), the actions, b, ``log pi0``, the
    tile size, then the later layers' weights and biases. The gradient of ``c`` is only
    wanted through ``w1``, so it is accumulated as ``gz1^T u`` per tile (``m`` columns,
    6 on the surgical physics) and no ``[A, H1]`` buffer is written per frame. Returns the
    loss sum and the sums of Q and Q^2.
    """

    @staticmethod
    def forward(
        ctx: Any,
        a: torch.Tensor,
        u: torch.Tensor,
        gt: torch.Tensor | None,
        w1: torch.Tensor,
        actions: torch.Tensor,
        beta: torch.Tensor,
        log_pi0: torch.Tensor | None,
        tile_rows: int,
        *params: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        need = any(ctx.needs_input_grad[i] for i in (0, 3, 5, *range(8, 8 + len(params))))
        loss, q_sum, q2_sum, grads = _online_tanh_nll(
            a, u, gt, w1.detach(), actions, beta.detach(), log_pi0, params, tile_rows, need
        )
        ctx.save_for_backward(*grads)
        ctx.mark_non_differentiable(q_sum, q2_sum)
        return loss, q_sum, q2_sum

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, g_loss: torch.Tensor, *_: torch.Tensor) -> tuple[Any, ...]:
        ga, gw1, g_beta, *gp = (g * g_loss for g in ctx.saved_tensors)
        return (ga, None, None, gw1, None, g_beta, None, None, *gp)


def _tanh_layers(
    z1: torch.Tensor, hs: list[torch.Tensor], params: Sequence[torch.Tensor]
) -> torch.Tensor:
    """``tanh`` layers over one tile in the buffers ``hs`` (``z1`` is ``hs[0]``, in place).

    Returns the last hidden output ``[n, H]``; every product writes into a buffer.
    """
    _tanh_(z1)
    for k in range(len(hs) - 1):
        torch.addmm(params[2 * k + 1], hs[k], params[2 * k].T, out=hs[k + 1])
        _tanh_(hs[k + 1])
    return hs[-1]


def _tanh_tile_grads(
    g: torch.Tensor,
    hs: list[torch.Tensor],
    params: Sequence[torch.Tensor],
    bufs: list[torch.Tensor],
    gp: list[torch.Tensor],
) -> torch.Tensor:
    """Backpropagate ``g = dL/dq [n]`` of one tile from its kept outputs ``hs``.

    ``d tanh = 1 - h^2`` from the outputs; accumulates the later layers' gradients into
    ``gp`` and returns ``dL/dz1 [n, H1]`` (in one of the workspaces ``bufs``).
    """
    tanh_bw = torch.ops.aten.tanh_backward.grad_input
    n_hidden = len(hs) - 1
    n = g.shape[0]
    gp[-2][0].addmv_(hs[-1].T, g)
    gp[-1] += g.sum()
    gz = bufs[0][: n * hs[-1].shape[1]].view(n, -1)
    torch.mul(g[:, None], params[-2][0], out=gz)
    tanh_bw(gz, hs[-1], grad_input=gz)
    for k in range(n_hidden - 1, -1, -1):
        gp[2 * k].addmm_(gz.T, hs[k])
        gp[2 * k + 1] += gz.sum(0)
        g_prev = bufs[(n_hidden - k) % 2][: n * hs[k].shape[1]].view(n, -1)
        torch.mm(gz, params[2 * k], out=g_prev)
        tanh_bw(g_prev, hs[k], grad_input=g_prev)
        gz = g_prev
    return gz


def _shares(a: torch.Tensor) -> int:
    """Shares of the frames for the tile loops: one per intra-op thread on the CPU."""
    return torch.get_num_threads() if a.device.type == "cpu" else 1


def native_kernel(a: torch.Tensor) -> Any | None:
    """The compiled kernels (``vrirl.native``) where ``VRIRL_NATIVE=1`` asks for them and
    ``a`` is a float32 CPU tensor, else None."""
    return online_kernel() if a.device.type == "cpu" and a.dtype == torch.float32 else None


def _online_tanh_nll(
    a: torch.Tensor,
    u: torch.Tensor,
    gt: torch.Tensor | None,
    w1: torch.Tensor,
    actions: torch.Tensor,
    beta: torch.Tensor,
    log_pi0: torch.Tensor | None,
    params: Sequence[torch.Tensor],
    tile_rows: int,
    need_grad: bool,
    *,
    workers: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """The loop of ``OnlineNLL``: frames in shares, a frame's actions in tiles, one pass.

    ``dL/dq[a] = b (p[a] - onehot(a_t))`` with ``p = exp(s - lse)``, ``s = b q + log pi0``.
    The softmax term is backpropagated tile by tile as soon as the tile's Q is known, with
    the weights ``exp(s - m)`` against the running maximum ``m`` of the frame's ``s`` (the
    online softmax): the frame's accumulators are rescaled by ``exp(m_old - m)`` when ``m``
    grows and divided by ``sum exp(s - m)`` at the frame's end, which is exact. The
    ``-b onehot(a_t)`` term is one batch of the taken pairs after the loop. So each tile is
    forwarded and backpropagated while it is in cache, and nothing of size ``[A, H]``
    lives beyond a tile.

    On the CPU with several intra-op threads (``workers``, default
    ``torch.get_num_threads()``) the frames are cut into that many contiguous shares, each
    run by one thread with one intra-op thread of its own and its own tiles of
    ``tile_rows / workers`` pairs (the plan's tile is one cache-sized share per thread), so
    the tile's small products and elementwise passes need no barrier between cores; the
    shares' sums are added in share order, so the result does not depend on the threads'
    timing. With ``VRIRL_NATIVE=1`` the same loop and shares run compiled
    (``vrirl.native``), with no Python between the ops; where a frame's actions fit a
    share's tile (``A <= tile_rows / workers``) the compiled loop takes blocks of whole
    frames instead, as ``_kept_tanh_nll`` does. Returns the loss, the sums of Q and Q^2,
    and the gradients ``[ga, gw1, g_beta, *gp]``.
    """
    n_frames = a.shape[0]
    w1u = w1.T if gt is None else gt @ w1.T  # [m, H1]
    c = u @ w1u  # [A, H1]
    # The offsets with a row of ones, action-major: one product per tile gives
    # dL/d(w1 gt^T) and the frame's dL/da together, and ``[m + 1, n] @ [n, H1]`` runs about
    # three times as fast as ``[H1, n] @ [n, m + 1]`` at these shapes.
    u1t = torch.cat([u.T, u.new_ones(1, u.shape[0])]).contiguous()  # [m + 1, A]
    k = max(1, min(_shares(a) if workers is None else int(workers), n_frames))
    shares = [slice(i * n_frames // k, (i + 1) * n_frames // k) for i in range(k)]

    rows = max(1, tile_rows // k)

    def run(fs: slice) -> tuple[Any, ...]:
        return _online_frames(a[fs], u1t, c, actions[fs], beta, log_pi0, params, rows, need_grad)

    native = native_kernel(a)
    if native is not None:
        # VRIRL_NATIVE=1: the same loop and shares in C++ (vrirl.native), sums in share order;
        # where a frame's actions fit one share's tile, blocks of whole frames as in
        # ``_kept_tanh_nll``.
        pi0 = None if log_pi0 is None else log_pi0.detach()
        outs = [
            native.online_nll(a, u1t, c, w1u, actions, beta, pi0, list(params), rows, need_grad, k)
        ]
    elif k == 1:
        outs = [run(shares[0])]
    else:
        threads = torch.get_num_threads()

        def run_alone(fs: slice) -> tuple[Any, ...]:
            torch.set_num_threads(1)  # this thread's own OpenMP team and MKL setting
            return run(fs)

        try:
            with ThreadPoolExecutor(k - 1) as pool:
                futures = [pool.submit(run_alone, fs) for fs in shares[1:]]
                first = run_alone(shares[0])
                outs = [first, *(f.result() for f in futures)]
        finally:
            torch.set_num_threads(threads)
    loss, q_sum, q2_sum, _, gw1, g_beta, _ = outs[0]
    for o in outs[1:]:
        loss, q_sum, q2_sum = loss + o[0], q_sum + o[1], q2_sum + o[2]
        gw1, g_beta = gw1 + o[4], g_beta + o[5]
    ga = torch.cat([o[3] for o in outs]) if len(outs) > 1 else outs[0][3]
    gp = [sum(ps[1:], ps[0]) for ps in zip(*(o[6] for o in outs), strict=True)]
    gw1 = gw1[:-1].T  # [H1, m]
    if gt is not None:
        gw1 = gw1 @ gt  # back to [H1, d]
    return loss, q_sum, q2_sum, [ga, gw1, g_beta, *gp]


def _online_frames(
    a: torch.Tensor,
    u1t: torch.Tensor,
    c: torch.Tensor,
    actions: torch.Tensor,
    beta: torch.Tensor,
    log_pi0: torch.Tensor | None,
    params: Sequence[torch.Tensor],
    tile_rows: int,
    need_grad: bool,
) -> tuple[Any, ...]:
    """``_online_tanh_nll`` over one share of frames, with ``u1t = [u, 1]^T [m + 1, A]`` and
    ``c [A, H1]``.

    Returns the loss, the sums of Q and Q^2, ``ga``, ``(dL/d(w1 gt^T))^T`` with a spare last
    row (``[m + 1, H1]``, the product with the ones of ``u1t``), ``g_beta`` and ``gp``.
    """
    n_frames, n_actions = a.shape[0], c.shape[0]
    n_tiles = -(-n_actions // max(1, tile_rows))
    af = -(-n_actions // n_tiles)  # even tiles: no short last tile
    tiles = [slice(j, min(j + af, n_actions)) for j in range(0, n_actions, af)]
    widths = _hidden_widths(a, params)
    hs_buf = [a.new_empty(af, w) for w in widths]
    bufs = [a.new_empty(af * max(widths)) for _ in range(2)]
    tile_hs = [[h[: t.stop - t.start] for h in hs_buf] for t in tiles]
    gw1 = a.new_zeros(u1t.shape[0], c.shape[1])  # (dL/d(w1 gt^T))^T and a spare row
    q = a.new_empty(n_actions)  # one frame's Q
    s = a.new_empty(n_actions)  # and its logits b q + log pi0
    ga = torch.zeros_like(a)
    # One frame's softmax-weighted gradients, in one flat buffer so that a rescale is one op;
    # the last block is [dL/d(w1 gt^T), dL/da]^T for the frame.
    sizes = [p.numel() for p in params] + [gw1.numel()]
    acc_flat = a.new_zeros(sum(sizes))
    acc = [v.view_as(p) for v, p in zip(acc_flat.split(sizes), [*params, gw1], strict=True)]
    acc_p, acc_w1 = acc[: len(params)], acc[-1]
    gp_flat = a.new_zeros(sum(sizes[: len(params)]))
    gp = [v.view_as(p) for v, p in zip(gp_flat.split(sizes[: len(params)]), params, strict=True)]
    loss, q_sum, g_beta = a.new_zeros(()), a.new_zeros(()), torch.zeros_like(beta)
    q2_sum = a.new_zeros((), dtype=torch.float64)
    with torch.no_grad():
        for f in range(n_frames):
            m = -math.inf  # a Python number: the max is one item per tile, no tensor ops
            acc_flat.zero_()
            for as_, hs in zip(tiles, tile_hs, strict=True):
                torch.add(a[f], c[as_], out=hs[0])
                h_last = _tanh_layers(hs[0], hs, params)
                torch.addmv(params[-1], h_last, params[-2][0], out=q[as_])
                if not need_grad:
                    continue
                s_t = torch.mul(q[as_], beta, out=s[as_])
                if log_pi0 is not None:
                    s_t += log_pi0[as_]
                m_t = float(s_t.max())
                if not m_t <= m:  # a new maximum (or NaN, which then propagates)
                    if m > -math.inf:  # the first tile's accumulators are still zero
                        acc_flat.mul_(math.exp(m - m_t))
                    m = m_t
                g = torch.sub(s_t, m).exp_().mul_(beta)  # b exp(s - m), unnormalised
                gz1 = _tanh_tile_grads(g, hs, params, bufs, acc_p)
                acc_w1.addmm_(u1t[:, as_], gz1)
            taken = actions[f]
            if need_grad:
                e = torch.sub(s, m).exp_()  # under the final m
                z = float(e.sum())
                inv = 1.0 / z
                loss += m + math.log(z) - s[taken]
                gp_flat.add_(acc_flat[: gp_flat.numel()], alpha=inv)
                ga[f].add_(acc_w1[-1], alpha=inv)
                gw1.add_(acc_w1, alpha=inv)
                # d/db of eq. 11: E_p[q_t] - q[t, a_t].
                g_beta += torch.dot(e, q) * inv - q[taken]
            else:
                s_f = q * beta if log_pi0 is None else q * beta + log_pi0
                loss += torch.logsumexp(s_f, 0) - s_f[taken]
            q_sum += q.sum()
            q2_sum += torch.dot(q, q)
        if need_grad:
            # The -b onehot(a_t) term: the taken pairs as tiles of their own.
            for i in range(0, n_frames, af):
                fs = slice(i, min(i + af, n_frames))
                hs = [h[: fs.stop - fs.start] for h in hs_buf]
                torch.add(a[fs], c[actions[fs]], out=hs[0])
                _tanh_layers(hs[0], hs, params)
                g = (-beta).expand(fs.stop - fs.start).contiguous()
                gz1 = _tanh_tile_grads(g, hs, params, bufs, gp)
                ga[fs] += gz1
                gw1.addmm_(u1t[:, actions[fs]], gz1)
    return loss, q_sum, q2_sum, ga, gw1, g_beta, gp
