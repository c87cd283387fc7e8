"""Fitting the VR function: IRL by maximum likelihood (Algorithm 2) and RL by least squares
(Algorithm 1). Both continue from the model's parameters and update it in place.
"""

from __future__ import annotations

import copy
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from vrirl.backups import at_level
from vrirl.checkpoint import (
    load_checkpoint,
    mdp_fingerprint,
    pairs_fingerprint,
    rng_states,
    save_checkpoint,
    set_rng_states,
    vector_fingerprint,
)
from vrirl.checks import nonnegative_float, positive_float, positive_int
from vrirl.continuous import fit_irl_continuous
from vrirl.demos import as_pairs, pair_counts, split_holdout
from vrirl.distributed import (
    ShardedObjective,
    TabularShard,
    broadcast_module,
    current,
)
from vrirl.equations import expect, neumann_series, neumann_terms, reward_from_f
from vrirl.mdp import as_tensor
from vrirl.motion import MotionModel, get_motion
from vrirl.result import FitResult
from vrirl.vr import VRModel

__all__ = ["RL_LR", "RL_STEPS", "fit_irl", "fit_rl", "k_schedule", "neumann_terms", "rl_backward"]

Callback = Callable[[dict[str, Any]], None]

RL_STEPS = 8000
"""``fit_rl``'s default number of Adam updates."""
RL_LR = 3e-3
"""``fit_rl``'s default initial learning rate."""


def _refuse_tabular_only(**given: bool) -> None:
    """Refuse, by name, the arguments a continuous model cannot honour."""
    names = [name for name, is_set in given.items() if is_set]
    if names:
        raise ValueError(
            f"{', '.join(names)}: supported for tabular models only (this model is continuous)"
        )


