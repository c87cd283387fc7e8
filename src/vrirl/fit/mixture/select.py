"""The number of intentions, when not known: ``select_intentions`` (held-out
log-likelihood per trajectory; ``vrirl.fit.mixture`` says why not BIC)."""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from vrirl.checks import nonnegative_float, positive_int
from vrirl.demos import holdout_mask
from vrirl.fit.em_checkpoint import EMCheckpoint, em_config
from vrirl.fit.mixture.em import (
    MixtureResult,
    _check_models,
    _check_resume,
    _em_of,
    _motion_setting,
    _motion_without_parameters,
)
from vrirl.fit.mixture.likelihood import (
    _compact,
    _trajectory_pairs,
    e_step,
    trajectory_log_likelihoods,
)
from vrirl.metrics import pearson
from vrirl.motion import MotionModel
from vrirl.vr import VRModel


@dataclass
class IntentionSelection:
    """What ``select_intentions`` found.

    Attributes:
        k_values: the numbers of intentions tried, ascending (every per-K list below
            follows this order).
        heldout_ll: the held-out trajectories' mean log-likelihood per K (nats per
            trajectory, under the mixture fitted on the other trajectories).
        heldout_se: the standard error of each K's paired difference from the best K.
        reward_correlation: per K, the largest Pearson correlation between two of its
            fitted rewards (None for K = 1: no pair).
        distinct: per K, True when that correlation is at most ``duplicate`` (only these
            compete).
        chosen: the smallest distinct K within two standard errors of the best distinct K.
        models, results: per K, the fitted models and their ``MixtureResult``.
        heldout: bool ``[n]``, the held-out trajectories.
    """

    k_values: list[int]
    heldout_ll: list[float]
    heldout_se: list[float]
    reward_correlation: list[float | None]
    distinct: list[bool]
    chosen: int
    models: dict[int, list[VRModel]]
    results: dict[int, MixtureResult]
    heldout: torch.Tensor


