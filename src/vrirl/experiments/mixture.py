"""Several intentions on the seed paper's object grid: demonstrations from K reward
functions (each emitted by its own object set), a mixture of VR functions fitted by EM
(``vrirl.fit.fit_irl_mixture``), and how well it recovers each reward and each
trajectory's intention."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from sklearn.metrics import adjusted_rand_score

from vrirl.demos import as_pairs
from vrirl.device import resolve_device
from vrirl.envs.grid import ObjectGrid, boltzmann_demos
from vrirl.experiments.grid import GridConfig, is_mixture
from vrirl.fit.mixture import (
    IntentionSelection,
    MixtureResult,
    e_step,
    fit_irl_mixture,
    select_intentions,
    trajectory_log_likelihoods,
)
from vrirl.metrics import pearson
from vrirl.motion import get_motion
from vrirl.solvers import value_iteration
from vrirl.vr import VRModel

__all__ = [
    "MixtureRun",
    "default_split",
    "intention_demos",
    "is_mixture",
    "match_intentions",
    "run_grid_mixture",
]


@dataclass
class MixtureRun:
    """What ``run_grid_mixture`` produced: metrics (JSON-ready), arrays, the fitted
    models and the EM record (and the choice of K, when it was chosen)."""

    metrics: dict[str, Any]
    arrays: dict[str, torch.Tensor]
    models: list[VRModel]
    result: MixtureResult
    selection: IntentionSelection | None
    grid: ObjectGrid


def default_split(k: int) -> tuple[float, ...]:
    """The uneven default share of each intention: 60/30/10 for three; otherwise
    proportional to ``k, k-1, ..., 1``."""
    if k == 3:
        return (0.6, 0.3, 0.1)
    total = k * (k + 1) / 2
    return tuple((k - j) / total for j in range(k))


def _counts(n: int, split: tuple[float, ...]) -> list[int]:
    """``n`` trajectories divided by ``split`` (largest remainders); ``ValueError`` where
    an intention would get none (raising ``n`` instead would change what was asked)."""
    raw = np.asarray(split) * n
    counts = np.floor(raw).astype(int)
    for j in np.argsort(-(raw - counts))[: n - counts.sum()]:
        counts[j] += 1
    if (counts < 1).any():
        j = int(np.argmin(counts))
        shown = ", ".join(f"{w:g}" for w in split[:6]) + (", ..." if len(split) > 6 else "")
        raise ValueError(
            f"trajectories: {n} split {shown} gives intention {j + 1} no trajectory; give "
            "more trajectories"
        )
    return [int(c) for c in counts]


def intention_demos(
    grid: ObjectGrid,
    rewards: torch.Tensor,
    split: tuple[float, ...],
    n_trajectories: int,
    length: int,
    beta: float,
    seed: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Boltzmann demonstrations (eq. 9 on each reward's true Q*) of every intention,
    shuffled together.

    ``rewards [K, S]``, ``split`` the share of each. Returns ``(states [n, L+1],
    actions [n, L], labels [n])`` int64, ``labels`` the intention of each trajectory.
    """
    states, actions, labels = [], [], []
    for j, count in enumerate(_counts(n_trajectories, split)):
        _, q = value_iteration(grid.mdp, rewards[j])
        s, a = boltzmann_demos(grid.mdp, q, count, length, beta, seed=seed * 1000 + j)
        states.append(s)
        actions.append(a)
        labels.append(torch.full((count,), j, dtype=torch.int64))
    gen = torch.Generator().manual_seed(seed)
    perm = torch.randperm(sum(len(x) for x in labels), generator=gen)
    return torch.cat(states)[perm], torch.cat(actions)[perm], torch.cat(labels)[perm]


def assignment_ari(labels: torch.Tensor, assignments: torch.Tensor) -> float | None:
    """The adjusted Rand index of the fitted ``assignments [n]`` against the true
    ``labels [n]``; None where the labels hold one intention: agreement with a partition
    of one block is undefined (scikit-learn's 1.0 for two single blocks is a convention,
    not a recovery)."""
    if len(torch.unique(labels)) < 2:
        return None
    return float(adjusted_rand_score(labels.numpy(), assignments.numpy()))


def match_intentions(corr: np.ndarray, weights: Any = None) -> list[int | None]:
    """The true intention matched to each fitted one, maximising the summed Pearson
    (Hungarian, ``scipy.optimize.linear_sum_assignment``); ``corr [K_fit, K_true]``.
    With more fitted than true intentions the extra ones are matched to None.

    ``weights [K_fit]``: the mixing weights; a component of weight 0 holds no trajectory
    (its network was never fitted, or was emptied) and is matched to None, where its
    random reward could take a true intention from a fitted component. An undefined
    Pearson (a constant reward) counts as -1."""
    live = np.arange(corr.shape[0])
    if weights is not None:
        live = live[np.asarray(weights, dtype=np.float64).reshape(-1) > 0]
    score = np.nan_to_num(np.asarray(corr, dtype=np.float64)[live], nan=-1.0)
    rows, cols = linear_sum_assignment(score, maximize=True)
    match: list[int | None] = [None] * corr.shape[0]
    for r, c in zip(rows, cols, strict=True):
        match[int(live[r])] = int(c)
    return match


