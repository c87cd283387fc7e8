"""Continuous transition models and their Q* (eq. 6) over state vectors, memory-bounded.

A continuous model maps state vectors ``x [B, d]`` to successors ``x' [B, A, K, d]`` with
probabilities ``p [B, A, K]``; with the VR function ``f`` (eq. 5)

    Q*(x, a) = sum_k p[x, a, k] f(x'[x, a, k])          (eq. 6)

and ``V*``, ``r`` follow as in ``vrirl.vr`` (eqs. 7-8). The likelihood (eq. 11) is a softmax
over every action, so its memory is bounded by chunking *frames*, never actions alone
(``memory_plan``); the fit that does so lives in ``vrirl.continuous``.

Where the dynamics are affine in the action, ``x' = g(x) + G u_a`` (``AffineModel``), the
first layer of ``f`` is split: ``W1 (x' - mu) / sigma = W1 (g(x) - mu) / sigma + W1 G u_a /
sigma``, i.e. one ``[B, H]`` product per frame plus one ``[A, H]`` product per step, broadcast
to ``[B, A, H]``. The rest of the network then runs over tiles of ``(frame, action)`` pairs
that stay in cache, so memory is ``O(B A)`` for Q itself plus a fixed workspace:

- ``factored_q`` (any loss of Q): a custom autograd function recomputes each tile in the
  backward pass instead of storing ``[B, A, H]`` activations;
- ``factored_nll`` (the likelihood, used by the fit): each tile holds whole frames, so the
  gradient of eq. 11 with respect to Q is known right after the tile's forward pass and the
  tile is backpropagated at once: one pass instead of forward, recomputation and backward.

The second layer and the tanh over ``[B, A, H]`` dominate the cost once the first layer is
factored; the hand-written tanh backward works from the saved outputs (``1 - h^2``), in
place where it can.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.autograd.function import once_differentiable

from vrirl.equations import (
    boltzmann_log_prob,
    expectation,
    reference_log_prob,
    taken_log_prob,
)
from vrirl.mdp import AffineDynamics
from vrirl.native import online_kernel

__all__ = [
    "DEFAULT_MAX_MEMORY_MB",
    "AffineModel",
    "ChunkPlan",
    "StepModel",
    "as_state_tensor",
    "continuous_q",
    "drifts",
    "factored_nll",
    "factored_q",
    "iter_q",
    "log_prob_actions",
    "materialised_q",
    "memory_plan",
    "state_vectors",
]

DEFAULT_MAX_MEMORY_MB = 1024.0
_F32 = 4  # bytes


def _tensor(x: Any, name: str, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach().to(dtype)
    arr = np.asarray(x)
    if arr.dtype == object:
        raise TypeError(f"{name}: expected a numeric array, got dtype object")
    return torch.as_tensor(arr).to(dtype)


def _move(obj: Any, device: torch.device) -> Any:
    """A shallow copy of ``obj`` with every tensor attribute on ``device``."""
    new = copy.copy(obj)
    for key, value in vars(obj).items():
        if isinstance(value, torch.Tensor):
            setattr(new, key, value.to(device))
    return new


# ---------------------------------------------------------------------------- models
class StepModel:
    """A continuous model from any step function (the general, materialised case).

    Args:
        step: ``step(x [B, d]) -> (x' [B, A, K, d], p [B, A, K])``; probabilities of each
            ``[b, a]`` row sum to 1.
        n_actions, state_dim: A and d.
        gamma: discount factor in [0, 1).
        feature_mean, feature_std: optional ``[d]`` statistics with which f standardises
            its input (fit them on the training states).
        max_memory_mb: optional memory bound (MiB) that ``continuous_q`` and
            ``fit_irl_continuous`` respect when not given one (default 1024).
    """

    def __init__(
        self,
        step: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]],
        n_actions: int,
        state_dim: int,
        gamma: float,
        feature_mean: Any = None,
        feature_std: Any = None,
        max_memory_mb: float | None = None,
    ) -> None:
        self._step = step
        self.n_actions = int(n_actions)
        self.state_dim = int(state_dim)
        self.gamma = _check_gamma(gamma)
        self.feature_mean = None if feature_mean is None else _tensor(feature_mean, "feature_mean")
        self.feature_std = None if feature_std is None else _tensor(feature_std, "feature_std")
        self.max_memory_mb = max_memory_mb

    def step(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Successors ``[B, A, K, d]`` and probabilities ``[B, A, K]`` of states ``[B, d]``."""
        return self._step(x)

    def to(self, device: torch.device | str) -> StepModel:
        """A copy with its tensors on ``device``."""
        return _move(self, torch.device(device))


class AffineModel:
    """Deterministic dynamics affine in the action: ``x' = g(x) + G u_a`` (K = 1).

    Args:
        g: the action-free part ``g(x [B, d]) -> [B, d]``; a subclass may instead override
            ``drift``.
        G: ``[d, m]`` action matrix.
        u: ``[A, m]`` action vectors ``u_a``.
        gamma, feature_mean, feature_std, max_memory_mb: as in ``StepModel``.

    ``step`` materialises the successors (the reference); ``continuous_q`` uses the factored
    first layer through ``drift`` and ``offsets`` instead.
    """

    def __init__(
        self,
        g: Callable[[torch.Tensor], torch.Tensor] | None,
        G: Any,
        u: Any,
        gamma: float,
        feature_mean: Any = None,
        feature_std: Any = None,
        max_memory_mb: float | None = None,
    ) -> None:
        self._g = g
        self.G = _tensor(G, "G")
        self.u = _tensor(u, "u")
        if self.G.ndim != 2 or self.u.ndim != 2 or self.u.shape[1] != self.G.shape[1]:
            raise ValueError(
                f"G {tuple(self.G.shape)} and u {tuple(self.u.shape)}: expected G [d, m] "
                "and u [A, m]"
            )
        self.n_actions = int(self.u.shape[0])
        self.state_dim = int(self.G.shape[0])
        self.gamma = _check_gamma(gamma)
        self.feature_mean = None if feature_mean is None else _tensor(feature_mean, "feature_mean")
        self.feature_std = None if feature_std is None else _tensor(feature_std, "feature_std")
        self.max_memory_mb = max_memory_mb

    def drift(self, x: torch.Tensor) -> torch.Tensor:
        """``g(x)``: where each state goes with a zero action, ``[B, d]``."""
        if self._g is None:
            raise NotImplementedError("AffineModel: pass g or override drift()")
        return self._g(x)

    def offsets(self) -> torch.Tensor:
        """``G u_a`` for every action, ``[A, d]``."""
        return self.u @ self.G.T

    def step(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Materialised successors ``[B, A, 1, d]`` and probabilities (all 1) ``[B, A, 1]``."""
        succ = self.drift(x)[:, None, :] + self.offsets()[None]
        return succ[:, :, None, :], torch.ones((*succ.shape[:2], 1), device=succ.device)

    def to(self, device: torch.device | str) -> AffineModel:
        """A copy with its tensors on ``device``."""
        return _move(self, torch.device(device))


def _check_gamma(gamma: float) -> float:
    gamma = float(gamma)
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma: expected a value in [0, 1), got {gamma!r}")
    return gamma


def _is_affine(mdp: Any) -> bool:
    return isinstance(mdp, AffineDynamics)


# ------------------------------------------------------------------------- memory plan
@dataclass(frozen=True)
class ChunkPlan:
    """How a computation over ``[frames, actions]`` is cut to fit ``max_memory_mb``.

    ``chunk_frames`` frames are processed (and, when fitting, backpropagated) at a time;
    ``tile_rows`` (frame, action) pairs go through the network at once on the factored
    path. ``bytes_per_frame`` and ``workspace_bytes`` are the estimates the plan used.
    """

    chunk_frames: int
    tile_rows: int
    bytes_per_frame: int
    workspace_bytes: int
    factored: bool


def _widths(model: Any) -> list[int]:
    return [m.out_features for m in model.f_net.layers if isinstance(m, nn.Linear)]


def _hidden_widths(a: torch.Tensor, params: Sequence[torch.Tensor]) -> list[int]:
    """The widths of the hidden outputs a tile keeps: the first layer's (``a [B, H1]``),
    then each later hidden layer's (``params``: the layers after the first, weights and
    biases in turn, the output layer last)."""
    return [a.shape[1], *(params[2 * k].shape[0] for k in range(len(params) // 2 - 1))]


def memory_plan(
    model: Any,
    max_memory_mb: float | None = None,
    chunk_frames: int | None = None,
    tile_rows: int | None = None,
    materialise: bool = False,
) -> ChunkPlan:
    """Frames per chunk (and pairs per tile) that keep a fit step under ``max_memory_mb``.

    The estimate counts float32 tensors: on the factored path Q, its log-softmax and their
    gradients (~8 values per (frame, action)) plus a tile workspace; on the materialised
    path every successor's input, each layer's activations and their gradients. An explicit
    ``chunk_frames`` overrides the estimate. Raises ``ValueError`` when not even one frame
    fits.
    """
    mdp = model.mdp
    if max_memory_mb is None:
        max_memory_mb = getattr(mdp, "max_memory_mb", None) or DEFAULT_MAX_MEMORY_MB
    max_memory_mb = float(max_memory_mb)
    if not (math.isfinite(max_memory_mb) and max_memory_mb > 0):
        raise ValueError(f"max_memory_mb: expected a positive number, got {max_memory_mb!r}")
    budget = int(max_memory_mb * 2**20)
    widths = _widths(model)
    factored = _is_affine(mdp) and not materialise
    n_actions = int(mdp.n_actions)
    if tile_rows is None:
        # Cache-sized tiles on CPU (a 2048-pair share for each intra-op thread), large ones
        # on a GPU; at most half the budget either way.
        cpu_rows = 2048 * min(max(1, torch.get_num_threads()), 8)
        tile_rows = cpu_rows if model.device.type == "cpu" else 1 << 18
        row_bytes = (sum(widths) + 2 * max(widths)) * _F32
        tile_rows = min(tile_rows, max(1, budget // (2 * row_bytes)))
    tile_rows = max(1, int(tile_rows))
    if factored:
        # Live per tile (the fused likelihood holds at least one whole frame): every hidden
        # activation, plus two gradient temporaries.
        workspace = max(tile_rows, n_actions) * (sum(widths) + 2 * max(widths)) * _F32
        per_frame = 8 * n_actions * _F32
    else:
        # Per successor: the state and its standardised copies, each layer's saved output
        # and its gradient temporaries (measured peak RSS is ~0.9 of this). A model may
        # declare its successors per (x, a) as ``n_successors`` (default 1).
        workspace = 0
        k = int(getattr(mdp, "n_successors", 1) or 1)
        per_frame = n_actions * k * (4 * int(mdp.state_dim) + 6 * sum(widths) + 16) * _F32
    if chunk_frames is None:
        if budget < workspace + per_frame:
            raise ValueError(
                f"max_memory_mb: {max_memory_mb:g} MiB is below one frame's need "
                f"({(workspace + per_frame) / 2**20:.3g} MiB for {n_actions} actions)"
            )
        chunk_frames = max(1, (budget - workspace) // per_frame)
    elif isinstance(chunk_frames, bool) or int(chunk_frames) <= 0:
        raise ValueError(f"chunk_frames: expected a positive integer, got {chunk_frames!r}")
    return ChunkPlan(int(chunk_frames), tile_rows, int(per_frame), int(workspace), factored)


# ------------------------------------------------------------------ factored forward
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


def _tanh_(x: torch.Tensor) -> torch.Tensor:
    return x.tanh_()


class _FactoredMLP(torch.autograd.Function):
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
        native = _native_kernel(a)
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
    """Backward of ``_FactoredMLP`` for tanh: recompute each tile, then backpropagate it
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


class _FactoredNLL(torch.autograd.Function):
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
        loss, q_sum, q2_sum, grads = _fused_nll(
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


def _fused_nll(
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
    """The loop of ``_FactoredNLL``: blocks of whole frames, their Q, softmax and gradients.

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
    """``_fused_nll`` for tanh networks by hand, in preallocated buffers.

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


class _OnlineNLL(torch.autograd.Function):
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
    z1.tanh_()
    for k in range(len(hs) - 1):
        torch.addmm(params[2 * k + 1], hs[k], params[2 * k].T, out=hs[k + 1])
        hs[k + 1].tanh_()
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


def _native_kernel(a: torch.Tensor) -> Any | None:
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
    """The loop of ``_OnlineNLL``: frames in shares, a frame's actions in tiles, one pass.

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

    native = _native_kernel(a)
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


def _offset_factors(mdp: Any, std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The scaled offsets ``G u_a / sigma [A, d]`` as ``u [A, m]`` and ``gt [m, d]`` when
    ``AffineModel``'s own ``G`` and ``u`` give them with fewer columns (``m < d``), else
    ``(offsets / sigma, None)``."""
    own = type(mdp).offsets is AffineModel.offsets and isinstance(mdp, AffineModel)
    if own and mdp.u.shape[1] < mdp.G.shape[0]:
        return mdp.u, mdp.G.T / std
    return mdp.offsets() / std, None


def _split_net(model: Any) -> tuple[nn.Linear, Callable[[torch.Tensor], torch.Tensor], list]:
    layers = list(model.f_net.layers)
    first = layers[0]
    act = layers[1] if len(layers) > 1 else None
    rest = [p for m in layers[2:] if isinstance(m, nn.Linear) for p in (m.weight, m.bias)]
    return first, act, rest


def factored_q(
    model: Any, x: torch.Tensor, tile_rows: int = 4096, *, drift: torch.Tensor | None = None
) -> torch.Tensor:
    """Eq. 6 for affine dynamics without materialising successors -> ``[B, A]``.

    ``h1 = W1 (g(x) - mu)/sigma + b1`` once per frame ``[B, H]`` plus ``W1 (G u_a)/sigma``
    once per call ``[A, H]``, broadcast to ``[B, A, H]`` one tile of ``tile_rows`` pairs at
    a time; the backward pass recomputes each tile (``_FactoredMLP``), so memory is the
    ``[B, A]`` output plus one tile. ``drift``: ``g(x) [B, d]`` when the caller has it
    (a fit computes it once per frame, not once per update).
    """
    mdp, net = model.mdp, model.f_net
    first, act, rest = _split_net(model)
    g = mdp.drift(x) if drift is None else drift
    a = first((g - net.mean) / net.std)  # [B, H1], bias included
    c = (mdp.offsets() / net.std) @ first.weight.T  # [A, H1]: the offset carries no bias
    if act is None:  # linear f: Q is the sum of the two parts
        return a + c.T
    is_tanh = isinstance(act, nn.Tanh)
    return _FactoredMLP.apply(a, c, int(tile_rows), is_tanh, act, *rest)


def factored_nll(
    model: Any,
    x: torch.Tensor,
    actions: torch.Tensor,
    beta: float | torch.Tensor = 1.0,
    tile_rows: int = 4096,
    *,
    log_pi0: torch.Tensor | None = None,
    q_sq: list[float] | None = None,
    drift: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 11 summed over frames, ``-sum_t log softmax_a(beta Q + log pi0)[a_t]``, and ``sum Q``.

    The affine fast path of ``factored_q`` fused with the likelihood (``_FactoredNLL``):
    every block holds whole frames, is forwarded and backpropagated once, and its gradient
    is accumulated during the forward pass. The loss carries autograd to the first layer,
    the rest of the network and ``beta`` when it is a tensor that requires grad (a learned
    b); ``sum Q`` is a plain number for centring. ``log_pi0 [A]``: a reference measure
    (``vrirl.equations.reference_log_prob``; None: eq. 9). ``q_sq`` receives ``sum Q^2``;
    ``drift``: ``g(x) [B, d]`` when the caller has it (as in ``factored_q``).
    """
    mdp, net = model.mdp, model.f_net
    first, act, rest = _split_net(model)
    g = mdp.drift(x) if drift is None else drift
    a = first((g - net.mean) / net.std)
    u, gt = _offset_factors(mdp, net.std)
    b = beta if isinstance(beta, torch.Tensor) else torch.tensor(float(beta), device=a.device)
    pi0 = None if log_pi0 is None else log_pi0.to(device=a.device, dtype=a.dtype)
    fixed = not (u.requires_grad or (gt is not None and gt.requires_grad))
    online = u.shape[0] > tile_rows or _native_kernel(a) is not None
    if isinstance(act, nn.Tanh) and online and fixed:
        # A frame's actions span several tiles: the one-pass online kernel (_OnlineNLL); the
        # compiled one (VRIRL_NATIVE=1) also takes blocks of whole frames.
        loss, q_sum, q2_sum = _OnlineNLL.apply(
            a, u, gt, first.weight, actions, b, pi0, int(tile_rows), *rest
        )
        if q_sq is not None:
            q_sq.append(float(q2_sum))
        return loss, q_sum
    c = (mdp.offsets() / net.std) @ first.weight.T
    if act is None:
        q = a + c.T
        logp = taken_log_prob(reference_log_prob(q, b, pi0), actions)
        loss, q_sum, q2_sum = -logp.sum(), q.detach().sum(), q.detach().square().sum()
    elif not torch.is_grad_enabled():
        # No gradient wanted (an evaluation): the forward tiles alone, no backward pass.
        loss, q_sum, q2_sum, _ = _fused_nll(
            a, c, actions, b.detach(), pi0, rest, act, int(tile_rows), need_grad=False
        )
    else:
        loss, q_sum, q2_sum = _FactoredNLL.apply(a, c, actions, b, pi0, int(tile_rows), act, *rest)
    if q_sq is not None:
        q_sq.append(float(q2_sum))
    return loss, q_sum


def materialised_q(model: Any, x: torch.Tensor) -> torch.Tensor:
    """Eq. 6 from the model's ``step``: ``sum_k p[b, a, k] f(x'[b, a, k])`` -> ``[B, A]``."""
    succ, probs = model.mdp.step(x)
    return expectation(model.f_net(succ), probs)  # f on [B, A, K] successors


def as_state_tensor(model: Any, states: Any) -> torch.Tensor:
    """State vectors as float32 ``[B, d]`` on the model's device (checked)."""
    return state_vectors(states, int(model.mdp.state_dim), model.device)


def state_vectors(states: Any, state_dim: int, device: torch.device) -> torch.Tensor:
    """``states`` as float32 ``[B, d]`` on ``device``; one vector ``[d]`` becomes ``[1, d]``."""
    if states is None:
        raise ValueError("states: a continuous model needs state vectors [B, d], got None")
    x = states if isinstance(states, torch.Tensor) else _tensor(states, "states")
    x = x.to(device=device, dtype=torch.float32)
    d = state_dim
    if x.ndim == 1 and x.shape[0] == d:
        x = x[None]
    if x.ndim != 2 or x.shape[1] != d:
        raise ValueError(f"states: expected state vectors [B, {d}], got shape {tuple(x.shape)}")
    return x


def continuous_q(
    model: Any,
    states: Any,
    *,
    max_memory_mb: float | None = None,
    chunk_frames: int | None = None,
    tile_rows: int | None = None,
    materialise: bool = False,
) -> torch.Tensor:
    """Eq. 6 on state vectors: ``Q*(x, a) = sum_k p f(x')`` -> float32 ``[B, A]``.

    Affine models (with ``drift`` and ``offsets``) take the factored fast path unless
    ``materialise``; others call ``mdp.step``. Frames go in chunks from ``memory_plan``;
    on the factored path memory stays bounded with gradients too, while on the materialised
    path a graph is kept per chunk, so fit with ``fit_irl_continuous`` (which backpropagates
    chunk by chunk) to bound it.
    """
    x = as_state_tensor(model, states)
    plan = memory_plan(model, max_memory_mb, chunk_frames, tile_rows, materialise)
    parts = [_q_chunk(model, x[i : i + plan.chunk_frames], plan) for i in _starts(len(x), plan)]
    if not parts:
        return x.new_zeros(0, int(model.mdp.n_actions))
    return parts[0] if len(parts) == 1 else torch.cat(parts)


def _starts(n: int, plan: ChunkPlan) -> range:
    return range(0, n, plan.chunk_frames)


def _q_chunk(
    model: Any, x: torch.Tensor, plan: ChunkPlan, drift: torch.Tensor | None = None
) -> torch.Tensor:
    if plan.factored:
        return factored_q(model, x, plan.tile_rows, drift=drift)
    return materialised_q(model, x)


def drifts(model: Any, x: torch.Tensor, plan: ChunkPlan) -> torch.Tensor | None:
    """``g(x) [M, d]`` of every frame on the factored path (chunk by chunk, no graph), for
    a fit to compute once instead of once per update; None on the materialised path."""
    if not plan.factored:
        return None
    with torch.no_grad():
        parts = [model.mdp.drift(x[i : i + plan.chunk_frames]) for i in _starts(len(x), plan)]
    return torch.cat(parts) if parts else x.new_zeros(x.shape)


def iter_q(
    model: Any,
    states: Any,
    *,
    max_memory_mb: float | None = None,
    chunk_frames: int | None = None,
) -> Iterator[tuple[slice, torch.Tensor]]:
    """``(frames, q [b, A])`` per chunk, without gradients: for scoring long recordings."""
    x = as_state_tensor(model, states)
    plan = memory_plan(model, max_memory_mb, chunk_frames)
    with torch.no_grad():
        for i in _starts(len(x), plan):
            sl = slice(i, min(i + plan.chunk_frames, len(x)))
            yield sl, _q_chunk(model, x[sl], plan)


def log_prob_actions(
    model: Any,
    states: Any,
    actions: Any,
    beta: float = 1.0,
    *,
    max_memory_mb: float | None = None,
    chunk_frames: int | None = None,
    motion: Any = None,
) -> torch.Tensor:
    """Eq. 9 at the taken actions: ``log P(a_t | x_t)`` per frame, float32 ``[M]`` (no grad).

    ``motion``: a motion model (``vrirl.motion``) whose ``log_prob(q)`` replaces eq. 9 at
    ``beta``; None for eq. 9.
    """
    acts = _actions(actions, int(model.mdp.n_actions), model.device)
    out = torch.empty(acts.shape[0], device=model.device)
    for sl, q in iter_q(model, states, max_memory_mb=max_memory_mb, chunk_frames=chunk_frames):
        lp = boltzmann_log_prob(q, beta) if motion is None else motion.log_prob(q)
        out[sl] = taken_log_prob(lp, acts[sl])
    return out


def _actions(actions: Any, n_actions: int, device: torch.device) -> torch.Tensor:
    a = actions if isinstance(actions, torch.Tensor) else torch.as_tensor(np.asarray(actions))
    if a.dtype.is_floating_point or a.dtype == torch.bool:
        raise ValueError(f"actions: expected integer indices, got dtype {a.dtype}")
    a = a.reshape(-1).to(device=device, dtype=torch.int64)
    if a.numel() and (int(a.min()) < 0 or int(a.max()) >= n_actions):
        raise ValueError(
            f"actions: indices must lie in [0, A={n_actions}), got range "
            f"[{int(a.min())}, {int(a.max())}]"
        )
    return a
