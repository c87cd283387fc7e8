"""Continuous IRL (Algorithm 2 on state vectors): the chunked likelihood and its fit.

``nll_backward`` backpropagates each chunk of frames on its own and accumulates the
gradient, which is exact because the loss (eq. 11) is a sum over frames; under several
ranks each takes a share of every update's frames (``ContinuousNLL``). The fit itself is
the one training loop (``vrirl.fit.loop.train``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any

import torch

from vrirl.checkpoint import vector_fingerprint
from vrirl.checks import (
    nonnegative_float,
    positive_float,
    positive_int,
    seed_number,
)
from vrirl.demos import holdout_mask
from vrirl.dynamics import (
    ChunkPlan,
    _actions,
    _q_chunk,
    as_state_tensor,
    drifts,
    factored_nll,
    memory_plan,
    state_action_pairs,
)
from vrirl.equations import taken_log_prob
from vrirl.fit.loop import LoopConfig, Update, train
from vrirl.motion import MotionModel, bind, get_motion, motion_backup
from vrirl.parallel import (
    all_reduce_gradients,
    all_reduce_sum,
    broadcast_module,
    current,
    same_settings_on_every_rank,
    shard_bounds,
)
from vrirl.result import FitResult
from vrirl.vr import require_vr_model

__all__ = ["ContinuousNLL", "fit_irl_continuous", "nll_backward"]


def nll_backward(
    model: Any,
    states: torch.Tensor,
    actions: torch.Tensor,
    *,
    beta: float = 1.0,
    motion: Any = None,
    n_total: int | None = None,
    plan: ChunkPlan | None = None,
    backward: bool = True,
    chunk_log: list[int] | None = None,
    q_sq: list[float] | None = None,
    drift: torch.Tensor | None = None,
) -> tuple[float, float]:
    """Eq. 11 per frame, ``-(1/n) sum_t log P(a_t | x_t)``, backpropagated chunk by chunk.

    Each chunk of ``plan.chunk_frames`` frames is forwarded and (with ``backward``)
    backpropagated on its own, so gradients accumulate in ``.grad`` exactly as one
    full-batch backward would put them, with the memory of one chunk. ``n_total`` is the
    divisor (default: the number of frames here). ``chunk_log`` collects the chunk sizes;
    ``q_sq`` receives the mean of Q^2 over all (frame, action) pairs; ``drift``: the
    frames' ``g(x) [n, d]`` on the factored path (``vrirl.dynamics.drifts``), else None.

    Returns the loss and the mean of Q over all (frame, action) pairs (both floats).
    """
    mot = motion if motion is not None else get_motion("boltzmann", beta)
    plan = plan if plan is not None else memory_plan(model, states=states)
    n = int(states.shape[0])
    n_total = n if n_total is None else int(n_total)
    # A motion model that is log_softmax(b Q + log pi0) (eq. 9, or against a reference
    # measure) says so; the fused kernel computes it, the gradient of a learned b included.
    fused = plan.factored and getattr(mot, "softmax_logits", None) is not None
    loss_sum, q_sum, q2_sum = 0.0, 0.0, 0.0
    for i in range(0, n, plan.chunk_frames):
        x, a = states[i : i + plan.chunk_frames], actions[i : i + plan.chunk_frames]
        g = None if drift is None else drift[i : i + plan.chunk_frames]
        if chunk_log is not None:
            chunk_log.append(int(x.shape[0]))
        with torch.set_grad_enabled(backward):
            if fused:
                # Per chunk: a learned b's graph (exp of log b) is freed by each backward.
                b, log_pi0 = mot.softmax_logits
                q2: list[float] = []
                nll, q_chunk_sum = factored_nll(
                    model, x, a, b, plan.tile_rows, log_pi0=log_pi0, q_sq=q2, drift=g
                )
                q2_sum += q2[0]
            else:
                q = _q_chunk(model, x, plan, g)
                nll = -taken_log_prob(mot.log_prob(q), a).sum()
                q_chunk_sum = q.detach().sum()
                q2_sum += float(q.detach().double().square().sum())
            loss = nll / n_total
        if backward:
            loss.backward()
        loss_sum += float(loss.detach())
        q_sum += float(q_chunk_sum)
    pairs = max(n * int(model.mdp.n_actions), 1)
    if q_sq is not None:
        q_sq.append(q2_sum / pairs)
    return loss_sum, q_sum / pairs


def _flatten_demos(
    model: Any, states: Any, actions: Any
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Frames ``[M, d]``, actions ``[M]`` and the trajectory of each frame ``[M]``."""
    if isinstance(states, list | tuple):
        if not isinstance(actions, list | tuple) or len(actions) != len(states):
            raise ValueError("states, actions: pass two sequences of equal length (trajectories)")
        if not states:
            raise ValueError("states: no demonstrated frames (no trajectories)")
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
    x, a = state_action_pairs(model, states, actions)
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