def run_grid_mixture(
    cfg: GridConfig,
    callback: Callable[[dict[str, Any]], None] | None = None,
    on_stage: Callable[[str], None] | None = None,
    checkpoint: Path | None = None,
    resume: bool = False,
) -> MixtureRun:
    """Build the grid with ``cfg.intentions`` object sets, sample their demonstrations,
    fit the mixture (K given, or chosen from 1..``max_intentions``) and measure it; the
    EM state saved to, or resumed from, ``checkpoint`` (``fit_irl_mixture``'s)."""
    if cfg.mode != "irl":
        raise ValueError("--intentions: several intentions need --mode irl")
    t_start = time.perf_counter()
    stage = on_stage or (lambda _name: None)
    k_true = cfg.intentions
    # Each intention, true or fitted, needs a trajectory: refused before anything of K's
    # size is built (a K of 10^20 would otherwise fill the memory first).
    asked = [("intentions", k_true)]
    if cfg.fit_intentions == "auto":
        if cfg.trajectories < 2:  # select_intentions scores held-out trajectories
            raise ValueError(
                "trajectories: fit_intentions 'auto' scores each K on held-out trajectories "
                "(a fifth of them); give at least 2"
            )
        asked.append(("max_intentions", cfg.max_intentions))
    elif cfg.fit_intentions is not None:
        asked.append(("fit_intentions", int(cfg.fit_intentions)))
    for name, k in asked:
        if k > cfg.trajectories:
            raise ValueError(
                f"{name}: {k} intentions need at least as many trajectories "
                f"(--trajectories {cfg.trajectories})"
            )
    split = cfg.intention_split or default_split(k_true)
    if len(split) != k_true:
        raise ValueError(
            f"--intention-split: expected {k_true} fractions (one per intention), got {len(split)}"
        )
    stage("building grid")
    grid = ObjectGrid(
        cfg.dims, cfg.size, cfg.n_objects * k_true, cfg.slip, cfg.decay, cfg.gamma, cfg.seed
    )
    true_r = grid.intention_rewards(k_true)
    stage("sampling demonstrations")
    states, actions, labels = intention_demos(
        grid, true_r, split, cfg.trajectories, cfg.length, cfg.beta, cfg.seed
    )

    def make_models(k: int) -> list[VRModel]:
        return [
            VRModel(
                grid.mdp,
                hidden=cfg.hidden,
                activation=cfg.activation,
                device=cfg.device,
                seed=cfg.seed * 100 + j,
            )
            for j in range(k)
        ]

    mixture = _em_options(cfg)
    dev_r = true_r.to(resolve_device(cfg.device)).float()

    def eval_fn(models: list[VRModel], res: MixtureResult) -> dict[str, Any]:
        corr = np.array([[pearson(m.reward(), dev_r[j]) for j in range(k_true)] for m in models])
        match = match_intentions(corr, res.weights)
        row: dict[str, Any] = {
            "pearson": [None if c is None else float(corr[i, c]) for i, c in enumerate(match)]
        }
        if res.responsibilities.shape[0] == len(labels):
            row["ari"] = assignment_ari(labels, res.assignments)
        return row

    selection = None
    t_fit = time.perf_counter()
    if cfg.fit_intentions == "auto":
        k_values = list(range(1, cfg.max_intentions + 1))

        def on_k(k: int) -> None:
            stage(f"fitting K={k} of {k_values[-1]}")

        selection = select_intentions(
            make_models,
            states,
            actions,
            k_values=k_values,
            beta=cfg.beta,
            seed=cfg.seed,
            on_k=on_k,
            eval_fn=eval_fn,
            callback=callback,
            checkpoint=checkpoint,
            resume=resume,
            **mixture,
        )
        k_fit = selection.chosen
        models, result = selection.models[k_fit], selection.results[k_fit]
    else:
        k_fit = k_true if cfg.fit_intentions is None else int(cfg.fit_intentions)
        models = make_models(k_fit)
        stage(f"fitting {k_fit} intentions (EM)")
        result = fit_irl_mixture(
            models,
            states,
            actions,
            beta=cfg.beta,
            seed=cfg.seed,
            eval_fn=eval_fn,
            callback=callback,
            checkpoint=checkpoint,
            resume=resume,
            **mixture,
        )
    fit_seconds = time.perf_counter() - t_fit
    stage("measuring")
    metrics, arrays = _measure(
        grid, models, result, selection, states, actions, labels, true_r, cfg.beta
    )
    metrics.update(
        {
            "fit_seconds": fit_seconds,
            "total_seconds": time.perf_counter() - t_start,
            "n_states": grid.mdp.n_states,
            "n_actions": grid.mdp.n_actions,
            "n_trajectories": len(labels),
            "device": str(models[0].device),
            "seed": cfg.seed,
            "config": asdict(cfg),
        }
    )
    return MixtureRun(metrics, arrays, models, result, selection, grid)


