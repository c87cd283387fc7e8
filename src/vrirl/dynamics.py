"""Continuous transition models and their Q* (eq. 6) over state vectors, memory-bounded.

A continuous model maps state vectors ``x [B, d]`` to successors ``x' [B, A, K, d]`` with
probabilities ``p [B, A, K]``; with the VR function ``f`` (eq. 5)

    Q*(x, a) = sum_k p[x, a, k] f(x'[x, a, k])          (eq. 6)

and ``V*``, ``r`` follow as in ``vrirl.vr`` (eqs. 7-8). The likelihood (eq. 11) is a softmax
over every action, so its memory is bounded by chunking *frames*, never actions alone
(``memory_plan``); the fit that does so lives in ``vrirl.continuous``.

Where the dynamics are affine in the action, ``x' = g(x) + G u_a`` (``AffineModel``),
``factored_q`` and ``factored_nll`` split f's first layer into a per-frame and a per-action
product and run the rest of the network over cache-sized tiles of (frame, action) pairs
(the kernels: ``vrirl.factored``), so memory is ``O(B A)`` plus a fixed workspace.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from vrirl.checks import fraction, positive_int
from vrirl.equations import (
    boltzmann_log_prob,
    expectation,
    reference_log_prob,
    taken_log_prob,
)
from vrirl.factored import FactoredMLP, FactoredNLL, OnlineNLL, fused_nll, native_kernel
from vrirl.mdp import AffineDynamics, check_distributions, index_tensor, require_finite
from vrirl.native import online_kernel

__all__ = [
    "DEFAULT_MAX_MEMORY_MB",
    "AffineModel",
    "ChunkPlan",
    "StepModel",
    "as_state_tensor",
    "checked_drift",
    "checked_offsets",
    "checked_step",
    "continuous_q",
    "drifts",
    "factored_nll",
    "factored_q",
    "iter_q",
    "log_prob_actions",
    "materialised_q",
    "memory_plan",
    "state_action_pairs",
    "state_vectors",
]

DEFAULT_MAX_MEMORY_MB = 1024.0
_F32 = 4  # bytes


def _tensor(x: Any, name: str, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach().to(dtype)
    if x is None:
        raise TypeError(f"{name}: expected a numeric array, got None")
    arr = np.asarray(x)
    if arr.dtype.kind not in "biuf":
        raise TypeError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    return torch.as_tensor(arr).to(dtype)


def _dims(n_actions: Any, state_dim: Any) -> tuple[int, int]:
    """A and d of a continuous model, each a positive integer."""
    return positive_int(n_actions, "n_actions"), positive_int(state_dim, "state_dim")  # type: ignore[return-value]


def _feature_stat(x: Any, name: str, state_dim: int) -> torch.Tensor | None:
    """An optional ``[d]`` standardisation statistic of f's input (finite)."""
    if x is None:
        return None
    t = require_finite(_tensor(x, name), name)
    if t.shape != (state_dim,):
        raise ValueError(f"{name}: expected [d={state_dim}], got shape {tuple(t.shape)}")
    return t


def _move(obj: Any, device: torch.device) -> Any:
    """A shallow copy of ``obj`` with every tensor attribute on ``device``."""
    new = copy.copy(obj)
    for key, value in vars(obj).items():
        if isinstance(value, torch.Tensor):
            setattr(new, key, value.to(device))
    return new


