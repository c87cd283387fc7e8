"""Tabular IRL (Algorithm 2): the likelihood objectives and ``fit_irl``.

``fit_irl`` validates its arguments, picks the objective (single process, or one rank's
shard under ``torch.distributed`` / ``chunk_rows``; state vectors go to the continuous
fit) and hands it to the one training loop (``vrirl.fit.loop.train``).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import torch

from vrirl.checkpoint import mdp_fingerprint, pairs_fingerprint, vector_fingerprint
from vrirl.checks import (
    choice,
    fraction,
    nonnegative_float,
    nonnegative_int,
    positive_float,
    positive_int,
    seed_number,
)
from vrirl.demos import DemoPairs, as_pairs, pair_counts, split_holdout
from vrirl.fit.continuous import fit_irl_continuous
from vrirl.fit.loop import Checkpoint, LoopConfig, Update, checkpoint_agreed, train
from vrirl.fit.sharded import ShardedObjective
from vrirl.motion import (
    Boltzmann,
    MaxEnt,
    MotionModel,
    Reference,
    bind,
    counts_nll_of,
    get_motion,
    motion_backup,
)
from vrirl.parallel import TabularShard, broadcast_module, current, same_settings_on_every_rank
from vrirl.result import FitResult
from vrirl.vr import VRModel, require_vr_model

__all__ = [
    "ADAM_BETAS",
    "IRL_LR",
    "IRL_OPTIMIZER",
    "IRL_OUT_SCALE",
    "IRL_STEPS",
    "IRL_WARMUP",
    "ShardedNLL",
    "TabularNLL",
    "fit_irl",
    "resolve_shard",
    "runs_sharded",
]

IRL_OPTIMIZER = "adam"
"""``fit_irl``'s default optimiser (``vrirl.fit.loop.OPTIMIZERS``)."""
IRL_STEPS = 1000
"""``fit_irl``'s default most updates: the horizon of its cosine schedule, which has
decayed the rate to a tenth by then (early stopping usually ends sooner)."""
IRL_LR: dict[str, float] = {"adam": 0.05, "sgd": 1e-2, "lbfgs": 1.0, "kfac": 1.0}
"""``fit_irl``'s default initial learning rate per optimiser (tabular models; a continuous
model's Adam keeps 1e-2, ``_CONTINUOUS_LR``)."""
IRL_WARMUP: dict[str, int] = {"adam": 100, "sgd": 0, "lbfgs": 0, "kfac": 0}
"""``fit_irl``'s default warm-up steps per optimiser (at most a tenth of ``steps``), taken
with its default rate (``IRL_LR``): a rate given explicitly starts without warm-up unless
``warmup`` says."""
ADAM_BETAS = (0.9, 0.999)
"""Adam's moment decay rates in ``fit_irl`` unless ``betas`` says: torch's own. A shorter
second-moment memory suits the exact full-batch gradient on the paper's grid (0.95:
Pearson 0.972 against 0.967 after 1 000 steps) but not the 12 other grids of
``benchmarks/optimizers.py``, where it ends lower on 11 (median -0.007; README)."""
IRL_OUT_SCALE = 0.1
"""The initial scale of f's output layer (``VRModel(out_scale=...)``) the IRL experiments
build their models with (``vrirl grid``, ``benchmarks/optimizers.py``): f starts nearly
flat, so the policy starts nearly uniform. ``fit_irl`` fits whatever model it is given."""
_CONTINUOUS_LR = 1e-2
"""A continuous model's default Adam rate (``fit_irl_continuous``'s own)."""