def _cosine(optimizer: torch.optim.Optimizer, steps: int, floor: float) -> Any:
    """Cosine decay from the initial rate to ``floor`` times it over ``steps`` updates."""

    def factor(step: int) -> float:
        t = min(step / max(steps, 1), 1.0)
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * t))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def _nll(
    model: VRModel, rows: torch.Tensor | None, counts: torch.Tensor, n: int, motion: Any
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 11 per pair: ``-(1/n) sum counts[s, a] log P(a | s)`` and the mean of Q."""
    q = model._q(rows)
    logp = motion.log_prob(q)
    return -(counts * logp).sum() / n, q.mean()


# ------------------------------------------------------------- shards and checkpoints
def _resolve_shard(
    model: VRModel, shard: TabularShard | None, chunk_rows: int | None
) -> TabularShard | None:
    """The shard a fit runs on: the given one, an even split under a process group of
    several ranks, a single-rank "shard" when only ``chunk_rows`` asks for the chunked
    path, else None (the single-process path)."""
    if shard is not None:
        return shard
    info = current()
    if info.world_size > 1 or chunk_rows is not None:
        return TabularShard.split(model.mdp, info.rank, info.world_size)
    return None


def _cpu(params: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().clone() for k, v in params.items()}


class _Saver:
    """Writes (rank 0 only) and reads one fit's checkpoint file."""

    def __init__(self, path: str | os.PathLike[str], kind: str, config: dict, every: int):
        self.path, self.kind, self.config, self.every = Path(path), kind, config, every
        self.main = current().is_main

    def load(self) -> dict[str, Any] | None:
        """The saved state when the file exists (checked against this fit), else None."""
        if not self.path.is_file():
            return None
        return load_checkpoint(self.path, self.config, kind=self.kind)

    def save(self, state: dict[str, Any]) -> None:
        if self.main:
            save_checkpoint(self.path, {"kind": self.kind, "config": self.config, **state})


def _capture(
    step: int,
    done: bool,
    model: VRModel,
    opt: torch.optim.Optimizer,
    sched: Any,
    gen: torch.Generator | None,
    result: FitResult,
    seconds: float,
) -> dict[str, Any]:
    """The state a fit needs to continue after ``step`` (or, when ``done``, its result)."""
    return {
        "step": step,
        "done": done,
        "model": _cpu(model.state_dict()),
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "rng": rng_states(gen),
        "history": copy.deepcopy(result.history),
        "seconds": seconds,
        "result": {
            "steps": result.steps,
            "stopped_early": result.stopped_early,
            "best_step": result.best_step,
        },
    }


def _restore(
    state: dict[str, Any],
    model: VRModel,
    opt: torch.optim.Optimizer,
    sched: Any,
    gen: torch.Generator | None,
    result: FitResult,
) -> tuple[int, float]:
    """Load what ``_capture`` saved; return the next step and the seconds already spent."""
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    set_rng_states(state["rng"], gen)
    result.history = list(state["history"])
    if state["done"]:
        saved = state["result"]
        result.steps, result.best_step = saved["steps"], saved["best_step"]
        result.stopped_early, result.seconds = saved["stopped_early"], state["seconds"]
    return int(state["step"]) + 1, float(state["seconds"])


def fit_irl(
    model: VRModel,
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
    center: float = 1.0,
    weight_decay: float = 0.0,
    eval_fn: Callable[[VRModel], dict[str, Any]] | None = None,
    eval_every: int = 50,
    seed: int = 0,
    callback: Callback | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    checkpoint_every: int | None = None,
    resume: bool = False,
    chunk_rows: int | None = None,
    shard: TabularShard | None = None,
) -> FitResult:
    """Fit f by maximum likelihood of demonstrated pairs (Algorithm 2, eqs. 9-13).

    Minimises the negative log-likelihood per pair, ``-(1/M) sum log P(a|s)`` with
    ``P(a|s) = softmax_a(beta Q*(s, a))`` (eq. 9, 11); autograd supplies eq. 12-13.

    Args:
        model: the model to fit, updated in place from its current parameters.
        states, actions: int ``[M]`` or ``[n, L]`` pairs, or trajectories ``[n, L+1]``
            with actions ``[n, L]`` (pairs ``states[:, :-1]``).
        beta: the seed's b, the demonstrator's inverse temperature (default 1).
        motion: ``"boltzmann"`` (eq. 9, default) or ``"maxent"``, which also sets the
            model's backup to the soft one (LogSumExp at ``beta = 1``) so that
            ``reward()`` reads r out the MaxEnt way; or any ``MotionModel`` object
            (``log_prob`` and ``backup``), whose own temperature then counts.
        steps: maximum optimiser updates (default 3000; early stopping usually ends
            sooner).
        lr: Adam's learning rate (default 1e-2), cosine-decayed to a tenth over ``steps``.
        batch_size: pairs per update; None (default) is the full batch, computed on
            aggregated counts so that 10^6 pairs cost one gather per step.
        holdout: fraction of trajectories (or pairs, for flat input) held out for early
            stopping (default 0.1; 0 disables early stopping).
        tol: an improvement of the held-out loss below ``tol`` nats per pair does not
            count (default 1e-4).
        patience: evaluations without improvement before stopping (default 10).
        center: weight of ``(mean Q)^2`` in the loss (default 1). The likelihood cannot
            see a constant added to f, and without this Adam lets f drift.
        weight_decay: Adam's (L2) weight decay (default 0).
        eval_fn: ``eval_fn(model) -> dict`` merged into each history row.
        eval_every: steps between history rows (default 50).
        seed: seeds the hold-out split and minibatch sampling.
        callback: called with each history row (progress bars live here).
        checkpoint: a file that receives the fit's whole state (``vrirl.checkpoint``) every
            ``checkpoint_every`` steps and at the end, atomically; None (default) writes
            nothing. Under ``torch.distributed`` only rank 0 writes.
        checkpoint_every: steps between checkpoints (default ``eval_every``).
        resume: continue from ``checkpoint`` when that file exists (else start afresh).
            It must come from this fit (same arguments, model configuration, MDP and
            demonstrations; ``CheckpointError`` otherwise); the result then equals the
            uninterrupted fit's.
        chunk_rows: evaluate f on at most this many feature rows at a time (recomputed in
            the backward pass) and Q on at most this many states, so memory stays bounded
            for any S; None (default) evaluates everything at once.
        shard: this rank's part of a bigger MDP (``vrirl.distributed.object_grid_shard``).
            By default, when a ``torch.distributed`` process group of several ranks is
            initialised, the model's MDP is split evenly (``TabularShard.split``). Either
            way ``states``/``actions`` are the global demonstrations, the same on every
            rank; each rank uses the pairs of its own states, gradients are summed over
            ranks, and the fit equals the single-process one (to float32 round-off).

    Returns:
        ``FitResult``; the model ends with the parameters of the best held-out step.
    """
    steps = positive_int(steps, "steps")
    eval_every = positive_int(eval_every, "eval_every")
    patience = positive_int(patience, "patience")
    batch_size = positive_int(batch_size, "batch_size", allow_none=True)
    every = positive_int(checkpoint_every, "checkpoint_every", allow_none=True)
    chunk_rows = positive_int(chunk_rows, "chunk_rows", allow_none=True)
    lr = positive_float(lr, "lr", "learning rate")
    tol = nonnegative_float(tol, "tol")
    center = nonnegative_float(center, "center")
    weight_decay = nonnegative_float(weight_decay, "weight_decay")
    if not model.is_tabular:  # continuous hook: state vectors, chunked over frames
        _refuse_tabular_only(
            checkpoint=checkpoint is not None,
            checkpoint_every=every is not None,
            resume=resume,
            chunk_rows=chunk_rows is not None,
            shard=shard is not None,
        )
        return fit_irl_continuous(
            model,
            states,
            actions,
            beta=beta,
            motion=motion,
            steps=steps,
            lr=lr,
            batch_size=batch_size,
            holdout=holdout,
            tol=tol,
            patience=patience,
            center=center,
            weight_decay=weight_decay,
            eval_fn=eval_fn,
            eval_every=eval_every,
            seed=seed,
            callback=callback,
        )
    mot = get_motion(motion, beta)
    if mot.backup is not None:
        model.backup = mot.backup
    mdp = model.mdp
    n_states, n_actions = mdp.n_states, mdp.n_actions
    shard = _resolve_shard(model, shard, chunk_rows)
    pairs = as_pairs(states, actions, n_states if shard is None else shard.n_states, n_actions)
    train, held = split_holdout(pairs, holdout, seed)
    dev = model.device
    train_s, train_a = train.states.to(dev), train.actions.to(dev)
    gen = torch.Generator(device="cpu").manual_seed(seed)

    if shard is None:
        rows, counts = pair_counts(train_s, train_a, n_states, n_actions)
        if held is not None:
            h_rows, h_counts = pair_counts(
                held.states.to(dev), held.actions.to(dev), n_states, n_actions
            )

        def train_step() -> torch.Tensor | float:
            if batch_size is None:
                b_rows, b_counts, n = rows, counts, len(train)
            else:
                # A CPU generator: CPU and CUDA fits draw the same minibatches.
                idx = torch.randint(len(train), (batch_size,), generator=gen).to(dev)
                b_s, b_a = train_s.index_select(0, idx), train_a.index_select(0, idx)
                uniq, inv = torch.unique(b_s, return_inverse=True)
                b_counts = torch.zeros(uniq.numel(), n_actions, device=dev)
                b_counts.index_put_(
                    (inv, b_a), torch.ones_like(inv, dtype=torch.float32), accumulate=True
                )
                b_rows, n = uniq, batch_size
            opt.zero_grad(set_to_none=True)
            loss, q_mean = _nll(model, b_rows, b_counts, n, mot)
            (loss + center * q_mean.square()).backward()
            return loss.detach()

        def train_nll() -> float:
            with torch.no_grad():
                return float(_nll(model, rows, counts, len(train), mot)[0])

        def held_nll() -> float:
            with torch.no_grad():
                return float(_nll(model, h_rows, h_counts, len(held), mot)[0])

    else:
        obj = ShardedObjective(model, shard, chunk_rows)
        broadcast_module(model)  # every rank starts from rank 0's parameters
        rows, counts, n_center = obj.counts(train_s, train_a)
        center_w = obj.center_weights(rows) if center else None
        if held is not None:
            h_rows, h_counts, _ = obj.counts(held.states.to(dev), held.actions.to(dev))

        def train_step() -> torch.Tensor | float:
            if batch_size is None:
                b_rows, b_counts, n, w, n_c = rows, counts, len(train), center_w, n_center
            else:
                # The same draw on every rank; each keeps the pairs of its own states.
                idx = torch.randint(len(train), (batch_size,), generator=gen).to(dev)
                b_rows, b_counts, n_c = obj.batch_counts(
                    train_s.index_select(0, idx), train_a.index_select(0, idx)
                )
                w = obj.center_weights(b_rows) if center else None
                n = batch_size
            opt.zero_grad(set_to_none=True)
            return obj.loss_backward(b_rows, b_counts, n, mot, center, w, n_c)

        def train_nll() -> float:
            return obj.nll(rows, counts, len(train), mot)

        def held_nll() -> float:
            # All-reduced: every rank sees the same held-out loss and stops together.
            return obj.nll(h_rows, h_counts, len(held), mot)

    opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)
    sched = _cosine(opt, steps, 0.1)
    result = FitResult()
    best = (math.inf, 0, copy.deepcopy(model.state_dict()))
    bad_evals = 0
    start, elapsed = 1, 0.0
    saver = None
    if checkpoint is not None:
        config = {
            "beta": float(beta),
            "motion": str(motion).lower(),
            "steps": steps,
            "lr": lr,
            "batch_size": batch_size,
            "holdout": float(holdout),
            "tol": float(tol),
            "patience": int(patience),
            "center": float(center),
            "weight_decay": float(weight_decay),
            "eval_every": eval_every,
            "seed": int(seed),
            "model": model.config(),
            "mdp": mdp_fingerprint(mdp, shard),
            "demos": pairs_fingerprint(pairs.states, pairs.actions),
        }
        saver = _Saver(checkpoint, "fit_irl", config, every or eval_every)
        state = saver.load() if resume else None
        if state is not None:
            es = state["early_stopping"]
            best = (es["best_loss"], es["best_step"], es["best_params"])
            bad_evals = es["bad_evals"]
            start, elapsed = _restore(state, model, opt, sched, gen, result)
            if state["done"]:
                return result
    t0 = time.perf_counter() - elapsed

    def evaluate(step: int, loss: float) -> bool:
        nonlocal best, bad_evals
        row: dict[str, Any] = {"step": step, "loss": loss}
        improved = True
        if held is not None:
            h_loss = held_nll()
            row["holdout_loss"] = h_loss
            improved = h_loss < best[0] - tol
            if h_loss < best[0]:
                best = (h_loss, step, copy.deepcopy(model.state_dict()))
        row["seconds"] = time.perf_counter() - t0
        result.record(row, model, eval_fn, callback)
        bad_evals = 0 if improved else bad_evals + 1
        return held is not None and bad_evals >= patience

    def capture(step: int, done: bool) -> dict[str, Any]:
        return {
            "early_stopping": {
                "best_loss": best[0],
                "best_step": best[1],
                "best_params": _cpu(best[2]),
                "bad_evals": bad_evals,
            },
            **_capture(step, done, model, opt, sched, gen, result, time.perf_counter() - t0),
        }

    if start == 1:
        evaluate(0, train_nll())
    step = start - 1
    for step in range(start, steps + 1):
        loss = train_step()
        opt.step()
        sched.step()
        if step % eval_every == 0 or step == steps:
            if evaluate(step, float(loss)):
                result.stopped_early = True
                break
        if saver is not None and step % saver.every == 0 and step < steps:
            saver.save(capture(step, done=False))
    result.steps = step
    if held is not None:
        model.load_state_dict(best[2])
        result.best_step = best[1]
    else:
        result.best_step = step
    result.seconds = time.perf_counter() - t0
    if saver is not None:
        saver.save(capture(step, done=True))
    return result