# ---------------------------------------------------------------------------- models
def checked_step(mdp: Any, x: torch.Tensor, out: Any = None) -> tuple[torch.Tensor, torch.Tensor]:
    """A continuous model's step on states ``x [B, d]`` (``out``: its output where the
    caller has it, else ``mdp.step(x)``), checked as ``StepModel.step`` documents: the pair
    of tensors ``[B, A, K, d]`` and ``[B, A, K]`` for the model's ``n_actions`` and
    ``state_dim`` (and ``n_successors`` where declared), finite float successors (read at
    ``x``'s precision) and a distribution in every row. A model of the user's own that
    implements ``ContinuousModel`` directly is checked here too: a step without the K axis
    gave Q ``[B]`` and V the batch's max, probabilities summing to 2 a doubled Q."""
    out = mdp.step(x) if out is None else out
    if not (isinstance(out, tuple | list) and len(out) == 2):
        raise TypeError("step: expected a pair (successors, probabilities) of tensors")
    succ, probs = out
    if not (isinstance(succ, torch.Tensor) and isinstance(probs, torch.Tensor)):
        raise TypeError(
            f"step: expected tensors, got {type(succ).__name__} and {type(probs).__name__}"
        )
    b, a, d = x.shape[0], int(mdp.n_actions), int(mdp.state_dim)
    if succ.ndim != 4 or succ.shape[:2] != (b, a) or succ.shape[3] != d:
        raise ValueError(
            f"step: expected successors [B={b}, A={a}, K, d={d}], got {tuple(succ.shape)}"
        )
    k = getattr(mdp, "n_successors", None)
    if k is not None and succ.shape[2] != k:
        raise ValueError(f"step: expected K={k} successors (n_successors), got {succ.shape[2]}")
    if not succ.dtype.is_floating_point:
        raise ValueError(f"step: expected float successors, got dtype {succ.dtype}")
    succ = require_finite(succ.to(x.dtype), "step's successors")
    if probs.shape != succ.shape[:3]:
        raise ValueError(
            f"step: expected probabilities {tuple(succ.shape[:3])} (successors' [B, A, K]), "
            f"got {tuple(probs.shape)}"
        )
    check_distributions(probs.detach(), "step's probabilities")
    return succ, probs


class StepModel:
    """A continuous model from any step function (the general, materialised case).

    Args:
        step: ``step(x [B, d]) -> (x' [B, A, K, d], p [B, A, K])``; probabilities of each
            ``[b, a]`` row sum to 1.
        n_actions, state_dim: A and d (positive).
        gamma: discount factor in [0, 1).
        feature_mean, feature_std: optional ``[d]`` statistics with which f standardises
            its input (fit them on the training states).
        max_memory_mb: optional memory bound (MiB) that ``continuous_q`` and
            ``fit_irl_continuous`` respect when not given one (default 1024).
        n_successors: K, the successors of each ``(x, a)``, which the memory bound counts;
            None (default): read from the step's output on the first frame planned for
            (``memory_plan``; declare it where the bound is planned without frames). A
            step that returns another K than a declared one is refused.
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
        n_successors: int | None = None,
    ) -> None:
        self._step = step
        self.n_actions, self.state_dim = _dims(n_actions, state_dim)
        self.gamma = fraction(gamma, "gamma", "value")
        self.feature_mean = _feature_stat(feature_mean, "feature_mean", self.state_dim)
        self.feature_std = _feature_stat(feature_std, "feature_std", self.state_dim)
        self.max_memory_mb = max_memory_mb
        self.n_successors = positive_int(n_successors, "n_successors", allow_none=True)

    def step(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Successors ``[B, A, K, d]`` and probabilities ``[B, A, K]`` of states ``[B, d]``.

        The user's function is checked on every call, as ``TabularMDP`` checks its
        arrays: a shape other than these, a K other than ``n_successors``, non-finite
        successors, or a row ``[b, a]`` that is not a distribution (which would scale Q,
        eq. 6, silently), raises ``ValueError``. Float successors of another precision
        are read as ``x``'s."""
        return checked_step(self, x, self._step(x))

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
        self.G = require_finite(_tensor(G, "G"), "G")
        self.u = require_finite(_tensor(u, "u"), "u")
        if self.G.ndim != 2 or self.u.ndim != 2 or self.u.shape[1] != self.G.shape[1]:
            raise ValueError(
                f"G {tuple(self.G.shape)} and u {tuple(self.u.shape)}: expected G [d, m] "
                "and u [A, m]"
            )
        if min(self.G.shape[0], self.u.shape[0]) == 0:
            raise ValueError(
                f"G {tuple(self.G.shape)} and u {tuple(self.u.shape)}: expected at least "
                "one state dimension (d) and one action (A)"
            )
        self.n_actions, self.state_dim = _dims(self.u.shape[0], self.G.shape[0])
        self.gamma = fraction(gamma, "gamma", "value")
        self.feature_mean = _feature_stat(feature_mean, "feature_mean", self.state_dim)
        self.feature_std = _feature_stat(feature_std, "feature_std", self.state_dim)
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
        succ = checked_drift(self, x)[:, None, :] + checked_offsets(self)[None]
        return succ[:, :, None, :], torch.ones((*succ.shape[:2], 1), device=succ.device)

    def to(self, device: torch.device | str) -> AffineModel:
        """A copy with its tensors on ``device``."""
        return _move(self, torch.device(device))


