"""The seed paper's simulated experiment on the object grid: IRL (Algorithm 2) from
Boltzmann demonstrations, or RL (Algorithm 1) from the true rewards."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

from vrirl.envs.grid import ObjectGrid
from vrirl.equations import boltzmann_log_prob
from vrirl.fit import fit_irl, fit_rl
from vrirl.metrics import (
    expected_value_difference,
    nll_per_step,
    pearson,
    policy_agreement,
    q_error,
    spearman,
)
from vrirl.result import FitResult
from vrirl.solvers import soft_value_iteration
from vrirl.vr import VRModel

__all__ = ["GridConfig", "GridRun", "run_grid"]


@dataclass
class GridConfig:
    """Configuration of one grid run (the defaults are the paper's IRL experiment)."""

    mode: str = "irl"
    """'irl' (Algorithm 2, from demonstrations) or 'rl' (Algorithm 1, from true rewards)."""
    dims: int = 4
    """Grid dimensions."""
    size: int = 10
    """Cells per dimension."""
    n_objects: int = 8
    """Reward-emitting objects."""
    slip: float = 0.0
    """Probability of staying put instead of moving."""
    decay: float = 2.0
    """Emission length scale, in cells."""
    gamma: float = 0.9
    """Discount factor."""
    trajectories: int = 200_000
    """Demonstrated trajectories (IRL)."""
    length: int = 10
    """Steps per trajectory (IRL)."""
    beta: float = 5.0
    """Demonstrator's inverse temperature b (IRL)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the VR function; () is linear."""
    activation: str = "tanh"
    """Hidden nonlinearity."""
    steps: int | None = None
    """Optimiser updates (None: the fit's default)."""
    lr: float | None = None
    """Learning rate (None: the fit's default)."""
    batch_size: int | None = None
    """Pairs per IRL update (None: full batch over counts)."""
    holdout: float = 0.1
    """Fraction of trajectories held out for early stopping (IRL)."""
    k: Any = "anneal"
    """Generalized-softmax level of the RL fit: a number or 'anneal'."""
    eval_every: int = 50
    """Steps between history rows."""
    seed: int = 0
    """Seeds the grid, the demonstrations, the initialisation and the fit."""
    device: str = "auto"
    """'auto', 'cpu' or 'cuda'."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Further keyword arguments for the fit."""


@dataclass
class GridRun:
    """What ``run_grid`` produced: metrics (JSON-ready), arrays, the model and the fit."""

    metrics: dict[str, Any]
    arrays: dict[str, torch.Tensor]
    model: VRModel
    result: FitResult
    grid: ObjectGrid


def run_grid(
    cfg: GridConfig,
    callback: Callable[[dict[str, Any]], None] | None = None,
    on_stage: Callable[[str], None] | None = None,
) -> GridRun:
    """Build the grid, fit the VR function, and measure the recovered quantities."""
    t_start = time.perf_counter()
    stage = on_stage or (lambda _name: None)
    stage("building grid")
    grid = ObjectGrid(cfg.dims, cfg.size, cfg.n_objects, cfg.slip, cfg.decay, cfg.gamma, cfg.seed)
    true_r, true_q = grid.reward, grid.q
    model = VRModel(
        grid.mdp, hidden=cfg.hidden, activation=cfg.activation, device=cfg.device, seed=cfg.seed
    )
    kwargs: dict[str, Any] = dict(cfg.extra)
    if cfg.steps is not None:
        kwargs["steps"] = cfg.steps
    if cfg.lr is not None:
        kwargs["lr"] = cfg.lr
    dev_true_r = true_r.to(model.device)
    if cfg.mode == "irl":
        stage("sampling demonstrations")
        states, actions = grid.sample_demos(cfg.trajectories, cfg.length, cfg.beta, seed=cfg.seed)

        def eval_fn(m: VRModel) -> dict[str, Any]:
            return {"pearson": pearson(m.reward(), dev_true_r)}

        stage("fitting (IRL)")
        result = fit_irl(
            model,
            states,
            actions,
            beta=cfg.beta,
            batch_size=cfg.batch_size,
            holdout=cfg.holdout,
            eval_fn=eval_fn,
            eval_every=cfg.eval_every,
            seed=cfg.seed,
            callback=callback,
            **kwargs,
        )
    elif cfg.mode == "rl":
        q_ref = true_q.to(model.device)

        def eval_fn(m: VRModel) -> dict[str, Any]:
            return {"q_error": q_error(m.q(), q_ref)}

        stage("fitting (RL)")
        result = fit_rl(
            model,
            rewards=true_r,
            k=cfg.k,
            eval_fn=eval_fn,
            eval_every=cfg.eval_every,
            seed=cfg.seed,
            callback=callback,
            **kwargs,
        )
    else:
        raise ValueError(f"mode: expected 'irl' or 'rl', got {cfg.mode!r}")
    stage("measuring")
    with torch.no_grad():
        q = model.q()
        v = model.backup(q, dim=-1)
        r = model.reward()
        log_policy = boltzmann_log_prob(q, cfg.beta)
        policy = log_policy.exp()
    metrics: dict[str, Any] = {
        "pearson": pearson(r, true_r),
        "spearman": spearman(r, true_r),
        "evd": expected_value_difference(grid.mdp, true_r, r.double().cpu()),
        "policy_agreement": policy_agreement(q.cpu(), true_q),
    }
    if cfg.mode == "irl":
        metrics["nll"] = nll_per_step(log_policy.cpu(), states, actions)
        metrics["nll_true"] = nll_per_step(boltzmann_log_prob(true_q, cfg.beta), states, actions)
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
            "steps": result.steps,
            "best_step": result.best_step,
            "stopped_early": result.stopped_early,
            "fit_seconds": result.seconds,
            "total_seconds": time.perf_counter() - t_start,
            "n_states": grid.mdp.n_states,
            "n_actions": grid.mdp.n_actions,
            "device": str(model.device),
            "seed": cfg.seed,
            "config": asdict(cfg),
        }
    )
    arrays = {"r": r, "v": v, "q": q, "policy": policy, "true_r": true_r, "true_q": true_q}
    return GridRun(metrics, arrays, model, result, grid)