def select_intentions(
    make_models: Callable[[int], Sequence[VRModel]],
    states: Any,
    actions: Any = None,
    *,
    k_values: Sequence[int] = (1, 2, 3, 4, 5),
    heldout: float = 0.2,
    beta: float = 1.0,
    motion: str | MotionModel = "boltzmann",
    seed: int = 0,
    duplicate: float = 0.9,
    on_k: Callable[[int], None] | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    resume: bool = False,
    **mixture: Any,
) -> IntentionSelection:
    """Choose the number of intentions by held-out log-likelihood over trajectories.

    Args:
        make_models: ``make_models(K)`` -> K fresh tabular ``VRModel``s on one MDP.
        states, actions: trajectories, as ``fit_irl_mixture`` takes them.
        k_values: the candidate numbers of intentions (default 1 to 5), in any order
            (fitted and reported in ascending order); a repeated value is refused
            (``ValueError`` naming ``k_values``).
        heldout: the fraction of trajectories scored, never fitted (default 0.2; the one
            hold-out draw, ``vrirl.demos.holdout_mask``).
        beta, motion, seed: as in ``fit_irl_mixture``.
        duplicate: a K with two fitted rewards correlated above this (Pearson; default
            0.9) found one intention twice and does not compete.
        on_k: called with each K before its fit (progress).
        checkpoint, resume: as in ``fit_irl_mixture``, one file for every K (each K's EM
            state an entry of it): a resumed selection takes the finished K whole and
            continues the others.
        mixture: further ``fit_irl_mixture`` keywords.

    Returns:
        ``IntentionSelection``: for each K the held-out trajectories' mean
        ``log sum_k w_k p(tau | k)``; among the K whose fitted rewards are distinct, the
        chosen K is the smallest whose mean is within two standard errors of the best
        one's (paired per-trajectory differences), since a larger mixture fits at least
        as well in expectation and only its significant gains count.
    """
    given = [positive_int(v, "k_values") for v in k_values]
    if not given:
        raise ValueError("k_values: expected at least one number of intentions")
    repeated = sorted({kk for kk in given if given.count(kk) > 1})
    if repeated:
        # Each K has one result, one score and one checkpoint entry: a repeat would
        # overwrite the other's and be scored twice.
        raise ValueError(f"k_values: expected distinct numbers of intentions, got {repeated} twice")
    # Ascending, so that "the smallest K within two SE" is the first qualifying one and
    # the choice (and every per-K list reported) does not depend on the order given.
    k_values = sorted(given)
    first = list(make_models(k_values[0]))
    mdp = first[0].mdp
    pairs, n = _trajectory_pairs(states, actions, mdp)
    mask = holdout_mask(pairs.group, nonnegative_float(heldout, "heldout"), seed)
    if mask is None:
        raise ValueError("heldout: expected a positive fraction and two or more trajectories")
    held_traj = torch.zeros(n, dtype=torch.bool)
    held_traj[pairs.group[mask]] = True
    train, n_train = _compact(pairs.take(~mask))
    held, n_held = _compact(pairs.take(mask))
    mot = _motion_without_parameters(motion, beta)
    em, callbacks = _em_of(seed, mixture)
    _check_resume(checkpoint, resume)
    store = None
    if checkpoint is not None:
        settings = {
            **em.settings(),
            "k_values": k_values,
            "heldout": float(heldout),
            "beta": float(beta),
            "motion": _motion_setting(motion),
        }
        config = em_config(mdp, train, first, settings)
        store = EMCheckpoint(checkpoint, config, k_values, resume=resume)
    scores: dict[int, torch.Tensor] = {}
    models_by_k: dict[int, list[VRModel]] = {}
    results: dict[int, MixtureResult] = {}
    for i, kk in enumerate(k_values):
        if on_k is not None:
            on_k(kk)
        models = first if i == 0 else list(make_models(kk))
        if len(models) != kk:
            raise ValueError(f"make_models({kk}): returned {len(models)} models")
        models = _check_models(models)
        res = em.fit(models, train, n_train, beta, motion, mot, *callbacks, store)
        log_lik = trajectory_log_likelihoods(models, held, n_held, mot)
        scores[kk] = e_step(log_lik, res.weights)[1]
        models_by_k[kk], results[kk] = models, res
    means = [float(scores[kk].mean()) for kk in k_values]
    corr = [_largest_correlation(models_by_k[kk]) for kk in k_values]
    distinct = [c is None or c <= duplicate for c in corr]
    if not any(distinct):
        distinct = [True] * len(k_values)
    best = max((i for i in range(len(k_values)) if distinct[i]), key=lambda i: means[i])
    ses = []
    for kk in k_values:
        diff = scores[k_values[best]] - scores[kk]
        ses.append(float(diff.std() / math.sqrt(n_held)) if n_held > 1 else 0.0)
    # min, not the first listed: the rule is the smallest qualifying K (k_values is
    # sorted above; min keeps the rule true on its own).
    chosen = min(
        kk
        for i, kk in enumerate(k_values)
        if distinct[i] and means[best] - means[i] <= 2.0 * ses[i]
    )
    return IntentionSelection(
        k_values, means, ses, corr, distinct, chosen, models_by_k, results, held_traj
    )


def _largest_correlation(models: Sequence[VRModel]) -> float | None:
    """The largest Pearson correlation between two of the models' rewards (eq. 8); None
    where no pair has one (one model, or every pair with one constant reward).

    A constant reward has no Pearson with another (NaN): two constant rewards are one
    intention twice (1, a duplicate), a constant and a varying one are not (no value).
    NaN must not reach ``max``, whose answer would then depend on the models' order."""
    if len(models) < 2:
        return None
    with torch.no_grad():
        rewards = [m.reward() for m in models]
    constant = [bool(r.max() == r.min()) for r in rewards]
    found = []
    for i in range(len(models)):
        for j in range(i + 1, len(models)):
            if constant[i] and constant[j]:
                found.append(1.0)
            elif not (constant[i] or constant[j]):
                found.append(pearson(rewards[i], rewards[j]))
    found = [c for c in found if not math.isnan(c)]
    return max(found) if found else None