def _own_affine_step(mdp: Any) -> bool:
    """Whether ``mdp`` steps by ``AffineModel``'s own step (the drift plus the offsets, one
    successor); a subclass that overrides it may give several, which the factored first
    layer would plan on the mean of."""
    return isinstance(mdp, AffineModel) and type(mdp).step is AffineModel.step


def _is_affine(mdp: Any) -> bool:
    return isinstance(mdp, AffineDynamics)


def checked_drift(mdp: Any, x: torch.Tensor) -> torch.Tensor:
    """An affine model's ``g(x)`` for states ``x [B, d]``, checked to be ``[B, d]`` (a
    user's ``g`` or ``drift`` of another shape would broadcast, or fail deep in a kernel)."""
    g = mdp.drift(x)
    if not isinstance(g, torch.Tensor) or g.shape != x.shape:
        shape = tuple(g.shape) if isinstance(g, torch.Tensor) else type(g).__name__
        raise ValueError(f"drift: expected g(x) [B={x.shape[0]}, d={x.shape[1]}], got {shape}")
    if not g.dtype.is_floating_point:
        raise ValueError(f"drift: expected float g(x), got dtype {g.dtype}")
    # At x's precision (float64 from a user's g met float32 weights); a NaN would come
    # out of the fit as a divergence that blamed the learning rate.
    return require_finite(g.to(x.dtype), "drift")


def checked_offsets(mdp: Any) -> torch.Tensor:
    """An affine model's ``G u_a`` for every action, checked to be finite ``[A, d]``
    (offsets of 2 of 3 actions gave Q ``[B, 2]``, and a fit an IndexError deep inside)."""
    c = mdp.offsets()
    want = (int(mdp.n_actions), int(mdp.state_dim))
    if not isinstance(c, torch.Tensor) or tuple(c.shape) != want:
        shape = tuple(c.shape) if isinstance(c, torch.Tensor) else type(c).__name__
        raise ValueError(f"offsets: expected G u_a [A={want[0]}, d={want[1]}], got {shape}")
    return require_finite(c, "offsets")


def _successors(mdp: Any, states: torch.Tensor | None) -> int:
    """K of a materialised model: its declared ``n_successors``, else the K its step gives
    the first of ``states`` (one frame, no graph), else 1 (no frames to ask about)."""
    k = getattr(mdp, "n_successors", None)
    if k is None and states is not None and len(states):
        with torch.no_grad():
            k = mdp.step(states[:1])[0].shape[2]
    return int(k or 1)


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


# A CPU thread's share of a tile, in (frame, action) pairs. The eager loop's 2048 amortise
# the dispatch of its ~25 ops per tile; the compiled kernel (``vrirl.native``) has none to
# amortise, so its share is the one that stays in a core's L2 cache: 1024 pairs keep its
# four buffers in 1 MiB at widths 64, 64. On a 2 MiB-L2 Xeon a training step at 256
# actions ran 4.7 % faster at one thread beside other work on the other core (as
# ``vrirl jigsaws evaluate``'s two workers run); at 10^4 actions on two threads, and for
# Q's forward pass, the two shares were even (``benchmarks/bench_continuous.py
# --tile-rows``).
EAGER_SHARE_ROWS = 2048
NATIVE_SHARE_ROWS = 1024


def _share_rows(model: Any) -> int:
    """Pairs per CPU thread's share of a tile for ``model``'s f: the compiled kernel's where
    it runs f (a float32 tanh network, ``VRIRL_NATIVE=1``), the eager loop's otherwise."""
    first, act, _ = _split_net(model)
    native = isinstance(act, nn.Tanh) and first.weight.dtype == torch.float32
    return NATIVE_SHARE_ROWS if native and online_kernel() is not None else EAGER_SHARE_ROWS


