"""Tabular RL (Algorithm 1): the least-squares step and ``fit_rl``.

``rl_residual`` is the one evaluation of eq. 8's residual and its f-space Newton step;
``rl_backward`` is the one Algorithm-1 gradient (the sharded objective computes the same
over one rank's states); ``fit_rl`` wraps it, or its sharded twin, in an objective for
the one training loop (``vrirl.fit.loop.train``), or hands the Newton step to
Gauss-Newton (``vrirl.fit.gauss_newton``) as a least-squares surrogate.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from vrirl.backups import Max, at_level
from vrirl.checkpoint import mdp_fingerprint, vector_fingerprint
from vrirl.checks import choice, nonnegative_int, positive_float, positive_int, seed_number
from vrirl.equations import continuation, expect, neumann_series, neumann_terms, reward_from_f
from vrirl.fit.gauss_newton import LeastSquares, module_outputs
from vrirl.fit.irl import resolve_shard
from vrirl.fit.loop import Checkpoint, LoopConfig, Update, checkpoint_agreed, train
from vrirl.fit.reward_scale import RewardScale
from vrirl.fit.sharded import ShardedObjective
from vrirl.mdp import as_tensor, require_finite
from vrirl.parallel import TabularShard, broadcast_module, refuse_together
from vrirl.result import FitResult
from vrirl.vr import VRModel, require_vr_model

__all__ = [
    "RL_GN_GAMMA",
    "RL_GN_STEPS",
    "RL_LR",
    "RL_LRS",
    "RL_OPTIMIZER",
    "RL_STEPS",
    "RL_TOL",
    "RLObjective",
    "fit_rl",
    "k_schedule",
    "level_at",
    "rl_backward",
    "rl_optimizer",
    "rl_residual",
]

RL_STEPS = 8000
"""``fit_rl``'s default number of updates for the gradient optimisers (Adam's recipe)."""
RL_GN_STEPS = 100
"""``fit_rl``'s default cap on Gauss-Newton steps (``RL_TOL`` usually stops it sooner)."""
RL_LR = 3e-3
"""``fit_rl``'s default initial learning rate (Adam's)."""
RL_OPTIMIZER = "gn"
"""``fit_rl``'s default optimiser (``vrirl.fit.loop.OPTIMIZERS``) up to ``RL_GN_GAMMA``."""
RL_GN_GAMMA = 0.95
"""The largest discount at which ``fit_rl`` chooses Gauss-Newton by itself: the range its
defaults were measured on (13 object grids, gamma 0.8-0.95, ``benchmarks/rl_defaults.py``).
Above it Gauss-Newton's policy-iteration steps can cycle: on a 2-D grid of 20^2 it stayed at
58% Q error for 100 steps at gamma 0.97 and 79% at 0.99, where Adam reached 0.09%; so the
default there is Adam (``optimizer="gn"`` still runs it)."""
RL_LRS: dict[str, float] = {"adam": RL_LR, "sgd": RL_LR, "lbfgs": 1.0, "gn": 0.5}
"""``fit_rl``'s default initial learning rate per optimiser (for ``gn``, the fraction of
the f-space Newton step its rows are asked to take)."""
RL_TOL = 1e-2
"""``fit_rl``'s default convergence test for ``gn``: stop at the hard max once the
f-space Newton step's root mean square is under this fraction of ``mean |f|``."""


def rl_optimizer(
    optimizer: str | None, *, sharded: bool, gamma: float, residual: float = 0.0
) -> str:
    """The optimiser ``fit_rl`` runs: ``optimizer`` where given, else ``RL_OPTIMIZER``
    (``"gn"``) where gn runs (one process, no ``chunk_rows``, ``residual=0``) and was
    measured (``gamma <= RL_GN_GAMMA``), else ``"adam"``. ``sharded``: the fit runs on a
    shard (several ranks or ``chunk_rows``). The CLI asks this too, so its progress bar
    and report name the optimiser that ran."""
    if optimizer is not None:
        return optimizer
    gn_runs = not sharded and residual == 0.0 and gamma <= RL_GN_GAMMA
    return RL_OPTIMIZER if gn_runs else "adam"


Schedule = Callable[[float], "float | None"]