def _em_options(cfg: GridConfig) -> dict[str, Any]:
    """``fit_irl_mixture``'s EM options from the config; its M-steps' ``fit_irl`` options
    (``lr``, ``batch_size``, ``eval_every`` and the config's extras) as ``fit_options``."""
    options: dict[str, Any] = dict(cfg.extra)
    for name in ("lr", "batch_size"):
        if getattr(cfg, name) is not None:
            options[name] = getattr(cfg, name)
    options["eval_every"] = cfg.eval_every
    mixture: dict[str, Any] = {
        "iterations": cfg.em_iterations,
        "restarts": cfg.em_restarts,
        "steps": cfg.em_steps,
        "holdout": cfg.holdout,
        "fit_options": options,
    }
    if cfg.steps is not None:
        mixture["first_steps"] = cfg.steps
    return mixture


def _measure(
    grid: ObjectGrid,
    models: list[VRModel],
    result: MixtureResult,
    selection: IntentionSelection | None,
    states: torch.Tensor,
    actions: torch.Tensor,
    labels: torch.Tensor,
    true_r: torch.Tensor,
    beta: float,
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """The fitted mixture's metrics against the true intentions, and its arrays.

    ``labels``: long ``[n]``, each trajectory's true intention; ``true_r``: ``[K_true, S]``;
    ``beta``: the Boltzmann model's b (eq. 9) under which trajectories are assigned.
    """
    k_true, k_fit = true_r.shape[0], len(models)
    # Every trajectory's posterior under the final mixture (the chosen K was fitted on a
    # training part only: its held-out trajectories are assigned here too).
    mdp = grid.mdp
    pairs = as_pairs(states, actions, mdp.n_states, mdp.n_actions)
    log_lik = trajectory_log_likelihoods(models, pairs, len(labels), get_motion("boltzmann", beta))
    resp, marginal = e_step(log_lik, result.weights)
    assign = resp.argmax(1)
    with torch.no_grad():
        r = torch.stack([m.reward().double().cpu() for m in models])
    corr = np.array([[pearson(r[i], true_r[j]) for j in range(k_true)] for i in range(k_fit)])
    match = match_intentions(corr, result.weights)
    per = [None if c is None else float(corr[i, c]) for i, c in enumerate(match)]
    # Per true intention: its matched fit's Pearson, None where no fitted intention is
    # matched to it (fewer fitted than true), so the minimum is over every true intention
    # (over the matched ones alone, fitting fewer intentions scored better).
    by_true: list[float | None] = [None] * k_true
    for p, c in zip(per, match, strict=True):
        if c is not None:
            by_true[c] = p
    defined = [p for p in by_true if p is not None and not math.isnan(p)]
    counts = torch.bincount(labels, minlength=k_true).double()
    metrics: dict[str, Any] = {
        "intentions": k_true,
        "fit_intentions": k_fit,
        "true_mixing_weights": (counts / counts.sum()).tolist(),
        "mixing_weights": [float(w) for w in result.weights],
        "intention_pearson": per,
        "intention_match": match,
        "true_intention_pearson": by_true,
        # NaN unless every true intention has a defined Pearson (min() would order NaNs
        # by position).
        "min_intention_pearson": min(defined) if len(defined) == k_true else float("nan"),
        "pearson_matrix": corr.tolist(),
        "true_reward_correlation": [
            [pearson(true_r[i], true_r[j]) for j in range(k_true)] for i in range(k_true)
        ],
        "assignment_ari": assignment_ari(labels, assign),
        "log_likelihood": float(marginal.sum()),
        "em_log_likelihood": [row["log_likelihood"] for row in result.history],
        "em_iterations": result.iterations,
        "em_converged": result.converged,
        "m_steps": [row["m_steps"] for row in result.history],
    }
    if result.start is not None:
        metrics["start"] = {
            "log_likelihoods": result.start.log_likelihoods,
            "iterations": result.start.iterations,
            "chosen": result.start.chosen,
            "seconds": result.start.seconds,
            "rule": "EM restarts of a mixture of VR functions linear in the features "
            "(restart 0 from k-means on the scores); the highest training log-likelihood",
        }
    if selection is not None:
        metrics["intention_selection"] = {
            "k": selection.k_values,
            "heldout_ll": selection.heldout_ll,
            "heldout_se": selection.heldout_se,
            "reward_correlation": selection.reward_correlation,
            "distinct": selection.distinct,
            "chosen": selection.chosen,
            "rule": "smallest K within 2 standard errors of the best held-out log-likelihood, "
            "among the K whose fitted rewards are distinct (pairwise Pearson <= 0.9)",
        }
    arrays = {
        "r": r,
        "true_r": true_r,
        "responsibilities": resp,
        "labels": labels,
        "assignments": assign,
    }
    return metrics, arrays
