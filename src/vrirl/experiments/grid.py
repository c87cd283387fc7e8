"""The seed paper's simulated experiment on the object grid: IRL (Algorithm 2) from
Boltzmann demonstrations, or RL (Algorithm 1) from the true rewards."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

from vrirl.backups import Max
from vrirl.demos import DemoPairs, as_pairs, holdout_mask, split_holdout
from vrirl.envs.grid import ObjectGrid
from vrirl.equations import boltzmann_log_prob
from vrirl.estimate import FALLBACKS, TabularEstimate, estimate_tabular, transition_triples
from vrirl.experiments.config import (
    GridProblem,
    Intentions,
    Network,
    Run,
    SoftmaxLevel,
    Training,
    fraction,
    option,
    prior_mass,
)
from vrirl.fit import IRL_OUT_SCALE, fit_irl, fit_rl
from vrirl.mdp import TabularMDP
from vrirl.memory import MemoryPlan, plan_grid_experiment
from vrirl.metrics import (
    epic,
    expected_value_difference,
    mean_total_variation,
    nll_per_step,
    pearson,
    policy_agreement,
    q_error,
    spearman,
    total_variation,
)
from vrirl.result import FitResult
from vrirl.solvers import soft_value_iteration, value_iteration
from vrirl.vr import VRModel

__all__ = [
    "MODE_ONLY",
    "GridConfig",
    "GridRun",
    "fit_grid_irl",
    "grid_model",
    "is_mixture",
    "learn_grid_model",
    "plan_grid",
    "run_grid",
]

MODE_ONLY: dict[str, tuple[str, ...]] = {
    "irl": (
        *("trajectories", "length", "beta", "batch_size", "holdout"),
        *("intentions", "fit_intentions", "max_intentions", "intention_split"),
        *(
            "em_iterations",
            "em_restarts",
            "em_steps",
            "learn_model",
            "model_fallback",
            "model_alpha",
        ),
    ),
    "rl": ("k",),
}
"""The ``GridConfig`` fields that one mode alone reads (the demonstrations, their b, the
IRL fit's batches and hold-out, several intentions, a learned model; the RL fit's softmax
level); the other mode ignores them (``--mode rl`` saves its policy at the default b)."""


@dataclass
class GridConfig(Run, Intentions, Training, Network, SoftmaxLevel, GridProblem):
    """Configuration of one grid run (the defaults are the paper's IRL experiment).

    The grid and its demonstrations (``GridProblem``), the VR function (``Network``), the
    fit (``Training``; ``k`` from ``SoftmaxLevel`` for RL), several intentions
    (``Intentions``; ``vrirl.experiments.mixture``) and the seed and device (``Run``),
    with these fields of its own; ``vrirl grid`` offers each field as a flag.
    """

    mode: str = field(
        default="irl",
        metadata=option(
            "irl: Algorithm 2 from demonstrations; rl: Algorithm 1 from the true rewards",
            choices=("irl", "rl"),
        ),
    )
    slip: float = field(
        default=0.0, metadata=option("probability of staying put instead of moving", parse=fraction)
    )
    learn_model: bool = field(
        default=False,
        metadata=option(
            "IRL on a transition model estimated from the demonstrations, beside the "
            "known-model fit it is compared with"
        ),
    )
    model_fallback: str = field(
        default="offsets",
        metadata=option(
            "the learned model's prior for unseen (s, a): the action's pooled moves, or stay",
            choices=FALLBACKS,
        ),
    )
    model_alpha: float | str = field(
        default="auto",
        metadata=option(
            "the learned model's prior mass per (s, a), or 'auto' (leave-one-out)",
            parse=prior_mass,
        ),
    )
    extra: dict[str, Any] = field(default_factory=dict)
    """Further keyword arguments for the fit (not a flag)."""


@dataclass
class GridRun:
    """What ``run_grid`` produced: metrics (JSON-ready), arrays, the model and the fit."""

    metrics: dict[str, Any]
    arrays: dict[str, torch.Tensor]
    model: VRModel
    result: FitResult
    grid: ObjectGrid


def is_mixture(cfg: GridConfig) -> bool:
    """True when ``cfg`` asks for several intentions (generated or fitted): the run is
    ``vrirl.experiments.mixture``'s, not ``run_grid``'s."""
    return cfg.intentions > 1 or cfg.fit_intentions is not None


_CHECKPOINT_KEYS = ("checkpoint", "checkpoint_every", "resume")


def grid_model(mdp: TabularMDP, cfg: GridConfig) -> VRModel:
    """A fresh VR model of ``cfg``'s network on ``mdp`` (the known or a learned model);
    for IRL its output layer starts at ``IRL_OUT_SCALE`` (f nearly flat)."""
    return VRModel(
        mdp,
        hidden=cfg.hidden,
        activation=cfg.activation,
        device=cfg.device,
        seed=cfg.seed,
        out_scale=IRL_OUT_SCALE if cfg.mode == "irl" else 1.0,
    )


def fit_grid_irl(
    model: VRModel, states: Any, actions: Any, cfg: GridConfig, **more: Any
) -> FitResult:
    """The IRL fit of ``run_grid`` (Algorithm 2, ``fit_irl``) with ``cfg``'s settings;
    ``states, actions``: as ``fit_irl`` takes them (trajectories, or ``DemoPairs`` and
    None); ``more``: further keywords of ``fit_irl`` (evaluation, callback, checkpoints)."""
    opts = cfg.given()
    return fit_irl(
        model,
        states,
        actions,
        beta=cfg.beta,
        batch_size=cfg.batch_size,
        holdout=cfg.holdout,
        eval_every=cfg.eval_every,
        seed=cfg.seed,
        **{**opts, **more},
    )


def learn_grid_model(
    grid: ObjectGrid, states: torch.Tensor, actions: torch.Tensor, cfg: GridConfig
) -> tuple[TabularEstimate, dict[str, Any]]:
    """P estimated from the demonstrations' transitions (``vrirl.estimate``) and how far
    it is from the grid's own: total variation per (s, a), averaged over every (s, a) and
    over the demonstrated visits.

    The trajectories ``[n, L+1]`` that the fit holds out for early stopping (``cfg.holdout``,
    the fit's own draw: ``vrirl.demos.holdout_mask`` over trajectories, ``cfg.seed``) judge
    a fit on this model, so P is estimated from the others alone."""
    t0 = time.perf_counter()
    mdp = grid.mdp
    held = holdout_mask(torch.arange(states.shape[0]), cfg.holdout, cfg.seed)
    if held is not None:
        states, actions = states[~held], actions[~held]
    triples = transition_triples(states, actions, mdp.n_states, mdp.n_actions)
    estimate = estimate_tabular(
        triples,
        mdp.n_actions,
        mdp.features,
        mdp.gamma,
        alpha=cfg.model_alpha,
        fallback=cfg.model_fallback,
        coords=grid.coords,
    )
    seconds = time.perf_counter() - t0
    tv = total_variation(estimate.mdp, mdp)
    visits = estimate.visits
    return estimate, {
        "fallback": cfg.model_fallback,
        "alpha": estimate.alpha,
        "n_successors": estimate.mdp.n_successors,
        "transitions": int(triples[0].numel()),
        "held_out_trajectories": 0 if held is None else int(held.sum()),
        "seen_fraction": float((visits > 0).double().mean()),
        "tv_mean": mean_total_variation(tv),
        "tv_weighted": mean_total_variation(tv, visits),
        # A mean over no pair is none: 0 would read as a perfect estimate.
        "tv_unseen": float(tv[visits == 0].mean()) if bool((visits == 0).any()) else None,
        "estimate_seconds": seconds,
        "tv": tv,
        "visits": visits,
    }


def plan_grid(cfg: GridConfig, world_size: int = 1, chunk_rows: int | None = None) -> MemoryPlan:
    """The per-process memory plan of ``run_grid(cfg)`` on ``world_size`` ranks."""
    return plan_grid_experiment(
        cfg.dims,
        cfg.size,
        cfg.n_objects,
        cfg.slip,
        cfg.hidden,
        trajectories=cfg.trajectories,
        length=cfg.length,
        mode=cfg.mode,
        world_size=world_size,
        chunk_rows=chunk_rows,
        batch_size=cfg.batch_size,
        learn_model=cfg.learn_model,
    )


def run_grid(
    cfg: GridConfig,
    callback: Callable[[dict[str, Any]], None] | None = None,
    on_stage: Callable[[str], None] | None = None,
) -> GridRun:
    """Build the grid, fit the VR function, and measure the recovered quantities."""
    if cfg.learn_model and cfg.mode != "irl":
        raise ValueError("--learn-model: a learned transition model is for IRL (--mode irl)")
    if cfg.mode not in ("irl", "rl"):
        raise ValueError(f"mode: expected 'irl' or 'rl', got {cfg.mode!r}")
    t_start = time.perf_counter()
    stage = on_stage or (lambda _name: None)
    stage("building grid")
    grid = ObjectGrid(cfg.dims, cfg.size, cfg.n_objects, cfg.slip, cfg.decay, cfg.gamma, cfg.seed)
    model = grid_model(grid.mdp, cfg)
    pairs, learned = None, {}
    if cfg.mode == "irl":
        model, result, pairs, learned = _fit_irl(grid, model, cfg, callback, stage)
    else:
        result = _fit_rl(grid, model, cfg, callback, stage)
    stage("measuring")
    metrics, arrays = _measure(grid, cfg, model, result, pairs)
    metrics["total_seconds"] = time.perf_counter() - t_start
    if learned:
        learned["pearson_gap"] = learned["pearson_known_model"] - metrics["pearson"]
        arrays["model_tv"] = learned.pop("tv")
        arrays["model_visits"] = learned.pop("visits")
        metrics["learned_model"] = learned
    return GridRun(metrics, arrays, model, result, grid)


def _fit_irl(
    grid: ObjectGrid,
    model: VRModel,
    cfg: GridConfig,
    callback: Callable[[dict[str, Any]], None] | None,
    stage: Callable[[str], None],
) -> tuple[VRModel, FitResult, DemoPairs, dict[str, Any]]:
    """``run_grid``'s IRL: the demonstrations, and ``model`` fit to them (with
    ``learn_model``, a model on the learned transition model instead, beside the same fit
    on the known one) -> ``(fitted model, result, pairs, learned-model metrics or {})``."""
    stage("sampling demonstrations")
    states, actions = grid.sample_demos(cfg.trajectories, cfg.length, cfg.beta, seed=cfg.seed)
    # The trajectories' pairs once (2 * 10^6 on the paper's grid): the fits and the scores
    # all read them.
    pairs = as_pairs(states, actions, grid.mdp.n_states, grid.mdp.n_actions)
    dev_true_r = grid.reward.to(model.device)

    def eval_fn(m: VRModel) -> dict[str, Any]:
        return {"pearson": pearson(m.reward(), dev_true_r)}

    learned: dict[str, Any] = {}
    if cfg.learn_model:
        # The reference: the same fit on the known model (no checkpoint of its own).
        stage("fitting (IRL) on the known model")
        known = grid_model(grid.mdp, cfg)
        plain = {k: v for k, v in cfg.extra.items() if k not in _CHECKPOINT_KEYS}
        known_result = fit_grid_irl(known, pairs, None, cfg, eval_fn=eval_fn, **plain)
        stage("estimating the transition model")
        estimate, learned = learn_grid_model(grid, states, actions, cfg)
        learned["pearson_known_model"] = pearson(known.reward(), dev_true_r)
        learned["known_fit_seconds"] = known_result.seconds
        model = grid_model(estimate.mdp, cfg)
    stage("fitting (IRL)")
    result = fit_grid_irl(model, pairs, None, cfg, eval_fn=eval_fn, callback=callback, **cfg.extra)
    return model, result, pairs, learned


def _fit_rl(
    grid: ObjectGrid,
    model: VRModel,
    cfg: GridConfig,
    callback: Callable[[dict[str, Any]], None] | None,
    stage: Callable[[str], None],
) -> FitResult:
    """``run_grid``'s RL: ``model`` fit to the grid's true rewards (Algorithm 1)."""
    q_ref = grid.q.to(model.device)

    def eval_fn(m: VRModel) -> dict[str, Any]:
        return {"q_error": q_error(m.q(), q_ref)}

    kwargs: dict[str, Any] = {**cfg.extra, **cfg.given()}
    if cfg.optimizer == "lbfgs":
        # L-BFGS steps a loss's gradient: fit_rl's least-squares setting, the one it takes.
        kwargs.update(residual=1.0, precondition=0)
    stage("fitting (RL)")
    return fit_rl(
        model,
        rewards=grid.reward,
        k=cfg.k,
        eval_fn=eval_fn,
        eval_every=cfg.eval_every,
        seed=cfg.seed,
        callback=callback,
        **kwargs,
    )


def _measure(
    grid: ObjectGrid,
    cfg: GridConfig,
    model: VRModel,
    result: FitResult,
    pairs: DemoPairs | None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The fitted model's metrics against the grid's truth, and the report's arrays."""
    true_r, true_q = grid.reward, grid.q
    with torch.no_grad():
        q = model.q()
        v = model.backup(q, dim=-1)
        r = model.reward()
        log_policy = boltzmann_log_prob(q, cfg.beta)
        policy = log_policy.exp()
    # The grid's V* is solved once (``grid.v``); on the grid's own model with the hard max,
    # the recovered reward's Q* is the model's Q (eqs. 6-8 hold for every parameter value),
    # so EVD runs no value iteration of its own.
    known_max = not cfg.learn_model and isinstance(model.backup, Max)
    own_q = q.cpu() if known_max else None
    if cfg.learn_model:
        # The model's Q plans on the learned dynamics; the reward's policy is judged on the
        # true ones, by EVD and the agreement alike (one value iteration for both).
        _, own_q = value_iteration(grid.mdp, r.double().cpu())
    metrics: dict[str, Any] = {
        "pearson": pearson(r, true_r),
        "spearman": spearman(r, true_r),
        "evd": expected_value_difference(
            grid.mdp, true_r, r.double().cpu(), v_opt=grid.v, q_recovered=own_q
        ),
        "policy_agreement": policy_agreement(
            q.cpu() if own_q is None else own_q, true_q, grid.mdp.terminal
        ),
    }
    if pairs is not None:
        metrics["epic"] = epic(r.double().cpu(), true_r, grid.mdp)
        true_log_policy = boltzmann_log_prob(true_q, cfg.beta)
        s_, a_ = pairs.states, pairs.actions
        # Every pair: most of them (1 - holdout) are the fit's own.
        metrics["nll"] = nll_per_step(log_policy.cpu(), s_, a_)
        metrics["nll_true"] = nll_per_step(true_log_policy, s_, a_)
        # The trajectories the fit held out (its own draw): never trained on, but their loss
        # chose the step kept, so this is a validation score, not a test one.
        _, held = split_holdout(pairs, cfg.holdout, cfg.seed)
        if held is not None:
            metrics["nll_holdout"] = nll_per_step(log_policy.cpu(), held.states, held.actions)
            metrics["nll_true_holdout"] = nll_per_step(true_log_policy, held.states, held.actions)
    else:
        metrics["q_error"] = q_error(q.cpu(), true_q)
        last_k = result.history[-1].get("k") if result.history else None
        if last_k is not None and last_k != float("inf"):
            _, q_soft = soft_value_iteration(grid.mdp, true_r, k=last_k)
            metrics["q_error_soft"] = q_error(q.cpu(), q_soft)
            metrics["final_k"] = last_k
        else:
            metrics["q_error_soft"] = metrics["q_error"]
            metrics["final_k"] = "max"
    metrics.update(
        {
            "optimizer": result.optimizer,
            "steps": result.steps,
            "best_step": result.best_step,
            "stopped_early": result.stopped_early,
            "fit_seconds": result.seconds,
            "n_states": grid.mdp.n_states,
            "n_actions": grid.mdp.n_actions,
            "device": str(model.device),
            "seed": cfg.seed,
            "config": asdict(cfg),
        }
    )
    arrays = {"r": r, "v": v, "q": q, "policy": policy, "true_r": true_r, "true_q": true_q}
    return metrics, arrays
