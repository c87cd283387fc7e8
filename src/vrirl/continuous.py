"""The IRL fit over state vectors (Algorithm 2 on a continuous model), chunked over frames.

``fit_irl_continuous`` backpropagates each chunk of frames on its own and accumulates the
gradient, which is exact because the loss (eq. 11) is a sum over frames. The models and
their Q* live in ``vrirl.dynamics``; their names are re-exported here, where the first
release defined them.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Iterator
from typing import Any

import torch

from vrirl.checks import nonnegative_float, positive_float, positive_int
from vrirl.demos import holdout_mask
from vrirl.distributed import (
    all_reduce_gradients,
    all_reduce_sum,
    broadcast_module,
    current,
    shard_bounds,
)
from vrirl.dynamics import (
    DEFAULT_MAX_MEMORY_MB,
    AffineModel,
    MemoryPlan,
    StepModel,
    _actions,
    _q_chunk,
    as_state_tensor,
    continuous_q,
    factored_nll,
    factored_q,
    iter_q,
    log_prob_actions,
    materialised_q,
    memory_plan,
)
from vrirl.motion import Boltzmann, MaxEnt, MotionModel, get_motion
from vrirl.result import FitResult

__all__ = [
    "DEFAULT_MAX_MEMORY_MB",
    "AffineModel",
    "MemoryPlan",
    "StepModel",
    "as_state_tensor",
    "continuous_q",
    "factored_nll",
    "factored_q",
    "fit_irl_continuous",
    "iter_q",
    "log_prob_actions",
    "materialised_q",
    "memory_plan",
    "nll_backward",
]


def nll_backward(
    model: Any,
    states: torch.Tensor,
    actions: torch.Tensor,
    *,
    beta: float = 1.0,
    motion: Any = None,
    n_total: int | None = None,
    plan: MemoryPlan | None = None,
    backward: bool = True,
    chunk_log: list[int] | None = None,
) -> tuple[float, float]:
    """Eq. 11 per frame, ``-(1/n) sum_t log P(a_t | x_t)``, backpropagated chunk by chunk.

    Each chunk of ``plan.chunk_frames`` frames is forwarded and (with ``backward``)
    backpropagated on its own, so gradients accumulate in ``.grad`` exactly as one
    full-batch backward would put them, with the memory of one chunk. ``n_total`` is the
    divisor (default: the number of frames here). ``chunk_log`` collects the chunk sizes.

    Returns the loss and the mean of Q over all (frame, action) pairs (both floats).
    """
    mot = motion if motion is not None else get_motion("boltzmann", beta)
    plan = plan if plan is not None else memory_plan(model)
    n = int(states.shape[0])
    n_total = n if n_total is None else int(n_total)
    # Both motion models are log_softmax(beta Q) (eq. 9), which the fused kernel computes.
    fused = plan.factored and isinstance(mot, Boltzmann | MaxEnt)
    loss_sum, q_sum = 0.0, 0.0
    for i in range(0, n, plan.chunk_frames):
        x, a = states[i : i + plan.chunk_frames], actions[i : i + plan.chunk_frames]
        if chunk_log is not None:
            chunk_log.append(int(x.shape[0]))
        with torch.set_grad_enabled(backward):
            if fused:
                nll, q_chunk_sum = factored_nll(model, x, a, mot.beta, plan.tile_rows)
            else:
                q = _q_chunk(model, x, plan)
                nll = -mot.log_prob(q).gather(1, a[:, None]).sum()
                q_chunk_sum = q.detach().sum()
            loss = nll / n_total
        if backward:
            loss.backward()
        loss_sum += float(loss.detach())
        q_sum += float(q_chunk_sum)
    return loss_sum, q_sum / max(n * int(model.mdp.n_actions), 1)


def _flatten_demos(
    model: Any, states: Any, actions: Any
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Frames ``[M, d]``, actions ``[M]`` and the trajectory of each frame ``[M]``."""
    if isinstance(states, list | tuple):
        if not isinstance(actions, list | tuple) or len(actions) != len(states):
            raise ValueError("states, actions: pass two sequences of equal length (trajectories)")
        xs = [as_state_tensor(model, s) for s in states]
        acts = [_actions(a, int(model.mdp.n_actions), model.device) for a in actions]
        for i, (x, a) in enumerate(zip(xs, acts, strict=True)):
            if x.shape[0] != a.shape[0]:
                raise ValueError(
                    f"trajectory {i}: {x.shape[0]} states but {a.shape[0]} actions "
                    "(one action per state)"
                )
        group = torch.cat(
            [torch.full((x.shape[0],), i, dtype=torch.int64) for i, x in enumerate(xs)]
        )
        return torch.cat(xs), torch.cat(acts), group
    x = as_state_tensor(model, states)
    a = _actions(actions, int(model.mdp.n_actions), model.device)
    if x.shape[0] != a.shape[0]:
        raise ValueError(f"states [{x.shape[0]}, d] and actions [{a.shape[0]}]: counts differ")
    return x, a, torch.arange(x.shape[0])