def k_schedule(
    k: float | str | Sequence[float] | Callable[[float], float] | None,
) -> Callable[[float], float | None]:
    """A generalized-softmax level as a function of training progress ``t`` in [0, 1].

    ``k`` may be a number (constant), ``"anneal"`` (geometric from 10 to 1000, then the
    hard max for the last 10%; also None, the gradient fits' default), a pair
    ``(k0, k1)`` (geometric from k0 to k1), or a callable ``t -> k``. A returned ``None``
    or ``inf`` means the hard max.
    """
    if k is None:
        k = "anneal"
    if callable(k):
        return k
    if isinstance(k, str):
        if k != "anneal":
            raise ValueError(f"k: expected a number, 'anneal', (k0, k1) or a callable, got {k!r}")
        return lambda t: None if t >= 0.9 else 10.0 * 100.0 ** (t / 0.9)
    expected = f"k: expected a number, 'anneal', (k0, k1) or a callable, got {k!r}"
    if isinstance(k, bool):
        raise ValueError(expected)
    if not isinstance(k, Sequence) and getattr(k, "ndim", 0) == 0:
        # A number of any kind: int, float, numpy scalar, 0-d tensor.
        try:
            level = float(k)
        except (TypeError, ValueError):
            raise ValueError(expected) from None
        if not level > 0:
            raise ValueError(f"k: expected a positive level, got {k!r}")
        return lambda t: None if math.isinf(level) else level
    try:
        k0, k1 = (float(x) for x in k)
    except (TypeError, ValueError):
        raise ValueError(expected) from None
    if not (k0 > 0 and k1 > 0 and math.isfinite(k0) and math.isfinite(k1)):
        raise ValueError(f"k: expected positive finite levels, got {k!r}")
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
    return neumann_series(e, succ, probs, model.gamma, terms, terminal=mdp.terminal)


def require_max_backup(model: VRModel, fit: str) -> None:
    """``ValueError`` naming ``backup`` where ``model`` reads r (eq. 8) through another
    backup than the hard max: Algorithm 1 fits eq. 8 under the smooth max annealed to the
    hard one, so such a model's ``reward()`` would not return the rewards it was fit to."""
    if not isinstance(model.backup, Max):
        raise ValueError(
            f"backup: {fit} fits eq. 8 under the hard max (Algorithm 1 anneals a smooth "
            f"max to it), but this model reads r through {model.backup!r}, so its reward() "
            "would not return the fitted rewards; build the model with backup='max'"
        )