def k_schedule(
    k: float | str | Sequence[float] | Callable[[float], float],
) -> Callable[[float], float | None]:
    """A generalized-softmax level as a function of training progress ``t`` in [0, 1].

    ``k`` may be a number (constant), ``"anneal"`` (geometric from 10 to 1000, then the
    hard max for the last 10%), a pair ``(k0, k1)`` (geometric from k0 to k1), or a
    callable ``t -> k``. A returned ``None`` or ``inf`` means the hard max.
    """
    if callable(k):
        return k
    if isinstance(k, str):
        if k != "anneal":
            raise ValueError(f"k: expected a number, 'anneal', (k0, k1) or a callable, got {k!r}")
        return lambda t: None if t >= 0.9 else 10.0 * 100.0 ** (t / 0.9)
    if isinstance(k, int | float):
        if not k > 0:
            raise ValueError(f"k: expected a positive level, got {k!r}")
        return lambda t: None if math.isinf(k) else float(k)
    k0, k1 = (float(x) for x in k)
    if not (k0 > 0 and k1 > 0):
        raise ValueError(f"k: expected positive levels, got {k!r}")
    return lambda t: k0 * (k1 / k0) ** t


def _neumann(model: VRModel, q: torch.Tensor, e: torch.Tensor, terms: int) -> torch.Tensor:
    """``neumann_series`` of ``e [S]`` under the greedy policy of ``q [S, A]``.

    ``P_pi`` is the Jacobian of the backup's value through Q: the greedy policy's
    transitions for the hard max. During the generalized-softmax phase the greedy policy
    stands in for the softmax one: S K gathers a term instead of S A K, and on the object
    grids it was as accurate.
    """
    mdp = model.mdp
    a = q.argmax(-1, keepdim=True)[..., None].expand(-1, 1, mdp.n_successors)  # [S, 1, K]
    succ, probs = mdp.successors.gather(1, a).squeeze(1), mdp.probs.gather(1, a).squeeze(1)
    return neumann_series(e, succ, probs, model.gamma, terms)