def _split(
    group: torch.Tensor, holdout: float, seed: int
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Indices of training and held-out frames: ``vrirl.demos.holdout_mask``'s draw."""
    idx = torch.arange(group.numel())
    mask = holdout_mask(group, holdout, seed)
    if mask is None:
        return idx, None
    return idx[~mask], idx[mask]


def fit_irl_continuous(
    model: Any,
    states: Any,
    actions: Any,
    *,
    beta: float = 1.0,
    motion: str | MotionModel = "boltzmann",
    steps: int = 3000,
    lr: float = 1e-2,
    batch_size: int | None = None,
    holdout: float = 0.1,
    tol: float = 1e-4,
    patience: int = 10,
    eval_fn: Callable[[Any], dict[str, Any]] | None = None,
    eval_every: int = 50,
    seed: int = 0,
    callback: Callable[[dict[str, Any]], None] | None = None,
    max_memory_mb: float | None = None,
    chunk_frames: int | None = None,
    center: float = 1.0,
    weight_decay: float = 0.0,
) -> FitResult:
    """Algorithm 2 on state vectors: maximise ``sum_t log P(a_t | x_t)`` (eqs. 9, 11).

    Each update draws ``batch_size`` frames (an epoch is a shuffled pass; None = all
    training frames every update) and accumulates the exact gradient chunk by chunk
    (``nll_backward``), so memory stays under ``max_memory_mb`` for any A.

    Args:
        model: a ``VRModel`` on a continuous model, updated in place.
        states: float ``[M, d]`` frames, or a sequence of ``[T_i, d]`` trajectories (then the
            hold-out keeps whole trajectories apart).
        actions: int ``[M]`` (or a sequence of ``[T_i]``), the action taken in each frame.
        beta, motion, steps, lr, holdout, tol, patience, eval_fn, eval_every, seed,
            callback: as in ``vrirl.fit.fit_irl``; lr is cosine-decayed to a tenth.
        batch_size: frames per update (default None: the full batch).
        max_memory_mb: the bound (MiB) that sets the frames per chunk (default: the
            model's ``max_memory_mb`` attribute, else 1024).
        chunk_frames: frames per chunk, overriding the estimate from ``max_memory_mb``.
        center: the weight of ``(mean Q)^2``, as in ``fit_irl`` (default 1; 0 turns it
            off). The likelihood cannot see a constant in f (eq. 9 is shift invariant), so
            for any positive weight that penalty's minimum lies where mean Q = 0; this fit
            goes there directly, shifting f's output bias after each update so that the
            batch's mean Q is 0 (r moves by c (1 - gamma) only). ``True``/``False`` are
            accepted as 1/0.
        weight_decay: Adam's L2 weight decay (default 0).

    Under a ``torch.distributed`` process group of several ranks (``torchrun``) every rank
    passes the same demonstrations and draws the same update from the same seeded
    generator; each rank backpropagates a contiguous share of the update's frames with the
    update's *global* frame count as divisor, the gradients and losses are summed over
    ranks (one all-reduce), and every rank takes the same Adam step. The held-out loss is
    summed the same way, so every rank stops together; the fit equals the single-process
    one to float32 round-off.

    Returns:
        ``FitResult`` whose rows carry ``step``, ``epoch``, ``loss`` (the update's batch),
        ``holdout_loss`` (with a hold-out), ``seconds`` and ``eval_fn``'s keys; the model
        ends with the parameters of the best held-out evaluation.
    """
    for name, value in (("steps", steps), ("eval_every", eval_every), ("patience", patience)):
        positive_int(value, name)
    positive_int(batch_size, "batch_size", allow_none=True)
    lr = positive_float(lr, "lr", "learning rate")
    tol = nonnegative_float(tol, "tol")
    center = nonnegative_float(center, "center")
    weight_decay = nonnegative_float(weight_decay, "weight_decay")
    mot = get_motion(motion, beta)
    if mot.backup is not None:
        model.backup = mot.backup
    x, a, group = _flatten_demos(model, states, actions)
    if x.shape[0] == 0:
        raise ValueError("states: no demonstrated frames")
    if not bool(torch.isfinite(x).all()):
        raise ValueError("states: contains non-finite values")
    train, held = _split(group, holdout, seed)
    plan = memory_plan(model, max_memory_mb, chunk_frames)
    n_train = int(train.numel())
    batch = n_train if batch_size is None else min(int(batch_size), n_train)
    gen = torch.Generator().manual_seed(seed)
    info = current()
    if info.world_size > 1:
        broadcast_module(model)  # every rank starts from rank 0's parameters
    opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)
    n_actions = int(model.mdp.n_actions)

    def reduced_nll(
        xs: torch.Tensor, acts: torch.Tensor, backward: bool = False
    ) -> tuple[float, float]:
        """``nll_backward`` over frames ``xs [n, d]``, ``acts [n]`` of every rank together.

        Each rank takes its contiguous share of the rows; the loss carries the global n, so
        the sums over ranks of the losses and of the gradients are the full batch's. Returns
        the loss and the mean of Q, as ``nll_backward``.
        """
        if info.world_size == 1:
            return nll_backward(model, xs, acts, motion=mot, plan=plan, backward=backward)
        n = int(xs.shape[0])
        lo, hi = shard_bounds(n, info.world_size)[info.rank]
        loss, q_mean = nll_backward(
            model, xs[lo:hi], acts[lo:hi], motion=mot, n_total=n, plan=plan, backward=backward
        )
        sums = [loss, q_mean * (hi - lo) * n_actions]  # mean Q -> sum, summed over ranks
        if backward:
            loss, q_sum = all_reduce_gradients(list(model.parameters()), sums)
        else:
            loss, q_sum = all_reduce_sum(sums, model.device)
        return loss, q_sum / max(n * n_actions, 1)

    def factor(step: int) -> float:
        t = min(step / steps, 1.0)
        return 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * t))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    bias = model.f_net.layers[-1].bias
    result = FitResult()
    best = (math.inf, 0, copy.deepcopy(model.state_dict()))
    bad = 0
    t0 = time.perf_counter()
    held_x = x[held.to(x.device)] if held is not None else None
    held_a = a[held.to(x.device)] if held is not None else None

    def evaluate(step: int, loss: float) -> bool:
        nonlocal best, bad
        row: dict[str, Any] = {"step": step, "epoch": step * batch / n_train, "loss": loss}
        improved = True
        if held_x is not None:
            # Summed over ranks: every rank sees the same held-out loss and stops together.
            h_loss, _ = reduced_nll(held_x, held_a)
            row["holdout_loss"] = h_loss
            improved = h_loss < best[0] - tol
            if h_loss < best[0]:
                best = (h_loss, step, copy.deepcopy(model.state_dict()))
        row["seconds"] = time.perf_counter() - t0
        result.record(row, model, eval_fn, callback)
        bad = 0 if improved else bad + 1
        return held_x is not None and bad >= patience

    def batches() -> Iterator[torch.Tensor]:
        while True:
            perm = train[torch.randperm(n_train, generator=gen)]
            for i in range(0, n_train - batch + 1, batch):
                yield perm[i : i + batch]

    order = batches()
    loss0, _ = reduced_nll(x[train.to(x.device)], a[train.to(x.device)])
    evaluate(0, loss0)
    step = 0
    for step in range(1, steps + 1):
        idx = next(order).to(x.device)
        opt.zero_grad(set_to_none=True)
        loss, q_mean = reduced_nll(x[idx], a[idx], backward=True)
        opt.step()
        sched.step()
        if center > 0:
            with torch.no_grad():
                bias -= q_mean
        if step % eval_every == 0 or step == steps:
            if evaluate(step, loss):
                result.stopped_early = True
                break
    result.steps = step
    if held_x is not None:
        model.load_state_dict(best[2])
        result.best_step = best[1]
    else:
        result.best_step = step
    result.seconds = time.perf_counter() - t0
    return result