def memory_plan(
    model: Any,
    max_memory_mb: float | None = None,
    chunk_frames: int | None = None,
    tile_rows: int | None = None,
    materialise: bool = False,
    *,
    states: torch.Tensor | None = None,
) -> ChunkPlan:
    """Frames per chunk (and pairs per tile) that keep a fit step under ``max_memory_mb``.

    The estimate counts float32 tensors: on the factored path Q, its log-softmax and their
    gradients (~8 values per (frame, action)) plus a tile workspace; on the materialised
    path every successor's input, each layer's activations and their gradients, for each
    of the K successors of an ``(x, a)`` (the model's ``n_successors``; undeclared, the K
    its step gives the first of ``states [B, d]``, the frames planned for; 1 without
    them). An explicit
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
    if factored and not _own_affine_step(mdp):
        # AffineDynamics by its members alone: one whose step gives several successors (a
        # noisy model with helpers named drift and offsets) would lose its noise here.
        k = _successors(mdp, states)
        if k != 1:
            raise ValueError(
                f"mdp: has drift and offsets (AffineDynamics: x' = g(x) + G u_a, one "
                f"successor), but its step gives K = {k}; the factored first layer would "
                "plan on the mean successor alone (pass materialise=True, or leave "
                "AffineModel's own step for affine dynamics)"
            )
    n_actions = int(mdp.n_actions)
    if tile_rows is None:
        # Cache-sized tiles on CPU (a share of them for each intra-op thread), large ones
        # on a GPU; at most half the budget either way.
        row_bytes = (sum(widths) + 2 * max(widths)) * _F32
        if model.device.type == "cpu":
            tile_rows = _share_rows(model) * min(max(1, torch.get_num_threads()), 8)
        else:
            tile_rows = 1 << 18
        tile_rows = min(tile_rows, max(1, budget // (2 * row_bytes)))
    tile_rows = max(1, int(tile_rows))
    if factored:
        # Live per tile (the fused likelihood holds at least one whole frame): every hidden
        # activation, plus two gradient temporaries.
        workspace = max(tile_rows, n_actions) * (sum(widths) + 2 * max(widths)) * _F32
        per_frame = 8 * n_actions * _F32
    else:
        # Per successor: the state and its standardised copies, each layer's saved output
        # and its gradient temporaries (measured peak RSS is ~0.9 of this).
        workspace = 0
        # K counts only where the estimate sets the chunk (no step is probed otherwise).
        k = _successors(mdp, states if chunk_frames is None else None)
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


def _offset_factors(mdp: Any, std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The scaled offsets ``G u_a / sigma [A, d]`` as ``u [A, m]`` and ``gt [m, d]`` when
    ``AffineModel``'s own ``G`` and ``u`` give them with fewer columns (``m < d``), else
    ``(offsets / sigma, None)``."""
    own = type(mdp).offsets is AffineModel.offsets and isinstance(mdp, AffineModel)
    if own and mdp.u.shape[1] < mdp.G.shape[0]:
        return mdp.u, mdp.G.T / std
    return checked_offsets(mdp) / std, None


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
    a time; the backward pass recomputes each tile (``FactoredMLP``), so memory is the
    ``[B, A]`` output plus one tile. ``drift``: ``g(x) [B, d]`` when the caller has it
    (a fit computes it once per frame, not once per update).
    """
    mdp, net = model.mdp, model.f_net
    first, act, rest = _split_net(model)
    g = checked_drift(mdp, x) if drift is None else drift
    a = first((g - net.mean) / net.std)  # [B, H1], bias included
    c = (checked_offsets(mdp) / net.std) @ first.weight.T  # [A, H1]: the offset has no bias
    if act is None:  # linear f: Q is the sum of the two parts
        return a + c.T
    is_tanh = isinstance(act, nn.Tanh)
    return FactoredMLP.apply(a, c, int(tile_rows), is_tanh, act, *rest)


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

    The affine fast path of ``factored_q`` fused with the likelihood (``FactoredNLL``):
    every block holds whole frames, is forwarded and backpropagated once, and its gradient
    is accumulated during the forward pass. The loss carries autograd to the first layer,
    the rest of the network and ``beta`` when it is a tensor that requires grad (a learned
    b); ``sum Q`` is a plain number for centring. ``log_pi0 [A]``: a reference measure
    (``vrirl.equations.reference_log_prob``; None: eq. 9). ``q_sq`` receives ``sum Q^2``;
    ``drift``: ``g(x) [B, d]`` when the caller has it (as in ``factored_q``).
    """
    mdp, net = model.mdp, model.f_net
    first, act, rest = _split_net(model)
    g = checked_drift(mdp, x) if drift is None else drift
    a = first((g - net.mean) / net.std)
    u, gt = _offset_factors(mdp, net.std)
    b = beta if isinstance(beta, torch.Tensor) else torch.tensor(float(beta), device=a.device)
    pi0 = None if log_pi0 is None else log_pi0.to(device=a.device, dtype=a.dtype)
    fixed = not (u.requires_grad or (gt is not None and gt.requires_grad))
    online = u.shape[0] > tile_rows or native_kernel(a) is not None
    if isinstance(act, nn.Tanh) and online and fixed:
        # A frame's actions span several tiles: the one-pass online kernel (OnlineNLL); the
        # compiled one (VRIRL_NATIVE=1) also takes blocks of whole frames.
        loss, q_sum, q2_sum = OnlineNLL.apply(
            a, u, gt, first.weight, actions, b, pi0, int(tile_rows), *rest
        )
        if q_sq is not None:
            q_sq.append(float(q2_sum))
        return loss, q_sum
    c = (checked_offsets(mdp) / net.std) @ first.weight.T
    if act is None:
        q = a + c.T
        logp = taken_log_prob(reference_log_prob(q, b, pi0), actions)
        loss, q_sum, q2_sum = -logp.sum(), q.detach().sum(), q.detach().square().sum()
    elif not torch.is_grad_enabled():
        # No gradient wanted (an evaluation): the forward tiles alone, no backward pass.
        loss, q_sum, q2_sum, _ = fused_nll(
            a, c, actions, b.detach(), pi0, rest, act, int(tile_rows), need_grad=False
        )
    else:
        loss, q_sum, q2_sum = FactoredNLL.apply(a, c, actions, b, pi0, int(tile_rows), act, *rest)
    if q_sq is not None:
        q_sq.append(float(q2_sum))
    return loss, q_sum