class ContinuousNLL:
    """Eq. 11 over frames for the loop: shuffled minibatches (epochs), chunked exact
    gradients, and, with ``center``, a shift of f's bias by the batch's mean Q.

    Under several ranks every rank draws the same update from the same seeded generator
    and backpropagates a contiguous share of its frames with the update's *global* frame
    count as divisor; gradients and losses are summed over ranks (one all-reduce).
    """

    def __init__(
        self,
        model: Any,
        x: torch.Tensor,
        a: torch.Tensor,
        train: torch.Tensor,
        held: torch.Tensor | None,
        motion: Any,
        plan: ChunkPlan,
        batch_size: int | None,
        center: float,
        seed: int,
    ) -> None:
        self.model, self.x, self.a, self.train, self.motion, self.plan = (
            model,
            x,
            a,
            train,
            motion,
            plan,
        )
        self.center = center
        # f's parameters, and a motion model's own (a learned log b) where it has them.
        self.params = list(model.parameters())
        if isinstance(motion, torch.nn.Module):
            self.params += list(motion.parameters())
        self.n_train = int(train.numel())
        self.batch = self.n_train if batch_size is None else min(int(batch_size), self.n_train)
        self.gen = torch.Generator().manual_seed(seed_number(seed))
        self.info = current()
        if self.info.world_size > 1:
            broadcast_module(model)  # every rank starts from rank 0's parameters
        # g(x) of every frame once: it does not depend on f, and an update would otherwise
        # recompute it for its batch (on the surgical physics, a rotation per frame and arm).
        self.g = drifts(model, x, plan)
        self.held = None
        if held is not None:
            h = held.to(x.device)
            self.held = (x[h], a[h], None if self.g is None else self.g[h])
        self.order = self._batches()

    def _batches(self) -> Iterator[torch.Tensor]:
        while True:
            perm = self.train[torch.randperm(self.n_train, generator=self.gen)]
            for i in range(0, self.n_train - self.batch + 1, self.batch):
                yield perm[i : i + self.batch]

    def reduced_nll(
        self,
        xs: torch.Tensor,
        acts: torch.Tensor,
        backward: bool = False,
        q_sq: list[float] | None = None,
        drift: torch.Tensor | None = None,
    ) -> tuple[float, float]:
        """``nll_backward`` over frames ``xs [n, d]``, ``acts [n]`` (and their ``drift``, see
        ``nll_backward``) of every rank together.

        Each rank takes its contiguous share of the rows; the loss carries the global n, so
        the sums over ranks of the losses and of the gradients are the full batch's. Returns
        the loss and the mean of Q, as ``nll_backward``; ``q_sq`` receives the mean of Q^2.
        """
        model, mot, plan, info = self.model, self.motion, self.plan, self.info
        if info.world_size == 1:
            return nll_backward(
                model, xs, acts, motion=mot, plan=plan, backward=backward, q_sq=q_sq, drift=drift
            )
        n, n_actions = int(xs.shape[0]), int(model.mdp.n_actions)
        lo, hi = shard_bounds(n, info.world_size)[info.rank]
        mine: list[float] = []
        loss, q_mean = nll_backward(
            model,
            xs[lo:hi],
            acts[lo:hi],
            motion=mot,
            n_total=n,
            plan=plan,
            backward=backward,
            q_sq=mine,
            drift=None if drift is None else drift[lo:hi],
        )
        pairs = (hi - lo) * n_actions
        # Means -> sums, summed over ranks.
        sums = [loss, q_mean * pairs, mine[0] * pairs]
        params = [p for p in self.params if p.requires_grad]
        if backward:
            loss, q_sum, q2_sum = all_reduce_gradients(params, sums)
        else:
            loss, q_sum, q2_sum = all_reduce_sum(sums, model.device)
        if q_sq is not None:
            q_sq.append(q2_sum / max(n * n_actions, 1))
        return loss, q_sum / max(n * n_actions, 1)

    def start(self) -> Update:
        idx = self.train.to(self.x.device)
        return Update(
            self.reduced_nll(self.x[idx], self.a[idx], drift=self._drift(idx))[0], {"epoch": 0.0}
        )

    def _drift(self, idx: torch.Tensor) -> torch.Tensor | None:
        return None if self.g is None else self.g[idx]

    def backward(self, step: int) -> Update:
        idx = next(self.order).to(self.x.device)
        q_sq: list[float] = []
        loss, q_mean = self.reduced_nll(
            self.x[idx], self.a[idx], backward=True, q_sq=q_sq, drift=self._drift(idx)
        )
        # The likelihood cannot see a constant in f; the centring penalty's minimum is
        # where the batch's mean Q is 0, so subtract the mean this forward pass measured.
        # It is taken off after the update's step, which moves the mean again: the batch
        # mean trails 0 by that step's own change (0 where the fit stops moving).
        shift = q_mean if self.center > 0 else None
        # An epoch is one permutation of the training frames: n_train // batch updates
        # (the remainder is left to the next permutation), as the models schedule them.
        return Update(loss, {"epoch": step / (self.n_train // self.batch)}, shift=shift)

    def q_spread(self) -> float:
        """The root mean square deviation of Q over the training frames' (frame, action)
        pairs (one forward pass, chunked as the updates are; summed over ranks)."""
        idx = self.train.to(self.x.device)
        q_sq: list[float] = []
        with torch.no_grad():
            q_mean = self.reduced_nll(self.x[idx], self.a[idx], q_sq=q_sq, drift=self._drift(idx))[
                1
            ]
        return math.sqrt(max(q_sq[0] - q_mean**2, 0.0)) if math.isfinite(q_sq[0]) else math.nan

    def holdout_loss(self) -> float | None:
        # Summed over ranks: every rank sees the same held-out loss and stops together.
        if self.held is None:
            return None
        xs, acts, g = self.held
        return self.reduced_nll(xs, acts, drift=g)[0]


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
        beta, motion, steps, lr, holdout, tol, patience, eval_fn, eval_every, seed, callback: as
            in ``vrirl.fit.fit_irl``; lr is cosine-decayed to a tenth.
            ``motion="reference"`` takes ``pi0`` from the training frames (those left after
            the hold-out); ``FitResult.motion`` is the fitted motion model.
        batch_size: frames per update (default None: the full batch).
        max_memory_mb: the bound (MiB) that sets the frames per chunk (default: the
            model's ``max_memory_mb`` attribute, else 1024).
        chunk_frames: frames per chunk, overriding the estimate from ``max_memory_mb``.
        center: the weight of ``(mean Q)^2``, as in ``fit_irl`` (default 1; 0 turns it
            off). The likelihood cannot see a constant in f (eq. 9 is shift invariant), so
            for any positive weight that penalty's minimum lies where mean Q = 0; this fit
            goes there directly, shifting f's output bias after each update by the mean
            Q of the batch's forward pass (the step itself moves it a little again; r
            moves by c (1 - gamma) only). ``True``/``False`` are accepted as 1/0.
        weight_decay: Adam's L2 weight decay (default 0).

    Under a ``torch.distributed`` process group of several ranks (``torchrun``) every rank
    passes the same demonstrations and draws the same update from the same seeded
    generator; each rank backpropagates a contiguous share of the update's frames with the
    update's *global* frame count as divisor, the gradients and losses are summed over
    ranks (one all-reduce), and every rank takes the same Adam step. The held-out loss is
    summed the same way, so every rank stops together; the fit equals the single-process
    one to float32 round-off. Ranks given other arguments (``seed``, ``holdout``, ...) or
    other demonstrations are refused on every rank (``ValueError`` naming them): each
    would draw its own split and batches, and the fit would equal no single-process one.

    Returns:
        ``FitResult`` whose rows carry ``step``, ``epoch``, ``loss`` (the update's batch),
        ``holdout_loss`` (with a hold-out), ``seconds`` and ``eval_fn``'s keys; the model
        ends with the parameters of the best held-out evaluation.
    """
    require_vr_model(model, "fit_irl_continuous")
    cfg = LoopConfig(
        steps=positive_int(steps, "steps"),
        lr=positive_float(lr, "lr", "learning rate"),
        weight_decay=nonnegative_float(weight_decay, "weight_decay"),
        floor=0.1,
        eval_every=positive_int(eval_every, "eval_every"),
        tol=nonnegative_float(tol, "tol"),
        patience=positive_int(patience, "patience"),
    )
    batch_size = positive_int(batch_size, "batch_size", allow_none=True)
    center = nonnegative_float(center, "center")
    mot = get_motion(motion, beta)
    x, a, group = _flatten_demos(model, states, actions)
    if x.shape[0] == 0:
        raise ValueError("states: no demonstrated frames")
    if current().world_size > 1:  # one fit: every rank draws the same split and batches
        settings = {"seed": int(seed), "holdout": float(holdout), "batch_size": batch_size}
        settings |= {"steps": cfg.steps, "lr": cfg.lr, "beta": float(beta), "center": center}
        settings |= {"weight_decay": cfg.weight_decay, "tol": cfg.tol}
        settings |= {"patience": cfg.patience, "eval_every": cfg.eval_every}
        settings["motion"] = motion if isinstance(motion, str) else type(motion).__name__
        # The frames, their actions, and which trajectory each belongs to (the hold-out
        # draws whole trajectories).
        fingerprints = (x.reshape(-1), a, group)
        settings["demos"] = [vector_fingerprint(t) for t in fingerprints]
        same_settings_on_every_rank(settings, model.device)
    with motion_backup(model, mot):
        train_idx, held_idx = _split(group, holdout, seed)
        # pi0 of a reference measure comes from the training frames only (leak-free).
        mot = bind(mot, a[train_idx.to(a.device)], int(model.mdp.n_actions))
        if isinstance(mot, torch.nn.Module):
            mot.to(model.device)
            if current().world_size > 1:
                broadcast_module(mot)
        plan = memory_plan(model, max_memory_mb, chunk_frames, states=x)
        objective = ContinuousNLL(
            model, x, a, train_idx, held_idx, mot, plan, batch_size, center, seed
        )
        result = train(model, objective, cfg, eval_fn=eval_fn, callback=callback, motion=mot)
    if getattr(mot, "learns_beta", False):
        # b and f's scale trade off exactly (the likelihood sees b Q alone): pin f's scale
        # once the fit ends, to a unit spread of Q over the training frames, so that b is
        # identified; the likelihood is unchanged. Not after every update, as the tabular
        # full-batch fit does: from f's nearly flat start the first rescales put b far below
        # its optimum, which Adam's bounded steps on log b climb back slowly (synthetic
        # JIGSAWS, 3 tasks x 3 seeds: held-out experts' gain over pi0 0.56 against 0.69
        # nats per frame, user-out macro accuracy 0.78 against 0.84).
        mot.rescale(model.f_net.layers[-1], objective.q_spread())
    result.motion = mot
    return result