def rl_backward(
    model: VRModel,
    rewards: torch.Tensor,
    level: float | None,
    residual: float = 0.0,
    precondition: int | str = "auto",
) -> tuple[torch.Tensor, float | None]:
    """One Algorithm-1 gradient into the parameters' ``.grad``.

    Returns the detached loss and, when preconditioned, ``mean_s delta(s)``: the constant
    part of the f-space Newton step, which ``fit_rl`` takes exactly by shifting f's output
    bias (the residual sees a constant c in f only as ``(1 - gamma) c``, so a gradient
    method would crawl along it); None without preconditioning.

    The loss is ``mean_s (r(s) - R(s))^2`` with ``r = f - gamma backup(Q)`` (eq. 8; Q from
    eq. 6; ``backup`` the hard max for ``level=None``, else ``GeneralizedSoftmax(level)``).
    With ``e = r - R`` detached, the pushed gradient is
    ``(2/S) [J_f^T delta - residual gamma J_v^T delta]`` where ``delta`` is ``e`` itself
    (``precondition`` of 0 or 1) or its truncated Neumann series ``sum_j (gamma P)^j e``.
    ``residual=1, precondition=0`` is exactly the gradient of the least-squares loss.

    Args:
        model: a tabular ``VRModel``; gradients accumulate into its parameters.
        rewards: observed ``R(s)`` float ``[S]`` on the model's device.
        level, residual, precondition: as in ``fit_rl``.
    """
    mdp, gamma, n = model.mdp, model.gamma, model.mdp.n_states
    precondition = neumann_terms(gamma, precondition)
    f_all = model.f()
    q = expect(f_all, mdp.successors, mdp.probs)  # eq. 6
    v = at_level(level)(q, dim=-1)
    f_s = f_all[:n]
    e = reward_from_f(f_s, v, gamma) - rewards  # r - R, eq. 8
    loss = e.square().mean()
    # The direction is a constant of the surrogate: were the gradient to flow through e as
    # well, the plain mode would minimise mean(e^2) + mean(R e) and settle at r = R / 2.
    e_const = e.detach()
    with torch.no_grad():
        delta = _neumann(model, q, e_const, precondition) if precondition > 1 else e_const
    # A surrogate whose gradient is (2/n) [J_f^T delta - phi gamma J_v^T delta].
    surrogate = (f_s * delta).sum() - residual * gamma * (v * delta).sum()
    (surrogate * (2.0 / n)).backward()
    return loss.detach(), (float(delta.mean()) if precondition > 1 else None)