def _nll(
    model: VRModel, rows: torch.Tensor | None, counts: torch.Tensor, n: int, motion: Any
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 11 per pair: ``-(1/n) sum counts[s, a] log P(a | s)`` and the mean of Q."""
    return _nll_q(model, rows, counts, n, motion)[:2]


def _nll_q(
    model: VRModel, rows: torch.Tensor | None, counts: torch.Tensor, n: int, motion: Any
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``_nll``'s loss and mean of Q, and Q itself ``[B, A]`` (with autograd)."""
    q = model._q(rows)
    return (*counts_nll_of(motion, q, counts, n), q)


def _draw(pairs: DemoPairs, batch_size: int, gen: torch.Generator) -> torch.Tensor:
    """``batch_size`` pair indices drawn with replacement by a CPU generator: CPU and CUDA
    fits draw the same minibatches."""
    return torch.randint(len(pairs), (batch_size,), generator=gen)


def _batch(
    pairs: DemoPairs, batch_size: int, gen: torch.Generator, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """``batch_size`` pairs drawn with replacement (``_draw``)."""
    idx = _draw(pairs, batch_size, gen).to(device)
    return pairs.states.index_select(0, idx), pairs.actions.index_select(0, idx)


class TabularNLL:
    """Eq. 11 over aggregated counts, plus ``center (mean Q)^2``, in one process.

    The full batch is one gather per step however many pairs there are; a minibatch is
    aggregated the same way over its distinct states. Weighted pairs (``DemoPairs.weight``)
    give the weighted likelihood per unit weight, ``-sum_m w_m log P(a_m|s_m) / sum_m w_m``.
    """

    def __init__(
        self,
        model: VRModel,
        train: DemoPairs,
        held: DemoPairs | None,
        motion: Any,
        center: float,
        batch_size: int | None,
        gen: torch.Generator,
    ) -> None:
        self.model, self.train, self.motion, self.center = model, train, motion, center
        self.batch_size, self.gen = batch_size, gen
        n_states, n_actions = model.mdp.n_states, model.mdp.n_actions
        self.rows, self.counts = pair_counts(
            train.states, train.actions, n_states, n_actions, train.weight
        )
        self.held = None
        if held is not None:
            counted = pair_counts(held.states, held.actions, n_states, n_actions, held.weight)
            self.held = (*counted, held.total)

    def start(self) -> Update:
        with torch.no_grad():
            loss = _nll(self.model, self.rows, self.counts, self.train.total, self.motion)[0]
        return Update(loss)

    def backward(self, step: int, fisher: bool = False) -> Update:
        """Eq. 11's gradient into ``.grad``; with ``fisher`` (full batch), first the sampled
        loss of ``fisher()`` backpropagated on the same forward pass (one pass of f less
        per K-FAC refresh; the same draw, so the same factors)."""
        if self.batch_size is None:
            rows, counts, n = self.rows, self.counts, self.train.total
        else:
            idx = _draw(self.train, self.batch_size, self.gen).to(self.model.device)
            b_s, b_a = self.train.states[idx], self.train.actions[idx]
            rows, inv = torch.unique(b_s, return_inverse=True)
            counts = torch.zeros(rows.numel(), self.model.mdp.n_actions, device=b_s.device)
            w = self.train.weight
            ones = torch.ones_like(inv, dtype=torch.float32) if w is None else w[idx]
            counts.index_put_((inv, b_a), ones, accumulate=True)
            n = self.batch_size if w is None else max(float(ones.sum()), 1e-12)
        loss, q_mean, q = _nll_q(self.model, rows, counts, n, self.motion)
        value = loss + self.center * q_mean.square()
        if fisher:
            if self.batch_size is not None:
                raise ValueError("fisher: the sampled loss is taken over the full batch only")
            self._sampled_grad(q, retain_graph=True)
        value.backward()
        rms = None
        if getattr(self.motion, "learns_beta", False):
            # Q's root mean square deviation, for pinning f's scale when b is learned.
            rms = float((q.detach() - q.detach().mean()).square().mean().sqrt())
        return Update(loss.detach(), value=value.detach(), scale=rms)

    def fisher(self) -> None:
        """Backpropagate the sampled loss of eq. 11's Fisher (``KFAC``'s factors).

        One action per state with counts, ``a_s ~ P(. | s)`` (eq. 9, the model's own
        policy), in ``-sum_s sqrt(n_s / n) log P(a_s | s)``: its gradient with respect to
        ``Q(s, .)`` is ``sqrt(n_s / n) beta (pi_s - e_a)``, whose covariance is the state's
        Fisher ``(n_s / n) beta^2 (diag pi_s - pi_s pi_s^T)``. Drawn by the CPU generator
        (saved in checkpoints) by inverse CDF, so CPU and CUDA fits sample alike.
        """
        self._sampled_grad(self.model._q(self.rows))

    fuses_fisher = True
    """``backward(step, fisher=True)`` runs ``fisher()`` on its own forward pass."""

    def _sampled_grad(self, q: torch.Tensor, retain_graph: bool = False) -> None:
        """``fisher()``'s sampled loss from Q over the count rows ``[R, A]``, backpropagated
        with ``torch.autograd.grad`` (``.grad`` untouched)."""
        logp = self.motion.log_prob(q)  # [R, A]
        weight = (self.counts.sum(1) / self.train.total).sqrt()  # [R]
        with torch.no_grad():
            u = torch.rand(logp.shape[0], 1, generator=self.gen).to(logp.device)
            cdf = logp.detach().exp().cumsum(1)
            a = torch.searchsorted(cdf, u * cdf[:, -1:]).clamp_(max=logp.shape[1] - 1)
        sampled = -(weight * logp.gather(1, a).squeeze(1)).sum()
        params = [p for p in self.model.parameters() if p.requires_grad]
        torch.autograd.grad(sampled, params, retain_graph=retain_graph)

    def holdout_loss(self) -> float | None:
        if self.held is None:
            return None
        with torch.no_grad():
            return float(_nll(self.model, *self.held, self.motion)[0])


class ShardedNLL:
    """``TabularNLL`` over this rank's shard (``ShardedObjective``): the same loss, every
    collective inside; every rank draws the same minibatch and keeps its own states'."""

    def __init__(
        self,
        model: VRModel,
        shard: TabularShard,
        chunk_rows: int | None,
        train: DemoPairs,
        held: DemoPairs | None,
        motion: Any,
        center: float,
        batch_size: int | None,
        gen: torch.Generator,
    ) -> None:
        self.obj = obj = ShardedObjective(model, shard, chunk_rows)
        broadcast_module(model)  # every rank starts from rank 0's parameters
        self.model, self.train, self.motion, self.center = model, train, motion, center
        self.batch_size, self.gen = batch_size, gen
        self.rows, self.counts, self.n_center = obj.counts(train.states, train.actions)
        self.center_w = obj.center_weights(self.rows) if center else None
        self.held = None
        if held is not None:
            self.held = (*obj.counts(held.states, held.actions)[:2], len(held))

    def start(self) -> Update:
        return Update(self.obj.nll(self.rows, self.counts, len(self.train), self.motion))

    def backward(self, step: int) -> Update:
        obj = self.obj
        if self.batch_size is None:
            rows, counts, n, w, n_c = (
                self.rows,
                self.counts,
                len(self.train),
                self.center_w,
                self.n_center,
            )
        else:
            b_s, b_a = _batch(self.train, self.batch_size, self.gen, self.model.device)
            rows, counts, n_c = obj.batch_counts(b_s, b_a)
            w = obj.center_weights(rows) if self.center else None
            n = self.batch_size
        return Update(obj.loss_backward(rows, counts, n, self.motion, self.center, w, n_c))

    def holdout_loss(self) -> float | None:
        # All-reduced: every rank sees the same held-out loss and stops together.
        return None if self.held is None else self.obj.nll(*self.held, self.motion)


def resolve_shard(
    model: VRModel, shard: TabularShard | None, chunk_rows: int | None
) -> TabularShard | None:
    """The shard a fit runs on: the given one, an even split under a process group of
    several ranks, a single-rank "shard" when only ``chunk_rows`` asks for the chunked
    path, else None (the single-process path)."""
    if shard is not None:
        return shard
    if runs_sharded(chunk_rows):
        info = current()
        return TabularShard.split(model.mdp, info.rank, info.world_size)
    return None


def runs_sharded(chunk_rows: int | None) -> bool:
    """Whether a fit given no shard runs on one (``resolve_shard``): under a process group
    of several ranks, or where ``chunk_rows`` asks for the chunked path. The CLI asks it
    before any model exists, to size a progress bar by the optimiser that will run."""
    return current().world_size > 1 or chunk_rows is not None


def _refuse_tabular_only(**given: bool) -> None:
    """Refuse, by name, the arguments a continuous model cannot honour."""
    names = [name for name, is_set in given.items() if is_set]
    if names:
        raise ValueError(
            f"{', '.join(names)}: supported for tabular models only (this model is continuous)"
        )


def fit_irl(
    model: VRModel,
    states: Any,
    actions: Any,
    *,
    beta: float = 1.0,
    motion: str | MotionModel = "boltzmann",
    steps: int = IRL_STEPS,
    lr: float | None = None,
    optimizer: str = IRL_OPTIMIZER,
    warmup: int | None = None,
    betas: tuple[float, float] = ADAM_BETAS,
    batch_size: int | None = None,
    holdout: float = 0.1,
    tol: float = 1e-4,
    patience: int = 10,
    center: float = 1.0,
    weight_decay: float = 0.0,
    eval_fn: Callable[[VRModel], dict[str, Any]] | None = None,
    eval_every: int = 50,
    seed: int = 0,
    callback: Callable[[dict[str, Any]], None] | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    checkpoint_every: int | None = None,
    resume: bool = False,
    chunk_rows: int | None = None,
    shard: TabularShard | None = None,
    weights: Any = None,
) -> FitResult:
    """Fit f by maximum likelihood of demonstrated pairs (Algorithm 2, eqs. 9-13).

    Minimises the negative log-likelihood per pair, ``-(1/M) sum log P(a|s)`` with
    ``P(a|s) = softmax_a(beta Q*(s, a))`` (eq. 9, 11); autograd supplies eq. 12-13.

    Args:
        model: the model to fit, updated in place from its current parameters (the IRL
            experiments build it with ``VRModel(out_scale=IRL_OUT_SCALE)``: f nearly flat).
        states, actions: int ``[M]`` or ``[n, L]`` pairs, or trajectories ``[n, L+1]``
            with actions ``[n, L]`` (pairs ``states[:, :-1]``); of different lengths as
            lists or padded with -1 after each end. Every pair given is fitted: an
            episode of an MDP with terminal states ends on arriving in one, so pad after
            it rather than repeat the terminal state (the MaxEnt baselines' convention,
            whose steps after an end count for nothing; here they would be pairs).
            ``vrirl fit`` counts and warns of pairs in terminal states.
        beta: the seed's b, the demonstrator's inverse temperature (default 1).
        motion: ``"boltzmann"`` (eq. 9, default) or ``"maxent"``, which also sets the
            model's backup to the soft one (LogSumExp at ``beta = 1``) so that
            ``reward()`` reads r out the MaxEnt way; ``"reference"``, eq. 9 against the
            training pairs' action frequencies ``pi0`` (``vrirl.motion.Reference``:
            ``P(a|s) ∝ pi0(a) exp(beta Q(s, a))``, ``pi0`` from the pairs left after the
            hold-out, add-one smoothed); or any ``MotionModel`` object (``log_prob`` and
            ``backup``), whose own temperature then counts. A ``Reference(learn_beta=True)``
            fits ``log b`` with f, pinning f's scale (``vrirl.motion``); the fitted model is
            ``FitResult.motion``. Single-process fits only for ``Reference``.
        steps: maximum optimiser updates (default ``IRL_STEPS`` = 1000), and the horizon
            of the cosine schedule; early stopping may end sooner.
        lr: the initial learning rate, cosine-decayed to a tenth over ``steps``; None
            (default) takes the optimiser's own (``IRL_LR``: 0.05 for Adam, after a
            linear warm-up over ``IRL_WARMUP`` = 100 steps (at most a tenth of
            ``steps``); 1e-2 for SGD and for a continuous model's Adam; 1 for L-BFGS and
            K-FAC, whose steps are already scaled). The default recipe was chosen from
            screening fits on the paper's grid and a 4-D grid of 6 cells
            (``benchmarks/results/optimizers_screen.md``) and compared with the recipe
            before it (Adam at 1e-2, no warm-up, 3000 steps) on the 13 object grids of
            ``benchmarks/optimizers.py``. What it does about the directions the
            likelihood cannot see: a constant in f moves no policy, so its gradient is
            the ``center`` term's alone, and Adam's per-parameter normalisation moves
            f's output bias at the full rate like any other parameter, pulling mean Q to
            0; the scale of f is identified by the given ``beta`` (with a learned b,
            ``Reference``, the loop pins it, ``vrirl.fit.loop``). The warm-up keeps
            Adam's first updates, whose second moments rest on a few gradients, small;
            at a peak rate of 0.1 the fit of one grid (4-D, 6 cells) jumped out of its
            basin when the warm-up ended and stayed at Pearson 0.83.
        optimizer: one of ``vrirl.fit.loop.OPTIMIZERS``: ``"adam"`` (default), ``"sgd"``,
            ``"lbfgs"`` (full batch only; history rows count its line search's function
            evaluations under ``evaluations``) or ``"kfac"`` (the natural gradient on
            eq. 11's Fisher, ``vrirl.fit.kfac``; full batch, single process).
        warmup: steps of linear warm-up of the rate; None (default): the optimiser's own
            (``IRL_WARMUP``, at most a tenth of ``steps``) with its default rate, none
            with a rate given as ``lr``. Tabular models only (a continuous model's Adam
            has no warm-up: a positive value is refused).
        betas: Adam's ``(beta1, beta2)`` for tabular models (default ``ADAM_BETAS``,
            torch's (0.9, 0.999)).
        batch_size: pairs per update; None (default) is the full batch, computed on
            aggregated counts so that 10^6 pairs cost one gather per step.
        holdout: fraction of trajectories (or pairs, for flat input) held out for early
            stopping (default 0.1; 0 disables early stopping).
        tol: an improvement of the held-out loss below ``tol`` nats per pair does not
            count (default 1e-4).
        patience: evaluations without improvement before stopping (default 10).
        center: weight of ``(mean Q)^2`` in the loss (default 1). The likelihood cannot
            see a constant added to f, and without this Adam lets f drift. The mean is
            over the rows the likelihood reads: the demonstrated states, or every state
            once more than half are demonstrated (one full pass is then cheaper than an
            indexed one; a minibatch: its own states). The set only moves the constant
            c it pins, which the likelihood does not see; by eq. 8 r moves by
            ``(1 - gamma) c`` on continuing states and by ``c`` on terminal ones (no V
            after them). Without terminal states that is a constant, which Pearson does
            not see either; with them the gap between terminal and other states' rewards
            is this pin's, not the data's, and Pearson and Spearman against a true reward
            depend on it, where EPIC (``vrirl.metrics.epic``: a shaping by a constant
            potential) does not.
        weight_decay: Adam's (L2) weight decay (default 0), on every fitted parameter,
            a learned ``log b`` included (it then pulls b toward 1).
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
        shard: this rank's part of a bigger MDP (``vrirl.envs.shard.object_grid_shard``),
            with the model built by ``vrirl.fit.sharded.shard_model`` (a ``VRModel`` built
            on the part alone standardises the features by that part's own statistics,
            which differ from rank to rank).
            By default, when a ``torch.distributed`` process group of several ranks is
            initialised, the model's MDP is split evenly (``TabularShard.split``). Either
            way ``states``/``actions`` are the global demonstrations, the same on every
            rank; each rank uses the pairs of its own states, gradients are summed over
            ranks, and the fit equals the single-process one (to float32 round-off).
            Ranks given other arguments (``seed``, ``holdout``, ``batch_size``, ...) or
            other demonstrations are refused on every rank (``ValueError`` naming them):
            each would draw its own hold-out, and the fit would equal no one-process fit.
        weights: float ``[n]``, one non-negative weight per trajectory (row or list entry;
            per pair for flat input), or None (default) for all ones: the fit then
            maximises the weighted likelihood ``sum_i w_i sum_t log P(a_it | s_it)`` per
            unit weight, the M-step of a mixture (``fit_irl_mixture``); multiplied into
            the pairs' own weights when ``states`` is a weighted ``DemoPairs``. Where the
            hold-out draw would leave the training fold no weight, the fit takes every
            pair and stops at ``steps``. Tabular, single-process fits only, as are
            weighted ``DemoPairs`` given as ``states``.

    Returns:
        ``FitResult``; the model ends with the parameters of the best held-out step.
    """
    require_vr_model(model, "fit_irl")
    recipe = dict(steps=steps, lr=lr, optimizer=optimizer, warmup=warmup, betas=betas)
    cfg = _loop_config(model, **recipe, weight_decay=weight_decay, eval_every=eval_every,
                       tol=tol, patience=patience)  # fmt: skip
    optimizer = cfg.optimizer
    batch_size = positive_int(batch_size, "batch_size", allow_none=True)
    every = positive_int(checkpoint_every, "checkpoint_every", allow_none=True)
    chunk_rows = positive_int(chunk_rows, "chunk_rows", allow_none=True)
    center = nonnegative_float(center, "center")
    shared = {"beta": beta, "motion": motion, "batch_size": batch_size, "holdout": holdout}
    shared |= {"center": center, "seed": seed}
    if optimizer in ("lbfgs", "kfac") and batch_size is not None:
        raise ValueError(
            f"batch_size: the {optimizer} optimizer fits the full batch (give no batch size)"
        )
    if not model.is_tabular:  # state vectors, chunked over frames
        if optimizer != "adam":
            raise ValueError(f"optimizer: continuous models fit with adam, not {optimizer!r}")
        _refuse_tabular_only(
            warmup=warmup is not None and warmup > 0,
            betas=tuple(cfg.betas) != ADAM_BETAS,
            checkpoint=checkpoint is not None,
            checkpoint_every=every is not None,
            resume=resume,
            chunk_rows=chunk_rows is not None,
            shard=shard is not None,
            weights=weights is not None,
        )
        loop = {k: getattr(cfg, k) for k in ("steps", "lr", "tol", "patience", "eval_every")}
        return fit_irl_continuous(
            model,
            states,
            actions,
            weight_decay=cfg.weight_decay,
            eval_fn=eval_fn,
            callback=callback,
            **loop,
            **shared,
        )
    mot = get_motion(motion, beta)
    shard = resolve_shard(model, shard, chunk_rows)
    if shard is not None and optimizer in ("lbfgs", "kfac"):
        raise ValueError(
            f"optimizer: {optimizer} runs in a single process without chunk_rows or a shard"
        )
    if shard is not None and isinstance(mot, Reference):
        raise ValueError("motion: 'reference' is supported in single-process fits only")
    pairs = _tabular_pairs(model, states, actions, weights, shard)
    with motion_backup(model, mot):  # (the model's config read with the fit's backup)
        settings = _agreed_settings(cfg, model, pairs, shard, checkpoint is not None, shared)
        gen = torch.Generator(device="cpu").manual_seed(seed_number(seed))
        objective, mot = _tabular_objective(
            model, pairs, mot, shard, chunk_rows, holdout, seed, center, batch_size, gen
        )
        saver = None
        if checkpoint_agreed(checkpoint, every, resume, shard, model.device):
            config = settings | {"mdp": mdp_fingerprint(model.mdp, shard)}
            saver = Checkpoint(checkpoint, "fit_irl", config, every or cfg.eval_every, resume)
        result = train(
            model,
            objective,
            cfg,
            eval_fn=eval_fn,
            callback=callback,
            checkpoint=saver,
            generator=gen,
            motion=mot,
        )
    result.motion = mot
    return result


def _tabular_pairs(
    model: VRModel, states: Any, actions: Any, weights: Any, shard: TabularShard | None
) -> DemoPairs:
    """``fit_irl``'s demonstrations as checked pairs of a tabular model (``as_pairs``),
    with ``weights`` multiplied in."""
    n_states = model.mdp.n_states if shard is None else shard.n_states
    # A final state's range: the global N (a partial model's unmodelled rows included),
    # the same on every rank; a shard's is the sum of every rank's rows.
    n_rows = model.mdp.n_rows if shard is None else shard.n_rows
    pairs = as_pairs(states, actions, n_states, model.mdp.n_actions, n_rows)
    if weights is not None:
        pairs = pairs.weighted(weights)
    if shard is not None and pairs.weight is not None:
        # The sharded objective counts pairs by torch.unique, which has no weights: a
        # weighted DemoPairs given as `states` would be fitted unweighted.
        what = "weights" if weights is not None else "states: a weighted DemoPairs"
        raise ValueError(f"{what}: supported in single-process fits only (no shard)")
    return pairs


def _tabular_objective(
    model: VRModel,
    pairs: DemoPairs,
    motion: MotionModel,
    shard: TabularShard | None,
    chunk_rows: int | None,
    holdout: float,
    seed: int,
    center: float,
    batch_size: int | None,
    gen: torch.Generator,
) -> tuple[TabularNLL | ShardedNLL, MotionModel]:
    """The hold-out split of ``pairs``, the motion model bound to the training fold, and
    the objective over them: one process's (``TabularNLL``) or this rank's shard's."""
    train_pairs, held = split_holdout(pairs, holdout, seed)
    if held is not None and not held.total > 0:  # weighted: no weight held out, no signal
        held = None
    if held is not None and not train_pairs.total > 0:
        # Weighted, with all the weight on the held-out trajectories (a mixture's rare
        # intention): nothing to fit on, so fit on every pair without early stopping.
        train_pairs, held = pairs, None
    # pi0 of a reference measure comes from the training pairs only (leak-free).
    motion = bind(motion, train_pairs.actions, model.mdp.n_actions, train_pairs.weight)
    if isinstance(motion, torch.nn.Module):
        motion.to(model.device)
    train_pairs = train_pairs.to(model.device)
    held = None if held is None else held.to(model.device)
    if shard is None:
        return TabularNLL(model, train_pairs, held, motion, center, batch_size, gen), motion
    objective = ShardedNLL(
        model, shard, chunk_rows, train_pairs, held, motion, center, batch_size, gen
    )
    return objective, motion


def _loop_config(
    model: VRModel,
    *,
    steps: int,
    lr: float | None,
    optimizer: str,
    warmup: int | None,
    betas: Any,
    weight_decay: float,
    eval_every: int,
    tol: float,
    patience: int,
) -> LoopConfig:
    """``fit_irl``'s loop settings, checked, with the optimiser's default recipe filled in
    (``IRL_LR``, ``IRL_WARMUP``; a continuous model's rate ``_CONTINUOUS_LR``)."""
    optimizer = choice(optimizer, "optimizer", tuple(IRL_LR))  # gn is RL's alone
    steps = positive_int(steps, "steps")
    if warmup is None:  # the default recipe's warm-up goes with its default rate
        warmup = min(IRL_WARMUP[optimizer], steps // 10) if lr is None else 0
    if lr is None:
        lr = IRL_LR[optimizer] if model.is_tabular else _CONTINUOUS_LR
    return LoopConfig(
        steps=steps,
        lr=positive_float(lr, "lr", "learning rate"),
        optimizer=optimizer,
        weight_decay=nonnegative_float(weight_decay, "weight_decay"),
        betas=_betas(betas),
        floor=0.1,
        warmup=nonnegative_int(warmup, "warmup"),
        eval_every=positive_int(eval_every, "eval_every"),
        tol=nonnegative_float(tol, "tol"),
        patience=positive_int(patience, "patience"),
    )


def motion_config(motion: Any) -> Any:
    """``motion`` as a checkpoint records it: a name, or eq. 9's and MaxEnt's models, by
    their text, as before; any other motion object by its class, b and, for a reference
    measure, ``learn_beta`` and its ``pi0``'s fingerprint (a user's object's text held a
    memory address, a ``Reference``'s its ``pi0``'s size alone)."""
    if isinstance(motion, str):
        return motion.lower()
    if isinstance(motion, Boltzmann | MaxEnt):
        # Their text says all they are ("boltzmann(beta=2.0)"), as the files before kept it.
        return str(motion).lower()
    out: dict[str, Any] = {"class": f"{type(motion).__module__}.{type(motion).__qualname__}"}
    beta = getattr(motion, "beta", None)
    if isinstance(beta, int | float):
        out["beta"] = float(beta)
    if isinstance(motion, Reference):
        out["learn_beta"] = motion.learns_beta
        if motion.log_pi0 is not None:
            out["log_pi0"] = vector_fingerprint(motion.log_pi0.detach().double().cpu())
    return out


def _betas(betas: Any) -> tuple[float, float]:
    """``betas`` checked: two decay rates in [0, 1)."""
    try:
        b1, b2 = betas
    except (TypeError, ValueError):
        raise ValueError(f"betas: expected two numbers (beta1, beta2), got {betas!r}") from None
    return fraction(b1, "betas[0]", "decay rate"), fraction(b2, "betas[1]", "decay rate")


def _agreed_settings(
    cfg: LoopConfig,
    model: VRModel,
    pairs: DemoPairs,
    shard: TabularShard | None,
    checkpointed: bool,
    shared: dict[str, Any],
) -> dict[str, Any] | None:
    """``_settings`` where a checkpoint records them or the ranks of a sharded fit compare
    them (``same_settings_on_every_rank``: one fit, each rank its own states' rows of it);
    None otherwise. Compared before the objective's collectives, which differ in number
    with a hold-out on some ranks only; the model's seed aside, since every rank starts
    from rank 0's parameters."""
    if shard is None and not checkpointed:
        return None
    settings = _settings(cfg, model, pairs, **shared)
    if shard is not None:
        mine = settings | {"model": {**settings["model"], "seed": None}}
        same_settings_on_every_rank(mine, model.device)
    return settings


def _settings(
    cfg: LoopConfig,
    model: VRModel,
    pairs: DemoPairs,
    *,
    beta: float,
    motion: Any,
    batch_size: int | None,
    holdout: float,
    center: float,
    seed: int,
) -> dict[str, Any]:
    """Everything a ``fit_irl`` result depends on but the MDP (whose fingerprint a
    checkpoint adds): a resume checks it against the file, and the ranks of a sharded fit
    against each other."""
    return {
        "beta": float(beta),
        "motion": motion_config(motion),
        "steps": cfg.steps,
        "lr": cfg.lr,
        **({} if cfg.optimizer == "adam" else {"optimizer": cfg.optimizer}),
        **({"warmup": cfg.warmup} if cfg.warmup else {}),
        **({"betas": list(cfg.betas)} if tuple(cfg.betas) != ADAM_BETAS else {}),
        "batch_size": batch_size,
        "holdout": float(holdout),
        "tol": float(cfg.tol),
        "patience": int(cfg.patience),
        "center": float(center),
        "weight_decay": float(cfg.weight_decay),
        "eval_every": cfg.eval_every,
        "seed": int(seed),
        "model": model.config(),
        "demos": pairs_fingerprint(pairs.states, pairs.actions),
        **({} if pairs.weight is None else {"weights": vector_fingerprint(pairs.weight)}),
    }