def materialised_q(model: Any, x: torch.Tensor) -> torch.Tensor:
    """Eq. 6 from the model's ``step``: ``sum_k p[b, a, k] f(x'[b, a, k])`` -> ``[B, A]``."""
    mdp = model.mdp
    # The package's own steps check themselves; any other (a subclass's own) is checked here.
    own = isinstance(mdp, StepModel) or _own_affine_step(mdp)
    succ, probs = mdp.step(x) if own else checked_step(mdp, x)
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
    return require_finite(x, "states")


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
    plan = memory_plan(model, max_memory_mb, chunk_frames, tile_rows, materialise, states=x)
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
        parts = [
            checked_drift(model.mdp, x[i : i + plan.chunk_frames]) for i in _starts(len(x), plan)
        ]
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
    plan = memory_plan(model, max_memory_mb, chunk_frames, states=x)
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
    x, acts = state_action_pairs(model, states, actions)
    out = torch.empty(acts.shape[0], device=model.device)
    for sl, q in iter_q(model, x, max_memory_mb=max_memory_mb, chunk_frames=chunk_frames):
        lp = boltzmann_log_prob(q, beta) if motion is None else motion.log_prob(q)
        out[sl] = taken_log_prob(lp, acts[sl])
    return out


def state_action_pairs(model: Any, states: Any, actions: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """``states [M, d]`` and ``actions [M]`` of a continuous model as its tensors
    (``float32 [M, d]``, ``int64 [M]``, on its device), one action per state; raises
    ``ValueError`` when the counts differ or an action is out of ``[0, A)``."""
    x = as_state_tensor(model, states)
    a = _actions(actions, int(model.mdp.n_actions), model.device)
    if x.shape[0] != a.shape[0]:
        raise ValueError(f"states [{x.shape[0]}, d] and actions [{a.shape[0]}]: counts differ")
    return x, a


def _actions(actions: Any, n_actions: int, device: torch.device) -> torch.Tensor:
    if actions is None:
        raise TypeError("actions: expected integer indices [M], got None")
    arr = actions if isinstance(actions, torch.Tensor) else np.asarray(actions)
    if isinstance(arr, np.ndarray) and arr.dtype.kind not in "biuf":
        raise TypeError(f"actions: expected integer indices, got dtype {arr.dtype}")
    a = torch.as_tensor(arr)
    if a.dtype.is_floating_point or a.dtype == torch.bool:
        raise ValueError(f"actions: expected integer indices, got dtype {a.dtype}")
    return index_tensor(a, n_actions, "actions", "A").to(device)