def rl_residual(
    model: VRModel, rewards: torch.Tensor, level: float | None, through_backup: bool = False
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Eq. 8's residual at the current parameters: ``(f [N], q [S, A], v [S], e [S])``.

    ``q`` by eq. 6, ``v = backup(q)`` (the hard max for ``level=None``, else
    ``GeneralizedSoftmax(level)``), ``e = r - R = f - gamma (1 - T) v - R`` on the S
    modelled states. Under grad mode ``f`` and ``e`` carry autograd; ``q`` and ``v`` only
    with ``through_backup`` (without it the backward pass is the network's alone, about
    half the cost of one through eq. 6's gather and the backup).
    """
    mdp = model.mdp
    f_all = model.f()
    with torch.set_grad_enabled(torch.is_grad_enabled() and through_backup):
        q = expect(f_all, mdp.successors, mdp.probs)  # eq. 6
        v = at_level(level)(q, dim=-1)
    e = reward_from_f(f_all[: mdp.n_states], v, model.gamma, mdp.terminal) - rewards  # eq. 8
    return f_all, q, v, e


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

    The loss is ``mean_s (r(s) - R(s))^2`` with ``r = f - gamma (1 - T) backup(Q)`` (eq. 8;
    Q from eq. 6; ``backup`` the hard max for ``level=None``, else
    ``GeneralizedSoftmax(level)``; ``T`` the terminal mask, 0 without one).
    With ``e = r - R`` detached, the pushed gradient is
    ``(2/S) [J_f^T delta - residual gamma J_v^T delta]`` where ``delta`` is ``e`` itself
    (``precondition`` of 0 or 1) or its truncated Neumann series ``sum_j (gamma (1 - T)
    P)^j e``, and ``v = (1 - T) backup(Q)``.
    ``residual=1, precondition=0`` is exactly the gradient of the least-squares loss.

    Args:
        model: a tabular ``VRModel``; gradients accumulate into its parameters.
        rewards: observed ``R(s)`` float ``[S]`` on the model's device.
        level, residual, precondition: as in ``fit_rl``.
    """
    mdp, gamma, n = model.mdp, model.gamma, model.mdp.n_states
    precondition = neumann_terms(gamma, precondition)
    # Without the residual term no gradient flows through the backup (the same gradient).
    f_all, q, v, e = rl_residual(model, rewards, level, through_backup=residual != 0.0)
    f_s = f_all[:n]
    v = continuation(v, mdp.terminal)  # what r reads of V; no gradient where the episode ends
    loss = e.square().mean()
    # The direction is a constant of the surrogate: were the gradient to flow through e as
    # well, the plain mode would minimise mean(e^2) + mean(R e) and settle at r = R / 2.
    e_const = e.detach()
    with torch.no_grad():
        delta = _neumann(model, q, e_const, precondition) if precondition > 1 else e_const
    # A surrogate whose gradient is (2/n) [J_f^T delta - phi gamma J_v^T delta].
    surrogate = (f_s * delta).sum()
    if residual != 0.0:
        surrogate = surrogate - residual * gamma * (v * delta).sum()
    (surrogate * (2.0 / n)).backward()
    return loss.detach(), (float(delta.mean()) if precondition > 1 else None)


def level_at(schedule: Schedule, step: int, steps: int) -> float | None:
    """The generalized-softmax level of update ``step`` (1-based) of ``steps``: the
    schedule at progress ``(step - 1) / (steps - 1)``; None for the hard max."""
    level = schedule(max(step - 1, 0) / max(steps - 1, 1))
    return None if level is None or math.isinf(level) else float(level)


class RLObjective:
    """Algorithm 1's step for the loop: ``rl_backward`` (or its sharded twin) at the
    schedule's level, handing back the exact Newton shift of f's output bias; or, with
    ``gauss_newton``, the f-space Newton step as ``least_squares()`` (the optimiser fits
    f's rows to it, the output bias included) and the convergence test ``tol``."""

    def __init__(
        self,
        model: VRModel,
        rewards: torch.Tensor,
        schedule: Schedule,
        steps: int,
        residual: float,
        precondition: int,
        shard: TabularShard | None = None,
        chunk_rows: int | None = None,
        gauss_newton: bool = False,
        tol: float | None = None,
    ) -> None:
        self.model, self.rewards, self.schedule, self.steps = model, rewards, schedule, steps
        self.residual, self.precondition = residual, precondition
        self.gauss_newton, self.tol = gauss_newton, tol
        # The softmax level follows its schedule, so one step's loss is not the next's.
        levels = {level_at(schedule, step, steps) for step in range(1, steps + 1)}
        self.varies_with_step = len(levels) > 1
        self._delta: torch.Tensor | None = None
        self.sharded = None
        if shard is not None:
            self.sharded = ShardedObjective(model, shard, chunk_rows)
            if precondition > 1 and not gauss_newton:
                # Each Neumann term gathers the state vector: the split is gathered (and a
                # non-contiguous one refused on every rank) before the first step.
                self.sharded.state_counts()
            broadcast_module(model)

    def start(self) -> None:
        return None  # RL's first row is after its first update

    def backward(self, step: int) -> Update:
        level = level_at(self.schedule, step, self.steps)
        if self.gauss_newton:
            return self._newton_step(level)
        args = (self.rewards, level, self.residual, self.precondition)
        if self.sharded is None:
            loss, shift = rl_backward(self.model, *args)
        else:
            loss, shift = self.sharded.rl_backward(*args)
        # residual 1 without preconditioning is exactly the loss's gradient (L-BFGS's case).
        value = loss if self.residual == 1.0 and self.precondition <= 1 else None
        return Update(
            loss, {"k": math.inf if level is None else float(level)}, shift=shift, value=value
        )

    def _newton_step(self, level: float | None) -> Update:
        """The f-space Newton step ``delta`` of the residual (no ``.grad``) and the row."""
        with torch.no_grad():
            f_all, q, _, e = rl_residual(self.model, self.rewards, level)
            p = self.precondition
            self._delta = _neumann(self.model, q, e, p) if p > 1 else e
            # delta estimates f's error (f - delta solves eq. 8 under the greedy policy):
            # its size relative to f's is what the convergence test reads.
            rms = float(self._delta.square().mean().sqrt())
            scale = float(f_all[: e.numel()].abs().mean())
            # A zero step is converged even where f is zero (the zero reward's solution).
            size = 0.0 if rms == 0.0 else rms / scale if scale > 0.0 else math.inf
        stop = self.tol is not None and level is None and size <= self.tol
        row = {"k": math.inf if level is None else float(level), "newton_step": size}
        return Update(e.square().mean(), row, stop=stop)

    def least_squares(self) -> LeastSquares:
        """The last step's surrogate: f on the modelled states should fall by ``delta``."""
        assert self._delta is not None
        x = self.model.mdp.features[: self.model.mdp.n_states]
        return LeastSquares(module_outputs(self.model.f_net, x), self._delta)

    def holdout_loss(self) -> None:
        return None


def fit_rl(
    model: VRModel,
    rewards: Any,
    *,
    k: float | str | Sequence[float] | Callable[[float], float] | None = None,
    steps: int | None = None,
    lr: float | None = None,
    optimizer: str | None = None,
    warmup: int = 0,
    residual: float = 0.0,
    precondition: int | str = "auto",
    tol: float | None = None,
    eval_fn: Callable[[VRModel], dict[str, Any]] | None = None,
    eval_every: int = 100,
    seed: int = 0,
    callback: Callable[[dict[str, Any]], None] | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    checkpoint_every: int | None = None,
    resume: bool = False,
    chunk_rows: int | None = None,
    shard: TabularShard | None = None,
) -> FitResult:
    """Fit f to observed rewards (Algorithm 1): minimise ``mean_s (R(s) - r(s))^2``.

    During the fit ``r = f - gamma GeneralizedSoftmax(k)(Q)`` (eq. 8 with a
    differentiable backup, Q from eq. 6), k annealed to the hard max; the model's own
    backup must be that max (``ValueError`` naming ``backup`` otherwise), so that its
    ``reward()`` reads r as the fit did.

    The plain gradient of this loss is badly conditioned: a constant error c in f moves
    r by only ``(1 - gamma) c``, and smooth errors barely more, so Adam leaves a large
    state-dependent offset in Q. Writing ``e = r - R`` and ``J = df/dtheta``, the loss
    gradient is ``J^T (I - gamma P_pi)^T e``; this fit instead follows the f-space Newton
    direction ``J^T (I - gamma P_pi)^-1 e`` (``precondition`` Neumann terms) with the
    backup's own gradient weighted by ``residual``; along the one direction Adam handles
    worst, a constant in f, it takes the Newton step ``-mean(delta)`` exactly, on f's
    output bias, after each update. ``residual=1, precondition=0`` is the seed's plain
    gradient, the exact gradient of the least-squares loss (no bias step).

    The default optimiser, Gauss-Newton (``"gn"``), uses that structure fully: the f-space
    Newton step ``delta = (I - gamma P_pi)^-1 e`` at the hard max is policy iteration's
    (``f - delta`` solves eq. 8 under the greedy policy), so each step fits f's rows to
    ``f - lr delta`` by one Levenberg-Marquardt solve of the network's Gauss-Newton
    system (``vrirl.fit.gauss_newton``; the output bias is one of its directions, so no
    separate bias step), and stops once ``rms(delta) <= tol mean |f|``: the training
    residual's own estimate of f's error, never the true Q. Half the Newton step
    (``lr`` 0.5) is taken because a full one, through an approximate f, can switch the
    greedy policy back and forth.

    What the default optimises: both directions vanish where the residual does, so when
    f can match R exactly (a rich enough network, as on the object grids) they reach the
    same least-squares solution, r = R. When it cannot, the Newton-like direction's fixed
    point ``J^T (I - gamma P_pi)^-1 e = 0`` is *not* the least-squares minimum
    ``J^T (I - gamma P_pi)^T e = 0``: it is a projection of R in another metric, with a
    larger squared error (a random 40-state MDP, linear f on 3 random features, normal R:
    mean squared error 0.755 by default against 0.693 by the plain gradient). For the
    least-squares fit of a model that cannot match R, pass ``residual=1, precondition=0``.

    Rewards far from the scale the defaults were chosen at (an RMS more than about 11
    times from 0.25) are fitted in units of a power of two that brings them there and
    f's output layer is scaled back (``vrirl.fit.reward_scale``): the same fit, exactly,
    with its rows (``loss``, ``k``) and ``eval_fn`` in the rewards' own units. The model
    starts from its own f in those units: for rewards far below a fresh network's output
    (about 0.1), build it with ``out_scale=0``, or float32 cannot hold the small f next
    to the large one it starts from.

    Args:
        model: updated in place from its current parameters (full-batch over all S).
        rewards: observed ``R(s)`` ``[S]`` (with a ``shard`` of a bigger MDP, also just the
            own states' ``[S_own]``).
        k: generalized-softmax level: a number, ``"anneal"`` (10 to 1000, then the hard
            max for the last 10% of steps), ``(k0, k1)``, or a callable of progress ``t``
            in [0, 1] (see ``k_schedule``); None (default): the hard max for ``gn``,
            ``"anneal"`` for the gradient optimisers. Levels given are in the rewards'
            units; where the rewards are fitted in other units, ``"anneal"``'s are in
            those (chosen at the reference scale, like the other defaults).
        steps: updates; None (default): at most ``RL_GN_STEPS`` = 100 for ``gn``, else
            ``RL_STEPS`` = 8000 (the rate cosine-decayed to 1/100; ``gn``'s is constant).
        lr: initial learning rate; None (default) takes the optimiser's own (``RL_LRS``:
            0.5 of the Newton step for ``gn``, ``RL_LR`` = 3e-3 for Adam, 1 for
            L-BFGS). Adam's defaults were chosen
            on 13 object grids no test or README example uses (dims 2-5, slip 0-0.2,
            gamma 0.8-0.95; ``benchmarks/rl_defaults.py``): at lr 1e-2 the
            Newton-like direction overshoots on some (Q error up to 20%), and fewer
            steps leave the hard-max phase unconverged.
        optimizer: None (default): ``"gn"`` where it runs (one process, no
            ``chunk_rows``, ``residual=0``) and the discount is at most
            ``RL_GN_GAMMA`` = 0.95, else ``"adam"``; ``"sgd"``; ``"lbfgs"`` only
            with ``residual=1, precondition=0``, the one setting whose direction is a
            loss's gradient. ``"kfac"`` is refused: preconditioning the f-space direction
            by its Kronecker-factored Gauss-Newton matrix ``J_f^T J_f`` (with the exact
            shift of f's constant) stalled at 30-60% Q error on a 64-state grid where
            Adam reaches 1%; ``"gn"`` solves with the exact ``J_f^T J_f`` instead.
        warmup: steps of linear warm-up of the rate (default 0).
        residual: weight ``phi`` in [0, 1] of the gradient through the backup (Baird's
            residual algorithm; default 0).
        precondition: Neumann terms of ``(I - gamma P_pi)^-1``: ``"auto"`` (default) takes
            enough for the series' tail ``gamma^terms`` to fall under 1%
            (``neumann_terms``: 44 at gamma 0.9, 90 at 0.95); 0 or 1 is no
            preconditioning. Each term is one sparse gather over the S x K successors
            of the policy: no network evaluation.
        tol: ``gn``'s convergence test (None: ``RL_TOL`` = 0.01): it stops, at the hard
            max, once ``rms(delta) <= tol mean |f|`` (the rows' ``newton_step``).
        eval_every, seed, callback: as in ``fit_irl``.
        checkpoint, checkpoint_every, resume, chunk_rows, shard: as in ``fit_irl``; under
            several ranks each Neumann term also all-gathers the S-vector.

    Returns:
        ``FitResult`` whose history rows carry ``loss`` (the least-squares loss) and ``k``
        (with ``gn`` also ``newton_step``, ``rms(delta) / mean |f|``).
    """
    require_vr_model(model, "fit_rl")
    if not model.is_tabular:
        raise ValueError(
            "model: fit_rl needs a tabular model (observed rewards R(s) per enumerated "
            "state); this model is continuous"
        )
    require_max_backup(model, "fit_rl")
    chunk_rows = positive_int(chunk_rows, "chunk_rows", allow_none=True)
    shard = resolve_shard(model, shard, chunk_rows)
    recipe = _recipe(model, shard, k=k, steps=steps, lr=lr, optimizer=optimizer, warmup=warmup,
                     residual=residual, precondition=precondition, tol=tol,
                     eval_every=eval_every)  # fmt: skip
    cfg = recipe.cfg
    every = positive_int(checkpoint_every, "checkpoint_every", allow_none=True)
    r_obs = _observed_rewards(model, rewards, shard)
    # Rewards far from the scale the defaults were chosen at are fitted in units that
    # bring them there, exactly (vrirl.fit.reward_scale).
    n_total = model.mdp.n_states if shard is None else shard.n_states
    scale = RewardScale(r_obs, n_total, sharded=shard is not None)
    # Full-batch and deterministic: the seed is recorded (and checked), and the caller's
    # global RNG is left alone (it was reseeded here, though nothing drew from it).
    seed = seed_number(seed)
    # "anneal"'s levels were chosen at the reference scale: they stay in the fit's units.
    anneal = isinstance(recipe.k, str)
    objective = RLObjective(
        model, scale.rewards(r_obs), scale.schedule(recipe.schedule, defaults=anneal), cfg.steps,
        recipe.residual, recipe.precondition, shard, chunk_rows,
        gauss_newton=recipe.gauss_newton, tol=recipe.tol,
    )  # fmt: skip
    saver = None
    if checkpoint_agreed(checkpoint, every, resume, shard, model.device):
        k_saved = _k_config(recipe.k)
        if anneal and scale.changed:  # its levels are in the fit's units (before: scaled)
            k_saved = f"{k_saved} in the fit's units"
        settings = {"k": k_saved, "residual": float(recipe.residual)}
        settings |= {"precondition": int(recipe.precondition), "tol": recipe.tol}
        settings["seed"] = int(seed)
        settings["reward_scale"] = scale.sigma  # its checkpoints hold f in the fit's units
        config = _checkpoint_config(cfg, model, shard, r_obs, **settings)
        saver = Checkpoint(checkpoint, "fit_rl", config, every or cfg.eval_every, resume)
    with scale.fitting(model):
        result = train(
            model,
            objective,
            cfg,
            eval_fn=scale.eval_fn(eval_fn),
            callback=scale.callback(callback),
            checkpoint=saver,
        )
    return scale.result(result)


@dataclass(frozen=True)
class _Recipe:
    """``fit_rl``'s settings, checked and with its defaults filled in."""

    cfg: LoopConfig
    k: Any
    schedule: Schedule
    residual: float
    precondition: int
    tol: float | None
    gauss_newton: bool


def _recipe(
    model: VRModel,
    shard: TabularShard | None,
    *,
    k: Any,
    steps: int | None,
    lr: float | None,
    optimizer: str | None,
    warmup: int,
    residual: float,
    precondition: int | str,
    tol: float | None,
    eval_every: int,
) -> _Recipe:
    """``fit_rl``'s arguments checked against each other, with the optimiser's defaults
    (``RL_OPTIMIZER``, ``RL_LRS``, ``RL_STEPS`` / ``RL_GN_STEPS``, ``RL_TOL``) filled in."""
    optimizer = rl_optimizer(
        optimizer, sharded=shard is not None, gamma=model.gamma, residual=residual
    )
    optimizer = choice(optimizer, "optimizer", tuple(RL_LRS))
    gauss_newton = optimizer == "gn"
    if steps is None:
        steps = RL_GN_STEPS if gauss_newton else RL_STEPS
    steps = positive_int(steps, "steps")
    if k is None:  # Gauss-Newton's Newton step is policy iteration's: the hard max
        k = math.inf if gauss_newton else "anneal"
    if tol is None and gauss_newton:
        tol = RL_TOL
    elif tol is not None and not gauss_newton:
        raise ValueError("tol: the convergence test is gn's (optimizer='gn')")
    if tol is not None:
        tol = positive_float(tol, "tol", "convergence test")
    eval_every = positive_int(eval_every, "eval_every")
    lr = positive_float(RL_LRS[optimizer] if lr is None else lr, "lr", "learning rate")
    warmup = nonnegative_int(warmup, "warmup")
    if not (0.0 <= residual <= 1.0):
        raise ValueError(f"residual: expected a weight in [0, 1], got {residual!r}")
    # Gauss-Newton's step and its convergence test are the series itself: it takes the
    # series whole, where a gradient fit's direction keeps neumann_terms' cap.
    precondition = neumann_terms(model.gamma, precondition, most=None if gauss_newton else 1000)
    if optimizer == "lbfgs" and (residual != 1.0 or precondition > 1):
        raise ValueError(
            "optimizer: lbfgs needs the least-squares gradient (residual=1, precondition=0); "
            "fit_rl's default direction is no loss's gradient"
        )
    if gauss_newton and residual != 0.0:
        raise ValueError("residual: gn fits f to the f-space Newton step; it needs residual=0")
    schedule = k_schedule(k)
    if gauss_newton and shard is not None:
        raise ValueError(
            "optimizer: gn runs in one process on the whole MDP, without chunk_rows (use adam)"
        )
    cfg = LoopConfig(
        steps=steps,
        lr=lr,
        optimizer=optimizer,
        floor=None if gauss_newton else 0.01,  # gn's rate is a fraction of Newton's step
        warmup=warmup,
        eval_every=eval_every,
        first_step_row=True,
    )
    return _Recipe(cfg, k, schedule, residual, precondition, tol, gauss_newton)


def _observed_rewards(model: VRModel, rewards: Any, shard: TabularShard | None) -> torch.Tensor:
    """The observed rewards ``R(s)`` as float32 ``[S]`` on the model's device, checked;
    under a shard, this rank's own ``[S_own]``: the global vector's part, or, with a shard
    of a bigger MDP (``local_rows`` set), the part itself.

    Under a shard the refusal is agreed before any collective (``refuse_together``): the
    checks read this rank's part, and a rank refusing alone left the others waiting in
    ``RewardScale``'s all-reduce.
    """
    mdp = model.mdp
    r_obs = as_tensor(rewards, torch.float32, "rewards").to(model.device).reshape(-1)
    if shard is None:
        if r_obs.numel() != mdp.n_states:
            raise ValueError(f"rewards: expected S={mdp.n_states} values, got {r_obs.numel()}")
        return require_finite(r_obs, "rewards")
    error = None
    # Only a part of a bigger MDP knows its own states' rewards alone; a split of the
    # model's whole MDP given S_own values took the same first S_own on every rank.
    part = shard.local_rows is not None
    if r_obs.numel() == shard.n_states:
        r_obs = r_obs[shard.global_states[0] : shard.global_states[1]]
    elif not (part and r_obs.numel() == shard.n_own):
        own = f", or this rank's S_own={shard.n_own}" if part else ""
        error = ValueError(f"rewards: expected S={shard.n_states} values{own}, got {r_obs.numel()}")
    if error is None:
        try:
            require_finite(r_obs, "rewards")
        except ValueError as exc:
            error = exc
    refuse_together(error, "rewards", model.device)
    return r_obs


def _checkpoint_config(
    cfg: LoopConfig,
    model: VRModel,
    shard: TabularShard | None,
    r_obs: torch.Tensor,
    *,
    k: Any,
    residual: float,
    precondition: int,
    tol: float | None,
    seed: int,
    reward_scale: float = 1.0,
) -> dict[str, Any]:
    """Everything a ``fit_rl`` result depends on: a resume checks it against the file
    (``reward_scale``, the fit's units, only where it is not 1: the files of fits in the
    rewards' own units stay as they were)."""
    offset = 0 if shard is None else shard.global_states[0]
    return {
        **({} if reward_scale == 1.0 else {"reward_scale": reward_scale}),
        "k": k,
        "steps": cfg.steps,
        "lr": cfg.lr,
        **({} if cfg.optimizer == "adam" else {"optimizer": cfg.optimizer}),
        **({"warmup": cfg.warmup} if cfg.warmup else {}),
        "residual": residual,
        "precondition": precondition,
        **({} if tol is None else {"tol": tol}),
        "eval_every": cfg.eval_every,
        "seed": seed,
        "model": model.config(),
        "mdp": mdp_fingerprint(model.mdp, shard),
        "rewards": vector_fingerprint(r_obs, offset, reduce=shard is not None),
    }


def _k_config(k: Any) -> Any:
    """A saved form of fit_rl's ``k`` (a callable by its name: it cannot be compared)."""
    if callable(k):
        return f"callable {getattr(k, '__qualname__', type(k).__name__)}"
    if isinstance(k, str | int | float):
        return k
    return [float(x) for x in k]