def fit_rl(
    model: VRModel,
    rewards: Any,
    *,
    k: float | str | Sequence[float] | Callable[[float], float] = "anneal",
    steps: int = RL_STEPS,
    lr: float = RL_LR,
    residual: float = 0.0,
    precondition: int | str = "auto",
    eval_fn: Callable[[VRModel], dict[str, Any]] | None = None,
    eval_every: int = 100,
    seed: int = 0,
    callback: Callback | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    checkpoint_every: int | None = None,
    resume: bool = False,
    chunk_rows: int | None = None,
    shard: TabularShard | None = None,
) -> FitResult:
    """Fit f to observed rewards (Algorithm 1): minimise ``mean_s (R(s) - r(s))^2``.

    During the fit ``r = f - gamma GeneralizedSoftmax(k)(Q)`` (eq. 8 with a
    differentiable backup, Q from eq. 6); the model's own backup is left as it was.

    The plain gradient of this loss is badly conditioned: a constant error c in f moves
    r by only ``(1 - gamma) c``, and smooth errors barely more, so Adam leaves a large
    state-dependent offset in Q. Writing ``e = r - R`` and ``J = df/dtheta``, the loss
    gradient is ``J^T (I - gamma P_pi)^T e``; this fit instead follows the f-space Newton
    direction ``J^T (I - gamma P_pi)^-1 e`` (``precondition`` Neumann terms) with the
    backup's own gradient weighted by ``residual``; along the one direction Adam handles
    worst, a constant in f, it takes the Newton step ``-mean(delta)`` exactly, on f's
    output bias, after each update. ``residual=1, precondition=0`` is the seed's plain
    gradient, the exact gradient of the least-squares loss (no bias step).

    What the default optimises: both directions vanish where the residual does, so when
    f can match R exactly (a rich enough network, as on the object grids) they reach the
    same least-squares solution, r = R. When it cannot, the Newton-like direction's fixed
    point ``J^T (I - gamma P_pi)^-1 e = 0`` is *not* the least-squares minimum
    ``J^T (I - gamma P_pi)^T e = 0``: it is a projection of R in another metric, with a
    larger squared error (a random 40-state MDP, linear f on 3 random features, normal R:
    mean squared error 0.755 by default against 0.693 by the plain gradient). For the
    least-squares fit of a model that cannot match R, pass ``residual=1, precondition=0``.

    Args:
        model: updated in place from its current parameters (full-batch over all S).
        rewards: observed ``R(s)`` ``[S]`` (with a ``shard`` of a bigger MDP, also just the
            own states' ``[S_own]``).
        k: generalized-softmax level: a number, ``"anneal"`` (default: 10 to 1000, then
            the hard max for the last 10% of steps), ``(k0, k1)``, or a callable of
            progress ``t`` in [0, 1] (see ``k_schedule``).
        steps: Adam updates (default ``RL_STEPS`` = 8000), lr cosine-decayed to 1/100.
        lr: initial learning rate (default ``RL_LR`` = 3e-3). Both defaults were chosen
            on 13 object grids no test or README example uses (dims 2-5, slip 0-0.2,
            gamma 0.8-0.95; ``benchmarks/rl_defaults.py``): at lr 1e-2 the
            Newton-like direction overshoots on some (Q error up to 20%), and fewer
            steps leave the hard-max phase unconverged.
        residual: weight ``phi`` in [0, 1] of the gradient through the backup (Baird's
            residual algorithm; default 0).
        precondition: Neumann terms of ``(I - gamma P_pi)^-1``: ``"auto"`` (default) takes
            enough for the series' tail ``gamma^terms`` to fall under 1%
            (``neumann_terms``: 44 at gamma 0.9, 90 at 0.95); 0 or 1 is no
            preconditioning. Each term is one sparse gather over the S x K successors
            of the policy: no network evaluation.
        eval_fn, eval_every, seed, callback: as in ``fit_irl``.
        checkpoint, checkpoint_every, resume, chunk_rows, shard: as in ``fit_irl``; under
            several ranks each Neumann term also all-gathers the S-vector.

    Returns:
        ``FitResult`` whose history rows carry ``loss`` (the least-squares loss) and ``k``.
    """
    if not model.is_tabular:
        raise ValueError(
            "model: fit_rl needs a tabular model (observed rewards R(s) per enumerated "
            "state); this model is continuous"
        )
    steps = positive_int(steps, "steps")
    eval_every = positive_int(eval_every, "eval_every")
    every = positive_int(checkpoint_every, "checkpoint_every", allow_none=True)
    chunk_rows = positive_int(chunk_rows, "chunk_rows", allow_none=True)
    lr = positive_float(lr, "lr", "learning rate")
    if not (0.0 <= residual <= 1.0):
        raise ValueError(f"residual: expected a weight in [0, 1], got {residual!r}")
    precondition = neumann_terms(model.gamma, precondition)
    schedule = k_schedule(k)
    mdp = model.mdp
    shard = _resolve_shard(model, shard, chunk_rows)
    r_obs = as_tensor(rewards, torch.float32, "rewards").to(model.device).reshape(-1)
    n_expected = mdp.n_states if shard is None else shard.n_states
    if shard is not None and r_obs.numel() == n_expected:
        r_obs = r_obs[shard.global_states[0] : shard.global_states[1]]
    elif shard is not None and r_obs.numel() == shard.n_own:
        pass
    elif r_obs.numel() != n_expected:
        raise ValueError(f"rewards: expected S={n_expected} values, got {r_obs.numel()}")
    if not bool(torch.isfinite(r_obs).all()):
        raise ValueError("rewards: contains non-finite values")
    torch.manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = _cosine(opt, steps, 0.01)

    if shard is None:

        def rl_step(level: float | None) -> tuple[torch.Tensor | float, float | None]:
            opt.zero_grad(set_to_none=True)
            return rl_backward(model, r_obs, level, residual, precondition)

    else:
        obj = ShardedObjective(model, shard, chunk_rows)
        broadcast_module(model)

        def rl_step(level: float | None) -> tuple[torch.Tensor | float, float | None]:
            opt.zero_grad(set_to_none=True)
            return obj.rl_backward(r_obs, level, residual, precondition)

    bias = model.f_net.layers[-1].bias
    result = FitResult()
    start, elapsed = 1, 0.0
    saver = None
    if checkpoint is not None:
        offset = 0 if shard is None else shard.global_states[0]
        config = {
            "k": _k_config(k),
            "steps": steps,
            "lr": lr,
            "residual": float(residual),
            "precondition": int(precondition),
            "eval_every": eval_every,
            "seed": int(seed),
            "model": model.config(),
            "mdp": mdp_fingerprint(mdp, shard),
            "rewards": vector_fingerprint(r_obs, offset, reduce=shard is not None),
        }
        saver = _Saver(checkpoint, "fit_rl", config, every or eval_every)
        state = saver.load() if resume else None
        if state is not None:
            start, elapsed = _restore(state, model, opt, sched, None, result)
            if state["done"]:
                return result
    t0 = time.perf_counter() - elapsed
    step = start - 1
    for step in range(start, steps + 1):
        level = schedule((step - 1) / max(steps - 1, 1))
        if level is not None and math.isinf(level):
            level = None
        loss, shift = rl_step(level)
        opt.step()
        sched.step()
        if shift is not None:  # the exact Newton step along the constant direction
            with torch.no_grad():
                bias -= shift
        if step % eval_every == 0 or step == steps or step == 1:
            row: dict[str, Any] = {
                "step": step,
                "loss": float(loss),
                "k": math.inf if level is None else float(level),
                "seconds": time.perf_counter() - t0,
            }
            result.record(row, model, eval_fn, callback)
        if saver is not None and step % saver.every == 0 and step < steps:
            saver.save(_capture(step, False, model, opt, sched, None, result, _since(t0)))
    result.steps = step
    result.best_step = step
    result.seconds = time.perf_counter() - t0
    if saver is not None:
        saver.save(_capture(step, True, model, opt, sched, None, result, result.seconds))
    return result


def _since(t0: float) -> float:
    return time.perf_counter() - t0


def _k_config(k: Any) -> Any:
    """A saved form of fit_rl's ``k`` (a callable by its name: it cannot be compared)."""
    if callable(k):
        return f"callable {getattr(k, '__qualname__', type(k).__name__)}"
    if isinstance(k, str | int | float):
        return k
    return [float(x) for x in k]
